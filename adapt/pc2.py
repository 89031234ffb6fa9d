"""PC2 point caches: per-frame vertex positions that Blender (Mesh Cache modifier) and 3ds Max
(Point Cache modifier) apply natively onto a mesh with the same vertex order (Maya reads
.pc2 through plug-ins; its own cache format is .mcx/.mcc).

Layout (little endian): a 32-byte header — ``b"POINTCACHE2\\0"`` (12 bytes), int32 version 1,
int32 numPoints, float32 startFrame, float32 sampleRate, int32 numSamples — then float32
x, y, z of every point for every sample (sample-major: all points of sample 0, then sample 1).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path

from ..reconstruction.mesh_sequence import MeshSequence

PC2_MAGIC = b"POINTCACHE2\0"
PC2_VERSION = 1
_HEADER = struct.Struct("<12siiffi")  # 32 bytes


def write_pc2(seq: MeshSequence, path: str | os.PathLike[str], force: bool = False,
              start_frame: float = 0.0) -> Path:
    """Write ``seq.vertices`` as a ``.pc2`` point cache, atomically.

    Args:
        seq: T frames of V vertices; positions are written in ``seq.units`` as they are.
        path: the output file (an existing one needs ``force``).
        start_frame: the cache's first frame number.

    The sample rate field is the *frame step* between samples (1.0 = one sample per frame, as
    Blender reads it), not frames per second: the cache plays at the scene's rate, so
    set the scene to ``seq.fps``.

    Raises:
        InputError: existing output without ``force``, or an unwritable output.
    """
    header = _HEADER.pack(PC2_MAGIC, PC2_VERSION, seq.num_vertices, float(start_frame), 1.0,
                          seq.num_frames)
    data = np.ascontiguousarray(seq.vertices, dtype="<f4")
    with atomic_path(path, force) as tmp, open(tmp, "wb") as fh:
        fh.write(header)
        fh.write(data.tobytes())
    return Path(path)


def read_pc2(path: str | os.PathLike[str]) -> tuple[np.ndarray, float, float]:
    """Read a ``.pc2`` file.

    Returns:
        float32 (T, V, 3) positions, start frame and sample rate (frame step).

    Raises:
        InputError: missing, truncated or not a PC2 file.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "no such file")
    raw = p.read_bytes()
    if len(raw) < _HEADER.size or not raw.startswith(PC2_MAGIC):
        raise InputError(p, "not a PC2 point cache (no POINTCACHE2 header)")
    _, version, n, start, rate, t = _HEADER.unpack_from(raw)
    if version != PC2_VERSION:
        raise InputError(p, f"unsupported PC2 version {version}")
    if len(raw) != _HEADER.size + 12 * n * t:
        raise InputError(p, f"truncated PC2 file: {n} points × {t} samples need "
                            f"{_HEADER.size + 12 * n * t} bytes, found {len(raw)}")
    pts = np.frombuffer(raw, dtype="<f4", offset=_HEADER.size).reshape(t, n, 3)
    return pts.astype(np.float32), float(start), float(rate)


__all__ = ["PC2_MAGIC", "PC2_VERSION", "read_pc2", "write_pc2"]
