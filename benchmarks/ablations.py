"""Baselines and ablations under one reduced protocol (the analogue of the paper's Tables 2, 4).

    .venv/bin/python benchmarks/ablations.py DATA_DIR --runs RUNS_DIR [--jobs 2] [--epochs 6]

Every variant is trained with the same data, epochs, batch, crops and learning-rate schedule
(the *reduced protocol*: the default TrainConfig except ``epochs`` and ``lr_decay_epoch`` =
epochs − 1), then evaluated with the evaluation protocol on Test-A and Test-B, plus a style
swap on Test-B (each unseen speaker animated with the next unseen speaker's reference: a model
that adapts has own-style LVE < swapped-style LVE). Variants (config overrides):

- ``full``: StyleSpeaker as shipped (seeds 0, 1, 2);
- ``onehot``: FaceFormer-style one-hot speaker embedding instead of the reference (unseen
  speakers: the mean training speaker) (seeds 0, 1, 2);
- ``no_primitives``: style added to the features (z^s = z + Linear(Ŝ_g)), no primitive table;
- ``no_sa``: no audio-condition enhancement (α = 0: Ŝ_g = S_r);
- ``no_trend``: velocity loss (R = 1) instead of the trend loss (R = 5);
- ``no_local``: plain (global) contrastive loss instead of the local one (k = ∞);
- ``feedback_motion``: the decoder reads the previous frame's motion (FaceFormer), trained
  with teacher forcing — the design the shipped model left (docs/model.md);
- ``centred``: the style extractors read motion minus its per-vertex mean
  (``style.centre_motion``) — a variant tried for real references, not kept.

Runs are cached in RUNS_DIR (a finished run with its ``eval.json`` is not redone), trained as
subprocesses of ``python -m stylespeaker.cli train``, ``--jobs`` at a time with one thread
each. Writes ``docs/results/ablations.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

VARIANTS: dict[str, dict[str, Any]] = {
    "full": {},
    "onehot": {"model": {"style": {"source": "onehot"}}},
    "no_primitives": {"model": {"style": {"infusion": "additive"}}},
    "no_sa": {"model": {"style": {"alpha": 0.0}}},
    "no_trend": {"loss": {"trend_orders": 1}},
    "no_local": {"loss": {"lcon_window": None}},
    "feedback_motion": {"model": {"decoder": {"feedback": "motion"}}},
    "centred": {"model": {"style": {"centre_motion": True}}},
}
SEEDS = {"full": (0, 1, 2), "onehot": (0, 1, 2)}
LABELS = {"full": "StyleSpeaker (full)", "onehot": "one-hot speaker (FaceFormer-style)",
          "no_primitives": "w/o style primitives", "no_sa": "w/o S_a enhancement",
          "no_trend": "w/o L_tre (velocity loss)", "no_local": "w/o local contrast (plain)",
          "feedback_motion": "FaceFormer feedback, teacher-forced",
          "centred": "centred style input (tried, not kept)"}
METRICS = ("lve_mm", "fve_mm", "fdd_abs", "fdtw_mm", "ffe")


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def run_one(data: str, runs: Path, variant: str, seed: int, epochs: int) -> dict[str, Any]:
    name = f"{variant}_s{seed}"
    out = runs / name
    done = out / "eval.json"
    if done.is_file():
        return json.loads(done.read_text())
    # the mel encoder: the documented ablations were run with it (the default is Whisper now)
    cfg = merge({"epochs": epochs, "lr_decay_epoch": epochs - 1, "seed": seed,
                 "num_threads": 1, "model": {"audio": {"kind": "mel"}}}, VARIANTS[variant])
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation_config.json").write_text(json.dumps(cfg, indent=1))
    env = _bench.thread_env(1)
    t0 = time.time()
    if not (out / "run" / "best" / "model.safetensors").is_file():
        again = "--resume" if (out / "run" / "train_state.json").is_file() else "--force"
        subprocess.run([sys.executable, "-m", "stylespeaker.cli", "train", data, "-o",
                        str(out / "run"), "--config", str(out / "ablation_config.json"),
                        "--quiet", again], check=True, env=env)
    train_s = time.time() - t0
    res = subprocess.run([sys.executable, __file__, data, "--runs", str(runs), "--evaluate",
                          str(out / "run" / "best")], check=True, env=env, capture_output=True,
                         text=True)
    result = json.loads(res.stdout.strip().splitlines()[-1])
    result.update(variant=variant, seed=seed, train_wall_s=round(train_s, 1))
    done.write_text(json.dumps(result, indent=1))
    return result


def evaluate_run(data: str, ckpt_dir: str) -> dict[str, Any]:
    """Test-A, Test-B and the Test-B style swap of one checkpoint (in this process)."""
    from style_check import SwappedStyle, test_b_swap  # benchmarks/ is on sys.path

    from stylespeaker.model.checkpoint import load_checkpoint
    from stylespeaker.model.datasets import open_dataset
    from stylespeaker.model.evaluate import ModelPredictor, evaluate

    _bench.set_threads(1)
    ckpt = load_checkpoint(ckpt_dir)
    model = ckpt.build_model("cpu").eval()
    index = open_dataset(data)
    base = ModelPredictor(model, "cpu", speakers=list(ckpt.speakers))
    out: dict[str, Any] = {}
    for split in ("test-a", "test-b"):
        out[split] = evaluate(base, index, split)["metrics"]
    _, _, swap = test_b_swap(index)
    out["test-b-swapped"] = evaluate(SwappedStyle(base, swap), index, "test-b")["metrics"]
    return out


def mean_std(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{np.mean(values):.3f} ± {np.std(values, ddof=1):.3f}"


def main() -> None:
    ap = _bench.parser(__doc__, out="docs/results")
    ap.add_argument("data")
    ap.add_argument("--runs", required=True, help="folder for the runs (cached)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--only", help="comma-separated variants to run (default: all); the "
                    "table is written from every cached run")
    ap.add_argument("--evaluate", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.evaluate:
        print(json.dumps(evaluate_run(args.data, args.evaluate)))
        return
    runs = Path(args.runs)
    jobs = [(v, s) for v in VARIANTS for s in SEEDS.get(v, (0,))]
    only = set(args.only.split(",")) if args.only else set(VARIANTS)
    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(lambda j: run_one(args.data, runs, j[0], j[1], args.epochs),
                      [j for j in jobs if j[0] in only]))
    results = [json.loads((runs / f"{v}_s{s}" / "eval.json").read_text()) for v, s in jobs
               if (runs / f"{v}_s{s}" / "eval.json").is_file()]
    by: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by.setdefault(r["variant"], []).append(r)
    lines = [
        "# Baselines and ablations (reduced protocol)", "",
        _bench.generated_by(f"benchmarks/ablations.py {args.data} --runs {args.runs} --epochs "
                            f"{args.epochs}", _bench.timestamp(), _bench.machine_cores())
        + f"; {len(results)} runs, "
        f"{sum(r.get('train_wall_s', 0) for r in results) / 60:.0f} min of training in all "
        "(one thread each, two at a time on a shared machine).", "",
        f"**Protocol**: the default corpus (`stylespeaker corpus synth`, 36 training + 8 unseen "
        f"speakers), the default TrainConfig except **{args.epochs} epochs** (lr × 0.25 after "
        f"epoch {args.epochs - 1}) — the shipped checkpoint trains 50 — same data, crops, "
        "batch and schedule for every variant; evaluation protocol of docs/metrics.md "
        "(Test-A: seen speakers, reference = their first training sentence; Test-B: unseen "
        "speakers, reference = their first Test-B sentence). Mean ± sample std over seeds "
        "where there are 3 (full model and one-hot baseline), else seed 0. *Swap* = Test-B "
        "LVE when each unseen speaker is animated with the next unseen speaker's reference: "
        "own-style LVE below it means the style reference is used.", ""]
    for split, title in (("test-a", "Test-A (seen speakers)"),
                         ("test-b", "Test-B (unseen speakers)")):
        lines += [f"### {title}", "",
                  "| model | seeds | LVE (mm) ↓ | FVE (mm) ↓ | \\|FDD\\| (mm²) ↓ | FDTW (mm) ↓ "
                  "| FFE (mm²) ↓ |" + (" swapped-style LVE (mm) |" if split == "test-b"
                                       else ""),
                  "|---|---:|---:|---:|---:|---:|---:|" + ("---:|" if split == "test-b"
                                                           else "")]
        for v, rs in by.items():
            cells = [mean_std([r[split][m] for r in rs]) for m in METRICS]
            if split == "test-b":
                cells.append(mean_std([r["test-b-swapped"]["lve_mm"] for r in rs]))
            lines.append(f"| {LABELS[v]} | {len(rs)} | " + " | ".join(cells) + " |")
        lines.append("")
    _bench.write_json(args.out / "ablations.json", {"epochs": args.epochs, "runs": results},
                      indent=1, newline=False)
    md = args.out / "ablations.md"
    _bench.write_text(md, _bench.with_notes("\n".join(lines) + "\n", md, "<!-- discussion -->"))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
