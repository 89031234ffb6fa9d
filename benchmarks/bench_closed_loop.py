"""Closed-loop benchmark of the video → mesh front end (issue 3, "Measured quality bar").

Usage: ``python benchmarks/bench_closed_loop.py [--clips 6] [--seconds 5] [--size 360x288]
[--out docs/benchmarks] [--keep DIR] [--light talking|random] [--no-lips] [--from-json FILE]``

Renders seeded synthetic talking-face videos of the face model with known truth
(:func:`stylespeaker.model.corpus.synthetic_video.render_clip`: an identity from the model's
identity basis, rig curves from ``articulate()`` on TTS phoneme timings with blinks and brow
raises, head yaw turns to ±30°, pitch ±10°, roll ±6°, ±1 cm translation, ±5 % scale, one
talking-head light per clip (key light at azimuth ±60°, elevation −10…+45°, varied colour,
ambient and intensity), astronaut texture with painted lips, capped eyes / mouth (teeth and a
dark interior) and a photo skirt), runs
``reconstruct_video`` on each and compares
(:func:`stylespeaker.reconstruction.closed_loop.compare_reconstruction`):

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

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.model.corpus.synthetic_video import render_clip, true_landmarks
from stylespeaker.reconstruction.closed_loop import compare_reconstruction
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.fitting import fit_track
from stylespeaker.reconstruction.landmarks import FaceLandmarker
from stylespeaker.reconstruction.reconstruct import reconstruct_video

BARS = {"lip_motion_error": 0.20, "lip_gap_r": 0.95, "rotation_error_deg": 2.0}


def run_clip(seed: int, folder: Path, *, seconds: float, size: tuple[int, int],
             max_yaw_deg: float = 30.0, light_spread: float = 1.0, light: str = "talking",
             lips: bool = True, landmarker: FaceLandmarker | None = None) -> dict[str, Any]:
    """Render, reconstruct and compare one clip; returns its metrics (and settings).

    ``light="random", lips=False`` renders the clips of the first version of this benchmark
    (any light direction up to 60° off-axis, the photo's own lips, a flat mouth cap)."""
    fm = load_face_model()
    t0 = time.perf_counter()
    clip = render_clip(folder / f"closed_loop_{seed}.mp4", seed, duration_s=seconds,
                       size=size, max_yaw_deg=max_yaw_deg, light_spread=light_spread, fm=fm,
                       force=True, light=light, lips=None if lips else {"off": True},
                       mouth="photo" if lips else "color")
    render_s = time.perf_counter() - t0
    seq, report = reconstruct_video(clip.video, device="cpu", landmarker=landmarker,
                                    face_model=fm)
    m = compare_reconstruction(clip.truth(), seq.vertices, seq.template, seq.pose, seq.valid,
                               landmarks=seq.landmarks)
    # the fit's own floor: the same fit on the exact projection of the true mesh
    exact = true_landmarks(clip)
    fit = fit_track(exact, None, np.arange(clip.num_frames) / clip.fps, fm)
    e = compare_reconstruction(clip.truth(), fit.vertices, fit.template, fit.pose)
    m["exact_landmarks"] = {k: e[k] for k in ("lip_motion_error", "lip_motion_error_centred",
                                              "lip_gap_r")}
    m["exact_landmarks"]["rotation_error_deg"] = e["rotation_error_deg"]["median"]
    m.update({
        "seed": seed, "seconds": seconds, "size": list(size),
        "yaw_range_deg": [float(clip.motion.yaw_deg.min()), float(clip.motion.yaw_deg.max())],
        "pitch_range_deg": [float(clip.motion.pitch_deg.min()),
                            float(clip.motion.pitch_deg.max())],
        "roll_range_deg": [float(clip.motion.roll_deg.min()),
                           float(clip.motion.roll_deg.max())],
        "scale_range": [float(clip.motion.scale.min()), float(clip.motion.scale.max())],
        "light": {"direction": list(clip.light.direction), "color": list(clip.light.color),
                  "ambient": clip.light.ambient, "diffuse": clip.light.diffuse,
                  "specular": clip.light.specular, "sampler": light},
        "lips_painted": lips,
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
        "landmark_lip_motion_error_image": med("landmark_lip_motion_error_image"),
        "landmark_lip_gap_r_image": med("landmark_lip_gap_r_image"),
        "lip_motion_rms_mm": med("lip_motion_rms_mm"),
        "exact_landmarks": {k: float(np.median([r["exact_landmarks"][k] for r in rows]))
                            for k in rows[0]["exact_landmarks"]},
        "lip_motion_rms_px": med("lip_motion_rms_px"),
        "lip_motion_axes_mm": {
            k: [float(np.median([r["lip_motion_axes_mm"][k][c] for r in rows]))
                for c in range(3)] for k in ("true", "error", "error_centred")},
    }


def _exact(e: dict[str, float]) -> str:
    return (f"{100 * e['lip_motion_error']:.0f} % / {100 * e['lip_motion_error_centred']:.0f} % "
            f"/ {e['lip_gap_r']:.3f}")


def markdown(rows: list[dict[str, Any]], summary: dict[str, Any], settings: dict[str, Any]
             ) -> str:
    """The report page."""
    yes = {True: "**yes**", False: "**no**"}
    ok = passes(summary)
    lines = [
        "# Benchmark: closed loop (synthetic video → front end → truth)", "",
        _bench.generated_by("benchmarks/bench_closed_loop.py", settings["date"],
                            f"{settings['machine']}, torch {settings['torch']}")
        + f"; {settings['clips']} clips × "
        f"{settings['seconds']} s at {settings['size'][0]}x{settings['size'][1]}, 30 fps.", "",
        "Clips (`model/corpus/synthetic_video.py`, seeds 0…n−1): face-model identity drawn "
        "from the identity basis; rig curves from `articulate()` on espeak TTS phoneme "
        "timings (jaw, lips, bilabial closures, blinks, brow raises); head yaw "
        "`30° sin(2πt/P + φ)` (P = 0.6–1 × clip, so both ±30° are reached), pitch ≤ 10°, "
        "roll ≤ 6°, x/y translation ≤ 1 cm, scale ±5 %; a grey background; orthographic "
        "camera (the front end's weak-perspective model), face = 55 % of the image height.",
        "",
        f"Light (`{settings.get('light', 'talking')}`): "
        + ("`talking_light()`, one per clip: the key light as in talking-head videos, never "
           "from below — azimuth uniform in ±60° (0 = from the camera), elevation uniform in "
           "−10…+45°, colour temperature ±0.15, ambient 0.18–0.42, diffuse 0.55–0.90, "
           "specular 0–0.27, shininess ×e^±0.7. (The first version used "
           "`random_light(spread=1)`: any direction up to 60° off-axis, half of the clips lit "
           "from below, down to −49°.)"
           if settings.get("light", "talking") == "talking" else
           "`random_light(spread=1)`, one per clip: any direction up to 60° off-axis "
           "(including from below), colour, ambient and specular varied."),
        "",
        "Texture: `astronaut_texture()`; the eye holes capped by a fan textured with the "
        "photo's own eyes, and a two-ring 'skirt' around the face outline showing the photo's "
        "hair, ears and neck (without it MediaPipe misplaced the forehead points — the pose's "
        "stable points — by ~5 px). "
        + ("Lips (`paint_lips()`): the lip triangles' texels (between the outer and the inner "
           "lip contour in the model's uv) tinted ×(0.80, 0.50, 0.52) with a 2.5-texel soft "
           "edge, a dark line (−45 %) along the inner contour where closed lips meet, and the "
           "mouth cap (a fan 10 mm behind the lips) textured with the photo's upper teeth "
           "under the upper lip fading into a dark-red mouth interior."
           if settings.get("lips", True) else
           "The photo's own (weak) lip contour; the mouth capped by a flat dark-red fan 10 mm "
           "behind the lips."),
        "",
        "Alignment: one constant rotation offset per clip (chordal mean of R_trueᵀ R_rec) "
        "is removed before the rotation error (`raw` = without); the reconstructed motion "
        "(vertices − its own template) is rotated by that offset and scaled to true metres "
        "by s_rec / (k · median σ) (one number per clip, from the poses). Lip motion error "
        "= RMS(rec − true) / RMS(true) over the 80 lip vertices, x/y/z, valid frames; "
        "`centred` removes each vertex's mean motion from both (a constant rest-face "
        "difference). Gap r: Pearson r of v13.y − v14.y. Landmark columns (no fit at all): "
        "`image` = MediaPipe's lip landmarks against the true mesh's projection in the image "
        "(x, y px, motion relative to the true template's projection, centred per vertex; "
        "error / true image motion) and their image gap r; `canonical` = the landmarks "
        "mapped into the canonical frame with the **true** pose (x/y/z, centred; at ±30° "
        "yaw MediaPipe's z guess mixes into x). `exact landmarks` = the same fit on the "
        "exact projection of the true mesh instead of MediaPipe's (`true_landmarks()`): the "
        "fit's own floor.",
        "",
        "| seed | light az/el ° | lip motion err | centred | gap r | rot err median / p95 ° | "
        "raw ° | offset ° | scale a | fit RMSE px | truth RMSE px | landmarks image: err / "
        "gap r | landmarks canonical: err / gap r | exact landmarks: err / centred / gap r |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        d = np.asarray(r["light"]["direction"], float)
        d = d / np.linalg.norm(d)
        az, el = np.degrees(np.arctan2(d[0], d[2])), np.degrees(np.arcsin(d[1]))
        lines.append(
            f"| {r['seed']} | {az:+.0f} / {el:+.0f} | {100 * r['lip_motion_error']:.0f} % | "
            f"{100 * r['lip_motion_error_centred']:.0f} % | {r['lip_gap_r']:.3f} | "
            f"{r['rotation_error_deg']['median']:.2f} / {r['rotation_error_deg']['p95']:.2f} | "
            f"{r['rotation_error_raw_deg']['median']:.2f} | {r['rotation_offset_deg']:.1f} | "
            f"{r['scale_ratio']:.3f} | {r['reprojection_rmse_px']:.2f} | "
            f"{r['truth_reprojection_rmse_px']:.2f} | "
            f"{100 * r['landmark_lip_motion_error_image']:.0f} % / "
            f"{r['landmark_lip_gap_r_image']:.3f} | "
            f"{100 * r['landmark_lip_motion_error_centred']:.0f} % / "
            f"{r['landmark_lip_gap_r']:.3f} | {_exact(r['exact_landmarks'])} |")
    s = summary
    ax = s["lip_motion_axes_mm"]
    worst = min(rows, key=lambda r: r["lip_gap_r"])
    lines += [
        f"| **median** | | {100 * s['lip_motion_error']:.0f} % | "
        f"{100 * s['lip_motion_error_centred']:.0f} % | {s['lip_gap_r']:.3f} | "
        f"{s['rotation_error_deg']['median']:.2f} / {s['rotation_error_deg']['p95']:.2f} | "
        f"{s['rotation_error_raw_deg_median']:.2f} | | | | | "
        f"{100 * s['landmark_lip_motion_error_image']:.0f} % / "
        f"{s['landmark_lip_gap_r_image']:.3f} | "
        f"{100 * s['landmark_lip_motion_error_centred']:.0f} % / "
        f"{s['landmark_lip_gap_r']:.3f} | {_exact(s['exact_landmarks'])} |",
        "",
        f"Bars (median over clips): lip motion error ≤ 20 %: {yes[ok['lip_motion_error']]}; "
        f"inner-lip gap r ≥ 0.95: {yes[ok['lip_gap_r']]}; rotation error ≤ 2° (median): "
        f"{yes[ok['rotation_error_deg']]}.", "",
        "## This version: mirror-averaged landmarks, and why the lip motion bar is out of "
        "reach", "",
        "- **Mirror averaging** (`FaceLandmarker(mirror=True)`, the front end's default; "
        f"this run: mirror = {settings.get('mirror', True)}). MediaPipe runs on each frame "
        "and on its horizontal mirror image; the mirror's landmarks are mapped back "
        "(x' = W − x, left/right partners swapped) and the two are averaged. MediaPipe's lip "
        "landmarks carry a left/right-asymmetric, pose-dependent bias (a yaw term changes "
        "sign in the mirror image), and the average cancels part of it. On the same 6 clips, "
        "against the previous version (one pass): landmark image error 53 % → "
        f"{100 * s['landmark_lip_motion_error_image']:.0f} %, their image gap r 0.929 → "
        f"{s['landmark_lip_gap_r_image']:.3f}; the fit's gap r 0.941 → {s['lip_gap_r']:.3f}, "
        f"lip motion error 45.0 % → {100 * s['lip_motion_error']:.1f} %, rotation 1.86° → "
        f"{s['rotation_error_deg']['median']:.2f}°. Cost: a second MediaPipe graph on a "
        "worker thread (MediaPipe computes outside the GIL): 1.3-1.5× the landmark time on "
        "the 2 cores (end to end in `frontend.md`).",
        f"- **The fit's floor.** Fitted to the *exact* projection of the true mesh "
        f"(`true_landmarks()`, last column), the same fit reaches "
        f"{100 * s['exact_landmarks']['lip_motion_error']:.0f} % (median; "
        f"{sum(r['exact_landmarks']['lip_motion_error'] <= 0.2 for r in rows)} of "
        f"{len(rows)} clips ≤ 20 %), centred "
        f"{100 * s['exact_landmarks']['lip_motion_error_centred']:.0f} %, gap r "
        f"{s['exact_landmarks']['lip_gap_r']:.3f}, rotation "
        f"{s['exact_landmarks']['rotation_error_deg']:.2f}°. The difference between the "
        "centred and the bar's number is a constant per vertex: the split between the "
        "speaker's neutral face and the expression. The rendered speakers hold constant "
        "expression offsets (their style), and the face model's identity basis spans most of "
        "the expression shapes' displacement (89 % of mouthPucker's, 66 % of jawOpen's), so "
        "the landmarks of one video cannot separate a held expression from the shape of the "
        "face; the fit takes the usual convention (every shape at its lower bound in some "
        "frame; no rest rule or a quantile rest did no better, below).",
        "- **A learned landmark correction** (diagnostic, not shipped: "
        "`benchmarks/landmark_calibration.py` → `landmark_calibration.md`): a linear map from "
        "MediaPipe's lip landmarks (and the head pose) to the true projection, learned on 60 "
        "other rendered clips, cuts the landmark image error roughly in half, and the fit's "
        "lip motion error falls only to about a third (numbers on that page), still above "
        "the bar and above the floor.",
        "- **So the lip motion bar (≤ 20 %) is blocked**: it needs landmarks much closer to "
        "the true lip motion than MediaPipe 0.10.21 gives on these renders (about half of "
        "the true image motion is missed) *and* a way to tell a held expression from the "
        "face's shape that monocular landmarks do not carry. The gap r and rotation bars are "
        "met.", "",
        "## Earlier versions", "",
        "- **The fit (the previous version).** On the same rendered clips and landmarks (6 × 5 s, "
        "the fit alone re-run on the stored landmarks), the previous fit gave lip motion "
        "error 62 % (centred 69 %), gap r 0.932, rotation 1.82°. Two changes: (1) the "
        "coefficients' ridge 1e-3 → 0.05 (`FitOptions.ridge`, relative to the mean diagonal "
        "of the rig's normal matrix): with the weak ridge every shape absorbed landmark "
        "noise and bias (on seeds 0-2 it moved shapes that the truth holds still — "
        "mouthFrown, mouthShrugUpper, browDown, cheekSquint — with std 0.06-0.37; 0.01 / 0.03 "
        "/ 0.1 / 0.3 gave 51 / 46 / 47 / 49 %); (2) MediaPipe's lip z no longer used "
        "(`lip_axis_weights = (1, 1, 0)`: the lips' depth comes from the rig's coupled "
        "shapes and the head turns; 46 → 45 %; lip z × 10 gave 62 %, lip x × 0.5 / 0.2 "
        "47 / 51 %). Together: 45 %, r 0.941, 1.86°; the 3-s clips of seeds 0-2 confirm "
        "(70 → 56 %, r 0.961 → 0.968). Tried and not kept (6 × 5 s, with both changes): "
        "an L1 penalty on the coefficients (≤ 1 point), a penalty on the coefficients' "
        "mean over the video (centred error 54 → 51 %, but the bar's error 45 → 53 %), no "
        "rest rule or a 5-20 % quantile rest (no gain / worse), inner-lip weight × 0-10 "
        "(gap r 0.925-0.946, within noise), smoothness 7 Hz / off (error 45.4 / 45.4 % vs "
        "45.0 % at 10 Hz, gap r 0.926 / 0.948 vs 0.941: kept 10 Hz against real-video "
        "jitter), lip weight 1 / 10 instead of 3 (48 / 49 %), "
        "a per-vertex pose-dependent landmark bias (a + b·yaw + c·|yaw| (+ pitch) per lip "
        "point, alternated with the fit: 45.1 → 44.8 %), MediaPipe z weight 0.003 / 0.03 "
        "(worse / rotation 2.46°), and more pose points (the upper face without the "
        "brows: lip error 41 %, but rotation 2.28° breaks its bar; weighted × 0.03-0.3: "
        "2.02-2.24°). With the **true** pose the same fit reaches 46 % (centred 44 %, gap "
        "r 0.955): the pose costs ~10 points of centred error. The rest rule (every shape "
        "at its lower bound in some frame) alone costs 5-17 % (median 12 %) even with the "
        "true coefficients: the rendered speakers hold a constant smile / dimple / frown "
        "that no rest rule can tell from their identity.",
        "- **Rendering (the previous version).** The first version of these clips (the same "
        "seeds, curves and head motion; `--light random --no-lips`) gave lip motion error "
        "77 %, gap r 0.810, rotation 1.90° (median of 6 × 5 s, the previous fit). "
        "Restricting the key light to elevations ≥ −10° and painting the lips and the mouth "
        "interior (above) gave 62 %, r = 0.932, 1.82° with the same fit. While developing "
        "(seeds 0-2, 3 s): the "
        "painted lips raised the gap r by 0.03-0.08 on every clip (0.93 / 0.94 / 0.78 → "
        "0.96 / 0.98 / 0.86, same lights); a stronger tint, no junction line or a plain dark "
        "mouth interior (no teeth) did no better (teeth best); the light restriction alone "
        "did not help on those 3-s clips, whose random lights happened to be from above "
        "(gap r 0.92 / 0.97 / 0.82 → 0.93 / 0.94 / 0.78): what it removes is the clips lit "
        "from below of the 5-s set (seeds 0, 1, 3 there: r 0.38-0.76). Rendering at "
        "720x576 instead of 360x288 changed nothing (landmark image error 0.61 / 0.41 vs "
        "0.61 / 0.43 on seeds 0, 1): MediaPipe resamples the face crop to 192 × 192, so "
        "360x288 (GRID's size) is kept.",
        f"- **The landmarks.** MediaPipe's lip landmarks miss the true projected lip motion "
        f"by {100 * s['landmark_lip_motion_error_image']:.0f} % of its RMS in the image "
        f"itself (median; the true lip motion is only {s['lip_motion_rms_px']:.1f} px RMS at "
        "this size), and by 34-38 % on a *frontal, static* head (measured while "
        "developing: no turns, seeds 0, 1); much of the extra error under ±30° turns is a "
        "pose-dependent lip bias (a per-coordinate a + b·yaw + c·|yaw| fit removes a third "
        "to a half of it in the canonical x, y). Their mouth-width motion is damped "
        "(regression gain of the landmarks' x "
        "motion on the true 0.3-0.5, y 0.9-1.0). The gap r of the landmarks themselves "
        f"(image: median {s['landmark_lip_gap_r_image']:.3f}) is about what the fit reaches "
        f"(r = {s['lip_gap_r']:.3f}); the lowest clip (seed {worst['seed']}, "
        f"r = {worst['lip_gap_r']:.2f}) has the smallest mouth opening (true gap range "
        f"{worst['lip_gap_range_mm'][0]:.0f} mm).",
        f"- **Depth and rest face.** Per canonical axis (median over clips), the true lip "
        f"motion is {ax['true'][0]:.1f} / {ax['true'][1]:.1f} / {ax['true'][2]:.1f} mm RMS "
        f"(x / y / z) and the error {ax['error'][0]:.1f} / {ax['error'][1]:.1f} / "
        f"{ax['error'][2]:.1f} mm ({ax['error_centred'][0]:.1f} / "
        f"{ax['error_centred'][1]:.1f} / {ax['error_centred'][2]:.1f} mm centred): the "
        "vertical motion is recovered best; the lips' depth motion (pucker, funnel, the lower "
        "lip moving back as the jaw opens) is invisible to a frontal camera and inferred "
        "only through the rig from the (damped, biased) x, y landmarks, and is the largest "
        "error. On the static frontal head the previous fit (ridge 1e-3, lip z used) left "
        "65-104 % (centred 55-60 %) "
        "against a landmark image error of 34-38 %, the z error there being mostly a "
        "constant offset (up to 4.5 mm: the split between the fitted template and the "
        "coefficients). A fit to the true projection + 0.3 px noise reaches 14-23 % / r > "
        "0.99 (first version's analysis), so the bar needs landmarks within a few tenths of "
        "a pixel of the true lip motion or a fit that constrains the lip depth better; the "
        "rendering alone does not get there.",
        f"- **Amplitude and alignment checks.** The true lip motion is "
        f"{s['lip_motion_rms_mm']:.1f} mm RMS (median; real clips: 2-3.3 mm) with a true "
        "inner-lip gap range of 7-20 mm, so the relative error is not inflated by "
        "unrealistically small motion. The comparison is in the truth's frame and scale: the "
        "rotation offset O (R_rec ≈ R_true O) maps reconstructed canonical points as "
        "p_true = O p_rec, the scale a comes from the poses only (within 10 % of 1 here), "
        "and frame j of both is at j / fps (the gap cross-correlation peaks at lag 0).",
        "- **Rotation** (bar met): the pose is fitted in the image's x, y (MediaPipe's z "
        "weighted 0.01); the remaining error is a slow, pose-dependent landmark bias "
        "(temporal smoothing of the fitted rotations does not reduce it).", "",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS, from_json="closed_loop.md")
    ap.add_argument("--clips", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--size", default="360x288", help="WIDTHxHEIGHT")
    ap.add_argument("--keep", default=None, help="folder to keep the rendered videos in")
    ap.add_argument("--light", default="talking", choices=("talking", "random"),
                    help="light sampler: talking (key light at elevation -10..+45 deg, the "
                    "default) or random (any direction up to 60 deg off-axis)")
    ap.add_argument("--no-lips", action="store_true",
                    help="the photo's own lips and a flat mouth cap (the first version)")
    ap.add_argument("--no-mirror", action="store_true",
                    help="MediaPipe on the frames only (the default also runs it on the "
                    "mirrored frames and averages)")
    a = ap.parse_args(argv)
    if a.from_json:
        _bench.page_from_json(a.from_json, a.out / "closed_loop.md",
                              lambda d: markdown(d["clips"], d["overall"], d["settings"]))
        return 0
    size = tuple(int(x) for x in a.size.lower().split("x"))
    assert len(size) == 2
    _bench.set_threads()
    rows = []
    with tempfile.TemporaryDirectory() as tmp, FaceLandmarker(mirror=not a.no_mirror) as lmk:
        folder = Path(a.keep) if a.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for seed in range(a.clips):
            m = run_clip(seed, folder, seconds=a.seconds, size=size, landmarker=lmk,
                         light=a.light, lips=not a.no_lips)
            rows.append(m)
            print(f"seed {seed}: lip err {m['lip_motion_error']:.3f} "
                  f"(centred {m['lip_motion_error_centred']:.3f}, landmark ceiling "
                  f"{m['landmark_lip_motion_error_centred']:.3f}) gap r {m['lip_gap_r']:.3f} "
                  f"rot {m['rotation_error_deg']['median']:.2f}/"
                  f"{m['rotation_error_deg']['p95']:.2f} deg", file=sys.stderr)
    summary = overall(rows)
    settings = {**_bench.machine_info("date", "machine", "torch"),
                "clips": a.clips, "seconds": a.seconds,
                "size": list(size), "bars": BARS, "light": a.light, "lips": not a.no_lips,
                "mirror": not a.no_mirror}
    _bench.write_report(a.out, "closed_loop", markdown(rows, summary, settings),
                        {"settings": settings, "overall": summary, "passes": passes(summary),
                         "clips": rows})
    print(json.dumps({"overall": summary, "passes": passes(summary)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
