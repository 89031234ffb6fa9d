"""Checkpoints and resumable training state (``../shared/docs/ARCHITECTURE.md``, Checkpoint).

    save_checkpoint(out_dir, model, face_model_id=MODEL_ID, units="m", speakers=names,
                    centres=mu, metrics={...})
    ckpt = load_checkpoint(path)                 # checks everything; InputError if not usable
    model = ckpt.build_model("cpu")              # StyleSpeaker in eval mode
    ckpt.check_compatible(face_model_id=..., num_vertices=..., source=style_path)

A checkpoint is a directory:

- ``model.safetensors``: the network's ``state_dict`` (float tensors; never a pickle).
- ``config.json``: ``format`` / ``version``, ``model`` (``ModelConfig.to_dict()``),
  ``audio_encoder`` (kind, WavLM id, feature size d_a), ``face_model`` (id, num_vertices),
  ``fps``, ``units``, ``motion_normalisation`` (scale and how it was measured), ``speakers``
  (the training speakers in one-hot order with their style centres μ, K × d_s),
  ``weights_sha256`` (of ``model.safetensors``; style files record it), ``training``.
- ``metrics.json``: validation (and other) metrics of these weights.

The whole directory is written with :func:`~stylespeaker.common.fileio.atomic_dir`, so
a reader never sees a half-written checkpoint. :func:`load_checkpoint` also accepts a training
output folder (``stylespeaker train … -o DIR``): it then loads ``DIR/best`` (else ``DIR/last``).

The training state (``train_state.safetensors`` + a ``train_state.json`` copy of its metadata)
holds the current weights, W_l and μ, Adam's moments, RNG states and the loop position; it is
one file replaced atomically, so a run killed at any time resumes from the last save.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor, nn

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir, atomic_path

from .config import ModelConfig
from .network import StyleSpeaker

FORMAT = "stylespeaker-checkpoint"
VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
METRICS = "metrics.json"
STATE = "train_state.safetensors"
STATE_JSON = "train_state.json"
STATE_FORMAT = "stylespeaker-train-state"


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file (what a StyleFile records for ``model.safetensors``)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _state_tensors(module: nn.Module) -> dict[str, Tensor]:
    """Persistent state of a module as contiguous CPU tensors (safetensors needs no aliasing)."""
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in module.state_dict().items()}


def _read_safetensors(path: Path, what: str) -> tuple[dict[str, Tensor], dict[str, str], bytes]:
    """Tensors, header metadata and raw bytes of a safetensors file; InputError if unreadable."""
    if not path.is_file():
        raise InputError(path, f"missing {what}")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    if len(raw) < 8:
        raise InputError(path, f"{what} is truncated ({len(raw)} bytes)")
    header_len = int.from_bytes(raw[:8], "little")
    if header_len <= 0 or 8 + header_len > len(raw):
        raise InputError(path, f"{what} is truncated or not a safetensors file")
    try:
        meta = json.loads(raw[8: 8 + header_len]).get("__metadata__") or {}
        tensors = st_load(raw)
    except Exception as e:  # safetensors raises its own error type; any failure = corrupt
        reason = " ".join(str(e).split())[:120]
        raise InputError(path, f"{what} is corrupted or truncated ({reason})") from None
    return tensors, {str(k): str(v) for k, v in meta.items()}, raw


def _safetensors_bytes(tensors: Mapping[str, Tensor], metadata: Mapping[str, str]) -> bytes:
    """``safetensors.torch.save`` with a reproducible header: the library writes the
    ``__metadata__`` map in a random order (a Rust HashMap), so the same weights got a
    different sha256 from save to save — and a style file's checkpoint sha256 must depend on
    the weights only. The header is rewritten with sorted metadata keys, tensor entries in
    the library's order, padded with spaces to a multiple of 8 bytes (the format's rule);
    the tensor bytes are untouched."""
    blob = st_save(dict(tensors), metadata=dict(metadata))
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8: 8 + n])
    ordered = {"__metadata__": dict(sorted(header.pop("__metadata__", {}).items())), **header}
    text = json.dumps(ordered, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + blob[8 + n:]


def _check_finite(tensors: Mapping[str, Tensor], path: Path) -> None:
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise InputError(path, f"tensor {name!r} contains NaN or infinite values")


def _read_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(path, f"missing {what}")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"{what} is not valid JSON ({' '.join(str(e).split())})") from None
    if not isinstance(obj, dict):
        raise InputError(path, f"{what} must be a JSON object")
    return obj


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n", encoding="utf-8")


# ─────────────────────────────────── checkpoint ───────────────────────────────────


@dataclass
class Checkpoint:
    """A loaded, validated checkpoint directory.

    Attributes:
        path: the checkpoint directory (``…/best`` when a training folder was given).
        config: the :class:`ModelConfig`.
        state_dict: the network weights (CPU tensors, bitwise as saved).
        face_model_id: the face model the motion lives on (``reconstruction.face_model.MODEL_ID``
            for the default one; a dataset kind such as ``"vocaset"`` otherwise).
        num_vertices: V. fps: frames/s. units: vertex units (``"m"``).
        motion_scale: data units per normalised motion unit (= ``config.mesh.motion_scale``).
        speakers: training speakers in one-hot order. centres: μ (K, d_s), same order.
        sha256: sha256 of ``model.safetensors``. metrics: ``metrics.json``.
        meta: the whole ``config.json``.
    """

    path: Path
    config: ModelConfig
    state_dict: dict[str, Tensor]
    face_model_id: str
    num_vertices: int
    fps: float
    units: str
    motion_scale: float
    speakers: list[str]
    centres: Tensor
    sha256: str
    metrics: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def build_model(self, device: str | torch.device = "cpu") -> StyleSpeaker:
        """A :class:`StyleSpeaker` with these weights, in eval mode, on ``device``."""
        model = StyleSpeaker(self.config)
        model.load_state_dict(self.state_dict, strict=True)
        return model.to(device).eval()

    def check_compatible(self, *, face_model_id: str | None = None,
                         num_vertices: int | None = None,
                         source: str | os.PathLike[str] | None = None) -> None:
        """Raise InputError (naming ``source``, else the checkpoint) if the data do not fit.

        Args:
            face_model_id: the id of the data's face model (None = not checked).
            num_vertices: the data's V (None = not checked).
        """
        where = source if source is not None else self.path
        if face_model_id is not None and face_model_id != self.face_model_id:
            raise InputError(where, f"face model {face_model_id!r} does not match the "
                                    f"checkpoint's {self.face_model_id!r} ({self.path})")
        if num_vertices is not None and num_vertices != self.num_vertices:
            raise InputError(where, f"{num_vertices} vertices, the checkpoint {self.path} "
                                    f"expects {self.num_vertices}")


def save_checkpoint(out_dir: str | os.PathLike[str], model: StyleSpeaker, *,
                    face_model_id: str, units: str, speakers: list[str], centres: Tensor,
                    metrics: Mapping[str, Any] | None = None,
                    training: Mapping[str, Any] | None = None,
                    motion_statistic: str = "rms of vertices - template over training frames",
                    force: bool = True) -> Path:
    """Write a checkpoint directory atomically (``model.safetensors``, ``config.json``,
    ``metrics.json``).

    Args:
        out_dir: the directory (replaced as a whole when it exists and ``force``).
        model: the network (its ``config`` is saved; weights go to CPU copies).
        face_model_id: id of the data's face model. units: vertex units.
        speakers: training speakers in one-hot order (K). centres: μ (K, d_s).
        metrics: written to ``metrics.json``. training: a summary stored in config.json
            (epoch, step, train config, data folder name...).
        motion_statistic: how ``mesh.motion_scale`` was measured (documentation).
    Returns:
        out_dir as a Path.
    Raises:
        InputError: unwritable output, NaN weights, or centres that do not fit.
    """
    cfg = model.config
    tensors = _state_tensors(model)
    _check_finite(tensors, Path(out_dir) / WEIGHTS)
    mu = centres.detach().to("cpu", torch.float32)
    if mu.dim() != 2 or mu.shape != (len(speakers), cfg.style.d_s):
        raise InputError(out_dir, f"centres have shape {tuple(mu.shape)}, expected "
                                  f"({len(speakers)}, {cfg.style.d_s})")
    blob = _safetensors_bytes(tensors, {"format": FORMAT, "version": str(VERSION)})
    meta = {
        "format": FORMAT, "version": VERSION,
        "model": cfg.to_dict(),
        "audio_encoder": {"kind": cfg.audio.kind, "wavlm": cfg.audio.wavlm,
                          "feature_dim": int(model.audio_encoder.output_dim),
                          "sample_rate": cfg.audio.sample_rate},
        "face_model": {"id": face_model_id, "num_vertices": cfg.mesh.num_vertices},
        "fps": cfg.mesh.fps, "units": units,
        "motion_normalisation": {"scale": cfg.mesh.motion_scale, "units": units,
                                 "statistic": motion_statistic},
        "speakers": {"names": list(speakers), "centres": mu.tolist()},
        "weights_sha256": hashlib.sha256(blob).hexdigest(),
        "training": dict(training or {}),
    }
    with atomic_dir(out_dir, force=force) as tmp:
        (tmp / WEIGHTS).write_bytes(blob)
        _write_json(tmp / CONFIG, meta)
        _write_json(tmp / METRICS, dict(metrics or {}))
    return Path(out_dir)


def resolve_checkpoint_dir(path: str | os.PathLike[str]) -> Path:
    """A checkpoint directory, or a training output folder → its ``best`` (else ``last``)."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "checkpoint not found")
    if not p.is_dir():
        raise InputError(p, "a checkpoint is a directory (model.safetensors + config.json)")
    if (p / WEIGHTS).exists() or (p / CONFIG).exists():
        return p
    for sub in ("best", "last"):
        if (p / sub / WEIGHTS).exists():
            return p / sub
    raise InputError(p, f"not a checkpoint: no {WEIGHTS} (nor best/ or last/ of a training run)")


def load_checkpoint(path: str | os.PathLike[str], *, face_model_id: str | None = None,
                    num_vertices: int | None = None) -> Checkpoint:
    """Load and validate a checkpoint; every problem is a one-line InputError.

    Checks: config.json format and version; the model config (unknown keys, types, values —
    ``ModelConfig.from_dict``); face model / vertex count agreement (with the optional
    expectations too); ``model.safetensors`` readable (not truncated or corrupted), its
    sha256 equal to ``weights_sha256``, finite, with exactly the network's tensor names and
    shapes; centres of shape (K, d_s).

    Args:
        path: a checkpoint directory or a training output folder.
        face_model_id, num_vertices: what the caller's data need (None = not checked).
    """
    root = resolve_checkpoint_dir(path)
    cpath = root / CONFIG
    meta = _read_json(cpath, CONFIG)
    if meta.get("format") != FORMAT:
        raise InputError(cpath, f"not a StyleSpeaker checkpoint config (format "
                                f"{meta.get('format')!r}, expected {FORMAT!r})")
    if meta.get("version") != VERSION:
        raise InputError(cpath, f"checkpoint version {meta.get('version')!r} is not supported "
                                f"(this version reads {VERSION})")
    model_dict = meta.get("model")
    if not isinstance(model_dict, dict):
        raise InputError(cpath, "config.json has no 'model' section")
    dec = model_dict.get("decoder")
    if isinstance(dec, dict) and "feedback" not in dec:
        # written before decoder.feedback existed: those models fed back the motion
        model_dict = {**model_dict, "decoder": {**dec, "feedback": "motion"}}
    cfg = ModelConfig.from_dict(model_dict, source=str(cpath))
    fm = meta.get("face_model")
    if not isinstance(fm, dict) or not isinstance(fm.get("id"), str) \
            or not isinstance(fm.get("num_vertices"), int):
        raise InputError(cpath, "config.json needs face_model.id and face_model.num_vertices")
    if fm["num_vertices"] != cfg.mesh.num_vertices:
        raise InputError(cpath, f"face_model.num_vertices {fm['num_vertices']} differs from "
                                f"model.mesh.num_vertices {cfg.mesh.num_vertices}")
    spk = meta.get("speakers")
    if not isinstance(spk, dict) or not isinstance(spk.get("names"), list):
        raise InputError(cpath, "config.json needs speakers.names and speakers.centres")
    names = [str(n) for n in spk["names"]]
    try:
        centres = torch.tensor(spk.get("centres"), dtype=torch.float32)
    except (TypeError, ValueError):
        raise InputError(cpath, "speakers.centres must be a K x d_s list of numbers") from None
    if centres.shape != (len(names), cfg.style.d_s) or not bool(torch.isfinite(centres).all()):
        raise InputError(cpath, f"speakers.centres must be finite, shape ({len(names)}, "
                                f"{cfg.style.d_s}), got {tuple(centres.shape)}")
    wpath = root / WEIGHTS
    tensors, _, raw = _read_safetensors(wpath, WEIGHTS)
    digest = hashlib.sha256(raw).hexdigest()
    if meta.get("weights_sha256") not in (None, digest):
        raise InputError(wpath, "sha256 differs from weights_sha256 in config.json "
                                "(corrupted or replaced weights)")
    _check_finite(tensors, wpath)
    expected = StyleSpeaker(cfg).state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        what = f"missing tensor {missing[0]!r}" if missing else f"unexpected tensor {extra[0]!r}"
        raise InputError(wpath, f"does not match the model config: {what}")
    for k, v in expected.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise InputError(wpath, f"tensor {k!r} has shape {tuple(tensors[k].shape)}, the "
                                    f"config needs {tuple(v.shape)}")
    metrics = _read_json(root / METRICS, METRICS) if (root / METRICS).exists() else {}
    ckpt = Checkpoint(path=root, config=cfg, state_dict=tensors, face_model_id=fm["id"],
                      num_vertices=fm["num_vertices"], fps=float(cfg.mesh.fps),
                      units=str(meta.get("units", "m")),
                      motion_scale=float(cfg.mesh.motion_scale), speakers=names,
                      centres=centres, sha256=digest, metrics=metrics, meta=meta)
    ckpt.check_compatible(face_model_id=face_model_id, num_vertices=num_vertices)
    return ckpt


# ─────────────────────────────────── training state ───────────────────────────────────


def save_train_state(out_dir: str | os.PathLike[str], tensors: Mapping[str, Tensor],
                     info: Mapping[str, Any]) -> Path:
    """Write ``train_state.safetensors`` (tensors + ``info`` as JSON metadata) atomically, then
    a readable ``train_state.json`` copy of ``info``.

    Args:
        tensors: name → tensor (model.*, criterion.*, optim.*, rng.*).
        info: JSON-ready loop position (epoch, step, lr, best metric, …).
    Returns:
        the path of the safetensors file.
    """
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    text = json.dumps(dict(info), allow_nan=False, sort_keys=True)
    clean = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    blob = _safetensors_bytes(clean, {"format": STATE_FORMAT, "version": str(VERSION),
                                      "info": text})
    with atomic_path(d / STATE, force=True) as tmp:
        tmp.write_bytes(blob)
    with atomic_path(d / STATE_JSON, force=True) as tmp:
        _write_json(tmp, dict(info))
    return d / STATE


def load_train_state(out_dir: str | os.PathLike[str]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Read what :func:`save_train_state` wrote (the safetensors file is authoritative).

    Raises:
        InputError: missing, truncated or corrupted state, or non-finite tensors.
    """
    p = Path(out_dir) / STATE
    tensors, meta, _ = _read_safetensors(p, "training state (nothing to resume)")
    if meta.get("format") != STATE_FORMAT or "info" not in meta:
        raise InputError(p, "not a StyleSpeaker training state")
    try:
        info = json.loads(meta["info"])
    except json.JSONDecodeError:
        raise InputError(p, "training state metadata is not valid JSON") from None
    _check_finite({k: v for k, v in tensors.items() if not k.startswith("rng.")}, p)
    return tensors, info


def optimizer_tensors(opt: torch.optim.Optimizer, prefix: str = "optim.") -> dict[str, Tensor]:
    """Adam-like optimizer state as flat tensors ``optim.<param index>.<key>``."""
    out: dict[str, Tensor] = {}
    for idx, st in opt.state_dict()["state"].items():
        for key, val in st.items():
            t = val if isinstance(val, Tensor) else torch.tensor(val)
            out[f"{prefix}{idx}.{key}"] = t
    return out


def load_optimizer_tensors(opt: torch.optim.Optimizer, tensors: Mapping[str, Tensor],
                           prefix: str = "optim.") -> None:
    """Inverse of :func:`optimizer_tensors` (param groups — lr — are set by the caller)."""
    sd = opt.state_dict()
    state: dict[int, dict[str, Tensor]] = {}
    for name, t in tensors.items():
        if not name.startswith(prefix):
            continue
        idx, key = name[len(prefix):].split(".", 1)
        state.setdefault(int(idx), {})[key] = t.clone()
    sd["state"] = state
    opt.load_state_dict(sd)


__all__ = ["CONFIG", "METRICS", "STATE", "STATE_JSON", "WEIGHTS", "Checkpoint",
           "default_checkpoint", "shipped_checkpoint_dir",
           "load_checkpoint", "load_optimizer_tensors", "load_train_state",
           "optimizer_tensors", "resolve_checkpoint_dir", "save_checkpoint", "save_train_state",
           "sha256_file"]


def shipped_checkpoint_dir() -> Path:
    """Where the package's default checkpoint lives (``model/assets/default``)."""
    from importlib import resources

    return Path(str(resources.files("stylespeaker.model") / "assets" / "default"))


def default_checkpoint() -> Path:
    """The checkpoint shipped inside the package (trained on the default synthetic corpus;
    ``docs/results/default.md``).

    Raises:
        InputError: no ``model.safetensors`` is shipped (the error names ``--checkpoint``).
    """
    path = shipped_checkpoint_dir()
    if not (path / "model.safetensors").is_file():
        raise InputError("--checkpoint", "no default checkpoint is shipped in this installation; "
                         "pass --checkpoint CKPT_DIR (train one with `stylespeaker train`)")
    return path

