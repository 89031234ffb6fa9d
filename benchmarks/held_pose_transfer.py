"""Can a reference's held mouth pose travel by a path of its own? (issue 13 diagnostic)

    python benchmarks/held_pose_transfer.py [--checkpoint DIR] [--out docs/benchmarks]

The real-clip style effect of the shipped model is mostly the held mouth pose
(``style_offset_share.py``): its own style puts the lips nearer the scored half's average pose
than the other styles do, and moves them about that pose barely better. A style trained to read
manner rather than pose (``corpus pseudo-speakers --rest-range``) spreads the real references
more but loses that pose. This asks whether the pose could be carried beside the style: taken
from the reference half directly and added to the animation. Two parts, on the clips and cases
of ``real_media_check.py`` (first half → reference, second half → speech + truth, in sync):

**How well one half's held pose predicts the other's** (model-free, the front end's
reconstruction only): per clip, the largest distance over the lip vertices between the two
halves' held poses (mm), each held pose the per-vertex mean over a set of frames: *all* frames,
the *closed*-mouth frames (the fifth of the half with the smallest inner-lip gap) and the
*silent* frames (audio loudness ``SILENCE_DB`` dB or more below the half's loudest 40 ms).
Beside it the checkpoint's own error on the same measure: the distance between its animation's
mean pose (own style) and the scored half's. Where copying the reference's pose misses by more
than the model already does, no copy of it can help. For scale: the same distance between the
reference halves of two different clips, and both distances over the held-out sentences of one
person (grid_s1), where the person cannot make the difference.

**Transfer**: each style's animation plus λ × (the held pose of that style's reference − the
same kind of held pose of the animation itself), on the lower face (the pseudo-speakers' smooth
mask), for each kind of held pose and λ ∈ {0.5, 1}. The animation's own held pose uses the
speech being animated (its closed or silent frames), so the transfer needs no more than
``animate`` has, plus the reference's audio for *silent*. Beside them the *oracle*: the scored
half's own mean pose (what no reference can give; an upper bound). Each row: the own and other
styles' LVE (mm, as the benchmark), the own style's margin, how many clips rank it in the best
quarter, and how far the transfer moves the animation's inner-lip gap on its own closed frames
(mm; > 0 opens the lips at closures, the lip-sync risk).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench
from lipsync_check import grid_s1_validation_ids
from real_media_check import clip_inputs, clip_offset, gap, group_of, loudness_db, split_clip

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import load_model
from stylespeaker.model import metrics as M
from stylespeaker.model.corpus.pseudo_speakers import region_masks
from stylespeaker.reconstruction.face_model import load_face_model

CLOSED_SHARE = 0.2
"""The closed-mouth frames: this share of a sequence's frames with the smallest inner-lip gap."""
SILENCE_DB = 25.0
"""The silent frames: loudness this many dB or more below the sequence's loudest window."""
MIN_FRAMES = 3
"""A held pose from fewer frames than this is not taken (no transfer for that style)."""
KINDS = ("mean", "closed", "silent")
LAMBDAS = (0.5, 1.0)


def closed_frames(motion: np.ndarray, share: float = CLOSED_SHARE) -> np.ndarray:
    """(T,) bool: the frames of ``motion`` (T, V, 3) whose inner-lip gap is in its lowest
    ``share``."""
    g = gap(motion)
    return g <= np.quantile(g, share)


def silent_frames(loudness: np.ndarray, drop: float = SILENCE_DB) -> np.ndarray:
    """(T,) bool: the frames at least ``drop`` dB below the loudest (``loudness`` in dB)."""
    return loudness <= loudness.max() - drop


def held_pose(motion: np.ndarray, frames: np.ndarray) -> np.ndarray | None:
    """(V, 3) per-vertex mean of ``motion`` (T, V, 3) over the ``frames`` (T,) bool; None for
    fewer than :data:`MIN_FRAMES`."""
    return motion[frames].mean(0) if int(frames.sum()) >= MIN_FRAMES else None


def lip_distance(a: np.ndarray, b: np.ndarray, lips: np.ndarray) -> float:
    """Largest distance over the ``lips`` vertices between two (V, 3) poses, in their units
    (callers pass metres and scale by 1000 for mm)."""
    return float(np.linalg.norm(a[lips] - b[lips], axis=-1).max())


def frame_sets(motion: np.ndarray, loudness: np.ndarray) -> dict[str, np.ndarray]:
    """The frames each kind of held pose averages over: :data:`KINDS` → (T,) bool."""
    return {"mean": np.ones(len(motion), bool), "closed": closed_frames(motion),
            "silent": silent_frames(loudness)}


def transferred(pred: np.ndarray, ref_pose: np.ndarray | None, pred_pose: np.ndarray | None,
                lam: float, lower: np.ndarray) -> np.ndarray:
    """``pred`` (T, V, 3) + λ · lower (V,) · (ref_pose − pred_pose); ``pred`` unchanged when
    either pose is missing."""
    if ref_pose is None or pred_pose is None:
        return pred
    return pred + lam * lower[:, None] * (ref_pose - pred_pose)


def reference_sets(video: Path, case: Any, lm: Any) -> dict[str, np.ndarray]:
    """:func:`frame_sets` of ``case``'s reference half, its audio shifted by the clip's
    audio–video offset as the scored half's is."""
    seq, samples, sr, _ = clip_inputs(video)
    T = case.reference.shape[0]
    return frame_sets(case.reference, loudness_db(samples, sr, T, seq.fps,
                                                  clip_offset(video, lm).offset_s))


def drift_row(video: Path, case: Any, lips: np.ndarray, ref_sets: dict[str, np.ndarray]
              ) -> dict[str, Any]:
    """How far ``case``'s reference half's held poses are from its scored half's (mm)."""
    truth = case.truth.vertices - case.truth.template
    sp = case.speech
    tgt = frame_sets(truth, loudness_db(sp.samples, sp.sample_rate, len(truth), case.truth.fps))
    row: dict[str, Any] = {"clip": case.name, "group": case.group,
                           "reference_frames": int(case.reference.shape[0]),
                           "scored_frames": int(len(truth))}
    for k in KINDS:
        a, b = held_pose(case.reference, ref_sets[k]), held_pose(truth, tgt[k])
        row[f"{k}_frames"] = [int(ref_sets[k].sum()), int(tgt[k].sum())]
        row[f"{k}_drift_mm"] = None if a is None or b is None else 1000 * lip_distance(a, b, lips)
    return row


def score_case(case: Any, refs: list[tuple[Any, dict[str, np.ndarray]]], lm: Any,
               lips: np.ndarray, lower: np.ndarray
               ) -> dict[str, list[tuple[float, float, bool]]]:
    """(LVE mm, mean gap change mm on the animation's closed frames, whether a transfer was
    made) per transfer row, for ``case`` animated with each reference's style (index 0 = its
    own). A style whose held pose has too few frames stays untransferred in its row."""
    truth = case.truth.vertices - case.truth.template
    sp = case.speech
    # the speech is the same for every style: its loudness once (frame t's does not depend
    # on how many frames are asked for)
    loud = loudness_db(sp.samples, sp.sample_rate, len(truth), case.truth.fps)
    out: dict[str, list[tuple[float, float, bool]]] = {}
    for ref, sets in refs:
        pred = animate(sp, [ref.style], lm, on_warning=lambda m: None)
        T = min(pred.num_frames, len(truth))
        p, g = pred.vertices[:T] - pred.template, truth[:T]
        own = frame_sets(p, loud[:T])
        closed = own["closed"]
        rows = {"none": (p, False),
                "oracle": (transferred(p, g.mean(0), p.mean(0), 1.0, lower), True)}
        for k in KINDS:
            a, b = held_pose(ref.reference, sets[k]), held_pose(p, own[k])
            for lam in LAMBDAS:
                rows[f"{k} × {lam:g}"] = (transferred(p, a, b, lam, lower),
                                          a is not None and b is not None)
        for name, (q, made) in rows.items():
            shift = float((gap(q)[closed] - gap(p)[closed]).mean()) * 1000
            out.setdefault(name, []).append((M.lve(g * 1000, q * 1000, lips), shift, made))
    return out


def summarise(per_clip: list[dict[str, list[tuple[float, float, bool]]]], quarter: int
              ) -> dict[str, dict[str, Any]]:
    """Per transfer row: own / other LVE (means over clips), margin, best-quarter count, the
    own style's mean closed-frame gap change, and how many (clip, style) pairs were
    transferred of all."""
    out = {}
    for name in per_clip[0]:
        own = np.array([c[name][0][0] for c in per_clip])
        other = np.array([np.mean([x[0] for x in c[name][1:]]) for c in per_clip])
        ranks = [1 + sum(x[0] < c[name][0][0] for x in c[name][1:]) for c in per_clip]
        out[name] = {"own_lve_mm": float(own.mean()), "other_lve_mm": float(other.mean()),
                     "below": float(1 - own.mean() / other.mean()),
                     "best_quarter": int(sum(r <= quarter for r in ranks)), "ranks": ranks,
                     "gap_change_closed_mm": float(np.mean([c[name][0][1] for c in per_clip])),
                     "transferred": int(sum(x[2] for c in per_clip for x in c[name])),
                     "pairs": int(sum(len(c[name]) for c in per_clip))}
    return out


def run(checkpoint: str, lips: np.ndarray, lower: np.ndarray) -> dict[str, Any]:
    """Both parts of the page for ``checkpoint`` on every real clip long enough to split."""
    lm = load_model(checkpoint, "cpu")
    pairs = [(v, split_clip(v, v.name, group_of(v.name), lm)) for v in _bench.real_clips()]
    pairs = [(v, c) for v, c in pairs if c is not None]
    refs = [(c, reference_sets(v, c, lm)) for v, c in pairs]
    drift = [drift_row(v, c, lips, s) for (v, c), (_, s) in zip(pairs, refs, strict=True)]
    per_clip = []
    for i, (_, c) in enumerate(pairs):
        order = [refs[i], *[r for j, r in enumerate(refs) if j != i]]
        per_clip.append(score_case(c, order, lm, lips, lower))
        drift[i]["model_offset_mm"] = model_offset(c, lm, lips)
    quarter = max(1, len(pairs) // 4)
    return {"checkpoint": checkpoint, "clips": len(pairs), "quarter_rank": quarter,
            "drift": drift, "transfer": summarise(per_clip, quarter),
            "between_clips_mm": between_clips([c.reference for _, c in pairs], lips),
            "one_person": one_person([_bench.GRID_S1 / "video" / f"{cid}.mpg"
                                      for cid in grid_s1_validation_ids()], lips)}


def one_person(videos: list[Path], lips: np.ndarray) -> dict[str, Any]:
    """The same two distances for many sentences of ONE person (the held-out grid_s1
    sentences, never trained on): the halves of each clip (mean over clips) and the first
    halves of different clips (mean over pairs), mm, all frames. Against the real clips' it
    tells how much of the between-clip distance is the person."""
    halves = []
    for v in videos:
        seq = clip_inputs(v)[0]
        m, h = seq.vertices - seq.template, seq.num_frames // 2
        halves.append((m[:h], m[h:]))
    return {"clips": len(halves),
            "within_mm": float(np.mean([1000 * lip_distance(a.mean(0), b.mean(0), lips)
                                        for a, b in halves])),
            "between_mm": between_clips([a for a, _ in halves], lips)}


def between_clips(references: list[np.ndarray], lips: np.ndarray) -> float:
    """Mean over pairs of clips of :func:`lip_distance` between their reference halves' mean
    poses (mm): how different the held poses of different people are, on the same measure."""
    means = [r.mean(0) for r in references]
    return float(np.mean([1000 * lip_distance(a, b, lips) for i, a in enumerate(means)
                          for b in means[i + 1:]]))


def model_offset(case: Any, lm: Any, lips: np.ndarray) -> float:
    """The checkpoint's own-style miss of the scored half's mean lip pose (mm)."""
    pred = animate(case.speech, [case.style], lm, on_warning=lambda m: None)
    truth = case.truth.vertices - case.truth.template
    T = min(pred.num_frames, len(truth))
    return 1000 * lip_distance((pred.vertices[:T] - pred.template).mean(0), truth[:T].mean(0),
                               lips)


def mean_of(rows: list[dict[str, Any]], key: str) -> float:
    """Mean of ``key`` over the rows that have it (NaN if none)."""
    vals = [r[key] for r in rows if r[key] is not None]
    return float(np.mean(vals)) if vals else float("nan")


def markdown(res: dict[str, Any]) -> str:
    """The page of :func:`run`'s result (with date, machine and wall time added)."""
    f = lambda x: "–" if x is None else f"{x:.2f}"   # noqa: E731
    lines = ["# Can a reference's held mouth pose travel by a path of its own?", "",
             _bench.generated_by("benchmarks/held_pose_transfer.py", res["date"],
                                 res["machine"]) + f"; {res['wall_s']:.0f} s; checkpoint "
             f"`{res['checkpoint_label']}`.", "",
             (__doc__ or "").split("\n\n", 2)[2].strip(), "",
             "## One half's held pose against the other's (mm, max over the lip vertices)", "",
             "| clip | frames (reference / scored) | all frames | closed frames | silent "
             "frames (reference / scored frames) | the model's own-style miss |",
             "|---|---|---:|---:|---:|---:|"]
    rows = res["drift"]
    for r in rows:
        sf = r["silent_frames"]
        lines.append(f"| {r['clip']} | {r['reference_frames']} / {r['scored_frames']} | "
                     f"{f(r['mean_drift_mm'])} | {f(r['closed_drift_mm'])} | "
                     f"{f(r['silent_drift_mm'])} ({sf[0]} / {sf[1]}) | "
                     f"{f(r['model_offset_mm'])} |")
    lines.append(f"| **mean** | | {mean_of(rows, 'mean_drift_mm'):.2f} | "
                 f"{mean_of(rows, 'closed_drift_mm'):.2f} | "
                 f"{mean_of(rows, 'silent_drift_mm'):.2f} | "
                 f"{mean_of(rows, 'model_offset_mm'):.2f} |")
    tr, op = res["transfer"], res["one_person"]
    better = [k for k, v in tr.items() if k not in ("none", "oracle")
              and v["own_lve_mm"] < tr["none"]["own_lve_mm"]]
    lines += ["", f"On the same measure the reference halves of two different clips lie "
              f"{res['between_clips_mm']:.2f} mm apart (mean over pairs; each clip's motion "
              "about its own template). Copying a reference half's mean pose misses its own "
              f"scored half by {mean_of(rows, 'mean_drift_mm'):.2f} mm on average, the model's "
              f"own style by {mean_of(rows, 'model_offset_mm'):.2f} mm. One person's "
              f"sentences for comparison ({op['clips']} held-out GRID s1 sentences, all "
              f"frames): the halves of a sentence {op['within_mm']:.2f} mm apart, the first "
              f"halves of two sentences {op['between_mm']:.2f} mm. Transfer rows that lower "
              "the own style's LVE: " + (", ".join(better) if better else "none") + ".", "",
              "## Transfer", "",
              "| row | own / other LVE (mm) | own below other | best quarter | own style's gap "
              "change at its closures (mm) | (clip, style) pairs transferred |",
              "|---|---|---:|---:|---:|---:|"]
    for name, s in res["transfer"].items():
        lines.append(f"| {name} | {s['own_lve_mm']:.3f} / {s['other_lve_mm']:.3f} | "
                     f"{100 * s['below']:.1f}% | {s['best_quarter']}/{res['clips']} | "
                     f"{s['gap_change_closed_mm']:+.2f} | {s['transferred']} of {s['pairs']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True)
    args = ap.parse_args()
    _bench.set_threads(1)
    fm = load_face_model()
    lower, _ = region_masks(fm)
    t0 = time.time()
    ckpt = _bench.checkpoint_or_default(args.checkpoint)
    res = run(ckpt, fm.regions["lips"], lower)
    res.update(date=_bench.timestamp(), machine=f"{_bench.machine_torch()}, 1 thread",
               wall_s=time.time() - t0,
               checkpoint_label=args.checkpoint or "shipped (model/assets/default)")
    text = markdown(res)
    _bench.write_report(args.out, "held_pose_transfer", text, res, indent=1, newline=False)
    print(text)


if __name__ == "__main__":
    main()
