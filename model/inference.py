"""One inference path: a checkpoint's network on a device, with the settings it is run with.

    im = InferenceModel.load("ckpt/", device="auto")          # α, windows: the checkpoint's
    s_r = im.speaker_style(reference_motion)                   # (d_s,) float64
    motion = im.generate_motion(samples, s_r)                  # (T, V, 3) float32, data units
    im2 = im.with_settings(alpha=0.3)                          # same network, another α

Every caller that runs the network on inputs — ``model.evaluate`` (Test-A / Test-B),
``adapt.extract`` (style files), ``adapt.animate``, ``adapt.inspect``, the demo and the CLI —
goes through :class:`InferenceModel`, so one checkpoint, audio and style give one motion
whoever asks (``tests/test_inference.py`` pins evaluate = animate).

Settings (:class:`InferenceSettings`) default to the checkpoint's: α = ``style.alpha`` (eq. 2),
windows = ``config.inference`` (:class:`~stylespeaker.model.config.InferenceConfig`). Long
inputs are cut into windows so work and memory stay bounded whatever the length:

- audio longer than ``window_s`` is generated in windows of ``window_s`` seconds overlapping
  by ``overlap_s``; in each overlap the two windows' motions are cross-faded with linear
  weights summing to 1 (no jump at a seam); each window gets the audio condition S_a of its
  own audio. A single window is fed the whole waveform.
- a style reference longer than ``reference_frames`` is cut into windows whose S_r are
  averaged weighted by their frame counts (a last window shorter than half a window joins the
  previous one).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import Union

import numpy as np
import torch
from numpy.typing import ArrayLike

from stylespeaker.common.device import resolve_device
from stylespeaker.common.progress import Progress, report
from stylespeaker.common.validate import check_alpha, check_window

from .audio import frames_for_samples
from .checkpoint import Checkpoint, load_checkpoint
from .config import ModelConfig
from .network import StyleSpeaker

CheckpointLike = Union[Checkpoint, str, "os.PathLike[str]"]


@dataclass(frozen=True)
class InferenceSettings:
    """How the network is run (defaults: :meth:`of` a model config).

    Attributes:
        alpha: α of eq. 2, Ŝ_g = S_r + α·S_bias (0 = the style alone, no audio bias).
        window_s, overlap_s: long-audio windows and their cross-faded overlap (seconds).
        reference_frames: the longest reference window of the speaker style extractor.
    """

    alpha: float
    window_s: float
    overlap_s: float
    reference_frames: int

    @classmethod
    def of(cls, config: ModelConfig, *, alpha: float | None = None,
           window_s: float | None = None, overlap_s: float | None = None,
           reference_frames: int | None = None) -> InferenceSettings:
        """The config's settings (``style.alpha``, ``inference.*``); a given value overrides
        its field (None = the config's).

        Raises:
            InputError: (``--alpha`` / ``window``) a bad override.
        """
        inf = config.inference
        base = cls(alpha=float(config.style.alpha), window_s=float(inf.window_s),
                   overlap_s=float(inf.overlap_s), reference_frames=int(inf.reference_frames))
        return base.updated(alpha=alpha, window_s=window_s, overlap_s=overlap_s,
                            reference_frames=reference_frames)

    def updated(self, *, alpha: float | None = None, window_s: float | None = None,
                overlap_s: float | None = None,
                reference_frames: int | None = None) -> InferenceSettings:
        """A copy with the given fields replaced (None = keep), checked."""
        a = self.alpha if alpha is None else check_alpha(alpha)
        w, o = check_window(self.window_s if window_s is None else window_s,
                            self.overlap_s if overlap_s is None else overlap_s)
        r = self.reference_frames if reference_frames is None else int(reference_frames)
        return replace(self, alpha=a, window_s=w, overlap_s=o, reference_frames=max(r, 1))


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


def crossfade_weights(a: int, b: int, T: int, overlap: int) -> np.ndarray:
    """(b − a,) weights of window [a, b) of a T-frame output: linear ramps over the overlaps
    with the previous and next windows (1 elsewhere), so overlapping weights sum to 1."""
    n = b - a
    w = np.ones(n)
    if a > 0:   # fade in over the overlap with the previous window
        w[:overlap] = np.arange(1, overlap + 1) / (overlap + 1)
    if b < T:   # fade out over the overlap with the next window
        w[n - overlap:] = np.minimum(w[n - overlap:], np.arange(overlap, 0, -1) / (overlap + 1))
    return w


def reference_windows(T: int, window: int) -> list[tuple[int, int]]:
    """Frame ranges of a T-frame reference cut into windows of ``window`` frames; a last
    window shorter than half a window is merged into the previous one."""
    window = max(int(window), 1)
    bounds = list(range(0, T, window)) + [T]
    if len(bounds) > 2 and bounds[-1] - bounds[-2] < window // 2:
        del bounds[-2]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


class InferenceModel:
    """A network on a device, with its :class:`InferenceSettings`.

    Args:
        network: the :class:`StyleSpeaker` (moved to ``device``; its train/eval mode is left
            as it is — :meth:`load` builds it in eval mode, ``evaluate`` switches a training
            network to eval mode and back).
        device: ``auto`` | ``cpu`` | ``cuda[:N]`` | a torch device.
        settings: default: :meth:`InferenceSettings.of` the network's config.
        checkpoint: the checkpoint it came from (None for a network built in memory).
    """

    def __init__(self, network: StyleSpeaker, device: str | torch.device = "auto",
                 settings: InferenceSettings | None = None,
                 checkpoint: Checkpoint | None = None) -> None:
        self.device = resolve_device(device)
        self.network = network.to(self.device)
        self.settings = settings if settings is not None else InferenceSettings.of(
            network.config)
        self.checkpoint = checkpoint
        self._closure_field: np.ndarray | None = None

    @classmethod
    def load(cls, checkpoint: CheckpointLike | InferenceModel,
             device: str | torch.device = "auto", **overrides: float | int | None
             ) -> InferenceModel:
        """Load a checkpoint (directory, training folder or :class:`Checkpoint`) on ``device``
        with its settings, overridden by ``alpha=``, ``window_s=``, ``overlap_s=``,
        ``reference_frames=`` (None = the checkpoint's). An InferenceModel passes through
        (with the overrides applied; its device is kept).

        Raises:
            InputError: an unusable checkpoint, a bad device or override.
        """
        if isinstance(checkpoint, InferenceModel):
            return checkpoint.with_settings(**overrides)
        dev = resolve_device(device)
        ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        settings = InferenceSettings.of(ckpt.config, **overrides)  # type: ignore[arg-type]
        return cls(ckpt.build_model(dev), dev, settings, ckpt)

    def with_settings(self, **overrides: float | int | None) -> InferenceModel:
        """The same network (shared, not copied) with some settings replaced."""
        if all(v is None for v in overrides.values()):
            return self
        return InferenceModel(self.network, self.device,
                              self.settings.updated(**overrides),  # type: ignore[arg-type]
                              self.checkpoint)

    # ── what callers need to know ──

    @property
    def config(self) -> ModelConfig:
        return self.network.config

    @property
    def fps(self) -> float:
        """Motion frame rate (frames/s)."""
        return float(self.config.mesh.fps)

    @property
    def sample_rate(self) -> int:
        """The audio rate the network reads (Hz)."""
        return int(self.config.audio.sample_rate)

    @property
    def num_vertices(self) -> int:
        return int(self.config.mesh.num_vertices)

    @property
    def dtype(self) -> torch.dtype:
        return next(self.network.parameters()).dtype

    @property
    def name(self) -> str:
        """A short label of the checkpoint (``run/best`` for a training folder's best)."""
        if self.checkpoint is None:
            return "stylespeaker"
        p = self.checkpoint.path
        return f"{p.parent.name}/{p.name}" if p.name in ("best", "last") and p.parent.name \
            else p.name

    def num_frames(self, num_samples: int) -> int:
        """Frames that ``num_samples`` of audio cover at :attr:`fps`: ceil(N · fps / rate)."""
        return int(frames_for_samples(int(num_samples), self.sample_rate, self.fps))

    def _tensor(self, a: ArrayLike) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(a), dtype=self.dtype, device=self.device)

    # ── inference ──

    @torch.no_grad()
    def speaker_style(self, motion: np.ndarray) -> np.ndarray:
        """S_r (d_s,) float64 of a reference motion (T, V, 3) (vertices − template, data
        units), in windows of ≤ ``settings.reference_frames`` frames whose S_r are averaged
        weighted by their frame counts.

        Raises:
            ValueError: no frames, or a network without a speaker style extractor.
        """
        T = motion.shape[0]
        if T < 1:
            raise ValueError("no frames")
        total = np.zeros(self.config.style.d_s, np.float64)
        for a, b in reference_windows(T, self.settings.reference_frames):
            s = self.network.speaker_style(self._tensor(motion[a:b])[None])[0]
            total += (b - a) * s.double().cpu().numpy()
        return total / T

    @torch.no_grad()
    def primitive_weights(self, style: ArrayLike) -> np.ndarray:
        """π (e,) float64, summing to 1, for Ŝ_g = ``style`` (d_s,) (no audio bias)."""
        pi = self.network.primitive_weights(self._tensor(style)[None])[0].double().cpu().numpy()
        return pi / pi.sum()

    def _frozen(self, samples: np.ndarray, T: int) -> torch.Tensor | None:
        """The audio encoder's frozen stage over the *whole* waveform, (1, T, F) at the motion
        rate, or None for encoders without one. A pretrained encoder thus hears each window
        with its full context (≤ 30 s windows of its own) and runs once, not once per
        generation window; training crops the same whole-utterance features."""
        enc = self.network.audio_encoder
        if enc.frozen_dim is None:
            return None
        x = self._tensor(samples if len(samples) else np.zeros(1, np.float32))[None]
        return enc.frozen(x, None, self.fps, T)

    @torch.no_grad()
    def generate_motion(self, samples: np.ndarray, style: ArrayLike | None = None, *,
                        speaker_id: int | None = None, num_frames: int | None = None,
                        progress: Progress | None = None) -> np.ndarray:
        """Motion (T, V, 3) float32 in data units for speech.

        Args:
            samples: mono waveform (N,) at :attr:`sample_rate`.
            style: S_r (d_s,) (e.g. :meth:`speaker_style` of a reference, or a style file's);
                None only for a one-hot checkpoint (``style.source = "onehot"``), which then
                uses ``speaker_id``'s embedding (−1 or None = the mean training speaker).
            num_frames: T (default :meth:`num_frames` of the audio).
            progress: ``progress("windows", done, total)`` after each generated window.
        """
        T = self.num_frames(len(samples)) if num_frames is None else int(num_frames)
        emb = self.network.speaker_embedding
        if style is None and emb is not None and speaker_id is not None \
                and not -1 <= int(speaker_id) < emb.shape[0]:
            raise ValueError(f"speaker_id {speaker_id} is not one of the {emb.shape[0]} "
                             "training speakers (−1 = the mean speaker)")
        sr, fps, s = self.sample_rate, self.fps, self.settings
        W = max(int(round(s.window_s * fps)), 2)
        ov = min(max(int(round(s.overlap_s * fps)), 0), W - 1)
        spans = windows(T, W, ov)
        V = self.num_vertices
        acc = np.zeros((T, V, 3), np.float32)   # float32: 10 min = 100 MB, not 200
        wsum = np.zeros(T, np.float64)
        style_t = None if style is None else self._tensor(style)[None]
        ids = None if style is not None else torch.tensor(
            [-1 if speaker_id is None else int(speaker_id)], device=self.device)
        zero = torch.zeros(V, 3, dtype=self.dtype, device=self.device)
        frozen = self._frozen(samples, T)
        for k, (a, b) in enumerate(spans):
            if len(spans) == 1:
                chunk = samples      # the whole waveform: nothing is cut at the end
            else:
                lo, hi = int(round(a * sr / fps)), min(int(round(b * sr / fps)), len(samples))
                chunk = samples[lo:hi] if hi > lo else np.zeros(1, np.float32)
            n = b - a
            out = self.network.generate(
                self._tensor(chunk)[None], zero, speaker_style=style_t, speaker_ids=ids,
                num_frames=n, frame_lengths=torch.tensor([n], device=self.device),
                alpha=float(s.alpha), frozen_audio=None if frozen is None else frozen[:, a:b])
            w = crossfade_weights(a, b, T, ov)
            acc[a:b] += w.astype(np.float32)[:, None, None] * out.displacement[0].float().cpu(
                ).numpy()
            wsum[a:b] += w
            report(progress, "windows", k + 1, len(spans))
        acc /= wsum.astype(np.float32)[:, None, None]
        if frozen is not None and self.network.closure_detector is not None:
            acc = self._close_lips(acc, frozen)
        return acc

    @torch.no_grad()
    def closure_probability(self, frozen: torch.Tensor) -> np.ndarray:
        """(T,) P(bilabial) per frame from (1, T, F) frozen audio features (a checkpoint with
        a closure detector, ``closure.enabled``)."""
        det = self.network.closure_detector
        logits = det(frozen.to(self.device))[0]
        return torch.sigmoid(logits).double().cpu().numpy()

    def _close_lips(self, motion: np.ndarray, frozen: torch.Tensor) -> np.ndarray:
        """The detector's bilabials closed (``model/closure.py``); the default face model's
        lip-closing field, so only checkpoints of that face model get here."""
        from ..reconstruction.face_model import load_face_model
        from .closure import close_lips
        from .corpus.grid_corpus import closure_field

        if self._closure_field is None:
            self._closure_field = closure_field(load_face_model())
        return close_lips(motion, self.closure_probability(frozen), self.fps,
                          self.config.closure, self._closure_field)


__all__ = ["CheckpointLike", "InferenceModel", "InferenceSettings", "crossfade_weights",
           "reference_windows", "windows"]
