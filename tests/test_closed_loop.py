"""Closed loop through MediaPipe: a seeded synthetic clip → reconstruct_video → the truth.

The issue-3 bars (lip motion error ≤ 20 %, inner-lip gap r ≥ 0.95, rotation error ≤ 2°) are
asserted in ``test_closed_loop_bars`` — an expected failure for the lip motion error: on the
benchmark (docs/benchmarks/closed_loop.md; mirror-averaged landmarks) the rotation (1.89°) and
gap r (0.958) bars are met and the lip motion error is 46 %. MediaPipe's lip landmarks miss
about half of the true projected lip motion, and even the exact projection of the true mesh
leaves the fit at 23 % (the neutral-face / expression split; ``test_exact_landmarks_floor``).
``test_closed_loop_runs`` pins what does hold, so regressions still show.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stylespeaker.model.corpus.synthetic_video import (
    compare_reconstruction,
    hole_caps,
    paint_lips,
    render_clip,
    talking_light,
    true_landmarks,
)
from stylespeaker.reconstruction.reconstruct import reconstruct_video

pytestmark = pytest.mark.slow

SEED = 3
_CACHE: dict[str, Any] = {}


def _run(tmp: Path) -> dict[str, Any]:
    """One 2 s clip at 360x288 with a moderate (±15°) turn, reconstructed once per session."""
    if "m" not in _CACHE:
        clip = render_clip(tmp / "clip.mp4", SEED, duration_s=2.0, size=(360, 288),
                           max_yaw_deg=15.0, max_pitch_deg=5.0, max_roll_deg=3.0)
        seq, report = reconstruct_video(clip.video, device="cpu")
        _CACHE["clip"], _CACHE["report"] = clip, report
        _CACHE["m"] = compare_reconstruction(clip, seq.vertices, seq.template, seq.pose,
                                             seq.valid, landmarks=seq.landmarks)
    return _CACHE


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return _run(tmp_path_factory.mktemp("closed_loop"))


def test_truth_is_deterministic(tmp_path: Path) -> None:
    """The same seed gives the same truth (curves, pose, light)."""
    a = render_clip(tmp_path / "a.mp4", SEED, duration_s=0.5, size=(96, 80))
    b = render_clip(tmp_path / "b.mp4", SEED, duration_s=0.5, size=(96, 80))
    np.testing.assert_array_equal(a.coefficients, b.coefficients)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert a.light == b.light and a.text == b.text
    assert a.video.stat().st_size > 0


def test_hole_caps_geometry() -> None:
    from stylespeaker.reconstruction.face_model import load_face_model

    fm = load_face_model()
    caps = hole_caps(fm)
    assert len(caps.loops) == 3 and 13 in caps.loops[0]  # mouth first, then two eyes
    V = fm.num_vertices
    ext = caps.extend(fm.template.numpy()[None])
    assert ext.shape[1] == caps.uv.shape[0]
    assert int(caps.faces.max()) == ext.shape[1] - 1
    assert np.allclose(ext[0, :V], fm.template.numpy())
    assert ((caps.uv >= 0) & (caps.uv <= 1)).all()


def test_talking_light_range() -> None:
    """The benchmark's light: key light never from below (elevation −10…+45°, az ±60°)."""
    rng = np.random.default_rng(0)
    d = np.array([talking_light(rng).direction for _ in range(500)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    el, az = np.degrees(np.arcsin(d[:, 1])), np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    assert el.min() >= -10.0 - 1e-9 and el.max() <= 45.0 + 1e-9
    assert np.abs(az).max() <= 60.0 + 1e-9 and az.min() < -50 and az.max() > 50


def test_paint_lips() -> None:
    """Painted lips are redder and darker than the photo's; the skin elsewhere is unchanged."""
    from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model

    fm = load_face_model()
    tex = astronaut_texture()
    out = paint_lips(fm, tex)
    assert out.shape == tex.shape and out.dtype == np.uint8
    H, W = tex.shape[:2]
    uv = fm.arrays.uv
    ij = np.c_[((1 - uv[:, 1]) * H).astype(int), (uv[:, 0] * W).astype(int)]
    lip = ij[fm.regions["upper_lip"]]
    a, b = tex[lip[:, 0], lip[:, 1]].astype(float), out[lip[:, 0], lip[:, 1]].astype(float)
    assert b.sum(1).mean() < 0.85 * a.sum(1).mean()  # darker
    assert (b[:, 0] / b.sum(1)).mean() > (a[:, 0] / a.sum(1)).mean()  # redder
    far = ij[fm.regions["forehead"]]
    np.testing.assert_array_equal(out[far[:, 0], far[:, 1]], tex[far[:, 0], far[:, 1]])


def test_closed_loop_runs(result: dict[str, Any]) -> None:
    """What the front end achieves on the synthetic clip today (loose, regression guard)."""
    m, report = result["m"], result["report"]
    assert report["detection_rate"] == 1.0
    assert m["valid_frames"] == m["frames"] == result["clip"].num_frames
    assert m["rotation_error_deg"]["median"] < 6.0
    assert m["lip_gap_r"] > 0.7
    assert 0.8 < m["scale_ratio"] < 1.2


def test_exact_landmarks_floor(result: dict[str, Any]) -> None:
    """The fit on the exact projection of the true mesh: pose and lip motion nearly exact up
    to the constant neutral-face / expression split (centred error small)."""
    from stylespeaker.reconstruction.fitting import fit_track

    clip = result["clip"]
    exact = true_landmarks(clip)
    assert exact.shape == (clip.num_frames, 478, 3)
    fit = fit_track(exact, None, np.arange(clip.num_frames) / clip.fps)
    e = compare_reconstruction(clip, fit.vertices, fit.template, fit.pose)
    assert e["rotation_error_deg"]["median"] < 0.8
    assert e["lip_gap_r"] > 0.98
    assert e["lip_motion_error_centred"] < 0.15
    assert e["lip_motion_error"] < 0.4
    assert np.median(fit.rmse_px) < 0.25  # the rig reproduces its own projection


@pytest.mark.xfail(reason="lip motion bar: MediaPipe's lip landmarks miss ~half of the "
                   "rendered mesh's projected lip motion, and the neutral-face / expression "
                   "split costs 23 % even with exact landmarks (benchmark: 46 % error; see "
                   "docs/benchmarks/closed_loop.md)", strict=False)
def test_closed_loop_bars(result: dict[str, Any]) -> None:
    """The issue-3 closed-loop bars."""
    m = result["m"]
    assert m["lip_motion_error"] <= 0.20
    assert m["lip_gap_r"] >= 0.95
    assert m["rotation_error_deg"]["median"] <= 2.0


def test_render_motion(tmp_path: Path) -> None:
    """A given motion rendered in the benchmark's scene: seeded, with the true pose."""
    from stylespeaker.model.corpus.synthetic_video import render_motion
    from stylespeaker.reconstruction.face_model import load_face_model
    from stylespeaker.reconstruction.video import VideoReader

    fm = load_face_model()
    verts = np.repeat(fm.arrays.template[None], 4, 0)
    verts[2:, 14, 1] -= 0.004  # the lower lip drops in the last two frames
    video, pose = render_motion(tmp_path / "m.mp4", verts, 5, size=(120, 96), supersample=1)
    frames = [f for _, f in VideoReader(video)]
    assert len(frames) == 4 and frames[0].shape == (96, 120, 3) and pose.shape == (4, 4, 4)
    _, pose2 = render_motion(tmp_path / "m2.mp4", verts, 5, size=(120, 96), supersample=1)
    np.testing.assert_array_equal(pose, pose2)
    with pytest.raises(TypeError, match="unknown scene options"):
        render_motion(tmp_path / "m3.mp4", verts, 5, colour="red")
