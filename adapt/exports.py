"""Exports of an animated :class:`MeshSequence` for game engines, DCC tools and other research code.

One entry point, :func:`export`, picks the format from the output's suffix (or ``fmt``):

=========  ==================================================================================
``npz``    the MeshSequence file itself (``seq.save``)
``npy``    FaceFormer layout, float32 (T, V*3) (``seq.to_faceformer_npy``)
``obj``    a folder of one OBJ per frame (``seq.export_frames``); ``ply`` likewise (binary PLY)
``mp4``    a shaded H.264 render, audio muxed with audio t = 0 at frame 0
``glb``    glTF 2.0 binary: the speaker's template + one morph target per rig shape, with the
           weights animated per frame (:func:`write_glb`, written by this module's own code)
``csv``    ARKit blendshape weights per frame in Live Link Face's columns
           (:func:`write_livelink_csv`)
``pc2``    a point cache: every frame's vertex positions of the mesh as exported (Blender and
           3ds Max apply it to a mesh with the same vertex order; :func:`~.pc2.write_pc2`)
=========  ==================================================================================

``glb`` and ``csv`` need rig coefficients: the sequence's own (``seq.coefficients`` with
``coefficient_names``) when they name rig shapes, else a bounded least-squares fit of the face
model's rig to the vertices (:func:`rig_coefficients`), whose residual is logged and written
into the glb. A fit needs the face model's topology (same V); a sequence of another topology
without coefficients is an :class:`InputError`.

Every file is written atomically (nothing appears under the final name unless complete) and an
existing output is an :class:`InputError` unless ``force``. See ``docs/exports.md``.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path, check_output
from stylespeaker.common.progress import Counter

from ..reconstruction.mesh_sequence import MeshSequence

log = logging.getLogger(__name__)

FORMATS: tuple[str, ...] = ("npz", "npy", "mp4", "obj", "ply", "glb", "csv", "pc2")

# The 52 ARKit blendshapes in Live Link Face's CSV column order (ARKit's camelCase spelling;
# the CSV header capitalises the first letter).
ARKIT_LIVELINK_ORDER: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawRight", "jawLeft", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthRight", "mouthLeft",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)
# Head and eye rotations that follow the 52 weights (9 more, so BlendShapeCount = 61).
LIVELINK_POSE_COLUMNS: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)
LIVELINK_BLENDSHAPE_COUNT = len(ARKIT_LIVELINK_ORDER) + len(LIVELINK_POSE_COLUMNS)  # 61
LIVELINK_HEADER: tuple[str, ...] = (
    ("Timecode", "BlendShapeCount")
    + tuple(n[0].upper() + n[1:] for n in ARKIT_LIVELINK_ORDER)
    + LIVELINK_POSE_COLUMNS
)

# A fitted rig whose mean per-vertex residual exceeds this (in the sequence's units, metres
# for the default face model) is logged as a warning: the glb/csv then lose visible motion.
RESIDUAL_WARN_M = 1e-3

# glTF 2.0 constants (spec section 3.6-3.7 and 4.4).
_GLB_MAGIC = 0x46546C67  # b"glTF" little-endian
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _USHORT, _UINT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4

AudioInput = Any  # a path, or (samples, sample_rate): see reconstruction.video_writer


# --------------------------------------------------------------------------------- rig weights

@dataclass(frozen=True)
class RigFit:
    """Rig coefficients for a sequence and how well they explain its vertices.

    Attributes:
        coefficients: float32 (T, K) weights of ``names``.
        names: K rig shape names (camelCase ARKit names for the default face model).
        source: ``"sequence"`` (the sequence's own coefficients) or ``"fitted"``.
        residual_mean: mean over frames and vertices of |vertices - (template + c·shapes)|,
            in the sequence's ``units``; NaN where it cannot be computed (other topology).
        residual_max: the largest such per-vertex distance (NaN likewise).
        units: the sequence's units (``"m"``...).
    """

    coefficients: np.ndarray
    names: tuple[str, ...]
    source: str
    residual_mean: float
    residual_max: float
    units: str

    def describe(self) -> str:
        """One line for logs, e.g. ``fitted 43 rig weights, residual mean 0.41 mm, max 3.2 mm``."""
        scale, unit = (1000.0, "mm") if self.units == "m" else (1.0, self.units)
        if not np.isfinite(self.residual_mean):
            return f"{self.source} {len(self.names)} rig weights (residual not computed)"
        return (f"{self.source} {len(self.names)} rig weights, residual mean "
                f"{self.residual_mean * scale:.3g} {unit}, max {self.residual_max * scale:.3g} "
                f"{unit}")


@dataclass(frozen=True)
class _Rig:
    names: tuple[str, ...]
    shapes: np.ndarray  # float32 (K, V, 3)
    bounds: np.ndarray  # float32 (K, 2)


def _rig(face_model: Any = None) -> _Rig:
    """Names, displacement shapes and bounds of a face model (default: the shipped one).

    Accepts a :class:`~reconstruction.face_model.FaceModel` (torch module), its
    :class:`~reconstruction.face_model.FaceModelArrays`, or any object with ``shape_names`` and
    ``shapes`` (K, V, 3) (``shape_bounds`` optional, default [0, 1]).
    """
    if face_model is None:
        from ..reconstruction.face_model import build_face_model_arrays

        face_model = build_face_model_arrays()
    names = tuple(str(n) for n in face_model.shape_names)
    shapes = face_model.shapes
    if hasattr(shapes, "detach"):  # torch tensor
        shapes = shapes.detach().cpu().numpy()
    shapes = np.asarray(shapes, dtype=np.float32)
    bounds = getattr(face_model, "shape_bounds", None)
    if bounds is None and hasattr(face_model, "arrays"):
        bounds = getattr(face_model.arrays, "shape_bounds", None)
    if bounds is None:
        bounds = np.tile(np.array([0.0, 1.0], dtype=np.float32), (len(names), 1))
    bounds = np.asarray(bounds, dtype=np.float32)
    if shapes.ndim != 3 or shapes.shape[0] != len(names) or shapes.shape[2] != 3:
        raise ValueError(f"face model shapes must be (K, V, 3) with K = {len(names)} names, "
                         f"got {tuple(shapes.shape)}")
    return _Rig(names, shapes, bounds)


def _residual(seq: MeshSequence, coeffs: np.ndarray, shapes: np.ndarray) -> tuple[float, float]:
    pred = seq.template[None].astype(np.float64) + np.einsum(
        "tk,kvc->tvc", coeffs.astype(np.float64), shapes.astype(np.float64))
    d = np.linalg.norm(seq.vertices.astype(np.float64) - pred, axis=-1)
    return float(d.mean()), float(d.max())


def rig_coefficients(seq: MeshSequence, face_model: Any = None, *,
                     path: str | os.PathLike[str] = "<sequence>",
                     require_rig_topology: bool = False) -> RigFit:
    """The rig weights to export for ``seq``.

    1. If ``seq.coefficients`` has ``coefficient_names`` and at least one of them is a shape of
       the face model's rig (matched case-insensitively), they are used as they are, reordered
       to the rig's order (rig shapes the sequence lacks are 0, names the rig lacks dropped).
       With ``require_rig_topology`` False (the csv case) any names are accepted instead, and
       the rig is not consulted at all when the sequence has its own coefficients.
    2. Otherwise, if the sequence has the face model's vertex count, the weights are fitted to
       ``vertices - template`` by bounded least squares (``rig_fit.fit_expressions``, within
       the rig's ``shape_bounds``).
    3. Otherwise :class:`InputError` naming ``path``.

    The residual (vertices the rig does not explain) is computed whenever the topologies match.
    """
    T, V = seq.num_frames, seq.num_vertices
    have = seq.coefficients is not None and seq.coefficient_names is not None
    if have and not require_rig_topology:
        names = tuple(seq.coefficient_names or ())
        coeffs = np.asarray(seq.coefficients, dtype=np.float32)
        rm = rmax = float("nan")
        rig = _rig(face_model)  # for the residual, when these are the rig's own coefficients
        if rig.names == names and rig.shapes.shape[1] == V:
            rm, rmax = _residual(seq, coeffs, rig.shapes)
        return RigFit(coeffs, names, "sequence", rm, rmax, seq.units)

    rig = _rig(face_model)
    K, Vr = rig.shapes.shape[0], rig.shapes.shape[1]
    if have:
        index = {n.lower(): i for i, n in enumerate(rig.names)}
        src = np.asarray(seq.coefficients, dtype=np.float32)
        coeffs = np.zeros((T, K), dtype=np.float32)
        hits = 0
        for j, n in enumerate(seq.coefficient_names or ()):
            i = index.get(n.lower())
            if i is not None:
                coeffs[:, i] = src[:, j]
                hits += 1
        if hits and Vr == V:
            rm, rmax = _residual(seq, coeffs, rig.shapes)
            return RigFit(coeffs, rig.names, "sequence", rm, rmax, seq.units)
        if hits and Vr != V:
            raise InputError(path, f"the sequence has {V} vertices but the face model's rig has "
                                   f"{Vr}: its morph targets cannot be applied to this mesh")
    if Vr != V:
        raise InputError(path, f"the sequence has {V} vertices and no usable rig coefficients; "
                               f"fitting the rig needs the face model's topology ({Vr} vertices)")

    import torch

    from ..reconstruction.rig_fit import fit_expressions

    with torch.no_grad():
        c = fit_expressions(torch.from_numpy(seq.vertices).double(),
                            torch.from_numpy(seq.template).double(),
                            torch.from_numpy(rig.shapes).double(),
                            torch.from_numpy(rig.bounds).double())
    coeffs = c.float().numpy()
    rm, rmax = _residual(seq, coeffs, rig.shapes)
    return RigFit(coeffs, rig.names, "fitted", rm, rmax, seq.units)


def _report(fit: RigFit, path: str | os.PathLike[str]) -> None:
    msg = f"{os.fspath(path)}: {fit.describe()}"
    limit = RESIDUAL_WARN_M if fit.units == "m" else float("inf")
    if np.isfinite(fit.residual_mean) and fit.residual_mean > limit:
        log.warning("%s (the rig misses part of the motion)", msg)
    else:
        log.info("%s", msg)


# ---------------------------------------------------------------------------------- glTF / glb

def _vertex_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3); isolated vertices get +z."""
    v64 = v.astype(np.float64)
    f = faces.astype(np.int64)
    n_face = np.cross(v64[f[:, 1]] - v64[f[:, 0]], v64[f[:, 2]] - v64[f[:, 0]])
    n = np.zeros_like(v64)
    for k in range(3):
        np.add.at(n, f[:, k], n_face)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.maximum(length, 1e-300), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


class _GltfBuilder:
    """Accumulates accessors and buffer views over one binary buffer (4-byte aligned)."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def add(self, data: np.ndarray, kind: str, *, component: int = _FLOAT,
            target: int | None = None, bounds: bool = False) -> int:
        """Append ``data`` as one buffer view + accessor; returns the accessor index."""
        dtype = {_FLOAT: "<f4", _USHORT: "<u2", _UINT: "<u4"}[component]
        arr = np.ascontiguousarray(data, dtype=dtype)
        width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[kind]
        count = arr.size // width
        view: dict[str, Any] = {"buffer": 0, "byteOffset": len(self.blob),
                                "byteLength": arr.nbytes}
        if target is not None:
            view["target"] = target
        self.blob += arr.tobytes()
        self.blob += b"\x00" * (-len(self.blob) % 4)
        self.views.append(view)
        acc: dict[str, Any] = {"bufferView": len(self.views) - 1, "componentType": component,
                               "count": int(count), "type": kind}
        if bounds:
            flat = arr.reshape(count, width)
            if component == _FLOAT:
                acc["min"] = [float(x) for x in flat.min(axis=0)]
                acc["max"] = [float(x) for x in flat.max(axis=0)]
            else:
                acc["min"] = [int(x) for x in flat.min(axis=0)]
                acc["max"] = [int(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def glb_bytes(template: np.ndarray, faces: np.ndarray, targets: np.ndarray,
              target_names: Sequence[str], weights: np.ndarray, fps: float, *,
              name: str = "face", extras: dict[str, Any] | None = None) -> bytes:
    """A glTF 2.0 binary (GLB) of one animated morph-target mesh.

    Args:
        template: (V, 3) base POSITION (metres in glTF's frame: +y up, the face toward +z).
        faces: (F, 3) triangles (counter-clockwise seen from outside).
        targets: (K, V, 3) morph-target POSITION displacements.
        target_names: K names (stored in ``mesh.extras.targetNames``, the de-facto convention
            Blender, three.js and Babylon.js read).
        weights: (T, K) weight of each target per frame; frame i is keyed at time i / fps with
            LINEAR interpolation (one ``weights`` channel).
        fps: frame rate.
        name: mesh, node and animation name.
        extras: JSON-serialisable dict stored in ``asset.extras``.

    Returns:
        the file's bytes: 12-byte header, JSON chunk (space padded), BIN chunk (zero padded).
    """
    template = np.asarray(template, dtype=np.float32)
    faces = np.asarray(faces)
    targets = np.asarray(targets, dtype=np.float32)
    weights = np.asarray(weights, dtype=np.float32)
    V, K, T = template.shape[0], targets.shape[0], weights.shape[0]
    if targets.shape[1:] != (V, 3) or weights.shape != (T, K) or len(target_names) != K:
        raise ValueError(f"inconsistent glb arrays: template {template.shape}, targets "
                         f"{targets.shape}, weights {weights.shape}, {len(target_names)} names")
    if K == 0:
        raise ValueError("a morph-target animation needs at least one target")

    b = _GltfBuilder()
    pos = b.add(template, "VEC3", target=_ARRAY_BUFFER, bounds=True)
    nrm = b.add(_vertex_normals(template, faces), "VEC3", target=_ARRAY_BUFFER)
    index_type = _USHORT if V <= 0xFFFF else _UINT
    idx = b.add(faces.reshape(-1), "SCALAR", component=index_type,
                target=_ELEMENT_ARRAY_BUFFER, bounds=True)
    # POSITION of a morph target MUST carry min/max too (glTF 2.0, 3.7.2.2).
    tgt = [{"POSITION": b.add(targets[k], "VEC3", target=_ARRAY_BUFFER, bounds=True)}
           for k in range(K)]
    times = np.arange(T, dtype=np.float64) / float(fps)
    t_in = b.add(times.astype(np.float32), "SCALAR", bounds=True)  # input MUST have min/max
    w_out = b.add(weights.reshape(-1), "SCALAR")

    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "StyleSpeaker adapt.exports"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "materials": [{"name": "skin", "doubleSided": False, "pbrMetallicRoughness": {
            "baseColorFactor": [0.80, 0.62, 0.53, 1.0], "metallicFactor": 0.0,
            "roughnessFactor": 0.6}}],
        "meshes": [{
            "name": name,
            "primitives": [{"attributes": {"POSITION": pos, "NORMAL": nrm}, "indices": idx,
                            "material": 0, "mode": _TRIANGLES, "targets": tgt}],
            "weights": [0.0] * K,
            "extras": {"targetNames": [str(n) for n in target_names]},
        }],
        "animations": [{
            "name": name,
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            "samplers": [{"input": t_in, "output": w_out, "interpolation": "LINEAR"}],
        }],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": len(b.blob)}],
    }
    if extras:
        doc["asset"]["extras"] = extras
    js = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    js += b" " * (-len(js) % 4)
    binary = bytes(b.blob)  # already 4-byte aligned
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([
        struct.pack("<III", _GLB_MAGIC, 2, total),
        struct.pack("<II", len(js), _CHUNK_JSON), js,
        struct.pack("<II", len(binary), _CHUNK_BIN), binary,
    ])


def write_glb(seq: MeshSequence, path: str | os.PathLike[str], force: bool = False,
              face_model: Any = None, *, targets: str = "rig") -> Path:
    """Write ``seq`` as an animated glTF 2.0 binary (``.glb``), atomically.

    ``targets="rig"`` (default, what ``animate -o x.glb`` writes): base POSITION = the
    speaker's neutral face ``seq.template``, one morph target per rig shape (the face model's
    displacements, named in ``mesh.extras.targetNames``), and one animation whose ``weights``
    channel holds the rig weights of every frame (:func:`rig_coefficients`: the sequence's own
    coefficients, else a bounded fit whose residual is logged and stored in
    ``asset.extras.stylespeaker``). Needs the face model's topology.

    ``targets="frames"``: any topology; one morph target per frame (vertices[t] - template)
    keyed one-hot, so LINEAR playback reproduces the vertices exactly. Files grow as T·V and
    engines limit the number of morph targets, so this is for short clips and for meshes the
    rig does not fit (FLAME, BIWI...).

    Raises:
        InputError: existing output without ``force``, unwritable output, or (``"rig"``) a
            sequence of another topology without usable coefficients.
        ValueError: unknown ``targets``.
    """
    check_output(path, force)
    extras: dict[str, Any] = {"units": seq.units, "fps": seq.fps, "frames": seq.num_frames}
    if targets == "rig":
        fit = rig_coefficients(seq, face_model, path=path, require_rig_topology=True)
        rig = _rig(face_model)
        _report(fit, path)
        shapes, names, weights = rig.shapes, fit.names, fit.coefficients
        extras.update(targets="rig", coefficients=fit.source)
        if np.isfinite(fit.residual_mean):
            extras.update(residual_mean=fit.residual_mean, residual_max=fit.residual_max)
    elif targets == "frames":
        shapes = seq.motion
        names = tuple(f"frame_{i:06d}" for i in range(seq.num_frames))
        weights = np.eye(seq.num_frames, dtype=np.float32)
        extras.update(targets="frames")
    else:
        raise ValueError(f"unknown glb targets {targets!r} (choose rig or frames)")
    if seq.units != "m":
        log.info("%s: values are in %r, not metres as glTF expects", os.fspath(path), seq.units)
    data = glb_bytes(seq.template, seq.faces, shapes, names, weights, seq.fps,
                     extras={"stylespeaker": extras})
    with atomic_path(path, force) as tmp:
        tmp.write_bytes(data)
    return Path(path)


# ------------------------------------------------------------------------------ Live Link CSV

def livelink_timecode(i: int, fps: float) -> str:
    """Timecode of frame ``i`` as Live Link Face writes it: ``HH:MM:SS:FF.mmm``.

    FF counts frames at the nominal integer rate ``round(fps)`` and ``.mmm`` is the sub-frame
    position in thousandths of a frame (``.000`` at integer rates; e.g. 29.97 fps gives
    ``00:00:00:01.001`` for frame 1). The clock starts at 00:00:00:00.000 at frame 0 and runs in
    real time (time = i / fps).
    """
    rate = max(1, round(fps))
    milli = round(i * rate * 1000 / fps)  # thousandths of a nominal frame since frame 0
    frames, sub = divmod(milli, 1000)
    secs, ff = divmod(frames, rate)
    mins, ss = divmod(secs, 60)
    hh, mm = divmod(mins, 60)
    return f"{hh:02d}:{mm:02d}:{ss:02d}:{ff:02d}.{sub:03d}"


def livelink_weights(fit: RigFit) -> np.ndarray:
    """(T, 52) ARKit weights in Live Link Face order from ``fit`` (matched by name,
    case-insensitively; shapes the rig lacks are 0), clipped to [0, 1]."""
    T = fit.coefficients.shape[0]
    out = np.zeros((T, len(ARKIT_LIVELINK_ORDER)), dtype=np.float32)
    index = {n.lower(): j for j, n in enumerate(fit.names)}
    for i, n in enumerate(ARKIT_LIVELINK_ORDER):
        j = index.get(n.lower())
        if j is not None:
            out[:, i] = fit.coefficients[:, j]
    return np.clip(out, 0.0, 1.0)


def write_livelink_csv(seq: MeshSequence, path: str | os.PathLike[str], force: bool = False,
                       face_model: Any = None) -> Path:
    """Write ARKit blendshape weights per frame as a Live Link Face CSV, atomically.

    Columns (63): ``Timecode`` (:func:`livelink_timecode`), ``BlendShapeCount`` (61), the 52
    ARKit weights in Live Link Face's order (``EyeBlinkLeft`` ... ``TongueOut``), then
    ``HeadYaw, HeadPitch, HeadRoll, LeftEyeYaw, ... RightEyeRoll``. One row per frame.
    Weights come from :func:`rig_coefficients` (own coefficients, else a fit), clipped to
    [0, 1]; ARKit shapes the rig lacks (``eyeLook*``, ``tongueOut`` for the default rig) are 0.
    Head and eye columns are 0: the head pose is removed from our sequences and the rig has no
    eye rotations. Values have 6 decimals; lines end with ``\\n``.

    Raises:
        InputError: existing output without ``force``, unwritable output, a sequence without
            coefficients whose topology is not the face model's, or coefficients none of
            whose names is an ARKit name.
    """
    check_output(path, force)
    known = {n.lower() for n in ARKIT_LIVELINK_ORDER}
    fit = rig_coefficients(seq, face_model, path=path)
    if fit.source == "sequence" and not any(n.lower() in known for n in fit.names):
        # the sequence's own coefficients are not ARKit-named: fit the rig instead
        fit = rig_coefficients(seq, face_model, path=path, require_rig_topology=True)
    if not any(n.lower() in known for n in fit.names):
        raise InputError(path, "none of the rig's shape names is an ARKit blendshape name "
                               f"({', '.join(fit.names[:4])}...)")
    dropped = [n for n in fit.names if n.lower() not in known]
    if dropped:
        log.info("%s: shapes without an ARKit column left out: %s", os.fspath(path),
                 ", ".join(dropped))
    _report(fit, path)
    w = livelink_weights(fit)
    zeros = ["0.000000"] * len(LIVELINK_POSE_COLUMNS)
    with atomic_path(path, force) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(LIVELINK_HEADER)
        for i in range(seq.num_frames):
            writer.writerow([livelink_timecode(i, seq.fps), LIVELINK_BLENDSHAPE_COUNT]
                            + [f"{x:.6f}" for x in w[i]] + zeros)
    return Path(path)


# ---------------------------------------------------------------------------------- dispatcher

def resolve_format(out: str | os.PathLike[str], fmt: str | None = None) -> str:
    """The export format: ``fmt`` if given, else OUT's suffix (case-insensitive).

    Raises:
        ValueError: unknown format, or no ``fmt`` and no recognisable suffix. The CLI maps it
            to a usage error (exit 2), like an unknown option.
    """
    if fmt is not None:
        f = str(fmt).strip().lower().lstrip(".")
        if f not in FORMATS:
            raise ValueError(f"unknown format {fmt!r} (choose from {', '.join(FORMATS)})")
        return f
    suffix = Path(out).suffix.lower().lstrip(".")
    if suffix in FORMATS:
        return suffix
    if not suffix:
        raise ValueError(f"cannot tell the format of {os.fspath(out)!r}: it has no suffix; "
                         f"give --format ({', '.join(FORMATS)})")
    raise ValueError(f"unknown format {suffix!r} of {os.fspath(out)!r} "
                     f"(choose from {', '.join(FORMATS)}, or give --format)")


def export(seq: MeshSequence, out: str | os.PathLike[str], fmt: str | None = None, *,
           audio: AudioInput | None = None, force: bool = False, face_model: Any = None,
           progress: Counter | None = None, size: int | tuple[int, int] = 512,
           device: str | torch.device | None = None) -> Path:
    """Write ``seq`` to ``out`` in one of :data:`FORMATS`.

    Args:
        seq: the animation (the speaker's template + motion; head pose removed).
        out: output path; for ``obj``/``ply`` it is the folder of frames (named exactly
            ``out``, e.g. ``-o frames --format obj`` or ``-o frames.obj``).
        fmt: format; default from ``out``'s suffix (case-insensitive), see
            :func:`resolve_format`.
        audio: for ``mp4`` only: a path or ``(samples, sample_rate)``, muxed with audio t = 0
            at video frame 0. Ignored by the other formats.
        force: replace an existing output.
        face_model: the rig for ``glb``/``csv`` (default: the shipped face model).
        progress: ``progress(done, total)``: per rendered chunk for ``mp4``; called once with
            ``(T, T)`` when any other format is written.
        size: ``mp4`` frame size (int or (width, height)).
        device: where ``mp4`` frames are rendered (``auto`` | ``cpu`` | ``cuda``; default CPU).

    Returns:
        ``Path(out)``.

    Raises:
        ValueError: unknown format (a usage error; nothing is checked or written).
        InputError: existing output without ``force`` (checked before any work), unwritable
            output, bad audio, or a sequence the format cannot represent (glb/csv of another
            topology without coefficients). Nothing is left under ``out`` on failure.
    """
    f = resolve_format(out, fmt)
    check_output(out, force)
    T = seq.num_frames
    if f == "mp4":
        from ..reconstruction.render import render_mesh_sequence

        render_mesh_sequence(seq, out, audio=audio, force=force, progress=progress, size=size,
                             device=device)
        return Path(out)
    if f == "npz":
        seq.save(out, force=force)
    elif f == "npy":
        seq.to_faceformer_npy(out, force=force)
    elif f == "pc2":
        from .pc2 import write_pc2

        write_pc2(seq, out, force=force)
    elif f in ("obj", "ply"):
        seq.export_frames(out, f, force=force)
    elif f == "glb":
        write_glb(seq, out, force=force, face_model=face_model)
    elif f == "csv":
        write_livelink_csv(seq, out, force=force, face_model=face_model)
    else:  # pragma: no cover - resolve_format only returns FORMATS
        raise ValueError(f"unknown format {f!r}")
    if progress is not None:
        progress(T, T)
    return Path(out)


__all__ = [
    "ARKIT_LIVELINK_ORDER", "FORMATS", "LIVELINK_BLENDSHAPE_COUNT", "LIVELINK_HEADER",
    "LIVELINK_POSE_COLUMNS", "RigFit", "export", "glb_bytes", "livelink_timecode",
    "livelink_weights", "resolve_format", "rig_coefficients", "write_glb", "write_livelink_csv",
]
