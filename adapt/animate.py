"""Animate speech audio in a speaker's style (no fine-tuning).

    seq = animate("speech.wav", [load_style("alice.json")], "ckpt/", alpha=0.1)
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
  condition, α = ``alpha``.
- Long audio: the network's causal decoder attends over the whole prefix (work and memory
  grow with T), so audio longer than ``window_s`` is generated in windows of
  ``window_s`` seconds overlapping by ``overlap_s``; in each overlap the two windows' motions
  are cross-faded with linear weights (summing to 1), so there is no jump at a seam. Each
  window gets its own audio condition S_a (from its own audio).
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
from typing import Union

import numpy as np
import torch

from stylespeaker.adapt.extract import (
    BatchResult,
    CheckpointLike,
    LoadedModel,
    Progress,
    list_inputs,
    load_model,
    run_batch,
)
from stylespeaker.adapt.style_file import StyleFile, check_compatible, load_style, mix_styles
from stylespeaker.common.errors import InputError
from stylespeaker.common.media import AUDIO_SUFFIXES
from stylespeaker.reconstruction.audio import Audio, load_audio, resample
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

log = logging.getLogger(__name__)

StyleLike = Union[StyleFile, str, "os.PathLike[str]"]
AudioLike = Union[Audio, str, "os.PathLike[str]"]

#: default window length and overlap for long audio (seconds)
WINDOW_S = 20.0
OVERLAP_S = 2.0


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


def checked_style(styles: StyleLike | Sequence[StyleLike], lm: LoadedModel,
                  weights: Sequence[float] | None = None) -> tuple[StyleFile, list[str],
                                                                   list[StyleFile]]:
    """Load, check and blend styles for ``lm``: (blended style, warnings, the styles).

    Raises:
        InputError: incompatible style (dims, primitives, vertices) or bad ``weights``.
    """
    pairs = resolve_styles(styles)
    ckpt = lm.checkpoint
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


def _faces(lm: LoadedModel) -> np.ndarray:
    from stylespeaker.reconstruction.face_model import MODEL_ID, load_face_model

    if lm.checkpoint.face_model_id == MODEL_ID:
        faces = np.asarray(load_face_model().faces, np.int32)
        if faces.size == 0 or int(faces.max()) < lm.checkpoint.num_vertices:
            return faces
    return np.zeros((0, 3), np.int32)


def windows(T: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """Frame ranges [a, b) covering 0…T: length ``window``, consecutive ones sharing
    ``overlap`` frames (the last one ends at T)."""
    if T <= window:
        return [(0, T)]
    hop = window - overlap
    out, a = [], 0
    while True:
        if a + window >= T:
            out.append((a, T))
            return out
        out.append((a, a + window))
        a += hop


@torch.no_grad()
def generate_motion(samples: np.ndarray, style: np.ndarray, lm: LoadedModel, alpha: float,
                    num_frames: int, window_s: float = WINDOW_S, overlap_s: float = OVERLAP_S,
                    progress: Progress | None = None) -> np.ndarray:
    """Motion (T, V, 3) float32 (data units) for mono ``samples`` at the model's rate, with
    windows + linear cross-fades for long audio (see the module docstring)."""
    model, dev = lm.model, lm.device
    cfg = lm.checkpoint.config
    sr, fps = cfg.audio.sample_rate, float(cfg.mesh.fps)
    dtype = next(model.parameters()).dtype
    W = max(int(round(window_s * fps)), 2)
    ov = min(max(int(round(overlap_s * fps)), 0), W - 1)
    spans = windows(num_frames, W, ov)
    V = lm.checkpoint.num_vertices
    acc = np.zeros((num_frames, V, 3), np.float32)   # float32: 10 min = 100 MB, not 200
    wsum = np.zeros(num_frames, np.float64)
    s_r = torch.as_tensor(np.asarray(style), dtype=dtype, device=dev)[None]
    zero = torch.zeros(V, 3, dtype=dtype, device=dev)
    for k, (a, b) in enumerate(spans):
        lo = int(round(a * sr / fps))
        hi = min(int(round(b * sr / fps)), len(samples))
        chunk = samples[lo:hi] if hi > lo else np.zeros(1, np.float32)
        x = torch.as_tensor(np.ascontiguousarray(chunk), dtype=dtype, device=dev)[None]
        n = b - a
        out = model.generate(x, zero, speaker_style=s_r, num_frames=n,
                             frame_lengths=torch.tensor([n]), alpha=float(alpha))
        disp = out.displacement[0].float().cpu().numpy()
        w = np.ones(n)
        if a > 0:   # fade in over the overlap with the previous window
            w[:ov] = np.arange(1, ov + 1) / (ov + 1)
        if b < num_frames:   # fade out over the overlap with the next window
            w[n - ov:] = np.minimum(w[n - ov:], np.arange(ov, 0, -1) / (ov + 1))
        acc[a:b] += w.astype(np.float32)[:, None, None] * disp
        wsum[a:b] += w
        if progress is not None:
            progress("windows", k + 1, len(spans))
    acc /= wsum.astype(np.float32)[:, None, None]
    return acc


def animate(audio: AudioLike, styles: StyleLike | Sequence[StyleLike],
            checkpoint: CheckpointLike | LoadedModel, weights: Sequence[float] | None = None,
            alpha: float = 0.1, fps: float | None = None, device: str | torch.device = "auto",
            progress: Progress | None = None, *, window_s: float = WINDOW_S,
            overlap_s: float = OVERLAP_S,
            on_warning: Callable[[str], None] | None = None) -> MeshSequence:
    """Animate ``audio`` with the blended style of ``styles``.

    Args:
        audio: an audio (or video) file, or an :class:`Audio` (resampled if needed).
        styles: one or more StyleFiles or style ``.json`` paths.
        checkpoint: checkpoint directory / run folder / Checkpoint / LoadedModel.
        weights: blend weights of S_r (normalised; default equal when several styles).
        alpha: α of eq. 2 (0 = the style alone, no audio-conditioned bias).
        fps: output frame rate (default: the checkpoint's).
        device: ``auto`` | ``cpu`` | ``cuda``.
        progress: ``progress("windows", done, total)`` after each generated window.
        window_s, overlap_s: long-audio windowing (seconds).
        on_warning: called with each warning (default: ``logging.warning``); they are also
            listed in ``meta["warnings"]``.

    Returns:
        the animation as a :class:`MeshSequence` (template = the first style's).

    Raises:
        InputError: unreadable / too short audio, an incompatible style, bad weights, α, fps
            or window settings, a bad checkpoint.
    """
    if isinstance(alpha, bool) or not math.isfinite(float(alpha)):
        raise InputError("--alpha", f"must be a finite number, got {alpha!r}")
    if fps is not None and (isinstance(fps, bool) or not math.isfinite(float(fps))
                            or float(fps) <= 0):
        raise InputError("--fps", f"must be a number > 0, got {fps!r}")
    if not (window_s > 0 and 0 <= overlap_s < window_s):
        raise InputError("window", f"need window_s > 0 and 0 <= overlap_s < window_s, got "
                                   f"{window_s}, {overlap_s}")
    lm = load_model(checkpoint, device)
    style, warnings, loaded = checked_style(styles, lm, weights)
    for w in warnings:
        (on_warning or log.warning)(w)
    ckpt = lm.checkpoint
    sr, model_fps = ckpt.config.audio.sample_rate, float(ckpt.fps)
    au = _audio(audio, sr)
    where = au.source or "audio"
    n = len(au.samples)
    if n * model_fps / sr < 1:
        raise InputError(where, f"audio too short ({1000 * n / sr:.1f} ms < one frame, "
                                f"{1000 / model_fps:.1f} ms at {model_fps:g} fps)")
    T = int(math.ceil(n * model_fps / sr - 1e-9))
    motion = generate_motion(au.samples, style.speaker_style, lm, float(alpha), T,
                             window_s, overlap_s, progress)
    template = style.template.astype(np.float32)
    names = [s.name for s in loaded]
    wts = np.ones(len(loaded)) if weights is None else np.asarray(weights, np.float64)
    wts = wts / wts.sum()
    meta = {"tool": "stylespeaker.adapt.animate", "audio": where,
            "audio_duration_s": round(n / sr, 6), "styles": names,
            "weights": [float(x) for x in wts], "checkpoint": lm.ref.name,
            "checkpoint_sha256": ckpt.sha256, "alpha": float(alpha),
            "face_model": ckpt.face_model_id, "warnings": warnings}
    seq = MeshSequence(vertices=template[None] + motion, faces=_faces(lm), fps=model_fps,
                       template=template, units=ckpt.units, meta=meta)
    if fps is not None and abs(float(fps) - model_fps) > 1e-9:
        seq = seq.resample(float(fps), num_frames=max(
            1, int(math.ceil(n / sr * float(fps) - 1e-9))))
    return seq


def animate_batch(audio_dir: str | os.PathLike[str], style: StyleLike | Sequence[StyleLike],
                  out_dir: str | os.PathLike[str], fmt: str,
                  checkpoint: CheckpointLike | LoadedModel, weights: Sequence[float] | None = None,
                  alpha: float = 0.1, fps: float | None = None,
                  device: str | torch.device = "auto", force: bool = False,
                  progress: Progress | None = None) -> BatchResult:
    """Animate every audio file of ``audio_dir`` into ``out_dir/<stem>.<fmt>``.

    Per-file failures are collected in ``BatchResult.errors`` (the batch goes on); other files
    are listed in ``skipped``; two inputs with the same stem, or an existing output without
    ``force``, are errors for that input. ``mp4`` outputs get the input's audio.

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
    lm = load_model(checkpoint, device)
    # load and check once, before any file: a bad style fails the whole batch
    _, warnings, styles = checked_style(style, lm, weights)
    for w in warnings:
        log.warning(w)
    def one(path: Path, target: Path) -> Path:
        seq = animate(path, styles, lm, weights=weights, alpha=alpha, fps=fps,
                      on_warning=lambda _w: None)
        return export(seq, target, f, audio=path, force=force)

    return run_batch(inputs, out, f, one, BatchResult(skipped=others, warnings=warnings), force,
                     progress, "files")


__all__ = ["OVERLAP_S", "WINDOW_S", "animate", "animate_batch", "checked_style", "resolve_styles",
           "generate_motion", "windows"]
