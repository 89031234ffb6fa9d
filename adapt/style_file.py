"""StyleFile: a speaker's style vector and neutral face, as JSON (ARCHITECTURE.md).

```
{"format": "stylespeaker-style", "version": 1, "name": "...",
 "checkpoint": {"name": "...", "sha256": "<sha256 of model.safetensors>", "style_dim": d_s,
                "primitives": e},
 "speaker_style": [d_s floats],            # S_r
 "primitive_weights": [e floats],          # π for Ŝ_g = S_r (no audio bias)
 "template": [[x, y, z], ...],             # V rows, the speaker's neutral face, metres
 "sources": [{"path": "...", "frames": n, "valid_frames": n}]}
```
Several references are pooled by a frame-weighted mean of their S_r (:func:`pool_styles`);
styles are mixed by normalised weights on S_r with the first style's template
(:func:`mix_styles`). Against a checkpoint, another sha256 is a warning, another style
dimension, primitive count or vertex count an error (:func:`check_compatible`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path, read_json

FORMAT = "stylespeaker-style"
VERSION = 1


@dataclass(frozen=True)
class CheckpointRef:
    """Which model a style belongs to."""

    name: str
    sha256: str
    style_dim: int
    primitives: int


@dataclass(frozen=True)
class StyleSource:
    """A reference the style was extracted from."""

    path: str
    frames: int
    valid_frames: int


@dataclass(frozen=True)
class StyleFile:
    """A speaker style.

    Attributes:
        name: a label (defaults to the first source's stem).
        checkpoint: the model that produced ``speaker_style``.
        speaker_style: float64 (d_s,) S_r.
        primitive_weights: float64 (e,) π, non-negative, summing to 1.
        template: float32 (V, 3) the speaker's neutral face in metres.
        sources: the references pooled into it.
    """

    name: str
    checkpoint: CheckpointRef
    speaker_style: np.ndarray
    primitive_weights: np.ndarray
    template: np.ndarray
    sources: tuple[StyleSource, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        s = np.asarray(self.speaker_style, np.float64)
        p = np.asarray(self.primitive_weights, np.float64)
        t = np.asarray(self.template, np.float32)
        if s.shape != (self.checkpoint.style_dim,):
            raise ValueError(f"speaker_style has {s.size} values, checkpoint.style_dim is "
                             f"{self.checkpoint.style_dim}")
        if p.shape != (self.checkpoint.primitives,):
            raise ValueError(f"primitive_weights has {p.size} values, checkpoint.primitives is "
                             f"{self.checkpoint.primitives}")
        if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] < 3:
            raise ValueError(f"template must be (V, 3), got {t.shape}")
        for label, a in (("speaker_style", s), ("primitive_weights", p), ("template", t)):
            if not np.isfinite(a).all():
                raise ValueError(f"{label} holds NaN or infinite values")
        if (p < -1e-6).any() or abs(p.sum() - 1) > 1e-3:
            raise ValueError("primitive_weights must be non-negative and sum to 1")
        object.__setattr__(self, "speaker_style", s)
        object.__setattr__(self, "primitive_weights", p)
        object.__setattr__(self, "template", t)
        object.__setattr__(self, "sources", tuple(self.sources))

    @property
    def num_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def frames(self) -> int:
        """Frames of reference motion behind the style (the pooling weight)."""
        return sum(s.frames for s in self.sources)

    def to_json(self) -> dict[str, Any]:
        c = self.checkpoint
        return {
            "format": FORMAT, "version": VERSION, "name": self.name,
            "checkpoint": {"name": c.name, "sha256": c.sha256, "style_dim": c.style_dim,
                           "primitives": c.primitives},
            "speaker_style": [float(x) for x in self.speaker_style],
            "primitive_weights": [float(x) for x in self.primitive_weights],
            "template": [[round(float(x), 7) for x in row] for row in self.template],
            "sources": [{"path": s.path, "frames": s.frames, "valid_frames": s.valid_frames}
                        for s in self.sources],
        }

    def save(self, path: str | os.PathLike[str], force: bool = False) -> Path:
        """Write the JSON atomically; an existing file needs ``force``."""
        with atomic_path(path, force) as tmp:
            tmp.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        return Path(path)


def _need(d: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise ValueError(f"missing key {where}{key!r}")
    v = d[key]
    if not isinstance(v, kind) or isinstance(v, bool) and kind is not bool:
        raise ValueError(f"{where}{key!r} has the wrong type ({type(v).__name__})")
    return v


def parse_style(data: Any) -> StyleFile:
    """A StyleFile from its JSON object (ValueError with the reason if malformed)."""
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    if data.get("format") != FORMAT:
        raise ValueError(f"not a style file (format is {data.get('format')!r}, "
                         f"expected {FORMAT!r})")
    version = data.get("version")
    if version != VERSION:
        raise ValueError(f"unsupported style file version {version!r} (this tool reads "
                         f"{VERSION})")
    ck = _need(data, "checkpoint", dict, "")
    ref = CheckpointRef(name=str(_need(ck, "name", str, "checkpoint.")),
                        sha256=str(_need(ck, "sha256", str, "checkpoint.")),
                        style_dim=int(_need(ck, "style_dim", int, "checkpoint.")),
                        primitives=int(_need(ck, "primitives", int, "checkpoint.")))

    def numbers(key: str) -> np.ndarray:
        v = _need(data, key, list, "")
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{key!r} must hold numbers") from None
        return a

    sources = []
    for i, s in enumerate(data.get("sources", [])):
        if not isinstance(s, dict):
            raise ValueError(f"sources[{i}] is not an object")
        sources.append(StyleSource(path=str(s.get("path", "")), frames=int(s.get("frames", 0)),
                                   valid_frames=int(s.get("valid_frames", 0))))
    return StyleFile(name=str(data.get("name", "")), checkpoint=ref,
                     speaker_style=numbers("speaker_style"),
                     primitive_weights=numbers("primitive_weights"),
                     template=numbers("template"), sources=tuple(sources))


def load_style(path: str | os.PathLike[str]) -> StyleFile:
    """Read and validate a style file (InputError naming the file and the problem)."""
    p = Path(path)
    data = read_json(p)
    try:
        return parse_style(data)
    except ValueError as e:
        raise InputError(p, str(e)) from None


def pool_styles(styles: list[StyleFile], name: str | None = None) -> StyleFile:
    """Pool several extractions of one speaker: frame-weighted mean of S_r.

    π is not averaged: the caller recomputes it from the pooled S_r with the model (π is a
    non-linear function of S_r); until then the frame-weighted mean of π is kept.
    The template is the frame-weighted mean of the templates (same topology required).
    """
    if not styles:
        raise ValueError("no styles to pool")
    first = styles[0]
    for s in styles[1:]:
        _same_space(first, s)
    w = np.array([max(s.frames, 1) for s in styles], np.float64)
    w /= w.sum()
    return StyleFile(
        name=name or first.name, checkpoint=first.checkpoint,
        speaker_style=np.einsum("i,id->d", w, np.stack([s.speaker_style for s in styles])),
        primitive_weights=np.einsum("i,id->d", w, np.stack([s.primitive_weights
                                                              for s in styles])),
        template=np.einsum("i,ivc->vc", w, np.stack([s.template for s in styles])),
        sources=tuple(src for s in styles for src in s.sources))


def mix_styles(styles: list[StyleFile], weights: list[float] | None = None) -> StyleFile:
    """Blend S_r linearly with normalised ``weights``; the template is the first style's."""
    if not styles:
        raise ValueError("no styles to mix")
    w = np.ones(len(styles)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(styles),):
        raise ValueError(f"{len(styles)} styles but {w.size} weights")
    if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError("weights must be non-negative numbers with a positive sum")
    w = w / w.sum()
    first = styles[0]
    for s in styles[1:]:
        if (s.checkpoint.style_dim, s.checkpoint.primitives) != (
                first.checkpoint.style_dim, first.checkpoint.primitives):
            raise ValueError(f"style {s.name!r} comes from a model with another style space")
    return StyleFile(
        name="+".join(f"{s.name}:{x:.2g}" for s, x in zip(styles, w, strict=True)),
        checkpoint=first.checkpoint,
        speaker_style=np.einsum("i,id->d", w, np.stack([s.speaker_style for s in styles])),
        primitive_weights=np.einsum("i,id->d", w, np.stack([s.primitive_weights
                                                              for s in styles])),
        template=first.template, sources=first.sources)


def _same_space(a: StyleFile, b: StyleFile) -> None:
    if (a.checkpoint.style_dim, a.checkpoint.primitives) != (b.checkpoint.style_dim,
                                                             b.checkpoint.primitives):
        raise ValueError(f"style {b.name!r} comes from a model with another style space")
    if a.num_vertices != b.num_vertices:
        raise ValueError(f"style {b.name!r} has {b.num_vertices} vertices, {a.name!r} "
                         f"{a.num_vertices}")


def check_compatible(style: StyleFile, path: str | os.PathLike[str], *, sha256: str,
                     style_dim: int, primitives: int, num_vertices: int) -> list[str]:
    """Check a style against the checkpoint about to use it.

    Returns:
        warnings (a different checkpoint sha256: the style space may have moved).

    Raises:
        InputError: another style dimension, primitive count or vertex count.
    """
    c = style.checkpoint
    if c.style_dim != style_dim:
        raise InputError(path, f"style dimension {c.style_dim} does not match the checkpoint's "
                         f"{style_dim}")
    if c.primitives != primitives:
        raise InputError(path, f"{c.primitives} primitives do not match the checkpoint's "
                         f"{primitives}")
    if style.num_vertices != num_vertices:
        raise InputError(path, f"template has {style.num_vertices} vertices, the checkpoint's "
                         f"face model {num_vertices}")
    warnings = []
    if c.sha256 != sha256:
        warnings.append(f"{os.fspath(path)}: extracted with checkpoint {c.name!r} "
                        f"(sha256 {c.sha256[:12]}…), not the one in use ({sha256[:12]}…)")
    return warnings


def softmax(x: np.ndarray) -> np.ndarray:
    """Numerically stable softmax of a (e,) vector (for tests and tools)."""
    z = np.exp(x - x.max())
    return z / z.sum()


__all__ = ["FORMAT", "VERSION", "CheckpointRef", "StyleFile", "StyleSource", "check_compatible",
           "load_style", "mix_styles", "parse_style", "pool_styles", "softmax"]
