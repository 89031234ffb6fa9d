"""Animate speech audio in a speaker's style (no fine-tuning).

    seq = animate("speech.wav", [load_style("alice.json")], "ckpt/")   # α: the checkpoint's
    export(seq, "out.mp4", audio="speech.wav")
    animate_batch("speech/", "alice.json", "out/", "npz", checkpoint="ckpt/")

Rules (``docs/adapt.md``):

- Audio: any format :func:`~stylespeaker.reconstruction.audio.load_audio` reads, mixed to mono
  and resampled to the model's rate. Frames: T = ceil(duration · fps) at the checkpoint's fps
  (frame t sits at t / fps s and exists while t / fps < duration). A clip shorter than one
  frame is an InputError; digital silence is valid and gives an (almost) still face — the
  model's response to no speech, i.e. the template plus a small, steady offset.
- Style: the styles are checked against the checkpoint (another sha256 → a warning, another
  style dimension / primitive count / vertex count → an InputError), blended by normalised
  ``weights`` on S_r (:func:`~stylespeaker.adapt.style_file.mix_styles`); the template is the
  first style's. The network then forms Ŝ_g = S_r + α·S_bias (eq. 2) with the audio
  condition, α = ``alpha`` (default: the checkpoint's ``style.alpha``, as in evaluation).
- Generation is :meth:`~stylespeaker.model.inference.InferenceModel.generate_motion`, the
  path ``evaluate`` uses too: audio longer than ``window_s`` (default: the checkpoint's
  ``inference.window_s``, 20 s) is generated in overlapping windows cross-faded linearly, so
  there is no jump at a seam and memory stays bounded; each window gets its own audio
  condition S_a.
- Output: a MeshSequence in the checkpoint's units (metres for the default face model) with
  the style's template, the face model's triangles (none for an unknown face model), no
  coefficients, and ``meta`` = audio source, style names, weights, checkpoint name and sha256,
  α, warnings. ``fps`` resamples the result to ceil(duration · fps) frames.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch

from stylespeaker.adapt.batch import BatchResult, list_inputs, run_batch
from stylespeaker.adapt.extract import load_model
from stylespeaker.adapt.style_file import StyleFile, check_compatible, load_style, mix_styles
from stylespeaker.common.errors import InputError
from stylespeaker.common.media import AUDIO_SUFFIXES
from stylespeaker.common.progress import Progress
from stylespeaker.common.validate import check_fps
from stylespeaker.model.inference import CheckpointLike, InferenceModel
from stylespeaker.reconstruction.audio import Audio, load_audio, resample
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

log = logging.getLogger(__name__)

StyleLike = Union[StyleFile, str, "os.PathLike[str]"]
AudioLike = Union[Audio, str, "os.PathLike[str]"]


def resolve_styles(styles: StyleLike | Sequence[StyleLike]) -> list[tuple[StyleFile, str]]:
    """(style, path or name for messages) for each StyleFile or style .json path."""
    if isinstance(styles, (StyleFile, str, os.PathLike)):
        styles = [styles]
    out = []
    for s in styles:
        if isinstance(s, StyleFile):
            out.append((s, s.name or "style"))
        else:
            out.append((load_style(s), os.fspath(s)))
    if not out:
        raise InputError("--style", "no style given")
    return out


def checked_style(styles: StyleLike | Sequence[StyleLike], im: InferenceModel,
                  weights: Sequence[float] | None = None) -> tuple[StyleFile, list[str],
                                                                   list[StyleFile]]:
    """Load, check and blend styles for ``im``: (blended style, warnings, the styles).

    Raises:
        InputError: incompatible style (dims, primitives, vertices) or bad ``weights``.
    """
    pairs = resolve_styles(styles)
    ckpt = im.checkpoint
    if ckpt is None:
        raise ValueError("styles are checked against a model loaded from a checkpoint")
    warnings: list[str] = []
    for style, where in pairs:
        warnings += check_compatible(style, where, sha256=ckpt.sha256,
                                     style_dim=ckpt.config.style.d_s,
                                     primitives=ckpt.config.style.primitives,
                                     num_vertices=ckpt.num_vertices)
    loaded = [s for s, _ in pairs]
    if weights is None and len(loaded) == 1:
        return loaded[0], warnings, loaded
    try:
        mixed = mix_styles(loaded, None if weights is None else [float(w) for w in weights])
    except (TypeError, ValueError) as e:
        raise InputError("--weights", str(e)) from None
    return mixed, warnings, loaded


def _audio(audio: AudioLike, sample_rate: int) -> Audio:
    if isinstance(audio, Audio):
        if audio.sample_rate == sample_rate:
            return audio
        return Audio(samples=resample(audio.samples, audio.sample_rate, sample_rate),
                     sample_rate=sample_rate, source=audio.source,
                     source_rate=audio.source_rate or audio.sample_rate,
                     source_channels=audio.source_channels)
    return load_audio(audio, sample_rate)


def _faces(im: InferenceModel) -> np.ndarray:
    from stylespeaker.reconstruction.face_model import MODEL_ID, load_face_model

    if im.checkpoint is not None and im.checkpoint.face_model_id == MODEL_ID:
        faces = np.asarray(load_face_model().faces, np.int32)
        if faces.size == 0 or int(faces.max()) < im.num_vertices:
            return faces
    return np.zeros((0, 3), np.int32)


def animate(audio: AudioLike, styles: StyleLike | Sequence[StyleLike],
            checkpoint: CheckpointLike | InferenceModel, weights: Sequence[float] | None = None,
            alpha: float | None = None, fps: float | None = None,
            device: str | torch.device = "auto", progress: Progress | None = None, *,
            window_s: float | None = None, overlap_s: float | None = None,
            on_warning: Callable[[str], None] | None = None) -> MeshSequence:
    """Animate ``audio`` with the blended style of ``styles``.

    Args:
        audio: an audio (or video) file, or an :class:`Audio` (resampled if needed).
        styles: one or more StyleFiles or style ``.json`` paths.
        checkpoint: checkpoint directory / run folder / Checkpoint / InferenceModel.
        weights: blend weights of S_r (normalised; default equal when several styles).
        alpha: α of eq. 2 (0 = the style alone, no audio-conditioned bias); None = the
            checkpoint's (``style.alpha``), as ``evaluate`` uses.
        fps: output frame rate (default: the checkpoint's).
        device: ``auto`` | ``cpu`` | ``cuda`` (ignored when an InferenceModel is given).
        progress: ``progress("windows", done, total)`` after each generated window.
        window_s, overlap_s: long-audio windowing (seconds; None = the checkpoint's).
        on_warning: called with each warning (default: ``logging.warning``); they are also
            listed in ``meta["warnings"]``.

    Returns:
        the animation as a :class:`MeshSequence` (template = the first style's).

    Raises:
        InputError: unreadable / too short audio, an incompatible style, bad weights, α, fps
            or window settings, a bad checkpoint.
    """
    if fps is not None:
        fps = check_fps(fps)
    im = load_model(checkpoint, device, alpha=alpha, window_s=window_s, overlap_s=overlap_s)
    style, warnings, loaded = checked_style(styles, im, weights)
    for w in warnings:
        (on_warning or log.warning)(w)
    sr, model_fps = im.sample_rate, im.fps
    au = _audio(audio, sr)
    where = au.source or "audio"
    n = len(au.samples)
    if n * model_fps / sr < 1:
        raise InputError(where, f"audio too short ({1000 * n / sr:.1f} ms < one frame, "
                                f"{1000 / model_fps:.1f} ms at {model_fps:g} fps)")
    motion = im.generate_motion(au.samples, style.speaker_style, progress=progress)
    template = style.template.astype(np.float32)
    seq = MeshSequence(vertices=template[None] + motion, faces=_faces(im), fps=model_fps,
                       template=template, units=im.checkpoint.units, meta=_meta(
                           im, where, n / sr, loaded, weights, warnings))
    if fps is not None and abs(fps - model_fps) > 1e-9:
        seq = seq.resample(fps, num_frames=max(1, int(math.ceil(n / sr * fps - 1e-9))))
    return seq


def _meta(im: InferenceModel, audio: str, duration_s: float, styles: list[StyleFile],
          weights: Sequence[float] | None, warnings: list[str]) -> dict[str, object]:
    """An animation's ``meta``: what made it (audio, styles and weights, checkpoint, α)."""
    wts = np.ones(len(styles)) if weights is None else np.asarray(weights, np.float64)
    wts = wts / wts.sum()
    return {"tool": "stylespeaker.adapt.animate", "audio": audio,
            "audio_duration_s": round(duration_s, 6), "styles": [s.name for s in styles],
            "weights": [float(x) for x in wts], "checkpoint": im.name,
            "checkpoint_sha256": im.checkpoint.sha256, "alpha": float(im.settings.alpha),
            "face_model": im.checkpoint.face_model_id, "warnings": warnings}


def animate_batch(audio_dir: str | os.PathLike[str], style: StyleLike | Sequence[StyleLike],
                  out_dir: str | os.PathLike[str], fmt: str,
                  checkpoint: CheckpointLike | InferenceModel,
                  weights: Sequence[float] | None = None, alpha: float | None = None,
                  fps: float | None = None, device: str | torch.device = "auto",
                  force: bool = False, progress: Progress | None = None,
                  post: Callable[[MeshSequence], MeshSequence] | None = None,
                  face_model: Any = None) -> BatchResult:
    """Animate every audio file of ``audio_dir`` into ``out_dir/<stem>.<fmt>``.

    Per-file failures are collected in ``BatchResult.errors`` (the batch goes on); other files
    are listed in ``skipped``; two inputs with the same stem, or an existing output without
    ``force``, are errors for that input. ``mp4`` outputs get the input's audio. ``alpha``:
    None = the checkpoint's. ``post``: applied to each animation before it is written (e.g.
    a :class:`~stylespeaker.adapt.retarget.RetargetPlan`'s ``apply``); ``face_model``: the
    rig the glb/csv exports use (default the face model's; a retargeted head's own with
    ``RetargetPlan.rig_on_target``).

    Raises:
        ValueError: unknown ``fmt`` (a usage error).
        InputError: missing / empty folder, incompatible style, bad checkpoint.
    """
    from stylespeaker.adapt.exports import export, resolve_format

    out = Path(out_dir)
    f = resolve_format(out / f"x.{fmt}", fmt)
    inputs, others = list_inputs(audio_dir, sorted(AUDIO_SUFFIXES), "audio")
    if out.exists() and not out.is_dir():
        raise InputError(out, "output must be a folder")
    im = load_model(checkpoint, device, alpha=alpha)
    # load and check once, before any file: a bad style fails the whole batch
    _, warnings, styles = checked_style(style, im, weights)
    for w in warnings:
        log.warning(w)

    def one(path: Path, target: Path) -> Path:
        seq = animate(path, styles, im, weights=weights, fps=fps, on_warning=lambda _w: None)
        if post is not None:
            seq = post(seq)
        return export(seq, target, f, audio=path, force=force, device=im.device,
                      face_model=face_model)

    return run_batch(inputs, out, f, one, BatchResult(skipped=others, warnings=warnings), force,
                     progress, "files")


__all__ = ["animate", "animate_batch", "checked_style", "resolve_styles"]
