"""Metrics on hand-computed examples (``docs/metrics.md``): LVE (both conventions), FVE, FDD,
FDTW, FFE, exact pooling, units, length handling and bad input. Regions are small explicit
index arrays (nothing assumes V = 468)."""

from __future__ import annotations

import numpy as np
import pytest

from stylespeaker.model import metrics as M

V = 6
LIPS = np.array([0, 1])
UPPER = np.array([4, 5])


def zeros(T: int, nv: int = V) -> np.ndarray:
    return np.zeros((T, nv, 3))


def offset(T: int, d: tuple[float, float, float], nv: int = V) -> np.ndarray:
    m = zeros(T, nv)
    m[:] = d
    return m


def seq(gt: np.ndarray, pred: np.ndarray, units: str = "mm",
        face: np.ndarray | None = None) -> M.SequenceMetrics:
    return M.sequence_metrics(gt, pred, lip=LIPS, upper_face=UPPER, face=face, units=units)


# ─────────────────────────────── constant offset: every metric ───────────────────────────────

def test_constant_offset_of_1mm_gives_1_everywhere() -> None:
    gt = zeros(10)
    pred = offset(10, (0.0006, 0.0008, 0.0), V)       # |d| = 1 mm, in metres
    s = seq(gt, pred, units="m")
    assert s.units == "mm" and s.frames == 10
    assert s.lve_mm == pytest.approx(1.0, rel=1e-6)
    assert s.lve_sq == pytest.approx(1.0, rel=1e-6)
    assert s.fve_mm == pytest.approx(1.0, rel=1e-6)
    assert s.fdtw_mm == pytest.approx(1.0, rel=1e-6)
    # constant motion has no dynamics on either side
    assert s.fdd == pytest.approx(0.0, abs=1e-12)
    # FFE of a pure DC offset: only bin 0 differs, by the offset; channels x, y, z of every
    # vertex → (0.6² + 0.8² + 0²) / 3
    assert s.ffe == pytest.approx(1.0 / 3.0, rel=1e-9)
    p = M.pool([s])
    assert set(p) == set(M.METRIC_KEYS)
    assert p["lve_mm"] == pytest.approx(1.0, rel=1e-6)
    assert p["fdd_abs"] == pytest.approx(0.0, abs=1e-12)


# ───────────────────────────────────────── LVE, FVE ─────────────────────────────────────────

def test_lve_max_over_lips_and_the_two_conventions() -> None:
    gt, pred = zeros(2), zeros(2)
    pred[0, 0, 0], pred[0, 1, 1] = 3.0, 4.0      # frame 0: lip errors 3, 4 → max 4
    pred[1, 0, 2], pred[1, 1, 0] = 1.0, 2.0      # frame 1: 1, 2 → max 2
    pred[:, 3, 0] = 100.0                         # not a lip vertex: ignored by LVE
    np.testing.assert_allclose(M.lip_max_error(gt, pred, LIPS), [4.0, 2.0])
    assert M.lve(gt, pred, LIPS) == pytest.approx(3.0)
    assert M.lve(gt, pred, LIPS, squared=True) == pytest.approx((16 + 4) / 2)
    s = seq(gt, pred)
    assert (s.lve_mm, s.lve_sq) == (pytest.approx(3.0), pytest.approx(10.0))


def test_fve_is_the_mean_over_face_vertices() -> None:
    gt, pred = zeros(1), zeros(1)
    pred[0, 0, 0] = 6.0                           # one vertex off by 6, five exact
    assert M.fve(gt, pred) == pytest.approx(1.0)
    assert M.fve(gt, pred, face=np.array([0, 1])) == pytest.approx(3.0)
    assert M.fve(gt, pred, face=np.array([2, 3])) == pytest.approx(0.0)


def test_lve_pooling_is_exact_over_frames() -> None:
    a = seq(zeros(2), offset(2, (1.0, 0, 0)))     # 2 frames, error 1
    b = seq(zeros(4), offset(4, (0, 4.0, 0)))     # 4 frames, error 4
    p = M.pool([a, b])
    assert p["lve_mm"] == pytest.approx((2 * 1 + 4 * 4) / 6)        # 3, not (1 + 4) / 2
    assert p["lve_sq"] == pytest.approx((2 * 1 + 4 * 16) / 6)
    assert p["fve_mm"] == pytest.approx(3.0)
    assert (a.lve_sum_mm, a.frames, b.lve_sum_mm, b.frames) == (2.0, 2, 16.0, 4)
    # sequence-level metrics average over sequences
    assert p["fdtw_mm"] == pytest.approx((1 + 4) / 2)
    assert p["ffe"] == pytest.approx((1 / 3 + 16 / 3) / 2)


# ─────────────────────────────────────────── units ───────────────────────────────────────────

@pytest.mark.parametrize(("units", "value", "label"),
                         [("m", 0.002, "mm"), ("mm", 2.0, "mm"), ("biwi", 2.0, "biwi")])
def test_units(units: str, value: float, label: str) -> None:
    s = seq(zeros(3), offset(3, (value, 0, 0)), units=units)
    assert s.units == label
    assert s.lve_mm == pytest.approx(2.0)
    assert s.lve_sq == pytest.approx(4.0)
    assert s.ffe == pytest.approx(4.0 / 3.0)
    assert M.unit_scale("m") == (1000.0, "mm")


def test_pool_refuses_mixed_units_and_nothing() -> None:
    a = seq(zeros(2), zeros(2), units="m")
    b = seq(zeros(2), zeros(2), units="biwi")
    with pytest.raises(ValueError, match="units"):
        M.pool([a, b])
    with pytest.raises(ValueError, match="no sequences"):
        M.pool([])


# ──────────────────────────────────────────── FDD ────────────────────────────────────────────

def test_fdd_value_and_sign() -> None:
    still = zeros(4)
    moving = zeros(4)
    moving[:, 4, 0] = [0.0, 0.001, 0.0, 0.001]    # metres; ‖m‖² = [0, 1, 0, 1] mm²
    # std over time of [0, 1, 0, 1] = 0.5, averaged over the 2 upper-face vertices → 0.25
    assert M.upper_face_dynamics(moving * 1000, UPPER) == pytest.approx(0.25)
    gt_moves = seq(moving, still, units="m")
    assert gt_moves.fdd == pytest.approx(0.25)     # GT − prediction > 0: prediction too still
    pred_moves = seq(still, moving, units="m")
    assert pred_moves.fdd == pytest.approx(-0.25)
    p = M.pool([gt_moves, pred_moves])
    assert p["fdd"] == pytest.approx(0.0)
    assert p["fdd_abs"] == pytest.approx(0.25)
    # motion outside the upper face does not count
    lips_move = zeros(4)
    lips_move[:, 0, 1] = [0.0, 1.0, 0.0, 1.0]
    assert M.fdd(lips_move, still, UPPER) == 0.0


def test_fdd_uses_the_squared_norm_not_coordinates() -> None:
    # a vertex circling at constant radius: coordinates vary, ‖m‖² does not → no dynamics
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    m = zeros(16)
    m[:, 4, 0], m[:, 4, 1] = np.cos(t), np.sin(t)
    assert M.upper_face_dynamics(m, UPPER) == pytest.approx(0.0, abs=1e-12)


# ──────────────────────────────────────────── FFE ────────────────────────────────────────────

def test_ffe_of_a_single_frequency() -> None:
    T = 100
    t = np.arange(T)
    for k, expected in ((0, 1.0), (3, 0.25), (19, 0.25), (20, 0.0), (25, 0.0)):
        x = np.ones(T) if k == 0 else np.cos(2 * np.pi * k * t / T)
        gt = zeros(T, 1)
        gt[:, 0, 0] = x
        # one vertex → 3 channels, only x moves
        assert M.ffe(gt, zeros(T, 1)) == pytest.approx(expected / 3, abs=1e-12), k
    X = M.fourier_components(np.ones((T, 2)))
    assert X.shape == (M.FFE_BINS, 2)
    np.testing.assert_allclose(X[0], [1.0, 1.0])                   # DC = mean
    np.testing.assert_allclose(X[1:], 0.0, atol=1e-12)


def test_ffe_zero_pads_short_spectra() -> None:
    x = np.full((10, 1), 2.0)
    X = M.fourier_components(x)
    assert X.shape == (20, 1)                    # 20 bins although T = 10 has only 6
    assert X[0, 0] == pytest.approx(2.0)         # DC = mean
    np.testing.assert_allclose(X[1:], 0.0, atol=1e-12)
    # the padded bins are zero whatever the signal; the existing ones are rfft / T
    y = np.random.default_rng(0).normal(size=(9, 2))
    Y = M.fourier_components(y)
    np.testing.assert_allclose(Y[:5], np.fft.rfft(y, axis=0) / 9)
    assert np.all(Y[5:] == 0)
    # so a DC offset scores the same on a short and a long sequence
    short = seq(zeros(10), offset(10, (1.0, 0, 0)))
    long = seq(zeros(100), offset(100, (1.0, 0, 0)))
    assert short.ffe == pytest.approx(long.ffe) == pytest.approx(1.0 / 3)


def test_ffe_compares_complex_spectra_not_magnitudes() -> None:
    # the metric compares complex spectra: a phase shift of the same sinusoid is an error
    T = 60
    t = np.arange(T)
    a, b = zeros(T, 1), zeros(T, 1)
    a[:, 0, 0] = np.cos(2 * np.pi * 2 * t / T)
    b[:, 0, 0] = -a[:, 0, 0]                      # phase π: |0.5 − (−0.5)|² = 1
    assert M.ffe(a, b) == pytest.approx(1.0 / 3)
    assert M.ffe(a, a) == 0.0


# ──────────────────────────────────────────── DTW ────────────────────────────────────────────

def _dtw_reference(c: np.ndarray) -> tuple[float, int]:
    """Plain O(nm) double loop with the same step set and tie rule."""
    n, m = c.shape
    acc = np.full((n + 1, m + 1), np.inf)
    length = np.zeros((n + 1, m + 1), dtype=int)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            opts = [(acc[i - 1, j - 1], length[i - 1, j - 1]), (acc[i - 1, j], length[i - 1, j]),
                    (acc[i, j - 1], length[i, j - 1])]
            best = min(range(3), key=lambda q: opts[q][0])
            acc[i, j] = c[i - 1, j - 1] + opts[best][0]
            length[i, j] = opts[best][1] + 1
    return float(acc[n, m]), int(length[n, m])


def test_dtw_hand_examples() -> None:
    assert M.dtw(np.array([[1.0, 2.0], [3.0, 1.0]])) == (2.0, 2)     # the diagonal
    assert M.dtw(np.array([[1.0, 2.0, 3.0]])) == (6.0, 3)             # one row: all cells
    assert M.dtw(np.array([[5.0]])) == (5.0, 1)
    # a detour that is cheaper than the diagonal
    c = np.array([[0.0, 0.0, 9.0], [9.0, 9.0, 0.0], [9.0, 9.0, 0.0]])
    assert M.dtw(c) == (0.0, 4)     # (0,0) (0,1) (1,2) (2,2)


@pytest.mark.parametrize(("n", "m"), [(1, 7), (7, 1), (5, 5), (9, 4), (4, 13), (17, 11)])
def test_dtw_matches_the_plain_double_loop(n: int, m: int) -> None:
    rng = np.random.default_rng(n * 100 + m)
    c = rng.random((n, m))
    total, steps = M.dtw(c)
    ref_total, ref_steps = _dtw_reference(c)
    assert total == pytest.approx(ref_total, abs=1e-12) and steps == ref_steps
    q = np.round(c * 3)                            # many ties: the tie rule must agree too
    assert M.dtw(q) == _dtw_reference(q)


def test_fdtw_of_a_time_shift_is_below_the_framewise_error() -> None:
    T, shift = 60, 4
    t = np.arange(T + shift)
    wave = np.sin(2 * np.pi * t / 30.0) * 3.0      # mm
    gt, pred = zeros(T), zeros(T)
    gt[:, :, 1] = wave[shift:, None]
    pred[:, :, 1] = wave[:T, None]                  # the same motion, 4 frames late
    s = seq(gt, pred)
    assert s.fdtw_mm < 0.25 * s.fve_mm
    assert seq(gt, gt).fdtw_mm == 0.0
    assert M.fdtw(gt, pred) == pytest.approx(s.fdtw_mm)


def test_fdtw_equals_fve_for_a_constant_prediction() -> None:
    # the cost does not depend on the predicted frame, so the diagonal (length T) is optimal
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(12, V, 3))
    pred = np.repeat(rng.normal(size=(1, V, 3)), 12, axis=0)
    s = seq(gt, pred)
    assert s.fdtw_mm == pytest.approx(s.fve_mm, rel=1e-6)


def test_frame_cost_matrix_in_blocks_matches_direct(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(2)
    g, p = rng.normal(size=(7, V, 3)), rng.normal(size=(5, V, 3))
    direct = np.linalg.norm(g[:, None] - p[None], axis=-1).mean(-1)
    monkeypatch.setattr(M, "_COST_CHUNK_BYTES", 1)   # one row per block
    np.testing.assert_allclose(M.frame_cost_matrix(g, p), direct, rtol=1e-5)
    face = np.array([1, 3])
    np.testing.assert_allclose(M.frame_cost_matrix(g, p, face),
                               np.linalg.norm(g[:, None, face] - p[None, :, face], axis=-1)
                               .mean(-1), rtol=1e-5)


# ─────────────────────────────────────── lengths, bad input ───────────────────────────────────────

def test_different_lengths_crop_except_fdtw() -> None:
    gt = offset(5, (1.0, 0, 0))
    pred = np.concatenate([zeros(5), offset(3, (50.0, 0, 0))])   # 3 extra, very wrong frames
    s = seq(gt, pred)
    assert (s.frames, s.frames_gt, s.frames_pred) == (5, 5, 8)
    assert s.lve_mm == pytest.approx(1.0) and s.fve_mm == pytest.approx(1.0)
    assert s.ffe == pytest.approx(1.0 / 3)
    assert s.fdtw_mm > 1.0                          # FDTW must visit the extra frames
    g2, p2 = M.crop_to_common(gt, pred)
    assert g2.shape == p2.shape == (5, V, 3)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="vertices"):
        M.lve(zeros(3), zeros(3, V + 1), LIPS)
    with pytest.raises(ValueError, match="non-finite"):
        bad = zeros(3)
        bad[1, 2, 0] = np.nan
        M.fve(zeros(3), bad)
    with pytest.raises(ValueError, match="outside"):
        M.lve(zeros(3), zeros(3), np.array([0, V]))
    with pytest.raises(ValueError, match="region"):
        M.lve(zeros(3), zeros(3), np.array([], dtype=int))
    with pytest.raises(ValueError, match=r"\(T, V, 3\)"):
        M.fve(np.zeros((3, V)), np.zeros((3, V)))
    with pytest.raises(ValueError, match="no frames"):
        M.fve(zeros(0), zeros(0))
    with pytest.raises(ValueError, match="2-D"):
        M.dtw(np.zeros((0, 3)))


def test_to_dict_is_json_ready() -> None:
    import json

    d = seq(zeros(2), offset(2, (1.0, 0, 0))).to_dict()
    assert json.loads(json.dumps(d)) == d
    assert {"frames", "lve_sum_mm", "lve_sq_sum", "fve_sum_mm", "lve_mm", "lve_sq", "fve_mm",
            "fdd", "fdtw_mm", "ffe", "units"} <= set(d)
