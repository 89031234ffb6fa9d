"""Build ``reconstruction/assets/face_base.npz``: the raw material of the default face model.

Everything comes from what registry packages ship, computed by this script:
- MediaPipe 0.10.21 face mesh (478 points with iris) run on ``skimage.data.astronaut()``
  (a public-domain photograph shipped in scikit-image), on a square crop around the face
  upscaled to 512 x 512 pixels;
- the triangles from MediaPipe's *ordered* tessellation (2556 connections, in threes -> 852
  triangles) and the named contours (lips, eyes, brows, irises, face oval, nose).

The photograph itself is not stored: the crop box is, and ``face_model.astronaut_texture()``
re-creates the texture from scikit-image at run time. Run once; the output is committed.

    .venv/bin/python scripts/build_face_assets.py
"""

from __future__ import annotations

from pathlib import Path

import cv2
import mediapipe as mp
import numpy as np
from mediapipe.tasks.python.vision import FaceLandmarksConnections
from skimage import data

OUT = Path(__file__).resolve().parents[1] / "reconstruction" / "assets" / "face_base.npz"
CROP_SIZE = 512


def _landmarks(img: np.ndarray) -> np.ndarray:
    """(478, 3) landmarks in pixels of ``img`` (z in the same pixel scale as x)."""
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True,
                                         max_num_faces=1) as fm:
        res = fm.process(img)
    if not res.multi_face_landmarks:
        raise RuntimeError("MediaPipe found no face in the photograph")
    h, w = img.shape[:2]
    lm = res.multi_face_landmarks[0].landmark
    return np.array([[p.x * w, p.y * h, p.z * w] for p in lm], dtype=np.float64)


def main() -> None:
    photo = data.astronaut()
    lm0 = _landmarks(photo)
    # Square crop centred on the face, 1.9x the landmark extent, so the texture covers the mesh.
    lo, hi = lm0[:468, :2].min(0), lm0[:468, :2].max(0)
    centre = (lo + hi) / 2
    half = 0.95 * float((hi - lo).max())
    x0, y0 = np.round(centre - half).astype(int)
    side = int(round(2 * half))
    x0, y0 = max(x0, 0), max(y0, 0)
    side = min(side, photo.shape[1] - x0, photo.shape[0] - y0)
    crop = cv2.resize(photo[y0:y0 + side, x0:x0 + side], (CROP_SIZE, CROP_SIZE),
                      interpolation=cv2.INTER_CUBIC)
    lm = _landmarks(crop)

    tess = FaceLandmarksConnections.FACE_LANDMARKS_TESSELATION
    edges = np.array([[c.start, c.end] for c in tess], dtype=np.int32)
    faces = edges[:, 0].reshape(-1, 3)  # each group of 3 connections walks one triangle
    assert faces.shape == (852, 3) and faces.max() == 467

    conns = mp.solutions.face_mesh_connections
    contours = {}
    for name in ["LIPS", "LEFT_EYE", "RIGHT_EYE", "LEFT_EYEBROW", "RIGHT_EYEBROW",
                 "LEFT_IRIS", "RIGHT_IRIS", "FACE_OVAL", "NOSE"]:
        pairs = np.array(sorted(getattr(conns, f"FACEMESH_{name}")), dtype=np.int32)
        contours[f"edges_{name.lower()}"] = pairs
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        OUT, landmarks=lm.astype(np.float32), image_size=np.array([CROP_SIZE, CROP_SIZE]),
        crop_box=np.array([x0, y0, side]), faces=faces, source=np.array(
            "mediapipe 0.10.21 face_mesh(refine_landmarks) on skimage.data.astronaut() crop"),
        **contours)
    print(f"wrote {OUT}: {lm.shape[0]} landmarks, {faces.shape[0]} triangles, "
          f"crop {x0},{y0},{side}")


if __name__ == "__main__":
    main()
