"""How much of the real-clip style effect is the held mouth offset (issue 13 diagnostic).

    python benchmarks/style_offset_share.py [--checkpoint DIR ...] [--out docs/benchmarks]

The real-media benchmark (``real_media_check.py``) scores an animation of a clip's second half
against the front end's reconstruction of it: lip vertex error (LVE, mm) with the own style
(from the first half) and with the other clips' styles. Its lips differ from the truth in two
ways: where they are on average over the half (the held offset; a per-vertex mean over frames)
and how they move about that mean. This scores the same cases (the same clips, in sync, the
same references) four ways:

- *LVE*: as the benchmark (max over lip vertices of the per-frame error, mean over frames);
- *dynamic LVE*: the same after removing each sequence's own per-vertex mean over its frames
  (prediction and truth alike), so only the motion about the held pose counts;
- *offset*: max over lip vertices of the distance between the two per-vertex means (mm);
- *with held-offset transfer*: LVE after adding to each style's animation that style's held
  correction (:func:`held_correction`: the reference's mean pose minus the model's mean pose
  for the reference's own speech in that style; parameter-free, uses the reference's audio),
  a test of carrying the held pose by a path of its own.

For each: the own style's margin below the mean of the other styles and the number of clips on
which the own style ranks in the best quarter. If the own style's advantage lives in *offset*
and vanishes in *dynamic LVE*, the benchmark's per-clip bars reward copying the reference's
held mouth pose, not its manner of moving.

``--corpora DIR ...`` adds, for training corpora, how far apart their speakers' held lower-face
offsets are (:func:`held_offsets`): the cue that the pseudo-speakers' ``--rest-range`` turns
down (docs/corpus.md).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import _bench
import numpy as np
from real_media_check import group_of, pairwise, split_clip

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import load_model
from stylespeaker.model import metrics as M
from stylespeaker.reconstruction.face_model import load_face_model


def held_offsets(corpus: str | Path) -> np.ndarray:
    """(S, 3L) each training speaker's held lower-face offset (mm): its mean displacement from
    its template over all its train frames, with the face model's identity + rigid span
    removed (what ``style.invariant_offsets`` ignores), on the lower-face vertices."""
    from stylespeaker.model.corpus import layout as L
    from stylespeaker.model.corpus.pseudo_speakers import LOWER_REGIONS
    from stylespeaker.model.offsets import split_basis

    fm = load_face_model()
    B = split_basis(fm).numpy()
    low = np.unique(np.concatenate([fm.regions[r] for r in LOWER_REGIONS]))
    d = Path(corpus)
    meta = L.read_metadata(d / L.METADATA)
    tpl = L.read_templates(d / L.TEMPLATES)
    sums: dict[str, list[Any]] = {}
    for uid in meta["splits"]["train"]:
        s = meta["utterances"][uid]["subject"]
        v = L.read_vertices(d / L.VERTICES_DIR / f"{uid}.npy") - tpl[s]
        acc = sums.setdefault(s, [0.0, 0])
        acc[0] = acc[0] + v.sum(0)
        acc[1] += len(v)
    out = []
    for _, (tot, n) in sorted(sums.items()):
        o = (np.asarray(tot, np.float64) / n).reshape(-1)
        o = o - B @ (B.T @ o)
        out.append(o.reshape(-1, 3)[low].reshape(-1) * 1000.0)
    return np.array(out)


def three_errors(g: np.ndarray, p: np.ndarray, lips: np.ndarray) -> dict[str, float]:
    """LVE, dynamic LVE and offset (mm) of a prediction ``p`` against the truth ``g``: (T, V, 3)
    motion in mm, ``lips`` the vertex indices."""
    return {"lve": M.lve(g, p, lips),
            "dynamic": M.lve(g - g.mean(0), p - p.mean(0), lips),
            "offset": float(np.linalg.norm(g.mean(0)[lips] - p.mean(0)[lips], axis=-1).max())}


def scores(case: Any, styles: list[Any], lm: Any, lips: np.ndarray,
           held: list[np.ndarray]) -> dict[str, list[float]]:
    """:func:`three_errors` of ``case`` animated with each of ``styles`` (index 0 = its own),
    and ``transfer``: the LVE of the animation plus that style's held correction (``held``:
    one (V, 3) offset in metres per style, :func:`held_correction`)."""
    gt = (case.truth.vertices - case.truth.template) * 1000
    out: dict[str, list[float]] = {k: [] for k in ("lve", "dynamic", "offset", "transfer")}
    for j, st in enumerate(styles):
        pred = animate(case.speech, [st], lm, on_warning=lambda m: None)
        T = min(pred.num_frames, gt.shape[0])
        p = (pred.vertices[:T] - pred.template) * 1000
        for k, v in three_errors(gt[:T], p, lips).items():
            out[k].append(v)
        out["transfer"].append(M.lve(gt[:T], p + held[j] * 1000, lips))
    return out


def held_correction(ref_case: Any, style: Any, lm: Any) -> np.ndarray:
    """(V, 3) metres: the reference's mean pose minus the model's mean pose when it animates
    the reference's own speech with the reference's style — what the style did not carry of
    where this person holds the face. Parameter-free; needs the reference's audio.

    ``ref_case``: the clip split the other way round (its scored half = the reference half)."""
    pred = animate(ref_case.speech, [style], lm, on_warning=lambda m: None)
    truth = ref_case.truth
    T = min(pred.num_frames, truth.num_frames)
    return ((truth.vertices[:T] - truth.template).mean(0)
            - (pred.vertices[:T] - pred.template).mean(0))


def run(checkpoint: str, lips: np.ndarray) -> dict[str, Any]:
    lm = load_model(checkpoint, "cpu")
    pairs = [(split_clip(v, v.name, group_of(v.name), lm),
              split_clip(v, v.name, group_of(v.name), lm, swap=True))
             for v in _bench.real_clips()]
    pairs = [(c, r) for c, r in pairs if c is not None and r is not None]
    cases = [c for c, _ in pairs]
    held = {c.name: held_correction(r, c.style, lm) for c, r in pairs}
    quarter = max(1, len(cases) // 4)
    per: dict[str, dict[str, list[Any]]] = {}
    rows = []
    for c in cases:
        others = [o for o in cases if o is not c]
        s = scores(c, [c.style, *[o.style for o in others]], lm, lips,
                   [held[c.name], *[held[o.name] for o in others]])
        row = {"clip": c.name}
        for k, v in s.items():
            rank = 1 + int(sum(x < v[0] for x in v[1:]))
            d = per.setdefault(k, {"own": [], "other": [], "rank": []})
            d["own"].append(v[0])
            d["other"].append(float(np.mean(v[1:])))
            d["rank"].append(rank)
            row[k] = {"own": v[0], "other": float(np.mean(v[1:])), "rank": rank}
        rows.append(row)
    summ = {}
    for k, d in per.items():
        own, other = float(np.mean(d["own"])), float(np.mean(d["other"]))
        summ[k] = {"own": own, "other": other, "below": 1 - own / other,
                   "best_quarter": int(sum(r <= quarter for r in d["rank"]))}
    return {"checkpoint": checkpoint, "clips": len(cases), "quarter_rank": quarter,
            "summary": summ, "rows": rows}


def markdown(res: dict[str, Any]) -> str:
    lines = ["# How much of the real-clip style effect is the held mouth offset", "",
             _bench.generated_by("benchmarks/style_offset_share.py", res["date"],
                                 res["machine"]) + f"; {res['wall_s']:.0f} s.", "",
             (__doc__ or "").split("\n\n", 2)[2].strip(), "",
             "Without `--checkpoint` only the shipped model is scored; other rows are training "
             "runs of docs/results/default.md (not shipped), named by their label.", "",
             "| checkpoint | LVE own / other (below), best quarter | dynamic LVE own / other "
             "(below), best quarter | offset own / other (below), best quarter | LVE with "
             "held-offset transfer own / other (below), best quarter |",
             "|---|---|---|---|---|"]
    for r in res["runs"]:
        cells = []
        for k in ("lve", "dynamic", "offset", "transfer"):
            s = r["summary"][k]
            cells.append(f"{s['own']:.2f} / {s['other']:.2f} ({100 * s['below']:.1f}%), "
                         f"{s['best_quarter']}/{r['clips']}")
        lines.append(f"| `{r['label']}` | " + " | ".join(cells) + " |")
    if res.get("corpora"):
        lines += ["", "Held lower-face offset between the training speakers of a corpus (mean "
                  "pairwise distance, mm; `held_offsets`):", "",
                  "| corpus | speakers | mean pairwise distance (mm) |", "|---|---:|---:|"]
        lines += [f"| `{c['corpus']}` | {c['speakers']} | {c['mean_pairwise_mm']:.2f} |"
                  for c in res["corpora"]]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS)
    ap.add_argument("--checkpoint", action="append", default=None,
                    help="checkpoint folder (repeatable; default: the shipped model); "
                         "LABEL=DIR names it in the table")
    ap.add_argument("--corpora", nargs="*", default=[],
                    help="training corpora whose speakers' held offsets to compare")
    args = ap.parse_args()
    _bench.set_threads(1)
    lips = load_face_model().regions["lips"]
    t0 = time.time()
    runs = []
    for spec in args.checkpoint or [""]:
        label, _, path = spec.rpartition("=") if "=" in spec else ("", "", spec)
        ckpt = _bench.checkpoint_or_default(path or None)
        r = run(ckpt, lips)
        r["label"] = label or Path(ckpt).name
        runs.append(r)
    corpora = []
    for c in args.corpora:
        offs = held_offsets(c)
        corpora.append({"corpus": Path(c).name, "speakers": len(offs),
                        "mean_pairwise_mm": pairwise(offs)})
    res = {"date": _bench.timestamp(), "machine": f"{_bench.machine_torch()}, 1 thread",
           "runs": runs, "corpora": corpora, "wall_s": time.time() - t0}
    text = markdown(res)
    _bench.write_report(args.out, "style_offset_share", text, res, indent=1, newline=False)
    print(text)


if __name__ == "__main__":
    main()
