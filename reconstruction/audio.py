"""Speech audio in: any common format, any sample rate, mixed to mono, resampled.

wav, flac and ogg are read by libsndfile (``soundfile``) and resampled with a polyphase filter
(``scipy.signal.resample_poly``); mp3, m4a/aac, opus, and the audio track of video files go
through the bundled ffmpeg (:func:`~.video.extract_audio`). Stereo (or more channels) is
averaged to mono. Nothing is trimmed or normalised: silence stays silence, so a silent clip
animates a still face (the caller decides what is too short to animate).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from math import gcd
from pathlib import Path

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.media import SNDFILE_SUFFIXES

SAMPLE_RATE = 16000



@dataclass(frozen=True)
class Audio:
    """Mono audio.

    Attributes:
        samples: float32 (N,), nominally in [-1, 1].
        sample_rate: Hz.
        source: the file it came from.
        source_rate: the file's own sample rate (Hz), 0 if unknown.
        source_channels: the file's channel count, 0 if unknown.
    """

    samples: np.ndarray
    sample_rate: int
    source: str = ""
    source_rate: int = 0
    source_channels: int = 0

    @property
    def duration(self) -> float:
        """Seconds."""
        return len(self.samples) / float(self.sample_rate)

    def rms_db(self) -> float:
        """Overall level in dB re full scale (−inf for digital silence)."""
        rms = float(np.sqrt(np.mean(np.square(self.samples, dtype=np.float64)))) if len(
            self.samples) else 0.0
        return 20 * np.log10(rms) if rms > 0 else float("-inf")


def resample(samples: np.ndarray, rate_in: int, rate_out: int) -> np.ndarray:
    """(N,) float → (M,) float32 at ``rate_out`` with a polyphase anti-aliasing filter."""
    if rate_in == rate_out:
        return samples.astype(np.float32, copy=False)
    from scipy.signal import resample_poly

    g = gcd(int(rate_in), int(rate_out))
    return resample_poly(samples, rate_out // g, rate_in // g).astype(np.float32)


def load_audio(path: str | os.PathLike[str], sample_rate: int = SAMPLE_RATE) -> Audio:
    """Read speech audio as mono float32 at ``sample_rate``.

    Raises:
        InputError: missing or empty file, a folder, not decodable audio, no audio stream,
            zero samples, or non-finite samples.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "file not found")
    if p.is_dir():
        raise InputError(p, "is a folder, not an audio file")
    if p.stat().st_size == 0:
        raise InputError(p, "empty file")
    if sample_rate <= 0:
        raise InputError(p, f"sample rate must be positive, got {sample_rate}")
    rate, channels = 0, 0
    if p.suffix.lower() in SNDFILE_SUFFIXES:
        import soundfile as sf

        try:
            data, rate = sf.read(os.fspath(p), dtype="float32", always_2d=True)
        except (RuntimeError, sf.LibsndfileError) as e:  # not audio, or damaged
            msg = str(e).split(":")[-1].strip() or "unreadable"
            raise InputError(p, f"not a readable audio file ({msg})") from None
        channels = data.shape[1]
        samples = resample(data.mean(axis=1), int(rate), sample_rate)
    else:
        from .video import extract_audio

        samples, _ = extract_audio(p, sr=sample_rate)
    if samples.size == 0:
        raise InputError(p, "the audio holds no samples")
    if not np.isfinite(samples).all():
        raise InputError(p, "the audio holds NaN or infinite samples")
    return Audio(samples=np.ascontiguousarray(samples, np.float32), sample_rate=int(sample_rate),
                 source=os.fspath(p), source_rate=int(rate), source_channels=int(channels))
