"""The one mesh-sequence type of the toolkit and its ``.npz`` file format (version 1).

A :class:`MeshSequence` is T frames of V vertices sharing one triangle list, sampled at ``fps``
frames per second, plus the speaker's neutral ``template`` (motion = vertices - template) and
optional per-frame extras (validity, removed head pose, detected landmarks, rig coefficients).
The file layout is the contract of ``docs/formats.md`` (MeshSequence section); files are read
with ``allow_pickle=False``, so every string is a fixed-width unicode array.

Nothing here assumes the default MediaPipe topology: V, F, L and K are whatever the data say.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir, atomic_path

FORMAT_VERSION = 1
REQUIRED_KEYS = ("version", "vertices", "faces", "fps", "template", "units")
OPTIONAL_KEYS = ("valid", "pose", "landmarks", "coefficients", "coefficient_names", "meta")
EXPORT_FORMATS = ("obj", "ply")

_ZIP_MAGIC = b"PK\x03\x04"
_NPY_MAGIC = b"\x93NUMPY"
# A resampling position closer than this (in source frames) to an integer is treated as
# coincident with that frame, so float noise (29.97 fps...) never creates a tiny blend weight
# that would wrongly mark the output frame invalid.
_SNAP_FRAMES = 1e-6
# Errors numpy/zipfile raise on truncated or corrupt archives (they vary with the damage).
_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, struct.error,
                NotImplementedError, KeyError)


# --------------------------------------------------------------------------- validation helpers

def _describe(a: np.ndarray) -> str:
    return f"shape {tuple(a.shape)}, dtype {a.dtype}"


def _real_array(name: str, value: Any, shape: str, ndim: int) -> np.ndarray:
    """``value`` as a finite float32 array of ``ndim`` dimensions (ints converted, not bools)."""
    try:
        a = np.asarray(value)
    except (ValueError, TypeError) as e:  # ragged nested lists
        raise ValueError(f"{name} is not a numeric array ({e})") from None
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be real numbers, got dtype {a.dtype}")
    if a.ndim != ndim:
        raise ValueError(f"{name} must have shape {shape}, got {_describe(a)}")
    with np.errstate(over="ignore"):  # overflow becomes inf, refused just below
        a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.isfinite(a).all():  # checked after the cast: float64 beyond float32's range -> inf
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise ValueError(f"{name} contains {bad} non-finite value(s) (NaN or inf)")
    return a


def _check_frames(name: str, a: np.ndarray, T: int) -> None:
    if a.shape[0] != T:
        raise ValueError(f"{name} has {a.shape[0]} frames but vertices have {T}")


def _json_meta(meta: Any) -> dict[str, Any]:
    """A JSON round trip of ``meta``: proves it serialises and makes save/load lossless."""
    if not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict, got {type(meta).__name__}")
    try:
        out = json.loads(json.dumps(meta, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"meta is not JSON-serialisable ({e})") from None
    if not isinstance(out, dict):  # pragma: no cover - json of a dict is a dict
        raise ValueError("meta must be a JSON object")
    return out


def _check_vertices(value: Any) -> np.ndarray:
    """``vertices`` as float32 (T, V, 3) with T, V > 0."""
    a = _real_array("vertices", value, "(T, V, 3)", 3)
    T, V, three = a.shape
    if three != 3:
        raise ValueError(f"vertices must have shape (T, V, 3), got {_describe(a)}")
    if T == 0:
        raise ValueError("vertices have no frames (T = 0)")
    if V == 0:
        raise ValueError("vertices have no vertices (V = 0)")
    return a


def _check_template(value: Any, V: int) -> np.ndarray:
    """``template`` as float32 (V, 3)."""
    a = _real_array("template", value, "(V, 3)", 2)
    if a.shape[1] != 3:
        raise ValueError(f"template must have shape (V, 3), got {_describe(a)}")
    if a.shape[0] != V:
        raise ValueError(f"template has {a.shape[0]} vertices but vertices have {V}")
    return a


def _check_faces(value: Any, V: int) -> np.ndarray:
    """``faces`` as int32 (F, 3) indexing 0..V-1 (integers only: floats are refused)."""
    faces = np.asarray(value)
    if faces.dtype.kind not in "iu":
        raise ValueError(f"faces must be integers, got dtype {faces.dtype}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {_describe(faces)}")
    if faces.size and (int(faces.min()) < 0 or int(faces.max()) >= V):
        raise ValueError(f"faces index vertices {int(faces.min())}..{int(faces.max())} "
                         f"outside 0..{V - 1}")
    return np.ascontiguousarray(faces, dtype=np.int32)  # in range, so the cast is safe


def _check_fps(value: Any) -> float:
    """``fps`` as a finite float > 0 (bools are refused, numeric strings accepted)."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError("fps must be a number, got a bool")
    try:
        fps = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"fps must be a number, got {value!r}") from None
    if not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be a finite number > 0, got {fps}")
    return fps


def _check_units(value: Any) -> None:
    """``units`` must be a non-empty string (kept as given)."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"units must be a non-empty string, got {value!r}")


def _check_valid(value: Any, T: int) -> np.ndarray | None:
    """``valid`` as bool (T,), or None; 0/1 integer flags are accepted."""
    if value is None:
        return None
    valid = np.asarray(value)
    if valid.dtype.kind in "iu" and np.isin(valid, (0, 1)).all():
        valid = valid.astype(bool)  # 0/1 flags are unambiguous; other ints are not
    if valid.dtype.kind != "b":
        raise ValueError(f"valid must be booleans, got dtype {valid.dtype}")
    if valid.ndim != 1:
        raise ValueError(f"valid must have shape (T,), got {_describe(valid)}")
    _check_frames("valid", valid, T)
    return np.ascontiguousarray(valid)


def _per_frame_array(name: str, value: Any, shape: str, ndim: int, T: int,
                     tail: tuple[int, ...] = ()) -> np.ndarray | None:
    """An optional per-frame field as float32, or None.

    Args:
        shape: the expected shape as written in messages, e.g. ``"(T, L, 3)"``.
        ndim: its number of dimensions; tail: its fixed trailing sizes, e.g. ``(3,)``.
        T: the number of frames it must have.
    """
    if value is None:
        return None
    a = _real_array(name, value, shape, ndim)
    if a.shape[ndim - len(tail):] != tail:
        raise ValueError(f"{name} must have shape {shape}, got {_describe(a)}")
    _check_frames(name, a, T)
    return a


def _check_names(names: Any, coefficients: np.ndarray | None) -> tuple[str, ...] | None:
    """``coefficient_names`` as a tuple of K distinct str (K columns of ``coefficients``)."""
    if names is None:
        return None
    if isinstance(names, (str, bytes)) or not isinstance(names, (Sequence, np.ndarray)):
        raise ValueError("coefficient_names must be a sequence of strings")
    if not all(isinstance(n, str) for n in names):
        raise ValueError("coefficient_names must all be strings")
    names = tuple(str(n) for n in names)  # np.str_ -> str
    if coefficients is None:
        raise ValueError("coefficient_names given without coefficients")
    K = coefficients.shape[1]
    if len(names) != K:
        raise ValueError(f"coefficient_names has {len(names)} names "
                         f"but coefficients have K = {K}")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"coefficient_names repeats {', '.join(dup)}")
    return names


# --------------------------------------------------------------------------------- the type

@dataclass(eq=False)
class MeshSequence:
    """T frames of a mesh with fixed topology; see ``docs/formats.md`` (MeshSequence).

    Attributes:
        vertices: float32 (T, V, 3), absolute positions in ``units``, head pose removed,
            canonical head frame (x right, y up, z toward the viewer).
        faces: int32 (F, 3), triangles indexing ``vertices``' second axis (0 <= i < V).
        fps: frame rate of ``vertices`` in frames per second (> 0).
        template: float32 (V, 3), the speaker's neutral face in ``units``.
        units: ``"m"`` (metres, default face model) or a dataset's own unit name (``"biwi"``).
        valid: bool (T,) or None (= all observed); False marks an interpolated frame.
        pose: float32 (T, 4, 4) or None: the per-frame similarity removed (canonical metres ->
            image pixels): upper-left 3x3 = rotation * scale, last column = translation (px).
        landmarks: float32 (T, L, 3) or None: detected landmarks, x, y in image pixels and z
            in the same pixel scale (MediaPipe convention), at this sequence's ``fps``.
        coefficients: float32 (T, K) or None: rig weights per frame.
        coefficient_names: K rig shape names or None (requires ``coefficients``).
        meta: JSON-serialisable dict (source file, face model id, tool version...).

    Construction validates everything and converts silently to the dtypes above (float64 ->
    float32, int64 -> int32, lists -> arrays); any problem raises ValueError naming the field.
    Arrays already of the right dtype are not copied.
    """

    vertices: np.ndarray
    faces: np.ndarray
    fps: float
    template: np.ndarray
    units: str = "m"
    valid: np.ndarray | None = None
    pose: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    coefficients: np.ndarray | None = None
    coefficient_names: tuple[str, ...] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # one validator per field, in field order: the first problem found is the one reported
        self.vertices = _check_vertices(self.vertices)
        T, V, _ = self.vertices.shape
        self.template = _check_template(self.template, V)
        self.faces = _check_faces(self.faces, V)
        self.fps = _check_fps(self.fps)
        _check_units(self.units)
        self.valid = _check_valid(self.valid, T)
        self.pose = _per_frame_array("pose", self.pose, "(T, 4, 4)", 3, T, (4, 4))
        self.landmarks = _per_frame_array("landmarks", self.landmarks, "(T, L, 3)", 3, T, (3,))
        self.coefficients = _per_frame_array("coefficients", self.coefficients, "(T, K)", 2, T)
        self.coefficient_names = _check_names(self.coefficient_names, self.coefficients)
        self.meta = _json_meta(self.meta)

    # ------------------------------------------------------------------------------ properties

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        """V, the number of vertices per frame."""
        return int(self.vertices.shape[1])

    @property
    def duration(self) -> float:
        """Seconds covered, T / fps (each frame stands for 1/fps seconds)."""
        return self.num_frames / self.fps

    @property
    def times(self) -> np.ndarray:
        """float64 (T,): time of frame i in seconds, i / fps."""
        return np.arange(self.num_frames, dtype=np.float64) / self.fps

    @property
    def motion(self) -> np.ndarray:
        """float32 (T, V, 3): vertices - template, in ``units`` (what the metrics score)."""
        return self.vertices - self.template[None]

    @property
    def valid_mask(self) -> np.ndarray:
        """bool (T,): ``valid``, or all True when it is None (a new array either way)."""
        if self.valid is None:
            return np.ones(self.num_frames, dtype=bool)
        return self.valid.copy()

    # ------------------------------------------------------------------------- basic methods

    def __repr__(self) -> str:  # the dataclass repr would print every array
        extras = [k for k in ("valid", "pose", "landmarks", "coefficients")
                  if getattr(self, k) is not None]
        return (f"MeshSequence(T={self.num_frames}, V={self.num_vertices}, "
                f"F={self.faces.shape[0]}, fps={self.fps:g}, units={self.units!r}"
                + (f", with {'+'.join(extras)}" if extras else "") + ")")

    def __eq__(self, other: object) -> bool:
        """Exact equality of every field (dtypes are normalised, so values decide)."""
        if not isinstance(other, MeshSequence):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if a is None or b is None or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # mutable, compared by value

    def __len__(self) -> int:
        return self.num_frames

    def replace(self, **changes: Any) -> MeshSequence:
        """A new sequence with some fields changed (re-validated), e.g. ``replace(fps=25)``."""
        return dataclasses.replace(self, **changes)

    def with_vertices(self, vertices: np.ndarray) -> MeshSequence:
        """A new sequence with ``vertices`` (T', V, 3) replaced; T' must match the extras."""
        return dataclasses.replace(self, vertices=vertices)

    def copy(self) -> MeshSequence:
        """A deep copy (no array shared with ``self``)."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        kw = {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in kw.items()}
        kw["meta"] = json.loads(json.dumps(self.meta))
        return MeshSequence(**kw)

    def slice(self, start: int | None = None, stop: int | None = None,
              step: int | None = None) -> MeshSequence:
        """Frames ``start:stop:step`` (Python slice rules) with every per-frame field cut alike.

        A ``step`` > 1 keeps every step-th frame, so ``fps`` becomes fps / step. The result
        must hold at least one frame (ValueError otherwise). Arrays are copies.
        """
        s = slice(start, stop, step)
        if s.step is not None and s.step <= 0:
            raise ValueError(f"slice step must be > 0, got {s.step}")
        if len(range(*s.indices(self.num_frames))) == 0:
            raise ValueError(f"slice {start}:{stop} of a {self.num_frames}-frame sequence "
                             "holds no frames")

        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[s].copy()

        return MeshSequence(
            vertices=cut(self.vertices), faces=self.faces.copy(),
            fps=self.fps / (s.step or 1), template=self.template.copy(), units=self.units,
            valid=cut(self.valid), pose=cut(self.pose), landmarks=cut(self.landmarks),
            coefficients=cut(self.coefficients), coefficient_names=self.coefficient_names,
            meta=self.meta)

    def __getitem__(self, index: slice) -> MeshSequence:
        """``seq[a:b]`` / ``seq[a:b:k]``: see :meth:`slice` (integer indexing is not offered)."""
        if not isinstance(index, slice):
            raise TypeError("MeshSequence supports only slices, e.g. seq[10:20]; "
                            "use seq.vertices[i] for one frame")
        return self.slice(index.start, index.stop, index.step)

    # ---------------------------------------------------------------------------- npz file

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays written to the ``.npz``, keyed and typed exactly as the format says.

        Optional keys are present only when they carry information (None fields and an empty
        ``meta`` are left out).
        """
        out: dict[str, np.ndarray] = {
            "version": np.array(FORMAT_VERSION, dtype=np.int64),
            "vertices": self.vertices,
            "faces": self.faces,
            "fps": np.array(self.fps, dtype=np.float64),
            "template": self.template,
            "units": np.array(self.units, dtype=np.str_),  # fixed-width '<Un', never object
        }
        for key in ("valid", "pose", "landmarks", "coefficients"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.coefficient_names is not None:
            out["coefficient_names"] = np.array(self.coefficient_names, dtype=np.str_)
        if self.meta:
            out["meta"] = np.array(json.dumps(self.meta, sort_keys=True), dtype=np.str_)
        return out

    def save(self, path: str | os.PathLike[str], force: bool = False) -> Path:
        """Write the sequence as an ``.npz`` (format version 1; large float arrays stored, the
        rest deflated: ``_write_npz``), atomically.

        The file is written under exactly ``path`` (numpy's habit of appending ``.npz`` is
        avoided by writing to an open file). Nothing appears under ``path`` unless the write
        completed.

        Raises:
            InputError: ``path`` exists and ``force`` is False, or it cannot be written.
        """
        arrays = self.to_arrays()
        with atomic_path(path, force) as tmp, open(tmp, "wb") as fh:
            _write_npz(fh, arrays)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> MeshSequence:
        """Read a MeshSequence ``.npz`` (``allow_pickle=False``); see :func:`load_mesh_sequence`."""
        return load_mesh_sequence(path)

    # ------------------------------------------------------------------------------ resample

    def resample(self, fps: float, num_frames: int | None = None) -> MeshSequence:
        """The sequence at another frame rate, by linear interpolation in time.

        Output frame j sits at time j / ``fps``. By default the output covers the span of the
        source samples, [0, (T - 1) / fps_src]: floor((T - 1) * fps / fps_src) + 1 frames, so
        no frame is extrapolated (it may end up to one output frame shorter than
        ``duration``). ``num_frames`` forces the count instead (e.g. to match audio length);
        frames past the last source time hold the last source frame.

        - vertices, template-relative motion, landmarks, coefficients: linear interpolation
          (a motion linear in time is reproduced exactly, up to float32 rounding).
        - pose: each similarity is split into rotation, scale and translation; rotations are
          slerped (so they stay orthonormal), scale and translation interpolated linearly.
          A pose with a reflection (det < 0, e.g. image y pointing down) keeps it.
        - valid: an output frame is valid only if every source frame it blends with a nonzero
          weight is valid; a sample coinciding with a source frame blends that frame alone.
        - Downsampling uses plain linear interpolation without a low-pass filter, so strong
          downsampling can alias fast motion.

        The same ``fps`` (and no ``num_frames``) returns a deep copy.
        """
        if isinstance(fps, (bool, np.bool_)) or not math.isfinite(float(fps)) or float(fps) <= 0:
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        fps = float(fps)
        T = self.num_frames
        if num_frames is None:
            if fps == self.fps:
                return self.copy()
            num_frames = int(math.floor((T - 1) * fps / self.fps + _SNAP_FRAMES)) + 1
        elif int(num_frames) < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        i0, i1, w = _blend_plan(T, self.fps, fps, int(num_frames))

        def lerp(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
            a64 = a.astype(np.float64)  # float64 blend: exact at w = 0, fewer rounding steps
            return (a64[i0] * (1.0 - ww) + a64[i1] * ww).astype(np.float32)

        valid = None
        if self.valid is not None:
            valid = self.valid[i0] & ((w == 0) | self.valid[i1])
        pose = None if self.pose is None else _interpolate_pose(self.pose, i0, i1, w)
        return MeshSequence(
            vertices=lerp(self.vertices), faces=self.faces.copy(), fps=fps,
            template=self.template.copy(), units=self.units, valid=valid, pose=pose,
            landmarks=lerp(self.landmarks), coefficients=lerp(self.coefficients),
            coefficient_names=self.coefficient_names, meta=self.meta)

    # ------------------------------------------------------------------------------- exports

    def to_faceformer_npy(self, path: str | os.PathLike[str], force: bool = False) -> Path:
        """Write float32 (T, V*3) ``.npy`` (FaceFormer layout, same ``units``), atomically.

        Row t is frame t's vertices flattened x0 y0 z0 x1 ...; fps, template and faces are not
        stored (FaceFormer keeps them elsewhere).
        """
        flat = self.vertices.reshape(self.num_frames, self.num_vertices * 3)
        with atomic_path(path, force) as tmp, open(tmp, "wb") as fh:
            np.save(fh, flat, allow_pickle=False)
        return Path(path)

    @classmethod
    def from_faceformer_npy(cls, path: str | os.PathLike[str], template: np.ndarray,
                            faces: np.ndarray, fps: float, units: str = "m") -> MeshSequence:
        """Read a FaceFormer-layout ``.npy`` of shape (T, V*3) (or (T, V, 3)).

        Args:
            path: the ``.npy`` file (read with ``allow_pickle=False``).
            template: (V, 3) neutral face in ``units``; its V must match the file's V*3.
            faces: (F, 3) triangles.
            fps: the frame rate the file was recorded at (FaceFormer: VOCASET 30, BIWI 25).
            units: units of the file's values (``"m"``, ``"biwi"``...).

        Raises:
            InputError: unreadable file, wrong shape, V mismatch, non-finite values.
        """
        p = _check_input_file(path, _NPY_MAGIC, "a .npy array")
        try:
            data = np.load(p, allow_pickle=False)
        except _READ_ERRORS as e:
            raise InputError(p, f"truncated or corrupt .npy file ({_short(e)})") from None
        if not isinstance(data, np.ndarray):  # pragma: no cover - magic checked above
            raise InputError(p, "not a .npy array")
        tmpl = np.asarray(template)
        if tmpl.ndim != 2 or tmpl.shape[1] != 3:
            raise InputError(p, f"template must have shape (V, 3), got {tuple(tmpl.shape)}")
        V = tmpl.shape[0]
        if data.ndim == 3 and data.shape[1:] == (V, 3):
            data = data.reshape(data.shape[0], V * 3)
        if data.ndim != 2:
            raise InputError(p, f"expected shape (T, V*3), got {tuple(data.shape)}")
        if data.shape[1] != V * 3:
            raise InputError(p, f"rows have {data.shape[1]} values but the template has "
                                f"{V} vertices (needs {V * 3})")
        if data.dtype.kind not in "fiu":
            raise InputError(p, f"values must be real numbers, got dtype {data.dtype}")
        try:
            return cls(vertices=data.reshape(data.shape[0], V, 3), faces=faces, fps=fps,
                       template=tmpl, units=units, meta={"source": os.fspath(path)})
        except ValueError as e:
            raise InputError(p, str(e)) from None

    def export_frames(self, folder: str | os.PathLike[str], fmt: str = "obj",
                      force: bool = False) -> Path:
        """Write one mesh per frame, ``folder/frame_000000.<fmt>`` ..., atomically.

        Vertex order and count are kept exactly (trimesh with ``process=False``: no merging,
        no removal of unreferenced vertices), so vertex i of every file is vertex i of the
        sequence. Values are in ``units``; fps is not stored in OBJ/PLY.

        Args:
            folder: output folder; it appears only once every frame is written.
            fmt: ``"obj"`` (text) or ``"ply"`` (binary), case-insensitive.
            force: replace an existing ``folder``.

        Raises:
            ValueError: unknown ``fmt``.
            InputError: ``folder`` exists and ``force`` is False, or it cannot be written.
        """
        fmt = fmt.lower().lstrip(".")
        if fmt not in EXPORT_FORMATS:
            raise ValueError(f"unknown frame format {fmt!r} (choose from "
                             f"{', '.join(EXPORT_FORMATS)})")
        import trimesh  # lazy: costs ~0.5 s of import time for every CLI command otherwise

        with atomic_dir(folder, force) as tmp:
            for i in range(self.num_frames):
                mesh = trimesh.Trimesh(vertices=self.vertices[i], faces=self.faces,
                                       process=False, validate=False)
                mesh.export(tmp / f"frame_{i:06d}.{fmt}", file_type=fmt)
        return Path(folder)


# ------------------------------------------------------------------------------- load helpers

def _short(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__


def _check_input_file(path: str | os.PathLike[str], magic: bytes, what: str) -> Path:
    """Existence, kind and magic bytes of an input file, as one-line InputErrors."""
    p = Path(path)
    if p.is_dir():
        raise InputError(p, f"is a folder, expected {what} file")
    if not p.exists():
        raise InputError(p, "no such file")
    try:
        with open(p, "rb") as fh:
            head = fh.read(len(magic))
    except OSError as e:
        raise InputError(p, f"cannot read: {e.strerror or e}") from None
    if not head:
        raise InputError(p, "file is empty")
    if head != magic:
        if head == _NPY_MAGIC[: len(head)] and magic == _ZIP_MAGIC:
            raise InputError(p, "is a .npy array, not a MeshSequence .npz "
                                "(a FaceFormer (T, V*3) .npy needs template, faces and fps)")
        if head == _ZIP_MAGIC[: len(head)] and magic == _NPY_MAGIC:
            raise InputError(p, "is a zip/.npz archive, not a .npy array")
        raise InputError(p, f"not {what} file (unrecognised content)")
    return p


def _member_is_object(npz: Any, key: str) -> bool:
    """Whether the stored array ``key`` has an object dtype (reading it would need pickle)."""
    try:
        with npz.zip.open(f"{key}.npy") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                _, _, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                _, _, dtype = np.lib.format.read_array_header_2_0(fh)
        return bool(dtype.hasobject)
    except _READ_ERRORS:
        return False


def _read_member(p: Path, npz: Any, key: str) -> np.ndarray:
    try:
        return npz[key]
    except _READ_ERRORS as e:
        if _member_is_object(npz, key):
            raise InputError(p, f"'{key}' is an object array (loading it would need pickle); "
                                "strings must be fixed-width unicode") from None
        raise InputError(p, f"truncated or corrupt file: cannot read '{key}' "
                            f"({_short(e)})") from None


def _scalar_string(p: Path, key: str, a: np.ndarray) -> str:
    if a.dtype.kind != "U" or a.ndim != 0:
        raise InputError(p, f"'{key}' must be a unicode string scalar, got {_describe(a)}")
    return str(a[()])


def _write_npz(fh: Any, arrays: dict[str, np.ndarray]) -> None:
    """A zip of ``.npy`` members that ``np.load`` reads like ``np.savez_compressed``'s, with
    large float arrays stored, not deflated: on 60 s of animation (1800 × 468 × 3 float32)
    deflate took 0.33 s (level 6; 0.28 s at level 1) — a third of ``animate`` + save — to
    make the file 9 % smaller (9.2 vs 10.1 MB), since float mantissas barely compress."""
    with zipfile.ZipFile(fh, "w") as zf:
        for name, arr in arrays.items():
            arr = np.asanyarray(arr)
            big = arr.nbytes > _STORE_ABOVE and arr.dtype.kind == "f"
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED if big else zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, arr, allow_pickle=False)


_STORE_ABOVE = 1 << 20
"""Float arrays above this many bytes go into the ``.npz`` uncompressed (``_write_npz``)."""


def load_mesh_sequence(path: str | os.PathLike[str]) -> MeshSequence:
    """Read a MeshSequence ``.npz`` written by :meth:`MeshSequence.save` (or any tool
    following ``docs/formats.md``), with ``allow_pickle=False``.

    Numeric arrays of any real float/int dtype are converted (float64 -> float32 ...);
    strings, bools, complex or object arrays where numbers are expected are refused. Keys this
    version does not know are ignored (forward compatibility) and not kept.

    Raises:
        InputError: missing file, folder, not an npz, truncated/corrupt archive, missing
            required keys, unsupported version, wrong dtypes or shapes, object arrays,
            non-finite values — always one line naming ``path``.
    """
    p = _check_input_file(path, _ZIP_MAGIC, "a MeshSequence .npz")
    try:
        npz = np.load(p, allow_pickle=False)
    except _READ_ERRORS as e:
        raise InputError(p, f"truncated or corrupt .npz file ({_short(e)})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):  # pragma: no cover - magic checked above
        raise InputError(p, "not an .npz archive")
    with npz:
        keys = set(npz.files)
        # The version first: a future format may rename keys, and "unsupported version" is
        # the useful message then.
        if "version" in keys:
            v = _read_member(p, npz, "version")
            if v.ndim != 0 or v.dtype.kind not in "iu":
                raise InputError(p, f"'version' must be an integer scalar, got {_describe(v)}")
            if int(v) != FORMAT_VERSION:
                raise InputError(p, f"unsupported MeshSequence format version {int(v)} "
                                    f"(this tool reads version {FORMAT_VERSION})")
        missing = [k for k in REQUIRED_KEYS if k not in keys]
        if missing:
            raise InputError(p, f"missing required key(s) {', '.join(missing)} "
                                "(not a MeshSequence file?)")
        a = {k: _read_member(p, npz, k) for k in REQUIRED_KEYS + OPTIONAL_KEYS if k in keys}

    fps = a["fps"]
    if fps.ndim != 0 or fps.dtype.kind not in "fiu":
        raise InputError(p, f"'fps' must be a numeric scalar, got {_describe(fps)}")
    units = _scalar_string(p, "units", a["units"])
    meta: dict[str, Any] = {}
    if "meta" in a:
        try:
            meta = json.loads(_scalar_string(p, "meta", a["meta"]))
        except json.JSONDecodeError as e:
            raise InputError(p, f"'meta' is not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise InputError(p, "'meta' must be a JSON object")
    names = None
    if "coefficient_names" in a:
        n = a["coefficient_names"]
        if n.dtype.kind != "U" or n.ndim != 1:
            raise InputError(p, "'coefficient_names' must be a 1-D unicode array, "
                                f"got {_describe(n)}")
        names = tuple(str(x) for x in n)
    if "valid" in a and a["valid"].dtype.kind != "b":
        raise InputError(p, f"'valid' must be bool, got dtype {a['valid'].dtype}")
    try:
        return MeshSequence(
            vertices=a["vertices"], faces=a["faces"], fps=float(fps), template=a["template"],
            units=units, valid=a.get("valid"), pose=a.get("pose"),
            landmarks=a.get("landmarks"), coefficients=a.get("coefficients"),
            coefficient_names=names, meta=meta)
    except ValueError as e:
        raise InputError(p, str(e)) from None


# ---------------------------------------------------------------------------- resample helpers

def _blend_plan(T: int, fps_src: float, fps_out: float,
                n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each output frame, the two source frames it blends and the weight of the second.

    Returns int (n,) i0, int (n,) i1 and float64 (n,) w with output = (1-w)·src[i0] + w·src[i1];
    w == 0 exactly where the sample coincides with a source frame (then i1 == i0 or unused).
    """
    # j * fps_src first, then the division: exact for integer rates (e.g. 25 -> 30 fps).
    u = np.arange(n_out, dtype=np.float64) * fps_src / fps_out
    u = np.minimum(u, T - 1)  # past the last source time: hold the last frame
    nearest = np.rint(u)
    snap = np.abs(u - nearest) < _SNAP_FRAMES
    u[snap] = nearest[snap]
    i0 = np.floor(u).astype(np.int64)
    w = u - i0
    i1 = np.minimum(i0 + 1, T - 1)
    w[i1 == i0] = 0.0
    return i0, i1, w


def _interpolate_pose(pose: np.ndarray, i0: np.ndarray, i1: np.ndarray,
                      w: np.ndarray) -> np.ndarray:
    """Blend similarity transforms (T, 4, 4) at plan (i0, i1, w); float32 (n, 4, 4).

    Each linear part A = s·Q is split by polar decomposition (SVD) into an orthogonal Q and a
    scale s; Q·D with D = diag(1, 1, det Q) is a proper rotation, slerped between the two
    frames (the choice of D does not change the result as long as both frames use the same).
    Where a pair cannot be split consistently (degenerate scale, or one frame mirrored and the
    other not) the 4x4 matrices are blended linearly instead.
    """
    from scipy.spatial.transform import Rotation  # lazy: only resampling with pose needs it

    P = pose.astype(np.float64)
    A = P[:, :3, :3]
    U, S, Vt = np.linalg.svd(A)
    Q = U @ Vt
    det = np.sign(np.linalg.det(Q))
    scale = S.mean(axis=1)
    ok = (S.min(axis=1) > 1e-12 * np.maximum(S.max(axis=1), 1e-300)) & (det != 0)
    D = np.ones((len(P), 3))
    D[:, 2] = np.where(det < 0, -1.0, 1.0)
    R = Q * D[:, None, :]  # Q @ diag(D): right-multiply by the reflection to get det +1

    wl = w[:, None, None]
    out = P[i0] * (1.0 - wl) + P[i1] * wl  # translation, last row and the fallback
    blend = (w > 0) & ok[i0] & ok[i1] & (det[i0] == det[i1])
    if blend.any():
        j0, j1, wb = i0[blend], i1[blend], w[blend]
        r0 = Rotation.from_matrix(R[j0])
        r1 = Rotation.from_matrix(R[j1])
        step = Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * wb[:, None])
        Rm = (r0 * step).as_matrix()
        s = scale[j0] * (1.0 - wb) + scale[j1] * wb
        out[blend, :3, :3] = s[:, None, None] * Rm * D[j0][:, None, :]
    exact = w == 0  # coincident samples copy their source matrix bit for bit
    out[exact] = P[i0[exact]]
    return out.astype(np.float32)
