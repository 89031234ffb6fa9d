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


def test_pairwise_is_the_mean_distance_over_pairs():
    X = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 0.0]])
    assert so.pairwise(X) == pytest.approx((5 + 5 + 0) * 2 / 6)


def test_held_correction_is_the_pose_the_style_did_not_carry(monkeypatch):
    from types import SimpleNamespace

    tpl = np.zeros((6, 3))
    truth_m = _motion(40) + 0.002                  # the person holds the face 2 mm off
    pred_m = _motion(45, seed=1)                   # the model, longer: cut to the truth's T
    seq = lambda m: SimpleNamespace(vertices=tpl + m, template=tpl, num_frames=len(m))  # noqa: E731
    monkeypatch.setattr(so, "animate", lambda speech, styles, lm, on_warning: seq(pred_m))
    h = so.held_correction(SimpleNamespace(speech=None, truth=seq(truth_m)), None, None)
    np.testing.assert_allclose(h, truth_m.mean(0) - pred_m[:40].mean(0))
