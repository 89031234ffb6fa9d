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
