"""benchmarks/real_media_check.py: the statistics-matching baseline and the bar arithmetic."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.model.corpus.pseudo_speakers import region_masks
from stylespeaker.reconstruction.face_model import load_face_model

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "real_media_check.py"
sys.path.insert(0, str(_PATH.parent))
_spec = importlib.util.spec_from_file_location("real_media_check", _PATH)
assert _spec is not None and _spec.loader is not None
rm = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = rm
_spec.loader.exec_module(rm)


@pytest.fixture(scope="module")
def baseline():
    fm = load_face_model()
    b = object.__new__(rm.Baseline)          # no model needed for adapt()
    b.masks = list(region_masks(fm))
    return b, fm


def test_baseline_matches_the_reference_amplitude(baseline):
    b, fm = baseline
    rng = np.random.default_rng(0)
    jaw = fm.arrays.shapes[fm.shape_index("jawOpen")]
    brow = fm.arrays.shapes[fm.shape_index("browInnerUp")]
    t = np.arange(60) / 30.0
    m0 = (np.sin(7 * t)[:, None, None] * jaw + 0.5 * np.sin(3 * t)[:, None, None] * brow
          + 0.01)
    ref = 2.0 * np.sin(5 * t[:45])[:, None, None] * jaw + 0.2 * np.sin(2 * t[:45])[:, None,
                                                                                    None] * brow
    ref = ref + 1e-4 * rng.standard_normal(ref.shape)
    out = b.adapt(m0, ref, rest=False)
    lips = fm.regions["lips"]

    def rms(x, idx, a):
        d = x[:, idx, a] - x[:, idx, a].mean(0)
        return np.sqrt(np.mean(d ** 2))

    for a in range(3):
        if rms(m0, lips, a) > 1e-6:
            assert rms(out, lips, a) == pytest.approx(rms(ref, lips, a), rel=0.05)
    np.testing.assert_allclose(out.mean(0), m0.mean(0), atol=1e-9)   # no rest shift
    rest = b.adapt(m0, ref, rest=True)
    np.testing.assert_allclose(rest.mean(0), ref.mean(0), atol=1e-9)
    np.testing.assert_allclose(rest - rest.mean(0), out - out.mean(0), atol=1e-12)


def test_baseline_factors_are_clipped(baseline):
    b, fm = baseline
    jaw = fm.arrays.shapes[fm.shape_index("jawOpen")]
    m0 = np.sin(np.arange(30) / 3.0)[:, None, None] * jaw
    out = b.adapt(m0, 100.0 * m0, rest=False)
    assert np.abs(out).max() == pytest.approx(4.0 * np.abs(m0 - m0.mean(0)).max()
                                              + np.abs(m0.mean(0)).max(), rel=0.2)


def test_summary_bars():
    rows = [{"own_lve_mm": 1.0, "other_lve_mm": 2.0, "own_rank": r, "references": 12,
             "own_gap_r": 0.5, "loudness_gap_r": 0.1, "mean_style_lve_mm": 1.5,
             "baseline_amplitude_lve_mm": 1.2, "baseline_rest_lve_mm": 1.4}
            for r in (1, 3, 4, 12)]
    s = rm.summary(rows)
    assert s["own_below_other"] == pytest.approx(0.5)
    assert s["best_quarter"] == 2 and s["own_better"] == 4 and s["clips"] == 4
    assert rm.group_of("s1_bbaf2n") == "grid_s1 (seen)" and rm.group_of("talk_1.mp4") == "web"


def test_consistency_counts_reidentified_clips():
    first = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    second = first + np.array([[0.5, 0.0], [0.0, 0.5], [3.5, -3.5]])   # c lands near b
    c = rm.consistency(["a", "b", "c"], first, second)
    assert c["ranks"] == {"a": 1, "b": 1, "c": 3}               # b and a are nearer
    assert c["reidentified"] == 2 and c["clips"] == 3
    assert c["same_clip"] == pytest.approx((0.5 + 0.5 + np.hypot(3.5, 3.5)) / 3)
    assert 0 < c["ratio"] < 1
    same = rm.consistency(["a", "b", "c"], first, first)
    assert same["same_clip"] == 0.0 and same["reidentified"] == 3


def _row(own: float, other: float, rank: int) -> dict:
    return {"own_lve_mm": own, "other_lve_mm": other, "own_rank": rank, "references": 12}


def test_uncertainty_of_a_uniform_set_is_a_point():
    rows = [[_row(0.9, 1.0, 2)] for _ in range(6)]              # every clip 10 % below, quarter
    u = rm.uncertainty(rows, draws=200)
    assert u["margin_interval"] == pytest.approx([0.1, 0.1])
    assert u["p_margin_bar"] == 1.0 and u["p_quarter_bar"] == 1.0
    assert u["quarter_interval"] == pytest.approx([1.0, 1.0]) and u["clusters"] == 6


def test_uncertainty_widens_with_disagreeing_clips_and_is_reproducible():
    rows = [[_row(0.5, 1.0, 1)], [_row(1.5, 1.0, 12)]] * 4     # half help a lot, half hurt
    u = rm.uncertainty(rows, draws=2000, seed=3)
    lo, hi = u["margin_interval"]
    assert lo < 0.0 < hi                                          # pooled margin is 0
    assert 0.2 < u["p_margin_bar"] < 0.8 and 0.3 < u["p_quarter_bar"] < 0.9
    assert rm.uncertainty(rows, draws=2000, seed=3) == u


def test_uncertainty_draws_clusters_whole():
    # a clip's two halves: one helps, one hurts by the same amount; drawn together they cancel
    pair = [_row(0.8, 1.0, 1), _row(1.2, 1.0, 12)]
    u = rm.uncertainty([pair] * 5, draws=300)
    assert u["margin_interval"] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert u["quarter_interval"] == pytest.approx([0.5, 0.5])


def test_spread_leave_one_out_brackets_the_full_ratio():
    rng = np.random.default_rng(0)
    S, mu = rng.normal(size=(8, 4)), rng.normal(size=(20, 4)) * 2
    lo, hi = rm.spread_leave_one_out(S, mu)
    full = rm.pairwise(S) / rm.pairwise(mu)
    assert lo <= full <= hi and lo < hi
    outlier = np.vstack([S, 50 * np.ones(4)])                   # one far reference inflates it
    lo2, hi2 = rm.spread_leave_one_out(outlier, mu)
    assert lo2 == pytest.approx(full) and hi2 > 3 * full       # leaving it out: the rest
