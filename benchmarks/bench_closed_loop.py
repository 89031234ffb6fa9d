"""Closed-loop benchmark of the video → mesh front end (issue 3, "Measured quality bar").

Usage: ``python benchmarks/bench_closed_loop.py [--clips 6] [--seconds 5] [--size 360x288]
[--out docs/benchmarks] [--keep DIR]``

Renders seeded synthetic talking-face videos of the face model with known truth
(:func:`stylespeaker.model.corpus.synthetic_video.render_clip`: an identity from the model's
identity basis, rig curves from ``articulate()`` on TTS phoneme timings with blinks and brow
raises, head yaw turns to ±30°, pitch ±10°, roll ±6°, ±1 cm translation, ±5 % scale, one
random light per clip, astronaut texture with capped eyes / mouth and a photo skirt), runs
``reconstruct_video`` on each and compares (:func:`~.synthetic_video.compare_reconstruction`):

- lip-region motion error: RMS of (reconstructed − true) lip-vertex motion (vertices − own
  template, 80 lip vertices, x/y/z, in true metres after the per-clip scale and rotation
  offset) / RMS of the true motion (bar ≤ 20 %);
- inner-lip gap correlation: Pearson r of v13.y − v14.y (bar ≥ 0.95);
- head rotation error: geodesic angle between reconstructed and true rotations after one
  constant rotation offset per clip (bar ≤ 2°; median and p95 reported; raw = no offset).

Diagnostics: the same lip measures computed on MediaPipe's landmarks mapped with the TRUE pose
(the ceiling of any fit to those landmarks) and the truth's reprojection RMSE against them.
Writes ``closed_loop.md`` and ``closed_loop.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.model.corpus.synthetic_video import compare_reconstruction, render_clip
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.landmarks import FaceLandmarker
from stylespeaker.reconstruction.reconstruct import reconstruct_video

BARS = {"lip_motion_error": 0.20, "lip_gap_r": 0.95, "rotation_error_deg": 2.0}


def run_clip(seed: int, folder: Path, *, seconds: float, size: tuple[int, int],
             max_yaw_deg: float = 30.0, light_spread: float = 1.0,
             landmarker: FaceLandmarker | None = None) -> dict[str, Any]:
    """Render, reconstruct and compare one clip; returns its metrics (and settings)."""
    fm = load_face_model()
    t0 = time.perf_counter()
    clip = render_clip(folder / f"closed_loop_{seed}.mp4", seed, duration_s=seconds,
                       size=size, max_yaw_deg=max_yaw_deg, light_spread=light_spread, fm=fm,
                       force=True)
    render_s = time.perf_counter() - t0
    seq, report = reconstruct_video(clip.video, device="cpu", landmarker=landmarker,
                                    face_model=fm)
    m = compare_reconstruction(clip, seq.vertices, seq.template, seq.pose, seq.valid,
                               landmarks=seq.landmarks)
    m.update({
        "seed": seed, "seconds": seconds, "size": list(size),
        "yaw_range_deg": [float(clip.motion.yaw_deg.min()), float(clip.motion.yaw_deg.max())],
        "pitch_range_deg": [float(clip.motion.pitch_deg.min()),
                            float(clip.motion.pitch_deg.max())],
        "roll_range_deg": [float(clip.motion.roll_deg.min()),
                           float(clip.motion.roll_deg.max())],
        "scale_range": [float(clip.motion.scale.min()), float(clip.motion.scale.max())],
        "light": {"direction": list(clip.light.direction), "ambient": clip.light.ambient,
                  "diffuse": clip.light.diffuse, "specular": clip.light.specular},
        "text": clip.text,
        "detection_rate": report["detection_rate"],
        "reprojection_rmse_px": report["reprojection_rmse_px"]["median"],
        "render_s": render_s, "reconstruct_s": report["timings_s"]["total"],
    })
    return m


def passes(m: dict[str, Any]) -> dict[str, bool]:
    """Which bars one clip's (or the overall) metrics meet."""
    return {"lip_motion_error": m["lip_motion_error"] <= BARS["lip_motion_error"],
            "lip_gap_r": m["lip_gap_r"] >= BARS["lip_gap_r"],
            "rotation_error_deg": m["rotation_error_deg"]["median"] <= BARS["rotation_error_deg"]}


def overall(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Medians over clips (rotation p95 = the median of per-clip p95)."""
    def med(key: str) -> float:
        return float(np.median([r[key] for r in rows]))
    return {
        "lip_motion_error": med("lip_motion_error"),
        "lip_motion_error_centred": med("lip_motion_error_centred"),
        "lip_gap_r": med("lip_gap_r"),
        "rotation_error_deg": {
            "median": float(np.median([r["rotation_error_deg"]["median"] for r in rows])),
            "p95": float(np.median([r["rotation_error_deg"]["p95"] for r in rows]))},
        "rotation_error_raw_deg_median": float(np.median(
            [r["rotation_error_raw_deg"]["median"] for r in rows])),
        "landmark_lip_motion_error_centred": med("landmark_lip_motion_error_centred"),
        "landmark_lip_motion_error_xy": med("landmark_lip_motion_error_xy"),
        "landmark_lip_gap_r": med("landmark_lip_gap_r"),
    }


def markdown(rows: list[dict[str, Any]], summary: dict[str, Any], settings: dict[str, Any]
             ) -> str:
    """The report page."""
    yes = {True: "**yes**", False: "**no**"}
    ok = passes(summary)
    lines = [
        "# Benchmark: closed loop (synthetic video → front end → truth)", "",
        f"Generated by `benchmarks/bench_closed_loop.py` on {settings['date']} "
        f"({settings['machine']}, torch {settings['torch']}); {settings['clips']} clips × "
        f"{settings['seconds']} s at {settings['size'][0]}x{settings['size'][1]}, 30 fps.", "",
        "Clips (`model/corpus/synthetic_video.py`, seeds 0…n−1): face-model identity drawn "
        "from the identity basis; rig curves from `articulate()` on espeak TTS phoneme "
        "timings (jaw, lips, bilabial closures, blinks, brow raises); head yaw "
        "`30° sin(2πt/P + φ)` (P = 0.6–1 × clip, so both ±30° are reached), pitch ≤ 10°, "
        "roll ≤ 6°, x/y translation ≤ 1 cm, scale ±5 %; one `random_light(spread=1)` and a "
        "grey background per clip; orthographic camera (the front end's weak-perspective "
        "model), face = 55 % of the image height. Texture: `astronaut_texture()`; the eye "
        "holes capped by a fan textured with the photo's own eyes, the mouth by a dark-red "
        "fan 10 mm behind the lips, and a two-ring 'skirt' around the face outline showing "
        "the photo's hair, ears and neck (without it MediaPipe misplaced the forehead "
        "points — the pose's stable points — by ~5 px).", "",
        "Alignment: one constant rotation offset per clip (chordal mean of R_trueᵀ R_rec) "
        "is removed before the rotation error (`raw` = without); the reconstructed motion "
        "(vertices − its own template) is rotated by that offset and scaled to true metres "
        "by s_rec / (k · median σ) (one number per clip, from the poses). Lip motion error "
        "= RMS(rec − true) / RMS(true) over the 80 lip vertices, x/y/z, valid frames; "
        "`centred` removes each vertex's mean motion from both (a constant rest-face "
        "difference). Gap r: Pearson r of v13.y − v14.y. Ceiling columns: MediaPipe's "
        "landmarks mapped into the canonical frame with the **true** pose (no fit at all).",
        "",
        "| seed | yaw range ° | light az/el ° | lip motion err | centred | gap r | rot err "
        "median / p95 ° | raw ° | offset ° | scale a | fit RMSE px | truth RMSE px | "
        "landmark ceiling: centred / xy / gap r |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        d = np.asarray(r["light"]["direction"], float)
        d = d / np.linalg.norm(d)
        az, el = np.degrees(np.arctan2(d[0], d[2])), np.degrees(np.arcsin(d[1]))
        lines.append(
            f"| {r['seed']} | {r['yaw_range_deg'][0]:+.0f} … {r['yaw_range_deg'][1]:+.0f} | "
            f"{az:+.0f} / {el:+.0f} | {100 * r['lip_motion_error']:.0f} % | "
            f"{100 * r['lip_motion_error_centred']:.0f} % | {r['lip_gap_r']:.3f} | "
            f"{r['rotation_error_deg']['median']:.2f} / {r['rotation_error_deg']['p95']:.2f} | "
            f"{r['rotation_error_raw_deg']['median']:.2f} | {r['rotation_offset_deg']:.1f} | "
            f"{r['scale_ratio']:.3f} | {r['reprojection_rmse_px']:.2f} | "
            f"{r['truth_reprojection_rmse_px']:.2f} | "
            f"{100 * r['landmark_lip_motion_error_centred']:.0f} % / "
            f"{100 * r['landmark_lip_motion_error_xy']:.0f} % / "
            f"{r['landmark_lip_gap_r']:.3f} |")
    s = summary
    lines += [
        f"| **median** | | | {100 * s['lip_motion_error']:.0f} % | "
        f"{100 * s['lip_motion_error_centred']:.0f} % | {s['lip_gap_r']:.3f} | "
        f"{s['rotation_error_deg']['median']:.2f} / {s['rotation_error_deg']['p95']:.2f} | "
        f"{s['rotation_error_raw_deg_median']:.2f} | | | | | "
        f"{100 * s['landmark_lip_motion_error_centred']:.0f} % / "
        f"{100 * s['landmark_lip_motion_error_xy']:.0f} % / {s['landmark_lip_gap_r']:.3f} |",
        "",
        f"Bars (median over clips): lip motion error ≤ 20 %: {yes[ok['lip_motion_error']]}; "
        f"inner-lip gap r ≥ 0.95: {yes[ok['lip_gap_r']]}; rotation error ≤ 2° (median): "
        f"{yes[ok['rotation_error_deg']]}.", "",
        "## Why the lip bars fail", "",
        f"- **The landmarks, not the fit.** MediaPipe's landmarks mapped with the *true* pose "
        f"(no fitting) miss the true lip motion by "
        f"{100 * s['landmark_lip_motion_error_centred']:.0f} % of its RMS "
        f"({100 * s['landmark_lip_motion_error_xy']:.0f} % in canonical x, y, which at ±30° "
        f"yaw still mix in MediaPipe's z) and their inner-lip gap correlates at "
        f"r = {s['landmark_lip_gap_r']:.2f}. The rig fit in the image's x, y through the "
        "*true* pose and the *true* speaker template (measured while developing, seeds 0-2: "
        "lip error 66-95 %, gap r 0.65-0.88) is the ceiling of any landmark fit; the same fit "
        "on the true mesh's own projection (+0.3 px noise) reaches 14-23 % and r > 0.99, so the "
        "fit itself would meet the bars. The true mesh reprojects onto MediaPipe's landmarks "
        "with 2.5-3.7 px RMSE (1.7-2.2 px of it varying over time after a per-frame affine "
        "map) against a lip motion of ~4 px RMS in the image.",
        "- **Light from below.** MediaPipe's raw image gap |L13 − L14| follows the true gap "
        "at r = 0.46-0.76 on the clips lit from below (seeds 0, 1, 3: elevation −27° to −49°) "
        "and 0.91-0.96 on the others (lag 0, frontal frames alike): the lip contour of the "
        "photo texture is weak and MediaPipe's face prior shapes it more than the image does.",
        "- **Rotation** (bar met): the pose is fitted in the image's x, y (MediaPipe's z "
        "weighted 0.01), which removed the 20-25 % yaw gain error of the 3-D alignment; the "
        "remaining error is a slow, pose-dependent landmark bias (temporal smoothing of the "
        "fitted rotations does not reduce it), largest on the clips lit from below.", "",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clips", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--size", default="360x288", help="WIDTHxHEIGHT")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs"
                                          / "benchmarks"))
    ap.add_argument("--keep", default=None, help="folder to keep the rendered videos in")
    a = ap.parse_args(argv)
    size = tuple(int(x) for x in a.size.lower().split("x"))
    assert len(size) == 2
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    rows = []
    with tempfile.TemporaryDirectory() as tmp, FaceLandmarker() as lmk:
        folder = Path(a.keep) if a.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for seed in range(a.clips):
            m = run_clip(seed, folder, seconds=a.seconds, size=size, landmarker=lmk)
            rows.append(m)
            print(f"seed {seed}: lip err {m['lip_motion_error']:.3f} "
                  f"(centred {m['lip_motion_error_centred']:.3f}, landmark ceiling "
                  f"{m['landmark_lip_motion_error_centred']:.3f}) gap r {m['lip_gap_r']:.3f} "
                  f"rot {m['rotation_error_deg']['median']:.2f}/"
                  f"{m['rotation_error_deg']['p95']:.2f} deg", file=sys.stderr)
    summary = overall(rows)
    settings = {"date": dt.date.today().isoformat(),
                "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                "torch": torch.__version__, "clips": a.clips, "seconds": a.seconds,
                "size": list(size), "bars": BARS}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "closed_loop.json").write_text(json.dumps(
        {"settings": settings, "overall": summary, "passes": passes(summary), "clips": rows},
        indent=2) + "\n", encoding="utf-8")
    (out / "closed_loop.md").write_text(markdown(rows, summary, settings), encoding="utf-8")
    print(json.dumps({"overall": summary, "passes": passes(summary)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
