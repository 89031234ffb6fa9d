"""Compare checkpoints trained with and without front-end reference views (one table).

    .venv/bin/python benchmarks/views_compare.py [--root docs/benchmarks/views]

Reads, per variant folder ``ROOT/<variant>/``, the JSON outputs of the committed scripts run
on that variant's checkpoint (same corpus, same front end):

- ``eval.json``: ``benchmarks/eval_checkpoint.py DATA CKPT`` (Test-A / Test-B LVE, clean
  references);
- ``video_adaptation.json``: ``benchmarks/video_adaptation_check.py --checkpoint CKPT``
  (16 rendered speakers, styles via the front end or from the clean motion, scored against
  the true motion);
- ``real_media.json``: ``benchmarks/real_media_check.py --checkpoint CKPT`` (the 8 real clips);
- ``style_domain_gap.json``: ``benchmarks/style_domain_gap.py --steps 0 --checkpoint CKPT``
  (how far the front end moves S_r, against the spacing of the training speakers' centres).

and writes ``ROOT/../reference_views.md``: one row per variant (folder names sorted; a
``variants.json`` there may give each a label and its training command).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench


def _load(folder: Path, name: str) -> Any:
    return json.loads((folder / name).read_text(encoding="utf-8"))


def summarise(folder: Path) -> dict[str, float]:
    """The numbers of one variant."""
    ev = _load(folder, "eval.json")
    model_rows = [r for r in ev if not str(r.get("checkpoint", "")).startswith("baseline")]
    lve = {}
    for r in model_rows:
        lve.setdefault(r["split"], r["metrics"]["lve_mm"])
    va = {r["styles_from"]: r for r in _load(folder, "video_adaptation.json")["rows"]}
    rm = _load(folder, "real_media.json")
    ranks = sorted(r["own_rank"] for r in rm["rows"])
    gap = _load(folder, "style_domain_gap.json")
    ss = rm["style_space"]
    return {
        "test_a": lve["test-a"], "test_b": lve["test-b"],
        "va_front_own": va["front end"]["own_lve_mm"],
        "va_front_other": va["front end"]["other_lve_mm"],
        "va_front_better": va["front end"]["own_better_clips"],
        "va_clean_own": va["clean"]["own_lve_mm"], "va_clean_other": va["clean"]["other_lve_mm"],
        "va_clean_better": va["clean"]["own_better_clips"],
        "rm_gap_r": rm["mean_own_gap_r"], "rm_own": rm["mean_own_lve_mm"],
        "rm_other": rm["mean_other_lve_mm"],
        "rm_median_rank": (ranks[(len(ranks) - 1) // 2] + ranks[len(ranks) // 2]) / 2,
        "rm_spread": ss["real_pairwise"] / ss["centre_pairwise"],
        "gap_rel": gap["gap_all_before"] / gap["centre_spacing_sq"],
    }


def markdown(rows: list[tuple[str, str, dict[str, float]]]) -> str:
    lines = [
        "# Front-end reference views: do they help adaptation from video?", "",
        _bench.generated_by("benchmarks/views_compare.py") + " from the JSON outputs of the "
        "committed scripts (`docs/benchmarks/views/<variant>/`), each run on that variant's "
        "checkpoint with the current front end (mirror-averaged landmarks). All variants: the "
        "default TrainConfig and seed on the same synthetic corpus (36 speakers), 50 epochs, "
        "one CPU thread; *views* variants draw a training item's style reference from "
        "`reference_views/` (10 sentences per speaker rendered and reconstructed by the front "
        "end, `stylespeaker corpus views`) with the given probability.", "",
        "Columns: Test-A / Test-B LVE (mm, clean references, `eval_checkpoint.py`). *Rendered "
        "speakers* (`video_adaptation_check.py`, 16 speakers the corpus never contains, scored "
        "against the true motion): own-style vs other-style LVE (mm) and the clips where the "
        "own style is better, with the style taken through the front end or from the clean "
        "motion. *Real clips* (`real_media_check.py`, 8 clips, pseudo ground truth = the front "
        "end's reconstruction): inner-lip gap r, own vs other LVE, the own style's median rank "
        "of 8, and the real styles' pairwise spread relative to the training speakers'. "
        "*Gap*: ‖S_r(front end) − S_r(clean)‖² over the mean squared distance between training "
        "speakers' centres (`style_domain_gap.py`, 40 rendered clips).", "",
        "| variant | Test-A | Test-B | rendered, via front end: own / other (better) | "
        "rendered, clean: own / other (better) | real: gap r | real: own / other | real: "
        "median rank | real: style spread | gap |",
        "|---|---:|---:|---|---|---:|---|---:|---:|---:|",
    ]
    for _, label, s in rows:
        lines.append(
            f"| {label} | {s['test_a']:.3f} | {s['test_b']:.3f} | "
            f"{s['va_front_own']:.3f} / {s['va_front_other']:.3f} "
            f"({s['va_front_better']}/16) | {s['va_clean_own']:.3f} / "
            f"{s['va_clean_other']:.3f} ({s['va_clean_better']}/16) | {s['rm_gap_r']:.3f} | "
            f"{s['rm_own']:.2f} / {s['rm_other']:.2f} | {s['rm_median_rank']:g} | "
            f"{100 * s['rm_spread']:.0f} % | {s['gap_rel']:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = _bench.parser(__doc__)
    ap.add_argument("--root", type=Path, default=_bench.DOCS / "views")
    a = ap.parse_args()
    labels: dict[str, str] = {}
    vj = a.root / "variants.json"
    if vj.exists():
        labels = {k: v["label"] for k, v in json.loads(vj.read_text()).items()}
    rows = [(d.name, labels.get(d.name, d.name), summarise(d))
            for d in sorted(p for p in a.root.iterdir() if p.is_dir())]
    out = a.root.parent / "reference_views.md"
    _bench.write_text(out, _bench.with_notes(markdown(rows) + "\n", out, "<!-- notes -->",
                                             new="\n"))
    print(out.read_text(encoding="utf-8"))


if __name__ == "__main__":
    main()
