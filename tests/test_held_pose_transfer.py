"""benchmarks/held_pose_transfer.py: held poses of a reference half and their transfer."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

# the benchmark scripts import each other by module name from their own folder
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import held_pose_transfer as hp  # noqa: E402
import real_media_check as rm  # noqa: E402

V = 16
LIPS = np.array([12, 13, 14, 15])


def _with_gap(gaps: np.ndarray) -> np.ndarray:
    """(T, V, 3) motion whose inner-lip gap (vertex 13 y − vertex 14 y) is ``gaps``."""
    m = np.zeros((len(gaps), V, 3))
    m[:, 13, 1] = gaps / 2
    m[:, 14, 1] = -gaps / 2
    return m


def test_closed_frames_are_the_smallest_gaps():
    gaps = np.array([5.0, 0.1, 3.0, 0.0, 4.0, 2.0, 6.0, 1.0, 7.0, 8.0])
    sel = hp.closed_frames(_with_gap(gaps), share=0.2)
    assert sel.tolist() == [g <= 0.1 for g in gaps]          # the two smallest of ten


def test_silent_frames_are_far_below_the_loudest():
    db = np.array([-20.0, -30.0, -44.0, -45.0, -60.0])
    assert hp.silent_frames(db, drop=25.0).tolist() == [False, False, False, True, True]


def test_held_pose_needs_enough_frames():
    m = np.arange(5 * V * 3, dtype=float).reshape(5, V, 3)
    few = np.array([True, True, False, False, False])
    assert hp.held_pose(m, few) is None
    sel = np.array([True, False, True, False, True])
    np.testing.assert_allclose(hp.held_pose(m, sel), m[[0, 2, 4]].mean(0))


def test_transfer_moves_the_masked_face_by_the_pose_difference():
    rng = np.random.default_rng(0)
    pred = rng.normal(size=(7, V, 3))
    a, b = rng.normal(size=(V, 3)), rng.normal(size=(V, 3))
    lower = np.zeros(V)
    lower[8:] = 1.0
    lower[7] = 0.5
    out = hp.transferred(pred, a, b, 0.5, lower)
    np.testing.assert_allclose(out[:, :7], pred[:, :7])             # outside the mask: untouched
    np.testing.assert_allclose(out[:, 8:] - pred[:, 8:], np.broadcast_to(0.5 * (a - b)[8:],
                                                                         (7, 8, 3)))
    np.testing.assert_allclose(out[:, 7] - pred[:, 7], np.broadcast_to(0.25 * (a - b)[7], (7, 3)))
    assert hp.transferred(pred, None, b, 1.0, lower) is pred        # no pose, no transfer
    assert hp.transferred(pred, a, None, 1.0, lower) is pred


def test_lip_distance_counts_only_the_lips():
    a, b = np.zeros((V, 3)), np.zeros((V, 3))
    b[0] = [9.0, 0, 0]                      # not a lip vertex
    b[13] = [0, 3.0, 4.0]
    assert hp.lip_distance(a, b, LIPS) == pytest.approx(5.0)


def test_between_clips_is_the_mean_over_pairs_in_mm():
    refs = [np.zeros((4, V, 3)), np.zeros((4, V, 3)), np.zeros((4, V, 3))]
    refs[1][:, 12, 0] = 0.002               # 2 mm
    refs[2][:, 12, 0] = 0.005               # 5 mm
    assert hp.between_clips(refs, LIPS) == pytest.approx((2 + 5 + 3) / 3)


def test_summarise_ranks_the_own_style_among_the_references():
    # two clips, four references each; (LVE, gap change); index 0 = the own style
    # (LVE, gap change, transferred)
    clip_a = {"none": [(1.0, 0.0, True), (2.0, 0.0, False), (3.0, 0.0, True),
                       (0.5, 0.0, True)]}                                  # own rank 2
    clip_b = {"none": [(4.0, 0.2, False), (1.0, 0.0, False), (2.0, 0.0, True),
                       (3.0, 0.0, True)]}                                  # own rank 4
    s = hp.summarise([clip_a, clip_b], quarter=2)["none"]
    assert s["ranks"] == [2, 4]
    assert s["best_quarter"] == 1
    assert s["own_lve_mm"] == pytest.approx(2.5)
    assert s["other_lve_mm"] == pytest.approx((11 / 6 + 2.0) / 2)
    assert s["below"] == pytest.approx(1 - 2.5 / ((11 / 6 + 2.0) / 2))
    assert s["gap_change_closed_mm"] == pytest.approx(0.1)
    assert (s["transferred"], s["pairs"]) == (5, 8)


def test_loudness_db_follows_the_frame_times():
    sr, fps = 16000, 25.0
    x = np.zeros(sr, np.float32)
    x[: sr // 2] = 0.1 * np.sin(2 * np.pi * 200 * np.arange(sr // 2) / sr)   # 0.5 s of tone
    db = rm.loudness_db(x, sr, 25, fps)
    assert db[2] == pytest.approx(10 * np.log10(0.1 ** 2 / 2), abs=0.2)
    assert db[20] < -90                                   # silence
    shifted = rm.loudness_db(x, sr, 25, fps, t0=0.5)      # starts where the tone ends
    assert shifted[5] < -90
    assert rm.loudness_db(x, sr, 40, fps)[-1] == -100.0  # past the samples
    early = rm.loudness_db(x, sr, 4, fps, t0=-0.1)       # frames at −100, −60, −20, +20 ms
    assert early[:3].tolist() == [-100.0] * 3             # windows wholly before sample 0 are
    assert early[3] == pytest.approx(db[2], abs=0.2)     # empty, not the clip's end (x[:-k])


def _old_loudness_r(samples, sr, gap_gt, fps):
    """loudness_r as it was written before loudness_db existed (pinned behaviour)."""
    x, half, env = samples.astype(np.float64), int(0.02 * sr), []
    for t in range(len(gap_gt)):
        c = int(round(t / fps * sr))
        w = x[max(0, c - half): c + half]
        env.append(10 * np.log10(np.mean(w ** 2) + 1e-10) if len(w) else -100.0)
    return float(np.corrcoef(np.asarray(env), gap_gt)[0, 1])


def test_loudness_r_is_the_correlation_of_the_envelope():
    sr, fps = 16000, 25.0
    rng = np.random.default_rng(1)
    x = (rng.normal(size=sr) * np.repeat(rng.uniform(0.01, 1, 25), sr // 25)).astype(np.float32)
    g = rng.normal(size=25)
    speech = rm.Audio(samples=x, sample_rate=sr, source="t")
    assert rm.loudness_r(speech, g, fps) == _old_loudness_r(x, sr, g, fps)


def test_one_person_measures_halves_and_first_halves(monkeypatch):
    class Seq:
        def __init__(self, shift_second: float, shift_all: float) -> None:
            self.num_frames = 10
            self.template = np.zeros((V, 3))
            self.vertices = np.zeros((10, V, 3))
            self.vertices[:, 12, 1] = shift_all
            self.vertices[5:, 12, 1] += shift_second

    seqs = {"a": Seq(0.003, 0.0), "b": Seq(0.001, 0.002)}
    monkeypatch.setattr(hp, "clip_inputs", lambda v: (seqs[v.stem],))
    out = hp.one_person([Path("a.mpg"), Path("b.mpg")], LIPS)
    assert out["clips"] == 2
    assert out["within_mm"] == pytest.approx((3 + 1) / 2)
    assert out["between_mm"] == pytest.approx(2.0)


def test_score_case_rows_oracle_and_gap_change(monkeypatch):
    """score_case with a stand-in for animate: every style gives the same motion, whose
    lips sit 1 mm below the truth's; the references' held poses differ."""
    from types import SimpleNamespace as Obj

    T = 12
    rng = np.random.default_rng(2)
    truth = rng.normal(scale=1e-3, size=(T, V, 3))
    truth[:, 13, 1] += np.linspace(0, 4e-3, T)                  # the mouth opening up
    pred = truth.copy()
    pred[:, LIPS, 1] -= 1e-3

    def fake_animate(speech, styles, lm, on_warning=None):
        return Obj(num_frames=T, vertices=pred.copy(), template=np.zeros((V, 3)), fps=30.0)

    monkeypatch.setattr(hp, "animate", fake_animate)
    sr = 16000
    case = Obj(truth=Obj(vertices=truth, template=np.zeros((V, 3)), fps=30.0),
              speech=Obj(samples=rng.normal(size=sr).astype(np.float32), sample_rate=sr))
    ref_full = Obj(style="own", reference=np.zeros((T, V, 3)))    # held pose at the template
    ref_none = Obj(style="other", reference=np.zeros((2, V, 3)))  # too few frames for a pose
    sets_full = {k: np.ones(T, bool) for k in hp.KINDS}
    sets_none = {k: np.ones(2, bool) for k in hp.KINDS}
    lower = np.ones(V)
    out = hp.score_case(case, [(ref_full, sets_full), (ref_none, sets_none)], None, LIPS, lower)
    assert set(out) == {"none", "oracle", *[f"{k} × {lam:g}" for k in hp.KINDS
                                            for lam in hp.LAMBDAS]}
    lve_none = out["none"][0][0]
    assert lve_none == pytest.approx(1.0)                        # 1 mm everywhere on the lips
    assert out["oracle"][0][0] == pytest.approx(0.0, abs=1e-9)   # the mean offset is all of it
    assert out["oracle"][0][2] and not out["none"][0][2]
    # the second reference has no held pose: untransferred, the same error as without
    assert out["mean × 1"][1] == (pytest.approx(lve_none), 0.0, False)
    # the first: its pose (the template) minus the animation's mean pose, added at full weight,
    # moves the inner-lip gap (vertex 13 − 14) on every frame by that difference's gap
    m = pred.mean(0)
    assert out["mean × 1"][0][2]
    assert out["mean × 1"][0][1] == pytest.approx(-1000 * (m[13, 1] - m[14, 1]))
    assert out["mean × 0.5"][0][1] == pytest.approx(-500 * (m[13, 1] - m[14, 1]))
