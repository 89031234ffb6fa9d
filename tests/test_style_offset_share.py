"""benchmarks/style_offset_share.py: the split of the lip error into held offset and motion."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

# the benchmark scripts import each other by module name from their own folder
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import style_offset_share as so  # noqa: E402

LIPS = np.arange(4)


def _motion(T: int = 50, V: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None, None]
    return np.sin(0.3 * t + rng.uniform(0, 6, (1, V, 3))) * rng.uniform(0.5, 2.0, (1, V, 3))


def test_a_held_offset_is_all_offset_and_no_dynamic_error():
    g = _motion()
    c = np.zeros(g.shape[1:])
    c[:, 1] = 1.5                                   # the lips held 1.5 mm higher throughout
    e = so.three_errors(g, g + c, LIPS)
    assert e["dynamic"] == pytest.approx(0.0, abs=1e-12)
    assert e["offset"] == pytest.approx(1.5)
    assert e["lve"] == pytest.approx(1.5)


def test_a_motion_error_about_the_same_mean_is_no_offset():
    g = _motion()
    p = g.mean(0) + 0.5 * (g - g.mean(0))           # the same held pose, half the amplitude
    e = so.three_errors(g, p, LIPS)
    assert e["offset"] == pytest.approx(0.0, abs=1e-12)
    assert e["dynamic"] == pytest.approx(e["lve"]) and e["lve"] > 0.1
    # vertices outside the lip set never count
    q = p.copy()
    q[:, 5] += 10.0
    assert so.three_errors(g, q, LIPS) == pytest.approx(e)


def test_mean_pairwise():
    X = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 0.0]])
    assert so.mean_pairwise(X) == pytest.approx((5 + 5 + 0) * 2 / 6)
