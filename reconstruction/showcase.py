"""Face-model showcase: every blendshape in turn on the textured template, with a head turn.

Until the full adaptation demo exists this is what ``stylespeaker demo`` renders. The audio
track holds a short click at the peak of every shape, so audio/video alignment can be checked
by eye and ear (and is checked by the tests).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from .face_model import MODEL_ID, astronaut_texture, load_face_model
from .mesh_sequence import MeshSequence

SAMPLE_RATE = 16000


def showcase_sequence(fps: float = 30.0, seconds_per_shape: float = 0.5,
                      shapes: list[str] | None = None) -> tuple[MeshSequence, np.ndarray]:
    """Build the showcase animation.

    Each shape ramps 0 → 1 → 0 (a raised cosine) over ``seconds_per_shape``.

    Returns:
        the MeshSequence (T, V, 3) at ``fps`` with its coefficients, and the (T, 4, 4) head
        rotations (a slow ±25° turn and a small nod) to render it with.
    """
    fm = load_face_model()
    names = list(shapes) if shapes else list(fm.shape_names)
    n = max(2, int(round(seconds_per_shape * fps)))
    T = n * len(names)
    coeffs = torch.zeros(T, fm.num_shapes)
    ramp = torch.from_numpy(0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / n)).float()
    for i, name in enumerate(names):
        coeffs[i * n:(i + 1) * n, fm.shape_index(name)] = ramp
    with torch.no_grad():
        verts = fm(coeffs)
    t = np.arange(T) / fps
    yaw = np.radians(25) * np.sin(2 * np.pi * t / (T / fps))
    pitch = np.radians(6) * np.sin(4 * np.pi * t / (T / fps))
    poses = np.tile(np.eye(4, dtype=np.float32), (T, 1, 1))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    # R = R_x(pitch) @ R_y(yaw)
    poses[:, 0, 0], poses[:, 0, 2] = cy, sy
    poses[:, 1, 0], poses[:, 1, 1], poses[:, 1, 2] = sp * sy, cp, -sp * cy
    poses[:, 2, 0], poses[:, 2, 1], poses[:, 2, 2] = -cp * sy, sp, cp * cy
    seq = MeshSequence(
        vertices=verts.numpy(), faces=fm.faces, fps=fps, template=fm.template.numpy(),
        coefficients=coeffs.numpy(), coefficient_names=tuple(fm.shape_names),
        meta={"source": "stylespeaker face-model showcase", "face_model": MODEL_ID,
              "shapes": names})
    return seq, poses


def click_track(num_frames: int, fps: float, click_frames: list[int],
                sample_rate: int = SAMPLE_RATE) -> np.ndarray:
    """(N,) float32 silence with a 10 ms 1 kHz click starting at each given frame's time."""
    audio = np.zeros(int(math.ceil(num_frames / fps * sample_rate)), np.float32)
    k = np.arange(int(0.01 * sample_rate))
    click = (0.6 * np.sin(2 * np.pi * 1000 * k / sample_rate)).astype(np.float32)
    for f in click_frames:
        s = int(round(f / fps * sample_rate))
        audio[s:s + len(click)] = click[: max(0, len(audio) - s)]
    return audio


def render_showcase(out_dir: str | os.PathLike[str], fps: float = 30.0, size: int = 512,
                    force: bool = False, progress=None) -> dict[str, Path]:
    """Write ``face_model_showcase.mp4`` (textured, with the click track) and
    ``face_model_showcase.npz`` (the MeshSequence) into ``out_dir``.

    Returns:
        {"video": path, "mesh": path}
    """
    from .render import frame_camera, render_sequence

    out = Path(out_dir)
    seq, poses = showcase_sequence(fps)
    fm = load_face_model()
    n = seq.num_frames // len(seq.meta["shapes"])
    peaks = [i * n + n // 2 for i in range(len(seq.meta["shapes"]))]
    audio = click_track(seq.num_frames, fps, peaks)
    mesh_path = out / "face_model_showcase.npz"
    video_path = out / "face_model_showcase.mp4"
    out.mkdir(parents=True, exist_ok=True)
    seq.save(mesh_path, force=force)
    camera = frame_camera(seq.vertices, poses=poses, size=size)
    render_sequence(seq.vertices, seq.faces, fps, video_path, audio=(audio, SAMPLE_RATE),
                    uv=fm.arrays.uv, texture=astronaut_texture(), camera=camera,
                    poses=poses, size=size, force=force,
                    progress=progress)
    return {"video": video_path, "mesh": mesh_path}
