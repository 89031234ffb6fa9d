"""Audio–video offset of a talking video, with the model as the lip reader.

    from stylespeaker.model.sync import estimate_av_offset
    seq, _ = reconstruct_video("talk.mp4", fps=30)
    samples, sr = extract_audio("talk.mp4", 16000)
    off = estimate_av_offset(seq, samples, sr, "ckpt/")   # off.offset_s > 0: audio late
    aligned = off.align(samples, sr)                       # audio that lines up with the video

Why: real videos are often a few frames out of sync (the two MEAD samples of
``../shared/data/real`` have their audio 167 ms behind the picture, the HDTF- and
VoxCeleb-style ones ≈ 67 ms; GRID is in sync). An offset of 5 frames makes every animation
look wrong against the video's own mouth, whatever the style, so benchmarks that score against
a reconstruction, and corpora built from such videos (``corpus from-videos --av-sync``), need
it found and removed.

How (SyncNet's offset search with our audio→motion model in SyncNet's place): the model
animates the audio with the mean training style (no reference needed); its inner-lip gap is
cross-correlated (Pearson r) with the reconstruction's inner-lip gap at every lag within
±``max_offset_s``; the best lag is the offset. Interpolated (unobserved) frames of the
reconstruction are left out. Sample 0 of the audio must be the instant of the reconstruction's
frame 0. ``reconstruct_video``'s frame 0 is the first video frame, which may start after the
audio stream (``talk_1.mp4``: 33 ms), so ``av-offset`` and ``corpus from-videos`` first align
the audio to it (``from_videos.aligned_audio``) and what is found is the offset in the
recording; the benchmarks take the audio from the container's start, so the offset they print
includes the video's start (talk_1: −1 there, −2 frames in the recording).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus.articulation import LIP_GAP_VERTICES
from stylespeaker.model.inference import CheckpointLike, InferenceModel
from stylespeaker.reconstruction.audio import resample
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

MIN_FRAMES = 30
"""Fewer overlapping frames than this (1 s at 30 fps) give no usable correlation."""


@dataclasses.dataclass(frozen=True)
class AVOffset:
    """The audio's offset against the video.

    Attributes:
        offset_s: seconds; > 0: the audio is late (a closure seen at t is heard at t + offset).
        frames: the same in frames of ``fps``.
        fps: the frame rate of the search.
        r: inner-lip gap correlation (model vs reconstruction) at the offset.
        r_zero: the same at offset 0 (how much the correction gained).
        curve: r at each lag, ``curve[i]`` for ``frames = i - (len(curve) - 1) // 2``.
    """

    offset_s: float
    frames: int
    fps: float
    r: float
    r_zero: float
    curve: tuple[float, ...]

    def align(self, samples: np.ndarray, sample_rate: int,
              length: int | None = None) -> np.ndarray:
        """``samples`` (N,) shifted so that they line up with the video: a late audio loses its
        first ``offset_s`` seconds, an early one gets that much silence in front; ``length``:
        then cut or zero-padded at the end to that many samples (default: as shifted)."""
        n = int(round(abs(self.offset_s) * sample_rate))
        y = samples[n:] if self.offset_s >= 0 else \
            np.concatenate([np.zeros(n, samples.dtype), samples])
        if length is None or y.size == length:
            return y
        return y[:length] if y.size > length else \
            np.concatenate([y, np.zeros(length - y.size, y.dtype)])


def lagged(video: np.ndarray, audio_driven: np.ndarray, frames: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """The overlapping parts of two per-frame signals paired at a lag: video frame t with
    audio-driven frame t + ``frames`` (the :class:`AVOffset` convention)."""
    n = min(len(video), len(audio_driven))
    t = np.arange(max(0, -frames), min(n, n - frames))
    return video[t], audio_driven[t + frames]


def lip_gap(vertices: np.ndarray) -> np.ndarray:
    """Vertical inner-lip gap (T,) of vertices (T, V, 3) (upper − lower mid inner-lip vertex)."""
    up, lo = LIP_GAP_VERTICES
    return vertices[:, up, 1] - vertices[:, lo, 1]


STILL = 1e-7
"""A gap that varies by less than this (in the model's units: 0.1 µm) is a still mouth."""


def _r(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(np.float64), b.astype(np.float64)
    if len(a) < 2 or a.std() < STILL or b.std() < STILL:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def estimate_av_offset(video: MeshSequence, samples: np.ndarray, sample_rate: int,
                       checkpoint: CheckpointLike | InferenceModel, *,
                       max_offset_s: float = 0.4,
                       device: str | torch.device = "auto") -> AVOffset:
    """The audio's offset against ``video`` (see the module docstring).

    Args:
        video: the reconstruction of the video (T frames at any fps; its ``valid_mask`` is
            used), on the checkpoint's face model.
        samples: the video's audio (N,), mono, from the container's time 0.
        sample_rate: Hz of ``samples`` (resampled to the model's if needed).
        checkpoint: a checkpoint (or a loaded InferenceModel); a reference-style model
            animates with the mean of its style centres, a one-hot one with its mean speaker.
        max_offset_s: the largest offset searched, either way (seconds).

    Raises:
        InputError: a reconstruction on another face model, too few frames for the search,
            a still mouth or silent audio (nothing to correlate).
    """
    im = InferenceModel.load(checkpoint, device)
    where = str(video.meta.get("source", "video")) if isinstance(video.meta, dict) else "video"
    if video.num_vertices != im.num_vertices:
        raise InputError(where, f"{video.num_vertices} vertices, the checkpoint's face model "
                                f"has {im.num_vertices}")
    if abs(video.fps - im.fps) > 1e-9:
        video = video.resample(im.fps)
    K = int(round(max_offset_s * im.fps))
    T = video.num_frames
    if T - K < MIN_FRAMES:
        raise InputError(where, f"{T} frames at {im.fps:g} fps are too few to search "
                                f"±{max_offset_s:g} s (need {MIN_FRAMES + K})")
    x = np.asarray(samples, np.float32)
    if sample_rate != im.sample_rate:
        x = resample(x, sample_rate, im.sample_rate)
    centres = im.checkpoint.centres if im.checkpoint is not None else None
    if im.config.style.source == "reference" and centres is not None:
        pred = lip_gap(im.generate_motion(x, centres.double().mean(0).numpy()))
    else:
        pred = lip_gap(im.generate_motion(x, None, speaker_id=-1))
    truth, valid = lip_gap(video.vertices), np.asarray(video.valid_mask, bool)
    n = min(len(pred), T)
    if n - K < MIN_FRAMES:
        raise InputError(where, f"the audio covers {n} of the {T} frames, too few to search "
                                f"±{max_offset_s:g} s (need {MIN_FRAMES + K})")
    curve = []
    for k in range(-K, K + 1):
        (a, b), (ok, _) = lagged(truth, pred, k), lagged(valid, pred, k)
        curve.append(_r(a[ok], b[ok]) if ok.sum() >= MIN_FRAMES else float("nan"))
    c = np.asarray(curve)
    if not np.isfinite(c).any():
        raise InputError(where, "no lip motion or no speech to find the audio offset from")
    best = int(np.nanargmax(c))
    frames = best - K
    return AVOffset(offset_s=frames / im.fps, frames=frames, fps=im.fps, r=float(c[best]),
                    r_zero=float(c[K]), curve=tuple(float(v) for v in c))
