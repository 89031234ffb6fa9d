"""Seeded audio augmentation."""

from __future__ import annotations

import numpy as np
import pytest

from stylespeaker.model.corpus import augment as aug

SR = 16000


def _speechlike(seed: int = 0, n: int = SR * 2) -> np.ndarray:
    r = np.random.default_rng(seed)
    t = np.arange(n) / SR
    x = 0.3 * np.sin(2 * np.pi * 140 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 4 * t)) ** 2
    return (x + 0.01 * r.standard_normal(n)).astype(np.float32)


def _snr(clean: np.ndarray, noisy: np.ndarray) -> float:
    c, d = clean.astype(np.float64), noisy.astype(np.float64) - clean
    return 10 * np.log10(np.mean(c**2) / np.mean(d**2))


@pytest.mark.parametrize("kind", aug.NOISE_KINDS)
@pytest.mark.parametrize("snr", [0.0, 10.0, 25.0])
def test_noise_hits_the_snr(kind: str, snr: float) -> None:
    x = _speechlike()
    y = aug.add_noise(x, SR, snr, np.random.default_rng(1), kind)
    assert y.shape == x.shape and y.dtype == np.float32
    assert abs(_snr(x, y) - snr) < 1.0


def test_each_transform_keeps_length_and_dtype() -> None:
    x = _speechlike()
    r = np.random.default_rng(2)
    for y in (aug.add_reverb(x, SR, 0.5, r), aug.band_limit(x, SR), aug.mu_law(x),
              aug.low_rate(x, SR, 8000)):
        assert y.shape == x.shape and y.dtype == np.float32 and np.isfinite(y).all()


def test_reverb_decay_and_band_limit() -> None:
    ir = aug.reverb_ir(SR, 0.6, np.random.default_rng(0))
    energy = np.cumsum(ir[::-1] ** 2)[::-1]  # Schroeder backward integration
    db = 10 * np.log10(energy / energy[1])
    t20 = np.argmax(db < -20) / SR  # -20 dB at a third of RT60
    assert 0.15 < t20 < 0.25
    r = np.random.default_rng(3)
    white = r.standard_normal(SR * 2).astype(np.float32)
    spec = np.abs(np.fft.rfft(aug.band_limit(white, SR))) ** 2
    f = np.fft.rfftfreq(white.size, 1 / SR)
    inside = spec[(f > 500) & (f < 3000)].mean()
    assert spec[f < 100].mean() < 0.01 * inside and spec[f > 5000].mean() < 0.01 * inside


def test_augment_is_seeded() -> None:
    x = _speechlike()
    cfg = aug.AugmentConfig(p_reverb=1, p_band_limit=1, p_codec=1, p_noise=1, p_gain=1)
    a, da = aug.augment(x, SR, np.random.default_rng(7), cfg)
    b, db = aug.augment(x, SR, np.random.default_rng(7), cfg)
    c, _ = aug.augment(x, SR, np.random.default_rng(8), cfg)
    assert np.array_equal(a, b) and da == db and not np.array_equal(a, c)
    assert a.shape == x.shape and a.dtype == np.float32 and np.abs(a).max() <= 1.0
    assert {"reverb_rt60_s", "band_limit_hz", "codec", "noise", "snr_db", "gain_db"} <= set(da)
    # nothing enabled: unchanged
    off = aug.AugmentConfig(p_reverb=0, p_band_limit=0, p_codec=0, p_noise=0, p_gain=0)
    same, done = aug.augment(x, SR, np.random.default_rng(0), off)
    assert np.array_equal(same, x) and done == {}
