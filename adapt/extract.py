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
3. S_r = the model's speaker style extractor on that motion
   (:meth:`~stylespeaker.model.inference.InferenceModel.speaker_style`): long references are
   cut into windows of at most the checkpoint's ``inference.reference_frames`` frames whose
   S_r are averaged weighted by their frame counts, so memory stays bounded whatever the
   length.

Several references are pooled into ONE style by a frame-weighted mean of their S_r and of
their neutral faces (:func:`~stylespeaker.adapt.style_file.pool_styles`); π is then computed by
the model for Ŝ_g = S_r (no audio bias: α·S_bias = 0).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Union

import numpy as np
import torch

from stylespeaker.adapt.batch import BatchResult, list_inputs, run_batch
from stylespeaker.adapt.style_file import CheckpointRef, StyleFile, StyleSource, pool_styles
from stylespeaker.common.errors import InputError
from stylespeaker.common.media import MESH_SEQUENCE_SUFFIX, VIDEO_SUFFIXES
from stylespeaker.common.progress import Progress, report
from stylespeaker.model.inference import CheckpointLike, InferenceModel
from stylespeaker.reconstruction.mesh_sequence import MeshSequence, load_mesh_sequence

StyleInput = Union[str, "os.PathLike[str]", MeshSequence]


def checkpoint_ref(im: InferenceModel) -> CheckpointRef:
    """The :class:`CheckpointRef` a style extracted with ``im`` records."""
    c = im.checkpoint
    if c is None:
        raise ValueError("a style needs a model loaded from a checkpoint (its sha256)")
    return CheckpointRef(name=im.name, sha256=c.sha256, style_dim=c.config.style.d_s,
                         primitives=c.config.style.primitives)


def load_model(checkpoint: CheckpointLike | InferenceModel,
               device: str | torch.device = "auto",
               **settings: float | int | None) -> InferenceModel:
    """:meth:`InferenceModel.load` for style adaptation: the checkpoint must be a full
    StyleSpeaker (a speaker style extractor and style primitives), not an ablation or the
    one-hot baseline. ``settings``: ``alpha=``, ``window_s=``… overrides (None = the
    checkpoint's).

    Raises:
        InputError: unusable checkpoint, unknown device, CUDA requested but absent, an
            ablation/baseline checkpoint.
    """
    im = InferenceModel.load(checkpoint, device, **settings)
    sc = im.config.style
    if sc.source != "reference" or sc.infusion != "primitives":
        where = im.checkpoint.path if im.checkpoint is not None else "--checkpoint"
        raise InputError(where, f"this is an ablation/baseline checkpoint (style.source "
                                f"{sc.source!r}, style.infusion {sc.infusion!r}); style "
                                "adaptation needs a full StyleSpeaker checkpoint")
    return im


def _label(item: StyleInput, i: int) -> str:
    if isinstance(item, MeshSequence):
        src = item.meta.get("source") if isinstance(item.meta, dict) else None
        return str(src) if src else f"<MeshSequence {i}>"
    return os.fspath(item)


def _reference_sequence(item: StyleInput, im: InferenceModel, label: str,
                        progress: Progress | None) -> MeshSequence:
    """The reference as a MeshSequence at the checkpoint's fps, checked against the model."""
    if isinstance(item, MeshSequence):
        seq = item
    else:
        p = Path(item)
        if not p.exists():
            raise InputError(p, "file not found")
        if p.is_dir():
            raise InputError(p, "is a folder, not a video or MeshSequence .npz")
        if p.suffix.lower() == MESH_SEQUENCE_SUFFIX:
            seq = load_mesh_sequence(p)
        else:
            from stylespeaker.reconstruction.reconstruct import reconstruct_video

            seq, _ = reconstruct_video(p, fps=im.fps, device=im.device, progress=progress)
    units = im.checkpoint.units if im.checkpoint is not None else seq.units
    if seq.num_vertices != im.num_vertices:
        raise InputError(label, f"{seq.num_vertices} vertices, the checkpoint's face model has "
                                f"{im.num_vertices}")
    if seq.units != units:
        raise InputError(label, f"units {seq.units!r}, the checkpoint works in {units!r}")
    if abs(seq.fps - im.fps) > 1e-9:
        if seq.num_frames < 2:
            raise InputError(label, f"a single frame at {seq.fps:g} fps cannot be resampled to "
                                    f"{im.fps:g} fps")
        seq = seq.resample(im.fps)
    return seq


def _one_reference(item: StyleInput, i: int, im: InferenceModel, ref: CheckpointRef,
                   progress: Progress | None) -> StyleFile:
    """The style of one reference (its valid frames only)."""
    label = _label(item, i)
    seq = _reference_sequence(item, im, label, progress)
    valid = seq.valid_mask
    motion = seq.motion[valid]
    if motion.shape[0] == 0:
        raise InputError(label, "no valid (observed) frames to take a style from")
    s_r = im.speaker_style(motion)
    if not np.isfinite(s_r).all():
        raise InputError(label, "the style extractor produced NaN (bad reference motion)")
    return StyleFile(
        name=Path(label).stem, checkpoint=ref, speaker_style=s_r,
        primitive_weights=im.primitive_weights(s_r), template=seq.template,
        sources=(StyleSource(path=label, frames=int(seq.num_frames),
                             valid_frames=int(valid.sum())),))


def extract_style(inputs: Sequence[StyleInput], checkpoint: CheckpointLike | InferenceModel,
                  name: str | None = None, device: str | torch.device = "auto",
                  progress: Progress | None = None) -> StyleFile:
    """Extract ONE style from one or more references of the same speaker.

    Args:
        inputs: videos (reconstructed at the checkpoint's fps), MeshSequence ``.npz`` files or
            in-memory :class:`MeshSequence` objects.
        checkpoint: a checkpoint directory, a training run folder, a loaded
            :class:`Checkpoint` or an :class:`InferenceModel`.
        name: the style's name (default: the first input's file stem — for a MeshSequence its
            ``meta["source"]`` — else ``"style"``).
        device: ``auto`` | ``cpu`` | ``cuda`` (ignored when an InferenceModel is given).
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
    im = load_model(checkpoint, device)
    ref = checkpoint_ref(im)
    parts: list[StyleFile] = []
    for i, item in enumerate(inputs):
        parts.append(_one_reference(item, i, im, ref, progress))
        report(progress, "references", i + 1, len(inputs))
    first = _label(inputs[0], 0)
    default = "style" if first.startswith("<") else Path(first).stem
    pooled = pool_styles(parts, name=name or default)
    return StyleFile(name=pooled.name, checkpoint=ref, speaker_style=pooled.speaker_style,
                     primitive_weights=im.primitive_weights(pooled.speaker_style),
                     template=pooled.template, sources=pooled.sources)


def extract_styles_batch(video_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                         checkpoint: CheckpointLike | InferenceModel,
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
    inputs, others = list_inputs(video_dir, (*VIDEO_SUFFIXES, MESH_SEQUENCE_SUFFIX), "video")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(out, "output must be a folder")
    im = load_model(checkpoint, device)

    def one(video: Path, target: Path) -> Path:
        return extract_style([video], im, name=video.stem).save(target, force=force)

    return run_batch(inputs, out, "json", one, BatchResult(skipped=others), force, progress,
                     "videos")


__all__ = ["checkpoint_ref", "extract_style", "extract_styles_batch", "load_model"]
