"""Style extraction: reference videos or MeshSequences → one :class:`StyleFile`.

    style = extract_style(["ref.mp4", "ref2.npz"], "ckpt/", name="alice")
    style.save("alice.json")
    result = extract_styles_batch("videos/", "styles/", "ckpt/")   # one style per video

What happens per reference (``docs/adapt.md``):

1. A video is reconstructed with :func:`~stylespeaker.reconstruction.reconstruct.reconstruct_video`
   at the checkpoint's fps; a ``.npz`` is read with
   :func:`~stylespeaker.reconstruction.mesh_sequence.load_mesh_sequence` and resampled to the
   checkpoint's fps when it has another one. Its vertex count (and units) must match the
   checkpoint's face model.
2. motion = vertices − template on the *valid* frames only (interpolated frames are dropped).
3. S_r = the model's speaker style extractor on that motion. Long references are cut into
   windows of at most :data:`WINDOW_FRAMES` frames whose S_r are averaged weighted by their
   frame counts, so memory stays bounded whatever the length.

Several references are pooled into ONE style by a frame-weighted mean of their S_r and of
their neutral faces (:func:`~stylespeaker.adapt.style_file.pool_styles`); π is then computed by
the model for Ŝ_g = S_r (no audio bias: α·S_bias = 0).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import numpy as np
import torch

from stylespeaker.adapt.style_file import CheckpointRef, StyleFile, StyleSource, pool_styles
from stylespeaker.common.device import resolve_device
from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import check_output
from stylespeaker.model.checkpoint import Checkpoint, load_checkpoint
from stylespeaker.model.network import StyleSpeaker
from stylespeaker.reconstruction.mesh_sequence import MeshSequence, load_mesh_sequence

Progress = Callable[[str, int, int], None]
PathLike = Union[str, "os.PathLike[str]"]
CheckpointLike = Union[Checkpoint, str, "os.PathLike[str]"]
StyleInput = Union[str, "os.PathLike[str]", MeshSequence]

#: video suffixes ``extract_styles_batch`` picks up (case-insensitive)
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v")
#: the longest reference window fed to the style extractor at once (frames)
WINDOW_FRAMES = 1800


@dataclass
class LoadedModel:
    """A checkpoint with its network on a device (shared by extract / animate / inspect)."""

    checkpoint: Checkpoint
    model: StyleSpeaker
    device: torch.device

    @property
    def ref(self) -> CheckpointRef:
        """The :class:`CheckpointRef` a style extracted with this model records."""
        c = self.checkpoint
        name = c.path.name
        if name in ("best", "last") and c.path.parent.name:
            name = f"{c.path.parent.name}/{name}"
        return CheckpointRef(name=name, sha256=c.sha256, style_dim=c.config.style.d_s,
                             primitives=c.config.style.primitives)


def load_model(checkpoint: CheckpointLike | LoadedModel,
               device: str | torch.device = "auto") -> LoadedModel:
    """Load (or pass through) a checkpoint and build its network on ``device``.

    Raises:
        InputError: unusable checkpoint, unknown device, CUDA requested but absent.
    """
    if isinstance(checkpoint, LoadedModel):
        return checkpoint
    dev = resolve_device(device)
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    sc = ckpt.config.style
    if sc.source != "reference" or sc.infusion != "primitives":
        raise InputError(ckpt.path, f"this is an ablation/baseline checkpoint (style.source "
                                    f"{sc.source!r}, style.infusion {sc.infusion!r}); style "
                                    "adaptation needs a full StyleSpeaker checkpoint")
    return LoadedModel(checkpoint=ckpt, model=ckpt.build_model(dev), device=dev)


def _label(item: StyleInput, i: int) -> str:
    if isinstance(item, MeshSequence):
        src = item.meta.get("source") if isinstance(item.meta, dict) else None
        return str(src) if src else f"<MeshSequence {i}>"
    return os.fspath(item)


def _reference_sequence(item: StyleInput, lm: LoadedModel, label: str,
                        progress: Progress | None) -> MeshSequence:
    """The reference as a MeshSequence at the checkpoint's fps, checked against the model."""
    ckpt = lm.checkpoint
    if isinstance(item, MeshSequence):
        seq = item
    else:
        p = Path(item)
        if not p.exists():
            raise InputError(p, "file not found")
        if p.is_dir():
            raise InputError(p, "is a folder, not a video or MeshSequence .npz")
        if p.suffix.lower() == ".npz":
            seq = load_mesh_sequence(p)
        else:
            from stylespeaker.reconstruction.reconstruct import reconstruct_video

            seq, _ = reconstruct_video(p, fps=ckpt.fps, device=lm.device, progress=progress)
    if seq.num_vertices != ckpt.num_vertices:
        raise InputError(label, f"{seq.num_vertices} vertices, the checkpoint's face model has "
                                f"{ckpt.num_vertices}")
    if seq.units != ckpt.units:
        raise InputError(label, f"units {seq.units!r}, the checkpoint works in {ckpt.units!r}")
    if abs(seq.fps - ckpt.fps) > 1e-9:
        if seq.num_frames < 2:
            raise InputError(label, f"a single frame at {seq.fps:g} fps cannot be resampled to "
                                    f"{ckpt.fps:g} fps")
        seq = seq.resample(ckpt.fps)
    return seq


@torch.no_grad()
def speaker_style_of(motion: np.ndarray, lm: LoadedModel,
                     window: int = WINDOW_FRAMES) -> np.ndarray:
    """S_r (d_s,) float64 of a motion (T, V, 3) in data units, in windows of ≤ ``window`` frames.

    Window S_r are averaged weighted by their frame counts (a last window shorter than half a
    window is merged into the previous one, so no tiny tail gets a window of its own).
    """
    T = motion.shape[0]
    if T < 1:
        raise ValueError("no frames")
    window = max(int(window), 1)
    bounds = list(range(0, T, window)) + [T]
    if len(bounds) > 2 and bounds[-1] - bounds[-2] < window // 2:
        del bounds[-2]
    dtype = next(lm.model.parameters()).dtype
    total = np.zeros(lm.checkpoint.config.style.d_s, np.float64)
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        m = torch.as_tensor(np.ascontiguousarray(motion[a:b]), dtype=dtype, device=lm.device)
        s = lm.model.speaker_style(m[None])[0]
        total += (b - a) * s.double().cpu().numpy()
    return total / T


@torch.no_grad()
def primitive_weights_of(style: np.ndarray, lm: LoadedModel) -> np.ndarray:
    """π (e,) float64 for Ŝ_g = S_r (no audio bias)."""
    dtype = next(lm.model.parameters()).dtype
    s = torch.as_tensor(np.asarray(style), dtype=dtype, device=lm.device)[None]
    pi = lm.model.primitive_weights(s)[0].double().cpu().numpy()
    return pi / pi.sum()


def extract_style(inputs: Sequence[StyleInput], checkpoint: CheckpointLike | LoadedModel,
                  name: str | None = None, device: str | torch.device = "auto",
                  progress: Progress | None = None) -> StyleFile:
    """Extract ONE style from one or more references of the same speaker.

    Args:
        inputs: videos (reconstructed at the checkpoint's fps), MeshSequence ``.npz`` files or
            in-memory :class:`MeshSequence` objects.
        checkpoint: a checkpoint directory, a training run folder, a loaded
            :class:`Checkpoint` or a :class:`LoadedModel`.
        name: the style's name (default: the first input's file stem — for a MeshSequence its
            ``meta["source"]`` — else ``"style"``).
        device: ``auto`` | ``cpu`` | ``cuda`` (ignored when a LoadedModel is given).
        progress: ``progress(stage, done, total)``; stages of the reconstruction, then
            ``("references", i, n)`` after each reference.

    Returns:
        the :class:`StyleFile` (not saved; call ``.save(path)``).

    Raises:
        InputError: no inputs, a missing / unreadable / wrong-topology reference, a reference
            without valid frames, or a bad checkpoint.
    """
    if isinstance(inputs, (str, os.PathLike, MeshSequence)):
        inputs = [inputs]
    if not inputs:
        raise InputError("INPUT", "no reference given (a video or a MeshSequence .npz)")
    lm = load_model(checkpoint, device)
    ref = lm.ref
    parts: list[StyleFile] = []
    for i, item in enumerate(inputs):
        label = _label(item, i)
        seq = _reference_sequence(item, lm, label, progress)
        valid = seq.valid_mask
        motion = seq.motion[valid]
        if motion.shape[0] == 0:
            raise InputError(label, "no valid (observed) frames to take a style from")
        s_r = speaker_style_of(motion, lm)
        if not np.isfinite(s_r).all():
            raise InputError(label, "the style extractor produced NaN (bad reference motion)")
        parts.append(StyleFile(
            name=Path(label).stem, checkpoint=ref, speaker_style=s_r,
            primitive_weights=primitive_weights_of(s_r, lm), template=seq.template,
            sources=(StyleSource(path=label, frames=int(seq.num_frames),
                                 valid_frames=int(valid.sum())),)))
        if progress is not None:
            progress("references", i + 1, len(inputs))
    first = _label(inputs[0], 0)
    default = "style" if first.startswith("<") else Path(first).stem
    pooled = pool_styles(parts, name=name or default)
    return StyleFile(name=pooled.name, checkpoint=ref, speaker_style=pooled.speaker_style,
                     primitive_weights=primitive_weights_of(pooled.speaker_style, lm),
                     template=pooled.template, sources=pooled.sources)


@dataclass
class BatchResult:
    """What a batch command did: every input is in exactly one of the lists.

    Attributes:
        written: outputs written.
        errors: (input, one-line problem) for inputs that failed.
        skipped: files in the folder that are not inputs of this command (by suffix).
        warnings: warnings that apply to the whole batch (e.g. a style's checkpoint sha256).
    """

    written: list[Path] = field(default_factory=list)
    errors: list[tuple[Path, str]] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors


def list_inputs(folder: str | os.PathLike[str], suffixes: Sequence[str],
                what: str) -> tuple[list[Path], list[Path]]:
    """(inputs, other files) of a folder, sorted by name; InputError if none is an input."""
    d = Path(folder)
    if not d.exists():
        raise InputError(d, "folder not found")
    if not d.is_dir():
        raise InputError(d, "not a folder")
    files = sorted(p for p in d.iterdir() if p.is_file() and not p.name.startswith("."))
    ok = {s.lower() for s in suffixes}
    inputs = [p for p in files if p.suffix.lower() in ok]
    if not inputs:
        raise InputError(d, f"no {what} files ({', '.join(sorted(ok))}) in the folder")
    return inputs, [p for p in files if p.suffix.lower() not in ok]


def extract_styles_batch(video_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                         checkpoint: CheckpointLike | LoadedModel,
                         device: str | torch.device = "auto", force: bool = False,
                         progress: Progress | None = None) -> BatchResult:
    """One style per video (or ``.npz``) of ``video_dir``, written to ``out_dir/<stem>.json``.

    Failures do not stop the batch: each is recorded in ``BatchResult.errors`` (the CLI prints
    them and exits 1 if there is any); files with other suffixes are listed in ``skipped``.
    An existing output without ``force`` and two inputs with the same stem are errors.

    Raises:
        InputError: a missing folder, no video in it, an output folder that is a file, or a
            bad checkpoint (nothing is written then).
    """
    inputs, others = list_inputs(video_dir, (*VIDEO_SUFFIXES, ".npz"), "video")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "output must be a folder")
    lm = load_model(checkpoint, device)

    def one(video: Path, target: Path) -> Path:
        return extract_style([video], lm, name=video.stem).save(target, force=force)

    return run_batch(inputs, out, "json", one, BatchResult(skipped=others), force, progress,
                     "videos")


def run_batch(inputs: Sequence[Path], out: Path, suffix: str,
              work: Callable[[Path, Path], Path], result: BatchResult, force: bool,
              progress: Progress | None, stage: str) -> BatchResult:
    """Run ``work(input, out/<stem>.<suffix>)`` for every input of a batch command.

    Per-file failures (InputError) are recorded in ``result.errors`` and the batch goes on;
    two inputs with the same stem, or an existing output without ``force``, are such failures.
    """
    seen: dict[str, Path] = {}
    for i, path in enumerate(inputs):
        target = out / f"{path.stem}.{suffix}"
        try:
            if path.stem in seen:
                raise InputError(path, f"same name as {seen[path.stem].name}: both would write "
                                       f"{target}")
            seen[path.stem] = path
            check_output(target, force)
            result.written.append(work(path, target))
        except InputError as e:
            result.errors.append((path, e.problem if e.path == os.fspath(path) else str(e)))
        if progress is not None:
            progress(stage, i + 1, len(inputs))
    return result


__all__ = ["VIDEO_SUFFIXES", "WINDOW_FRAMES", "BatchResult", "LoadedModel", "extract_style",
           "extract_styles_batch", "list_inputs", "load_model", "primitive_weights_of",
           "run_batch",
           "speaker_style_of"]
