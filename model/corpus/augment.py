"""Seeded audio augmentation (pure numpy/scipy), so that a model trained on clean TTS copes
with real recordings: additive noise at an SNR, reverberation, telephone band-limiting, a
codec-like degradation and gain.

Every function takes a ``numpy.random.Generator``; the same generator state gives the same
output. Audio is float32 mono, shape (N,), in [-1, 1]; every function keeps length and dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, fftconvolve, resample_poly, sosfilt

NOISE_KINDS = ("white", "pink", "babble")


def _as_audio(audio: np.ndarray) -> np.ndarray:
    a = np.asarray(audio)
    if a.ndim != 1:
        raise ValueError(f"audio must be mono with shape (N,), got {a.shape}")
    return a.astype(np.float32, copy=False)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) if x.size else 0.0


def make_noise(n: int, sr: int, kind: str, rng: np.random.Generator) -> np.ndarray:
    """Unit-RMS noise of ``n`` samples at ``sr`` Hz.

    ``white``: flat spectrum. ``pink``: 1/f power (white noise shaped in the frequency
    domain). ``babble``: a sum of six independent speech-like signals, each pink noise
    band-passed to 100-4000 Hz and amplitude-modulated at syllable rates (2-7 Hz), which is
    how overlapping distant talkers sound without using anyone's recording.
    """
    if kind not in NOISE_KINDS:
        raise ValueError(f"noise kind must be one of {NOISE_KINDS}, got {kind!r}")
    if n == 0:
        return np.zeros(0, np.float32)
    if kind == "white":
        x = rng.standard_normal(n)
    elif kind == "pink":
        x = _pink(n, rng)
    else:
        sos = butter(4, [100.0, min(4000.0, 0.45 * sr)], btype="bandpass", fs=sr, output="sos")
        t = np.arange(n) / sr
        x = np.zeros(n)
        for _ in range(6):
            talker = sosfilt(sos, _pink(n, rng))
            rate = rng.uniform(2.0, 7.0)
            env = np.clip(np.sin(2 * np.pi * rate * t + rng.uniform(0, 2 * np.pi)), 0, None)
            x += talker * env**2 * rng.uniform(0.5, 1.0)
    r = _rms(x)
    return (x / r if r > 0 else x).astype(np.float32)


def _pink(n: int, rng: np.random.Generator) -> np.ndarray:
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.arange(spec.size, dtype=np.float64)
    f[0] = 1.0
    return np.fft.irfft(spec / np.sqrt(f), n)


def add_noise(audio: np.ndarray, sr: int, snr_db: float, rng: np.random.Generator,
              kind: str = "white") -> np.ndarray:
    """Add ``kind`` noise so that 10·log10(P_signal / P_noise) = ``snr_db`` exactly (over the
    whole clip). Silent input is returned unchanged."""
    a = _as_audio(audio)
    p = _rms(a)
    if p == 0.0:
        return a.copy()
    noise = make_noise(a.size, sr, kind, rng).astype(np.float64)
    noise *= p / 10 ** (snr_db / 20.0) / _rms(noise)
    return (a + noise).astype(np.float32)


def reverb_ir(sr: int, rt60_s: float, rng: np.random.Generator,
              direct_to_reverb_db: float = 0.0) -> np.ndarray:
    """A synthetic room impulse response: a unit direct path plus exponentially decaying
    Gaussian noise whose energy falls by 60 dB in ``rt60_s`` seconds; length 1.5·RT60."""
    n = max(int(1.5 * rt60_s * sr), 1)
    t = np.arange(n) / sr
    tail = rng.standard_normal(n) * np.exp(-6.9078 * t / max(rt60_s, 1e-6))  # ln(1000) = 60 dB
    tail[0] = 0.0
    e_tail = float(np.sum(tail**2))
    if e_tail > 0:
        tail *= np.sqrt(10 ** (-direct_to_reverb_db / 10.0) / e_tail)
    tail[0] = 1.0
    return tail


def add_reverb(audio: np.ndarray, sr: int, rt60_s: float, rng: np.random.Generator,
               direct_to_reverb_db: float = 0.0) -> np.ndarray:
    """Convolve with :func:`reverb_ir` (truncated to the input length, RMS preserved)."""
    a = _as_audio(audio)
    if rt60_s <= 0 or a.size == 0:
        return a.copy()
    y = fftconvolve(a.astype(np.float64), reverb_ir(sr, rt60_s, rng, direct_to_reverb_db))
    y = y[: a.size]
    r_in, r_out = _rms(a), _rms(y)
    if r_out > 0:
        y *= r_in / r_out
    return y.astype(np.float32)


def band_limit(audio: np.ndarray, sr: int, low_hz: float = 300.0,
               high_hz: float = 3400.0) -> np.ndarray:
    """Telephone-like band-pass (4th-order Butterworth, default 300-3400 Hz)."""
    a = _as_audio(audio)
    high = min(high_hz, 0.49 * sr)
    sos = butter(4, [low_hz, high], btype="bandpass", fs=sr, output="sos")
    return sosfilt(sos, a.astype(np.float64)).astype(np.float32)


def mu_law(audio: np.ndarray, bits: int = 8, mu: float = 255.0) -> np.ndarray:
    """Mu-law compand, quantise to ``bits`` bits and expand again (G.711-like)."""
    a = np.clip(_as_audio(audio), -1.0, 1.0).astype(np.float64)
    y = np.sign(a) * np.log1p(mu * np.abs(a)) / np.log1p(mu)
    levels = 2 ** (bits - 1) - 1
    y = np.round(y * levels) / levels
    return (np.sign(y) * np.expm1(np.abs(y) * np.log1p(mu)) / mu).astype(np.float32)


def low_rate(audio: np.ndarray, sr: int, rate_hz: int = 8000) -> np.ndarray:
    """Down-sample to ``rate_hz`` and back (loses everything above rate/2, like a narrow-band
    codec); length is kept."""
    a = _as_audio(audio)
    if rate_hz >= sr:
        return a.copy()
    g = np.gcd(int(sr), int(rate_hz))
    y = resample_poly(resample_poly(a, rate_hz // g, sr // g), sr // g, rate_hz // g)
    out = np.zeros(a.size, np.float32)
    m = min(a.size, y.size)
    out[:m] = y[:m]
    return out


@dataclass
class AugmentConfig:
    """Which augmentations :func:`augment` may apply, each with a probability and ranges.

    A value drawn from a ``(lo, hi)`` range is uniform in it. Order: reverb, band-limit,
    codec, noise, gain (a room colours the voice before a phone line; noise is added at the
    microphone; gain last).
    """

    p_reverb: float = 0.3
    rt60_s: tuple[float, float] = (0.2, 0.8)
    p_band_limit: float = 0.2
    p_codec: float = 0.2
    codec: tuple[str, ...] = ("mulaw", "lowrate")
    p_noise: float = 0.5
    snr_db: tuple[float, float] = (5.0, 30.0)
    noise_kinds: tuple[str, ...] = NOISE_KINDS
    p_gain: float = 0.5
    gain_db: tuple[float, float] = (-12.0, 6.0)
    clip: bool = True  # keep the result in [-1, 1] like a real recording


def augment(audio: np.ndarray, sr: int, rng: np.random.Generator,
            config: AugmentConfig | None = None) -> tuple[np.ndarray, dict[str, object]]:
    """Apply a random chain of augmentations drawn from ``config`` with ``rng``.

    Args:
        audio: float32 mono (N,) at ``sr`` Hz.
        sr: sample rate in Hz.
        rng: the source of randomness; equal states give equal outputs.
        config: probabilities and ranges (default :class:`AugmentConfig`).

    Returns:
        ``(augmented float32 (N,), applied)`` where ``applied`` records what was done, e.g.
        ``{"reverb_rt60_s": 0.41, "noise": "pink", "snr_db": 12.3}`` (store it with the corpus).
    """
    cfg = config or AugmentConfig()
    x = _as_audio(audio).copy()
    done: dict[str, object] = {}
    if rng.random() < cfg.p_reverb:
        rt60 = float(rng.uniform(*cfg.rt60_s))
        x = add_reverb(x, sr, rt60, rng)
        done["reverb_rt60_s"] = rt60
    if rng.random() < cfg.p_band_limit:
        x = band_limit(x, sr)
        done["band_limit_hz"] = (300.0, 3400.0)
    if cfg.codec and rng.random() < cfg.p_codec:
        kind = cfg.codec[int(rng.integers(len(cfg.codec)))]
        x = mu_law(x) if kind == "mulaw" else low_rate(x, sr)
        done["codec"] = kind
    if cfg.noise_kinds and rng.random() < cfg.p_noise:
        kind = cfg.noise_kinds[int(rng.integers(len(cfg.noise_kinds)))]
        snr = float(rng.uniform(*cfg.snr_db))
        x = add_noise(x, sr, snr, rng, kind)
        done["noise"], done["snr_db"] = kind, snr
    if rng.random() < cfg.p_gain:
        g = float(rng.uniform(*cfg.gain_db))
        x = x * np.float32(10 ** (g / 20.0))
        done["gain_db"] = g
    if cfg.clip:
        np.clip(x, -1.0, 1.0, out=x)
    return x.astype(np.float32, copy=False), done
