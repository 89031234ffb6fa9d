"""Figure of docs/retarget.md: the source animation and the retargeted head, same frames.

    .venv/bin/python benchmarks/retarget_figure.py   # → docs/images/retarget_side_by_side.png

Source: the face model driven by its rig (jawOpen ramp to an open vowel, a blink, then
mouthClose + mouthPress sealing the lips: a bilabial closure). Target: the head that
``tests/test_retarget.py`` builds (the face model subdivided, with a neck/scalp skirt and two
separate eyeballs, scaled non-uniformly, rotated, in centimetres, vertices shuffled), retargeted
with the **automatic** correspondence. Both are rendered by the project's renderer from the
same view (the target's rotation undone, both turned 20° so depth shows), tinted by how far
each vertex moved from rest (skin → orange-red at 6 mm, target scaled to face-model mm), so the
fade to a still neck shows. Nothing third-party: every mesh is built here.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

sys.path.insert(0, str(_bench.ROOT / "tests"))  # the test-built head (tests/test_retarget.py)

TILE = 256
FRAMES = {"rest": 0, "open vowel (jaw 1.0)": 29, "blink, jaw 0.85": 45,
          "bilabial closure": 85}
SKIN, HOT = np.array([0.78, 0.66, 0.60]), np.array([0.95, 0.35, 0.15])


def _tiles(frames: np.ndarray, rest: np.ndarray, faces: np.ndarray, mm: float) -> np.ndarray:
    """(K, TILE, TILE, 3) renders of (K, V, 3) frames, tinted by distance from ``rest``
    (``mm``: units per face-model millimetre), turned 20° about y, framed on the rest."""
    from stylespeaker.reconstruction.render import frame_camera, render_frames

    yaw = math.radians(20)
    R = np.array([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                  [-math.sin(yaw), 0, math.cos(yaw)]])
    scale = 1.0 / float(np.ptp(rest, axis=0).max())  # any units render alike
    posed = ((frames - rest.mean(0)) * scale) @ R.T
    t = np.clip(np.linalg.norm(frames - rest, axis=2) / (6 * mm), 0, 1)[..., None]
    cam = frame_camera(((rest - rest.mean(0)) * scale @ R.T)[None], size=TILE, margin=0.06)
    return render_frames(posed.astype(np.float32), faces, camera=cam, size=TILE, supersample=2,
                         vertex_colors=(SKIN * (1 - t) + HOT * t).astype(np.float32)).numpy()


def main() -> None:
    _bench.parser(__doc__).parse_args()  # no options; --help says what the script writes
    from test_retarget import ROT, SHIFT, _build, source_sequence

    from stylespeaker.adapt import retarget as RT
    from stylespeaker.reconstruction.face_model import build_face_model_arrays

    fm = build_face_model_arrays()
    seq = source_sequence(fm)
    target = _build(fm, "head")[0]
    plan = RT.plan_retarget(seq.template, target)   # automatic correspondence
    out = plan.apply(seq)
    idx = list(FRAMES.values())
    upright = lambda x: (x - SHIFT) @ ROT  # noqa: E731  (undo the test's rotation and shift)
    src = _tiles(seq.vertices[idx], seq.template, fm.faces, 1e-3)
    tgt = _tiles(upright(out.vertices[idx].astype(np.float64)), upright(out.template),
                 target.faces, plan.report.scale * 1e-3)
    sheet = np.full((2 * TILE + 40, len(idx) * TILE, 3), 255, np.uint8)
    for k, name in enumerate(FRAMES):
        sheet[22:22 + TILE, k * TILE:(k + 1) * TILE] = src[k]
        sheet[40 + TILE:40 + 2 * TILE, k * TILE:(k + 1) * TILE] = tgt[k]
        cv2.putText(sheet, f"{name} (frame {idx[k]})", (k * TILE + 6, 15),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(sheet, f"above: source (face model, {fm.template.shape[0]} vertices); below: "
                f"the retargeted head ({len(target.vertices)} vertices, automatic "
                f"correspondence, axis {plan.report.axis})", (6, 33 + TILE),
                cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    path = _bench.IMAGES / "retarget_side_by_side.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {path}; report views: {plan.report.views}")


if __name__ == "__main__":
    main()
