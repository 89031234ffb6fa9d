"""End-to-end adaptation through the front end, against the TRUE motion (rendered speakers).

    .venv/bin/python benchmarks/video_adaptation_check.py --work /tmp/vad [--clips 16]

The real-media check (benchmarks/real_media_check.py) can only compare with the front end's
own reconstruction. Here the speakers are rendered (``render_clip``: textured, head turns,
varied light; seeds the corpus never uses), so the true motion is known. Per clip: the
first half of the **video** → front end → style; the second half's **audio** → animation;
scored against the **true** motion of the second half (lip vertex error on motion =
vertices − own template, mm). Each clip is animated with its own style and with every other
clip's style; the same is done with styles extracted from the clean (true) first-half
motion — the upper bound a perfect front end would give.

Also the **split check** (issue 13, item 3): the front end splits a video into neutral face and
motion in its own way; ``split`` moves the clean first half's per-vertex mean by the component,
in the face model's identity + rigid span (model/offsets.py), of the difference between the
reconstruction's mean and the clean one — the split the front end actually made — and reports
how far that moves S_r, next to how far the whole front end moves it, both relative to the
mean squared distance between the training speakers' centres. A model with
``style.invariant_offsets`` gives 0 for the split by construction.

Writes ``docs/benchmarks/video_adaptation.md`` and ``.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import extract_style, load_model
from stylespeaker.model import metrics as M
from stylespeaker.model.corpus.synthetic_video import render_clip
from stylespeaker.model.offsets import split_basis
from stylespeaker.reconstruction.audio import Audio
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.fitting import FitOptions
from stylespeaker.reconstruction.mesh_sequence import MeshSequence
from stylespeaker.reconstruction.reconstruct import reconstruct_video

SEED0 = 910000


def clip_data(work: Path, k: int, seconds: float, ridge: float | None = None
              ) -> dict[str, np.ndarray]:
    """Truth + audio of clip k (rendered once, video kept) and its reconstruction with the
    front end's default fit, or with ``FitOptions(ridge=ridge)`` (cached per ridge)."""
    work.mkdir(parents=True, exist_ok=True)
    video, f = work / f"clip{k}.mp4", work / f"clip{k}.npz"
    if not f.exists() or not video.exists():
        clip = render_clip(video, SEED0 + k, duration_s=seconds, force=True)
        samples, sr = clip.audio
        np.savez(f, true_v=clip.vertices.astype(np.float32),
                 true_t=clip.template.astype(np.float32),
                 audio=np.asarray(samples, np.float32), sr=np.int64(sr),
                 fps=np.float64(clip.fps))
    with np.load(f) as z:
        d = {k2: z[k2] for k2 in z.files}
    tag = "default" if ridge is None else f"ridge{ridge:g}"
    rf = work / f"clip{k}_rec_{tag}.npz"
    if not rf.exists():
        opts = None if ridge is None else FitOptions(ridge=ridge)
        rec, _ = reconstruct_video(video, fps=float(d["fps"]), options=opts)
        np.savez(rf, rec_v=rec.vertices.astype(np.float32), rec_t=rec.template.astype(np.float32))
    with np.load(rf) as z:
        T = min(z["rec_v"].shape[0], d["true_v"].shape[0])
        d.update(rec_v=z["rec_v"][:T], rec_t=z["rec_t"])
    d["true_v"] = d["true_v"][:T]
    return d


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True, work=True)
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--ridge", type=float, default=None,
                    help="front-end coefficient ridge (default: the front end's default)")
    ap.add_argument("--name", default="video_adaptation")
    args = ap.parse_args()
    _bench.set_threads(1)
    t0 = time.time()
    ckpt = _bench.checkpoint_or_default(args.checkpoint)
    lm = load_model(ckpt, "cpu")
    lips = load_face_model().regions["lips"]
    faces = load_face_model().faces
    data = [clip_data(args.work, k, args.seconds, args.ridge) for k in range(args.clips)]
    styles: dict[str, list] = {"front end": [], "clean": []}
    B = split_basis(load_face_model()).numpy()
    split_shift, split_styles = [], []
    tests = []
    for k, d in enumerate(data):
        T = d["true_v"].shape[0]
        half = T // 2
        fps = float(d["fps"])
        for kind, v, t in (("front end", d["rec_v"], d["rec_t"]),
                           ("clean", d["true_v"], d["true_t"])):
            ref = MeshSequence(vertices=v[:half], faces=faces, fps=fps, template=t)
            styles[kind].append(extract_style([ref], lm, name=f"clip{k}"))
        # the front end's split, applied to the clean motion
        rec_m = (d["rec_v"][:half] - d["rec_t"]).astype(np.float64)
        clean_m = (d["true_v"][:half] - d["true_t"]).astype(np.float64)
        delta = (rec_m.mean(0) - clean_m.mean(0)).reshape(-1)
        moved = (B @ (B.T @ delta)).reshape(-1, 3)
        split_shift.append(float(np.linalg.norm(moved) / max(np.linalg.norm(delta), 1e-12)))
        ref = MeshSequence(vertices=(d["true_v"][:half] + moved).astype(np.float32),
                           faces=faces, fps=fps, template=d["true_t"])
        split_styles.append(extract_style([ref], lm, name=f"clip{k}-split"))
        sr = int(d["sr"])
        a = int(round(half / fps * sr))
        speech = Audio(samples=d["audio"][a:a + int(round((T - half) / fps * sr))],
                       sample_rate=sr, source=f"clip{k}")
        tests.append((speech, (d["true_v"][half:] - d["true_t"]) * 1000.0))
    rows = []
    for kind in styles:
        own, other, ranks = [], [], []
        for k, (speech, gt) in enumerate(tests):
            lves = []
            for st in styles[kind]:
                pred = animate(speech, [st], lm, on_warning=lambda m: None)
                n = min(pred.num_frames, gt.shape[0])
                pm = (pred.vertices[:n] - pred.template) * 1000.0
                lves.append(M.lve(gt[:n], pm, lips))
            own.append(lves[k])
            others = [x for j, x in enumerate(lves) if j != k]
            other.append(float(np.mean(others)))
            ranks.append(1 + sum(x < lves[k] for x in others))
        rows.append({"styles_from": kind, "own_lve_mm": float(np.mean(own)),
                     "other_lve_mm": float(np.mean(other)),
                     "own_better_clips": int(sum(o < t for o, t in zip(own, other,
                                                                         strict=True))),
                     "median_rank": float(np.median(ranks)), "ranks": ranks})
    mu = lm.checkpoint.centres.double().numpy()
    scale = float(np.mean([np.sum((a - b) ** 2) for i, a in enumerate(mu) for b in mu[i + 1:]]))

    def d2(xs: list, ys: list) -> float:
        return float(np.mean([np.sum((x.speaker_style - y.speaker_style) ** 2)
                              for x, y in zip(xs, ys, strict=True)]))

    split = {"front_end_shift": d2(styles["front end"], styles["clean"]) / scale,
             "split_shift": d2(split_styles, styles["clean"]) / scale,
             "split_fraction_of_mean_change": float(np.mean(split_shift)),
             "centre_scale": scale}
    result = {"date": _bench.timestamp(), "checkpoint": ckpt, "ridge": args.ridge,
              "clips": args.clips, "seconds": args.seconds, "rows": rows, "split": split,
              "wall_s": round(time.time() - t0, 1)}
    lines = [
        "# Adaptation from video, against the true motion (rendered speakers)", "",
        _bench.generated_by(f"benchmarks/video_adaptation_check.py --clips {args.clips} "
                            f"--seconds {args.seconds:g}", result["date"],
                            f"{_bench.machine_torch()}, 1 thread")
        + f"; {result['wall_s']} s (rendered clips cached). "
        f"Checkpoint `{Path(ckpt).name}`; front-end ridge "
        f"{'default' if args.ridge is None else f'{args.ridge:g}'}.", "",
        f"{args.clips} rendered synthetic speakers ({args.seconds:g} s each, ±30° head turns, "
        "varied light, seeds the corpus never uses). First half of the video → style; "
        "second half's audio → animation; LVE against the **true** second-half motion. "
        "*own* = the clip's own style, *other* = the mean over the other clips' styles, "
        f"*rank* = the own style's place among all {args.clips} (1 = best).", "",
        "| styles extracted from | own-style LVE (mm) | other-style LVE (mm) | own better | "
        "median rank |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['styles_from']} first half | {r['own_lve_mm']:.3f} | "
                     f"{r['other_lve_mm']:.3f} | {r['own_better_clips']}/{args.clips} | "
                     f"{r['median_rank']:g} |")
    lines += ["", "*front end* is the product's path (video → reconstruct → extract-style); "
              "*clean* extracts the style from the true motion of the same first half, the "
              "bound a perfect front end would reach.", "",
              "Split check: the front end's change of the reference's per-vertex mean lies "
              f"{split['split_fraction_of_mean_change']:.0%} (norm, mean over clips) in the "
              "face model's identity + rigid span. ‖S_r(front end) − S_r(clean)‖² = "
              f"**{split['front_end_shift']:.3f}** and ‖S_r(clean moved by that split) − "
              f"S_r(clean)‖² = **{split['split_shift']:.3f}**, both relative to the mean "
              f"squared distance between the training centres ({scale:.2f}).", ""]
    _bench.write_report(args.out, args.name, "\n".join(lines), result, indent=1, newline=False)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
