"""Real-face check of the face model: does template + rig explain real lip motion?

For every talking clip in ``../shared/data/real/video/``:
1. MediaPipe landmarks (468 mesh points) per frame, image axes turned into the canonical
   orientation (x right, y up, z toward the viewer);
2. a similarity (Procrustes with scale) per frame onto the model template using only the
   stable points (forehead, nose bridge, eye corners), which removes head pose and camera scale;
3. frames are split in alternating blocks of 8: "fit" blocks estimate the clip's own template
   (a free per-vertex neutral face, jointly with bounded rig coefficients); "held-out" blocks
   are then explained by that fixed template + bounded rig coefficients (0 ≤ c ≤ 1) fitted per
   frame on all 468 points (lips weighted 3×);
4. explained variance of the lip-region landmark motion on the held-out frames:
   1 − Σ‖x − fit‖² / Σ‖x − mean_t x‖² over lip vertices.
Also reported: how many principal components carry 90 % / 95 % of the same variance, and the
landmark noise floor (frame-to-frame jitter on the stillest 20 % of frames, as a share of the
lip motion variance).

    .venv/bin/python benchmarks/face_model_real_check.py
    # writes docs/benchmarks/face_model_real.{md,json}
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.landmarks import detect_landmarks
from stylespeaker.reconstruction.rig_fit import (
    apply_similarity,
    fit_expressions,
    fit_template_and_expressions,
    similarity_align,
)

OUT = _bench.DOCS
BLOCK = 8


def canonical_orientation(lm: np.ndarray) -> np.ndarray:
    """(T, 478, 3) image-pixel landmarks → (T, 468, 3) with y up and z toward the viewer."""
    return lm[:, :468].astype(np.float64) * np.array([1.0, -1.0, -1.0])


def check_clip(path: Path, fm) -> dict:
    track = detect_landmarks(path)
    pts = torch.from_numpy(canonical_orientation(track.landmarks))
    T = pts.shape[0]
    template = fm.template.double()
    shapes = fm.shapes.double()
    bounds = torch.from_numpy(fm.arrays.shape_bounds).double()
    stable = torch.from_numpy(fm.regions["stable"])
    lips = torch.from_numpy(fm.regions["lips"])
    w = torch.ones(fm.num_vertices, dtype=torch.float64)
    w[lips] = 3.0

    R, s, t = similarity_align(pts[:, stable], template[stable])
    aligned = apply_similarity(pts, R, s, t)
    block = (torch.arange(T) // BLOCK) % 2
    fit_idx, held_idx = torch.nonzero(block == 0).ravel(), torch.nonzero(block == 1).ravel()

    clip_template, _ = fit_template_and_expressions(aligned[fit_idx], template, shapes, bounds,
                                                    w)
    # Held-out frames: re-align onto the clip's own template, then fit expressions only.
    R2, s2, t2 = similarity_align(pts[held_idx][:, stable], clip_template[stable])
    held = apply_similarity(pts[held_idx], R2, s2, t2)
    coeffs = fit_expressions(held, clip_template, shapes, bounds, w)
    recon = clip_template + torch.einsum("tk,kvc->tvc", coeffs, shapes)

    x = held[:, lips].reshape(len(held_idx), -1).numpy()
    r = recon[:, lips].reshape(len(held_idx), -1).numpy()
    centred = x - x.mean(0)
    sst = float((centred**2).sum())
    sse = float(((x - r) ** 2).sum())
    ev = 1 - sse / sst
    sv = np.linalg.svd(centred, compute_uv=False) ** 2
    cum = np.cumsum(sv) / sv.sum()
    # Noise floor: jitter between consecutive frames on the stillest 20 % of all frames.
    xa = aligned[:, lips].reshape(T, -1).numpy()
    step = np.diff(xa, axis=0)
    speed = np.linalg.norm(step, axis=1)
    still = np.argsort(speed)[: max(2, len(speed) // 5)]
    noise_var = 0.5 * float((step[still] ** 2).sum(1).mean())  # per frame, white-noise model
    motion_var = float(((xa - xa.mean(0)) ** 2).sum(1).mean())
    mouth = fm.shape_index("jawOpen")
    return {
        "clip": path.name,
        "frames": T,
        "held_out_frames": len(held_idx),
        "explained_variance_lips": ev,
        "pca_components_90": int(np.searchsorted(cum, 0.90) + 1),
        "pca_components_95": int(np.searchsorted(cum, 0.95) + 1),
        "pca_top3_share": float(cum[min(2, len(cum) - 1)]),
        "noise_floor_share": noise_var / motion_var,
        "lip_motion_rms_mm": float(np.sqrt(motion_var / len(lips))) * 1000,
        "residual_rms_mm": float(np.sqrt(sse / x.shape[0] / len(lips))) * 1000,
        "jaw_open_mean": float(coeffs[:, mouth].mean()),
        "coeff_at_bound_share": float(((coeffs <= 1e-6) | (coeffs >= 1 - 1e-6)).double().mean()),
    }


def main() -> int:
    _bench.parser(__doc__).parse_args()  # no options; --help says what the script does
    _bench.set_threads(2)
    clips = _bench.real_clips()
    fm = load_face_model()
    t0 = time.time()
    rows = [check_clip(p, fm) for p in clips]
    wall = time.time() - t0
    ok90 = all(r["explained_variance_lips"] >= 0.90 for r in rows)
    ok95 = sum(r["explained_variance_lips"] >= 0.95 for r in rows)
    result = {
        "date": _bench.timestamp(),
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads, "
                   f"torch {torch.__version__}",
        "face_model": fm.model_id,
        "shapes": fm.num_shapes,
        "bar": "explained variance of lip-region landmark motion >= 0.90 on held-out frames, "
               "per clip",
        "all_clips_meet_90": ok90,
        "clips_meeting_95": ok95,
        "wall_s": wall,
        "clips": rows,
    }
    lines = [
        "# Face model on real faces: lip motion explained by template + rig",
        "",
        _bench.generated_by("benchmarks/face_model_real_check.py", result["date"],
                            result["machine"])
        + f"; face model `{fm.model_id}` with {fm.num_shapes} shapes.",
        "",
        "Per clip: MediaPipe landmarks, per-frame Procrustes (with scale) on the stable points "
        "(forehead, nose bridge, eye corners), a per-clip template fitted on alternate "
        f"{BLOCK}-frame blocks, and bounded rig coefficients (0 ≤ c ≤ 1) on the *other* blocks. "
        "Explained variance = 1 − SSE/SST of the lip-region landmarks on those held-out frames. "
        "PCA columns: components of the held-out lip motion needed for 90 % / 95 % of its "
        "variance. Noise floor: frame-to-frame jitter on the stillest 20 % of frames as a "
        "share of the lip motion variance (what no model can explain).",
        "",
        "| clip | frames (held out) | explained | ≥ 90 % | ≥ 95 % | PCA 90 % / 95 % | "
        "noise floor | lip motion RMS mm | residual RMS mm |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = r["explained_variance_lips"]
        lines.append(
            f"| {r['clip']} | {r['frames']} ({r['held_out_frames']}) | {e:.3f} | "
            f"{'yes' if e >= 0.9 else 'NO'} | {'yes' if e >= 0.95 else 'no'} | "
            f"{r['pca_components_90']} / {r['pca_components_95']} | "
            f"{r['noise_floor_share']:.3f} | {r['lip_motion_rms_mm']:.2f} | "
            f"{r['residual_rms_mm']:.2f} |")
    lines += ["", f"All clips ≥ 90 %: **{'yes' if ok90 else 'no'}**; clips ≥ 95 %: "
              f"{ok95} of {len(rows)}. Wall time {wall:.1f} s.", ""]
    _bench.write_report(OUT, "face_model_real", "\n".join(lines), result, newline=False)
    print("\n".join(lines))
    return 0 if ok90 else 2


if __name__ == "__main__":
    sys.exit(main())
