"""Does the style path work? Own-style versus swapped-style animation of unseen speakers.

    .venv/bin/python benchmarks/style_check.py DATA_DIR CKPT_DIR [--out docs/results --name N]

For every Test-B speaker (unseen in training) each scored sentence is animated twice with
the evaluation protocol's reference (the speaker's first Test-B sentence): once with the
speaker's **own** reference and once with the reference of **another** Test-B speaker (the
next one in id order). If the model adapts, own-style LVE is lower than swapped-style LVE
and the two animations differ by a sizeable fraction of the motion. It also reports how much
the primitive attention π varies across the training speakers' style centres and the Test-B
references (a collapsed style path gives the same π for everyone).

Writes ``<out>/<name>_style.json`` and ``<out>/<name>_style.md``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.model.checkpoint import load_checkpoint
from stylespeaker.model.datasets import DatasetIndex, SequenceInfo, open_dataset
from stylespeaker.model.evaluate import ModelPredictor, PredictionInput, evaluate


def test_b_swap(index: DatasetIndex) -> tuple[dict[str, SequenceInfo], dict[str, np.ndarray],
                                               dict[str, np.ndarray]]:
    """Test-B protocol references (each unseen speaker's first sentence by id), their
    motions, and per speaker the reference motion of the next unseen speaker in id order
    (the swap)."""
    seqs = index.split("test-b")
    subjects = sorted({s.subject for s in seqs})
    refs = {s: min((q for q in seqs if q.subject == s), key=lambda q: q.id) for s in subjects}
    motion = {s: index.load(r).motion.astype(np.float32) for s, r in refs.items()}
    swap = {s: motion[subjects[(i + 1) % len(subjects)]] for i, s in enumerate(subjects)}
    return refs, motion, swap


class SwappedStyle:
    """A predictor that replaces the reference motion by another speaker's reference."""

    def __init__(self, inner: ModelPredictor, swap: dict[str, np.ndarray]) -> None:
        self.inner, self.swap = inner, swap
        self.name = "swapped-style"
        self.sample_rate = inner.sample_rate
        self.last: dict[str, np.ndarray] = {}

    def predict(self, inp: PredictionInput) -> np.ndarray:
        out = self.inner.predict(dataclasses.replace(inp, reference_motion=self.swap[inp.subject]))
        self.last[inp.id] = out
        return out


class Recording:
    def __init__(self, inner: ModelPredictor) -> None:
        self.inner, self.name, self.sample_rate = inner, "own-style", inner.sample_rate
        self.last: dict[str, np.ndarray] = {}

    def predict(self, inp: PredictionInput) -> np.ndarray:
        out = self.inner.predict(inp)
        self.last[inp.id] = out
        return out


def pi_stats(pi: torch.Tensor) -> dict[str, float]:
    """π (N, e): how different the rows are."""
    p = pi.double()
    ent = -(p * p.clamp_min(1e-12).log()).sum(1)
    return {"n": int(p.shape[0]),
            "mean_max_weight": float(p.max(1).values.mean()),
            "distinct_argmax": int(len(set(p.argmax(1).tolist()))),
            "mean_entropy_nats": float(ent.mean()),
            "mean_pairwise_l1": float(torch.cdist(p, p, p=1).sum() / max(1, p.shape[0] *
                                                                        (p.shape[0] - 1)))}


def main() -> None:
    ap = _bench.parser(__doc__, out="docs/results")
    ap.add_argument("data")
    ap.add_argument("checkpoint")
    ap.add_argument("--name", default=None)
    ap.add_argument("--max-sentences", type=int, default=None,
                    help="score at most this many sentences per speaker (default all)")
    args = ap.parse_args()
    _bench.set_threads(1)
    t0 = time.time()
    ckpt = load_checkpoint(args.checkpoint)
    model = ckpt.build_model("cpu").eval()
    index = open_dataset(args.data)
    seqs = index.split("test-b")
    refs, ref_motion, swap = test_b_swap(index)
    subjects = list(refs)
    if args.max_sentences:
        keep = set()
        for s in subjects:
            own = sorted(q.id for q in seqs if q.subject == s and q.id != refs[s].id)
            keep |= set(own[: args.max_sentences])
        index = dataclasses.replace(index, sequences=[q for q in index.sequences
                                                      if q.split != "test-b" or q.id in keep
                                                      or q.id == refs[q.subject].id])
    base = ModelPredictor(model, "cpu")
    own_p, other_p = Recording(base), SwappedStyle(base, swap)
    own = evaluate(own_p, index, "test-b")
    other = evaluate(other_p, index, "test-b")
    per = []
    for a, b in zip(own["per_sequence"], other["per_sequence"], strict=True):
        sample = index.load(a["id"])
        gt = sample.motion
        diff = np.sqrt(((own_p.last[a["id"]] - other_p.last[a["id"]]) ** 2).sum(-1)).mean()
        rms = np.sqrt((gt ** 2).sum(-1).mean())
        per.append({"id": a["id"], "subject": a["subject"], "own_lve_mm": a["lve_mm"],
                    "other_lve_mm": b["lve_mm"], "swap_change_rel": float(diff / rms)})
    by_subject = {}
    for s in subjects:
        rows = [r for r in per if r["subject"] == s]
        by_subject[s] = {k: float(np.mean([r[k] for r in rows]))
                         for k in ("own_lve_mm", "other_lve_mm", "swap_change_rel")}
    with torch.no_grad():
        ref_styles = torch.stack([model.speaker_style(torch.as_tensor(m)[None])[0]
                                  for m in ref_motion.values()])
        stats = {"test_b_references": pi_stats(model.primitive_weights(ref_styles)),
                 "training_centres": pi_stats(model.primitive_weights(ckpt.centres.float()))}
    result = {
        "checkpoint": str(ckpt.path), "data": args.data,
        "own_lve_mm": own["metrics"]["lve_mm"], "other_lve_mm": other["metrics"]["lve_mm"],
        "own_better_fraction": float(np.mean([r["own_lve_mm"] < r["other_lve_mm"]
                                              for r in per])),
        "own_better_speakers": int(sum(v["own_lve_mm"] < v["other_lve_mm"]
                                       for v in by_subject.values())),
        "speakers": len(subjects),
        "mean_swap_change_rel": float(np.mean([r["swap_change_rel"] for r in per])),
        "pi": stats, "by_subject": by_subject, "per_sequence": per,
        "wall_s": round(time.time() - t0, 1),
    }
    name = _bench.run_name(args.name, args.checkpoint)
    _bench.write_json(args.out / f"{name}_style.json", result, indent=1, newline=False)
    lines = [f"# Style check: `{name}`", "",
             _bench.generated_by(f"benchmarks/style_check.py {args.data} {args.checkpoint}",
                                 _bench.timestamp(), _bench.machine_torch())
             + f"; {result['wall_s']} s. Test-B (unseen speakers), "
             f"{len(per)} sentences; own style = the speaker's protocol reference, swapped = "
             "the next Test-B speaker's reference.", "",
             "| speaker | own-style LVE (mm) | swapped-style LVE (mm) | "
             "change by swap (× motion RMS) |",
             "|---|---:|---:|---:|"]
    for s, v in by_subject.items():
        lines.append(f"| {s} | {v['own_lve_mm']:.3f} | {v['other_lve_mm']:.3f} | "
                     f"{v['swap_change_rel']:.3f} |")
    lines += [f"| **all** | **{result['own_lve_mm']:.3f}** | **{result['other_lve_mm']:.3f}** | "
              f"**{result['mean_swap_change_rel']:.3f}** |", "",
              f"Own style better on {result['own_better_speakers']}/{len(subjects)} speakers and "
              f"{100 * result['own_better_fraction']:.0f} % of sentences.", "",
              "Primitive attention π:", "",
              "| styles | n | mean max weight | distinct argmax | mean entropy (nats) | "
              "mean pairwise L1 |", "|---|---:|---:|---:|---:|---:|"]
    for k, v in stats.items():
        lines.append(f"| {k} | {v['n']} | {v['mean_max_weight']:.3f} | {v['distinct_argmax']} "
                     f"| {v['mean_entropy_nats']:.3f} | {v['mean_pairwise_l1']:.3f} |")
    _bench.write_text(args.out / f"{name}_style.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
