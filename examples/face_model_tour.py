"""A tour of the face model API: identity, expression rig, MeshSequence, exports, rendering.

    .venv/bin/python examples/face_model_tour.py [OUT_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model
from stylespeaker.reconstruction.mesh_sequence import MeshSequence
from stylespeaker.reconstruction.render import render_sequence


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    fm = load_face_model()
    speaker = fm.sample_identity(1, torch.Generator().manual_seed(7))  # (1, J)
    T, fps = 90, 30.0
    t = torch.arange(T) / fps
    c = torch.zeros(T, fm.num_shapes)  # (T, K) rig weights in [0, 1]
    c[:, fm.shape_index("jawOpen")] = 0.35 * (1 - torch.cos(2 * np.pi * t * 1.5)) / 2
    c[:, fm.shape_index("mouthSmileLeft")] = c[:, fm.shape_index("mouthSmileRight")] = (
        t / t[-1])
    c[40:46, fm.shape_index("eyeBlinkLeft")] = c[40:46, fm.shape_index("eyeBlinkRight")] = 1.0
    with torch.no_grad():
        verts = fm(c, identity=speaker)          # (T, V, 3) metres
        neutral = fm.neutral(speaker)[0]         # (V, 3)
    seq = MeshSequence(vertices=verts.numpy(), faces=fm.faces, fps=fps,
                       template=neutral.numpy(), coefficients=c.numpy(),
                       coefficient_names=fm.shape_names, meta={"source": "face_model_tour"})
    seq.save(out / "tour.npz", force=True)
    seq.resample(60.0).to_faceformer_npy(out / "tour_60fps.npy", force=True)
    seq.export_frames(out / "tour_obj", fmt="obj", force=True)
    render_sequence(seq.vertices, seq.faces, seq.fps, out / "tour.mp4", uv=fm.arrays.uv,
                    texture=astronaut_texture(), force=True)
    print(f"wrote {out}/tour.npz, tour_60fps.npy, tour_obj/, tour.mp4")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("out/tour"))
