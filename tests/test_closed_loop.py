"""Closed loop through MediaPipe: a seeded synthetic clip → reconstruct_video → the truth.

The issue-3 bars: rotation error ≤ 2° (median) and inner-lip gap r ≥ 0.95 are met and asserted
in ``test_closed_loop_bars_met`` (this test's 2-s, ±15° clip: 0.67°, r = 0.955; the benchmark,
docs/benchmarks/closed_loop.md, 6 × 5 s at ±30°: 1.89°, r = 0.958). The lip motion error bar
(≤ 20 %) is not met (this clip: 44 %; the benchmark: 46 %): ``test_closed_loop_lip_motion_bar``
is a strict expected failure, so meeting it is reported. MediaPipe's lip landmarks miss about
half of the true projected lip motion, and even the exact projection of the true mesh leaves
the fit at 23 % (the neutral-face / expression split; ``test_exact_landmarks_floor``).
``test_closed_loop_runs`` pins what holds beyond the bars, so regressions still show.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from stylespeaker.model.corpus.synthetic_video import (
    CANONICAL_TO_IMAGE,
    head_motion,
    hole_caps,
    paint_lips,
    render_clip,
    render_motion,
    talking_light,
    true_landmarks,
)
from stylespeaker.reconstruction.closed_loop import Truth, compare_reconstruction
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.reconstruct import reconstruct_video

pytestmark = pytest.mark.slow

SEED = 3
BARS = {"lip_motion_error": 0.20, "lip_gap_r": 0.95, "rotation_error_deg": 2.0}
_CACHE: dict[str, Any] = {}


def _run(tmp: Path, device: str) -> dict[str, Any]:
    """One 2 s clip at 360x288 with a moderate (±15°) turn, reconstructed once per session."""
    if "m" not in _CACHE:
        clip = render_clip(tmp / "clip.mp4", SEED, duration_s=2.0, size=(360, 288),
                           max_yaw_deg=15.0, max_pitch_deg=5.0, max_roll_deg=3.0)
        seq, report = reconstruct_video(clip.video, device=device)
        _CACHE["clip"], _CACHE["report"] = clip, report
        _CACHE["m"] = compare_reconstruction(clip.truth(), seq.vertices, seq.template,
                                             seq.pose, seq.valid, landmarks=seq.landmarks)
    return _CACHE


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory, device: str) -> dict[str, Any]:
    return _run(tmp_path_factory.mktemp("closed_loop"), device)


def test_truth_is_deterministic(tmp_path: Path) -> None:
    """The same seed gives the same truth (curves, pose, light)."""
    a = render_clip(tmp_path / "a.mp4", SEED, duration_s=0.5, size=(96, 80))
    b = render_clip(tmp_path / "b.mp4", SEED, duration_s=0.5, size=(96, 80))
    np.testing.assert_array_equal(a.coefficients, b.coefficients)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert a.light == b.light and a.text == b.text
    assert a.video.stat().st_size > 0


def test_hole_caps_geometry() -> None:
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
    from stylespeaker.reconstruction.face_model import astronaut_texture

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
    e = compare_reconstruction(clip.truth(), fit.vertices, fit.template, fit.pose)
    assert e["rotation_error_deg"]["median"] < 0.8
    assert e["lip_gap_r"] > 0.98
    assert e["lip_motion_error_centred"] < 0.15
    assert e["lip_motion_error"] < 0.4
    assert np.median(fit.rmse_px) < 0.25  # the rig reproduces its own projection


def test_closed_loop_bars_met(result: dict[str, Any]) -> None:
    """The issue-3 bars the front end meets: rotation error and inner-lip gap correlation."""
    m = result["m"]
    assert m["rotation_error_deg"]["median"] <= BARS["rotation_error_deg"]
    assert m["lip_gap_r"] >= BARS["lip_gap_r"]


@pytest.mark.xfail(reason="lip motion bar: MediaPipe's lip landmarks miss ~half of the "
                   "rendered mesh's projected lip motion, and the neutral-face / expression "
                   "split costs 23 % even with exact landmarks (benchmark: 46 % error; see "
                   "docs/benchmarks/closed_loop.md)", strict=True)
def test_closed_loop_lip_motion_bar(result: dict[str, Any]) -> None:
    """The issue-3 lip motion bar (not met; strict, so meeting it fails this test)."""
    assert result["m"]["lip_motion_error"] <= BARS["lip_motion_error"]


def _synthetic_truth(T: int = 24) -> tuple[Any, Truth]:
    """A face-model motion (jaw and lips moving) under a head motion, k = 800 px/m."""
    import torch

    fm = load_face_model()
    t = np.arange(T) / 30.0
    c = torch.zeros(T, fm.num_shapes)
    c[:, fm.shape_index("jawOpen")] = torch.from_numpy(0.3 + 0.3 * np.sin(7 * t)).float()
    c[:, fm.shape_index("mouthPucker")] = torch.from_numpy(0.3 + 0.3 * np.cos(5 * t)).float()
    with torch.no_grad():
        verts = fm(c).numpy()
    motion = head_motion(T, 30.0, 1, max_yaw_deg=20.0)
    k = 800.0
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, :3] = k * CANONICAL_TO_IMAGE @ (motion.scale[:, None, None] * motion.rotation)
    pose[:, :3, 3] = [180.0, 144.0, 0.0]
    return fm, Truth(verts, fm.arrays.template.copy(), pose, motion.scale, k)


def test_compare_recovers_offset_and_scale() -> None:
    """The truth itself scores perfectly; a reconstruction in a rotated canonical frame and
    at another metric scale (the front end's conventions) does too once aligned, while the
    raw rotation error and the offset show the known 8° rotation."""
    from scipy.spatial.transform import Rotation

    fm, truth = _synthetic_truth()
    m = compare_reconstruction(truth, truth.vertices, truth.template, truth.pose)
    assert m["rotation_error_deg"]["max"] < 1e-4 and m["rotation_offset_deg"] < 1e-4
    assert m["lip_motion_error"] < 1e-6 and abs(m["lip_gap_r"] - 1.0) < 1e-9
    assert abs(m["scale_ratio"] - 1.0) < 1e-9 and m["lip_motion_rms_mm"] > 1.0
    # the reconstruction's canonical frame: p_true = rot · p_rec; its metres 1.25 × the truth's
    rot = Rotation.from_rotvec(np.radians(8.0) * np.array([0.6, 0.8, 0.0])).as_matrix()
    s = 1.25
    rec_v = s * truth.vertices.astype(np.float64) @ rot
    rec_t = s * truth.template.astype(np.float64) @ rot
    rec_pose = truth.pose.copy()
    rec_pose[:, :3, :3] = truth.pose[:, :3, :3] @ rot / s
    m = compare_reconstruction(truth, rec_v, rec_t, rec_pose)
    assert m["rotation_error_deg"]["max"] < 1e-3
    assert abs(m["rotation_offset_deg"] - 8.0) < 1e-3
    assert abs(m["rotation_error_raw_deg"]["median"] - 8.0) < 1e-3
    assert abs(m["scale_ratio"] - 1.0 / s) < 1e-6
    assert m["lip_motion_error"] < 1e-5 and abs(m["lip_gap_r"] - 1.0) < 1e-9
    assert abs(m["lip_motion_error_metric"] - (s - 1.0)) < 1e-5  # a = 1: 25 % too large
    # a reconstruction whose lips do not move scores 100 % error
    still = np.repeat(rec_v[:1], len(rec_v), 0)
    m = compare_reconstruction(truth, still, rec_t, rec_pose)
    assert m["lip_motion_error_centred"] > 0.99


def _frames(video: Path) -> np.ndarray:
    from stylespeaker.reconstruction.video import VideoReader

    return np.stack([f for _, f in VideoReader(video)]).astype(np.int16)


def _box(vertices: np.ndarray, pose: np.ndarray, idx: np.ndarray) -> tuple[slice, slice]:
    """The image rows / columns the vertices ``idx`` (V, 3) project to under ``pose``."""
    q = vertices[idx] @ pose[:3, :3].T + pose[:3, 3]
    x0, y0 = np.floor(q[:, :2].min(0)).astype(int) - 2
    x1, y1 = np.ceil(q[:, :2].max(0)).astype(int) + 2
    return slice(max(y0, 0), y1), slice(max(x0, 0), x1)


def test_render_motion(tmp_path: Path) -> None:
    """A given motion rendered in the benchmark's scene: seeded, with the true pose, and the
    motion shows: against the same scene rendered still, the jaw opening of the last two
    frames changes the mouth and chin pixels, not the upper face or the background."""
    import torch

    fm = load_face_model()
    c = torch.zeros(4, fm.num_shapes)
    c[2:, fm.shape_index("jawOpen")] = 0.6  # the jaw opens (~12 mm) in the last two frames
    with torch.no_grad():
        moving = fm(c).numpy()
    still = np.repeat(moving[:1], 4, 0)
    video, pose = render_motion(tmp_path / "m.mp4", moving, 5, size=(240, 192), supersample=1)
    frames = _frames(video)
    assert frames.shape == (4, 192, 240, 3) and pose.shape == (4, 4, 4)
    video2, pose2 = render_motion(tmp_path / "s.mp4", still, 5, size=(240, 192), supersample=1)
    np.testing.assert_array_equal(pose, pose2)  # the seed draws the scene, not the motion
    diff = np.abs(frames - _frames(video2)).mean(-1)  # (T, H, W) grey levels
    changed = diff > 16  # well above the H.264 (crf 18) noise of an unchanged region

    def share(t: int, *regions: str) -> float:  # of the pixels where the regions project
        idx = np.concatenate([fm.regions[r] for r in regions])
        return float(changed[t][_box(moving[t], pose[t], idx)].mean())

    mouth = [share(t, "lower_lip", "jaw") for t in range(4)]
    upper = [share(t, "forehead", "eyebrows") for t in range(4)]
    assert min(mouth[2:]) > 0.3  # the mouth and chin change where the jaw opened (~0.5) ...
    assert max(mouth[:2]) < 0.05  # ... and not before
    assert max(upper) < 0.05  # the upper face does not move
    assert diff[:, :24, :24].max() <= 2 and diff[:, :24, -24:].max() <= 2  # background
    with pytest.raises(TypeError, match="unknown scene options"):
        render_motion(tmp_path / "m3.mp4", moving, 5, colour="red")
