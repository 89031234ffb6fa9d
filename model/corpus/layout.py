"""The FaceFormer dataset layout, written and read safely (see ``docs/corpus.md``).

A corpus folder::

    OUTDIR/
      wav/<subject>_<sentence>.wav          16 kHz mono PCM-16 speech
      vertices_npy/<subject>_<sentence>.npy float32 (T, V*3), row t = x0 y0 z0 x1 ... of frame t
      templates.pkl                          dict subject -> float32 (V, 3) neutral face
      faces.npy                              int32 (F, 3) triangles (authoritative)
      template_mesh.obj                      the face model's template with its triangles (viewers)
      metadata.json                          our corpora only: fps, units, splits, styles, ...
      phonemes/<id>.json                     synthetic corpora: text, phone and word timings
      coefficients/<id>.npy                  synthetic corpora: float32 (T, K) rig weights

``templates.pkl`` is a pickle because that is what FaceFormer, CodeTalker and the public
VOCASET/BIWI preparations use. It is written as a plain pickle (protocol 4) of a ``dict`` of
numpy arrays and read with :class:`SafeUnpickler`, which resolves only the three globals a
numpy array needs; any other global (``os.system``, ``builtins.eval``, a class...) is refused
*before* anything is called, so a malicious file cannot run code.
"""

from __future__ import annotations

import io
import json
import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import read_json

FORMAT = "stylespeaker-corpus"
"""``metadata.json`` ``format`` value of our corpora."""
FORMAT_VERSION = 1
"""``metadata.json`` ``version`` value."""
SAMPLE_RATE = 16000
"""Sample rate (Hz) of every wav this module writes and of the audio the loaders return."""

WAV_DIR = "wav"
VERTICES_DIR = "vertices_npy"
TEMPLATES = "templates.pkl"
FACES = "faces.npy"
TEMPLATE_OBJ = "template_mesh.obj"
METADATA = "metadata.json"
PHONEMES_DIR = "phonemes"
COEFFICIENTS_DIR = "coefficients"

SPLITS = ("train", "val", "test-a", "test-b")
"""Split names. test-a: seen speakers' held-out sentences; test-b: unseen speakers."""

# (module, name) pairs an ndarray pickle needs; numpy 1.x writes numpy.core, 2.x numpy._core.
_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("_codecs", "encode"),  # protocol <= 2 from Python 3 stores bytes as encode(str, "latin1")
}


def _latin1_encode(obj: Any, encoding: str = "utf-8") -> bytes:
    """The one use of ``_codecs.encode`` an array pickle makes: str → bytes in latin-1."""
    if not isinstance(obj, str) or encoding.lower().replace("_", "-") not in ("latin1",
                                                                             "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode is allowed only as encode(str, 'latin1')")
    return obj.encode("latin1")


def sequence_id(subject: str, sentence: str) -> str:
    """The FaceFormer file stem ``<subject>_<sentence>``."""
    return f"{subject}_{sentence}"


# ------------------------------------------------------------------------------------ audio

def audio_to_pcm16(audio: np.ndarray) -> np.ndarray:
    """float audio in [-1, 1] (N,) → int16 (N,), clipped, rounded to nearest."""
    a = np.clip(np.asarray(audio, dtype=np.float64), -1.0, 1.0)
    return np.round(a * 32767.0).astype(np.int16)


def write_wav(path: str | os.PathLike[str], audio: np.ndarray,
              sample_rate: int = SAMPLE_RATE) -> Path:
    """Write mono float audio (N,) as a 16-bit PCM wav (byte-identical for identical input)."""
    from scipy.io import wavfile

    p = Path(path)
    wavfile.write(p, int(sample_rate), audio_to_pcm16(audio))
    return p


def read_wav(path: str | os.PathLike[str], sample_rate: int | None = SAMPLE_RATE
             ) -> tuple[np.ndarray, int]:
    """Read a wav (or any format libsndfile reads) as mono float32.

    Args:
        path: the audio file.
        sample_rate: resample to this rate (polyphase, scipy); None keeps the file's rate.

    Returns:
        ``(audio float32 (N,), rate Hz)``; channels are averaged.

    Raises:
        InputError: missing, empty or unreadable file.
    """
    import soundfile as sf
    from scipy.signal import resample_poly

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "audio file not found")
    if p.stat().st_size == 0:
        raise InputError(p, "empty audio file")
    try:
        data, sr = sf.read(os.fspath(p), dtype="float32", always_2d=True)
    except Exception as e:  # noqa: BLE001 - libsndfile raises its own error types
        raise InputError(p, f"cannot read audio: {' '.join(str(e).split())}") from None
    audio = data.mean(axis=1).astype(np.float32)
    if sample_rate is not None and int(sr) != int(sample_rate):
        g = int(np.gcd(int(sample_rate), int(sr)))
        audio = resample_poly(audio, int(sample_rate) // g, int(sr) // g).astype(np.float32)
        sr = int(sample_rate)
    return audio, int(sr)


# --------------------------------------------------------------------------------- vertices

def write_vertices(path: str | os.PathLike[str], vertices: np.ndarray) -> Path:
    """Write (T, V, 3) or (T, V*3) vertices as float32 (T, V*3) ``.npy``."""
    v = np.asarray(vertices, dtype=np.float32)
    flat = np.ascontiguousarray(v.reshape(v.shape[0], -1))
    p = Path(path)
    with open(p, "wb") as fh:
        np.save(fh, flat, allow_pickle=False)
    return p


def vertices_shape(path: str | os.PathLike[str]) -> tuple[int, ...]:
    """Shape of a ``.npy`` file from its header only (no data read).

    Raises:
        InputError: missing file, not a ``.npy``, object dtype.
    """
    p = Path(path)
    try:
        arr = np.load(p, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise InputError(p, "file not found") from None
    except (ValueError, OSError, EOFError) as e:
        raise InputError(p, f"not a readable .npy array ({' '.join(str(e).split())})") from None
    if not isinstance(arr, np.ndarray):
        raise InputError(p, "not a .npy array")
    if arr.dtype.kind not in "fiu":
        raise InputError(p, f"values must be real numbers, got dtype {arr.dtype}")
    return tuple(int(s) for s in arr.shape)


def read_vertices(path: str | os.PathLike[str], num_vertices: int | None = None) -> np.ndarray:
    """Read a FaceFormer ``.npy`` as float32 (T, V, 3).

    Args:
        path: (T, V*3) (or (T, V, 3)) array, loaded with ``allow_pickle=False``.
        num_vertices: expected V (the template's); None infers V = columns / 3.

    Raises:
        InputError: unreadable, wrong shape or V, non-finite values.
    """
    p = Path(path)
    try:
        data = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(p, "file not found") from None
    except (ValueError, OSError, EOFError) as e:
        raise InputError(p, f"not a readable .npy array ({' '.join(str(e).split())})") from None
    if not isinstance(data, np.ndarray) or data.dtype.kind not in "fiu":
        raise InputError(p, "values must be a real-number array")
    if data.ndim == 3 and data.shape[2] == 3:
        data = data.reshape(data.shape[0], -1)
    if data.ndim != 2 or data.shape[0] < 1 or data.shape[1] % 3:
        raise InputError(p, f"expected shape (T, V*3), got {tuple(data.shape)}")
    V = data.shape[1] // 3
    if num_vertices is not None and V != num_vertices:
        raise InputError(p, f"rows have {data.shape[1]} values but the template has "
                            f"{num_vertices} vertices (needs {3 * num_vertices})")
    out = data.reshape(data.shape[0], V, 3).astype(np.float32, copy=False)
    if not np.isfinite(out).all():
        raise InputError(p, "holds NaN or infinite values")
    return out


# -------------------------------------------------------------------------------- templates

def write_templates(path: str | os.PathLike[str], templates: Mapping[str, np.ndarray]) -> Path:
    """Write ``templates.pkl``: a plain ``dict`` subject → float32 (V, 3), pickle protocol 4.

    Only numpy arrays and strings go in, so :func:`read_templates` can read it back with its
    restricted unpickler (and FaceFormer with ``pickle.load``).
    """
    clean = {str(k): np.ascontiguousarray(np.asarray(v, dtype=np.float32).reshape(-1, 3))
             for k, v in templates.items()}
    p = Path(path)
    with open(p, "wb") as fh:
        pickle.dump(clean, fh, protocol=4)
    return p


def _reconstruct() -> Any:
    try:
        from numpy._core.multiarray import _reconstruct as r  # numpy >= 2
    except ImportError:
        from numpy.core.multiarray import _reconstruct as r  # numpy 1.x
    return r


class SafeUnpickler(pickle.Unpickler):
    """Unpickler that resolves only numpy array reconstruction (``_reconstruct``,
    ``numpy.ndarray``, ``numpy.dtype``) and, for protocol-2 pickles written by Python 3, a
    latin-1-only ``_codecs.encode`` (how they store the array bytes); dicts, lists, tuples,
    strings and numbers need no global. Anything else raises :class:`InputError`
    (``pickle holds <module.name>, refusing to load``) before it is looked up, let alone
    called."""

    def __init__(self, file: Any, path: str | os.PathLike[str]) -> None:
        # latin1: VOCASET's and BIWI's templates.pkl were written by Python 2 (as FaceFormer
        # reads them); bytes of array data survive it unchanged.
        super().__init__(file, encoding="latin1")
        self._path = os.fspath(path)

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED_GLOBALS:
            raise InputError(self._path, f"pickle holds {module}.{name}, refusing to load")
        if name == "_reconstruct":
            return _reconstruct()
        if name == "encode":
            return _latin1_encode
        return np.ndarray if name == "ndarray" else np.dtype

    def persistent_load(self, pid: Any) -> Any:
        raise InputError(self._path, "pickle holds a persistent reference, refusing to load")


def safe_load_pickle(path: str | os.PathLike[str]) -> Any:
    """Load a pickle with :class:`SafeUnpickler` (arrays, dicts, lists, strings, numbers).

    Raises:
        InputError: missing/empty file, a forbidden global, a truncated or corrupt pickle.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "file not found")
    data = p.read_bytes()
    if not data:
        raise InputError(p, "empty file")
    try:
        return SafeUnpickler(io.BytesIO(data), p).load()
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - corrupt pickles raise many types
        raise InputError(p, f"not a readable pickle ({type(e).__name__}: "
                            f"{' '.join(str(e).split())[:120]})") from None


def read_templates(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read ``templates.pkl`` safely.

    Returns:
        subject → float32 (V, 3) (a flat (V*3,) entry is reshaped).

    Raises:
        InputError: see :func:`safe_load_pickle`; not a dict of real arrays; bad shapes;
            non-finite values.
    """
    p = Path(path)
    obj = safe_load_pickle(p)
    if not isinstance(obj, dict):
        raise InputError(p, f"expected a dict subject -> (V, 3) array, got {type(obj).__name__}")
    out: dict[str, np.ndarray] = {}
    for k, v in obj.items():
        key = k.decode("latin1") if isinstance(k, bytes) else k
        if not isinstance(key, str):
            raise InputError(p, f"subject names must be strings, got {key!r}")
        if not isinstance(v, np.ndarray) or v.dtype.kind not in "fiu":
            raise InputError(p, f"template of {key!r} is not a real-number array")
        if not ((v.ndim == 2 and v.shape[1] == 3) or (v.ndim == 1 and v.size % 3 == 0)) \
                or v.size == 0:
            raise InputError(p, f"template of {key!r} must have shape (V, 3), got {v.shape}")
        t = v.reshape(-1, 3).astype(np.float32)
        if not np.isfinite(t).all():
            raise InputError(p, f"template of {key!r} holds NaN or infinite values")
        out[key] = t
    return out


# ------------------------------------------------------------------------------------ faces

def write_faces(folder: str | os.PathLike[str], faces: np.ndarray,
                template: np.ndarray | None = None) -> None:
    """Write ``faces.npy`` (int32 (F, 3)) and, given a template (V, 3), ``template_mesh.obj``."""
    d = Path(folder)
    f = np.ascontiguousarray(np.asarray(faces, dtype=np.int32))
    with open(d / FACES, "wb") as fh:
        np.save(fh, f, allow_pickle=False)
    if template is not None:
        lines = ["# stylespeaker template mesh (units: metres unless metadata.json says else)"]
        lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(template, np.float64)]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
        (d / TEMPLATE_OBJ).write_text("\n".join(lines) + "\n", encoding="ascii")


def read_faces(folder: str | os.PathLike[str]) -> np.ndarray | None:
    """Triangles of a dataset folder: ``faces.npy``, else the first ``.obj``/``.ply`` mesh
    (e.g. FaceFormer's ``FLAME_sample.ply``, ``BIWI.ply``) read with trimesh; None if none.

    Raises:
        InputError: a faces file that cannot be read or is not (F, 3) integers.
    """
    d = Path(folder)
    p = d / FACES
    if p.is_file():
        try:
            f = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise InputError(p, f"not a readable .npy array ({e})") from None
        if not isinstance(f, np.ndarray) or f.ndim != 2 or f.shape[1] != 3 \
                or f.dtype.kind not in "iu":
            raise InputError(p, "faces must be integers of shape (F, 3)")
        return f.astype(np.int32)
    meshes = sorted(x for x in d.iterdir() if x.suffix.lower() in (".obj", ".ply") and x.is_file())
    if not meshes:
        return None
    import trimesh

    try:
        mesh = trimesh.load(meshes[0], process=False, force="mesh")
    except Exception as e:  # noqa: BLE001 - trimesh raises many types
        raise InputError(meshes[0], f"cannot read mesh ({e})") from None
    return np.asarray(mesh.faces, dtype=np.int32)


# --------------------------------------------------------------------------------- metadata

def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Strict JSON (no NaN), sorted keys' order as given, 1-space indent, trailing newline."""
    p = Path(path)
    p.write_text(json.dumps(obj, indent=1, allow_nan=False, ensure_ascii=False) + "\n",
                 encoding="utf-8")
    return p


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and minimally validate ``metadata.json`` of our corpora.

    Raises:
        InputError: missing, not JSON, wrong format/version, missing keys.
    """
    p = Path(path)
    meta = read_json(p, "metadata.json")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(p, f"not a {FORMAT} metadata file (format field)")
    if meta.get("version") != FORMAT_VERSION:
        raise InputError(p, f"unsupported version {meta.get('version')!r} "
                            f"(this reader knows {FORMAT_VERSION})")
    for key in ("fps", "units", "sample_rate", "splits", "utterances"):
        if key not in meta:
            raise InputError(p, f"missing key {key!r}")
    fps = meta["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise InputError(p, f"fps must be a positive number, got {fps!r}")
    if not isinstance(meta["splits"], dict) or not isinstance(meta["utterances"], dict):
        raise InputError(p, "splits and utterances must be objects")
    return meta


__all__ = [
    "COEFFICIENTS_DIR", "FACES", "FORMAT", "FORMAT_VERSION", "METADATA", "PHONEMES_DIR",
    "SAMPLE_RATE", "SPLITS", "TEMPLATES", "TEMPLATE_OBJ", "VERTICES_DIR", "WAV_DIR",
    "SafeUnpickler", "audio_to_pcm16", "read_faces", "read_metadata", "read_templates",
    "read_vertices", "read_wav", "safe_load_pickle", "sequence_id", "vertices_shape",
    "write_faces", "write_json", "write_templates", "write_vertices", "write_wav",
]
