"""Fitting and the video → MeshSequence front end (reconstruction/fitting.py, reconstruct.py).

The closed loop here needs no MediaPipe: known template + rig coefficients are projected
through known poses (the documented scaled-orthographic camera) into fake landmarks.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.fitting import (
    CANONICAL_TO_IMAGE,
    FitOptions,
    fit_track,
    interpolate_poses,
    resample_plan,
    rotation_angle_deg,
)
from stylespeaker.reconstruction.mesh_sequence import load_mesh_sequence
from stylespeaker.reconstruction.reconstruct import (
    reconstruct_to_file,
    reconstruct_video,
    write_report,
)

SCALE = 1500.0  # px per metre: inter-ocular ~95 px


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


def synth(T: int = 90, seed: int = 0, noise: float = 0.3, deg: float = 25.0,
          identity: bool = False) -> dict:
    """Fake landmarks of a known face: smooth lip curves, head turns up to ``deg``, irregular
    times (mostly 1/30 s, some 2/30 s), Gaussian pixel noise."""
    fm64 = load_face_model(dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    tmpl = fm64.neutral(fm64.sample_identity(1, g)[0]) if identity else fm64.template
    times = np.concatenate([[0.0], np.cumsum(rng.choice([1 / 30, 2 / 30], T - 1,
                                                        p=[0.8, 0.2]))])
    C = np.zeros((T, fm64.num_shapes))
    for name, f, ph in [("jawOpen", 3.1, 0.0), ("mouthFunnel", 1.7, 1.0),
                        ("mouthSmileLeft", 0.9, 2.0), ("mouthSmileRight", 0.9, 2.2),
                        ("browInnerUp", 0.5, 0.3), ("mouthPucker", 2.3, 0.5)]:
        C[:, fm64.shape_index(name)] = np.clip(0.8 * np.sin(2 * np.pi * f * times + ph), 0, 1)
    r = np.deg2rad(deg)
    aa = np.stack([r * np.sin(2 * np.pi * 0.4 * times), r * np.sin(2 * np.pi * 0.23 * times + 1),
                   0.5 * r * np.sin(2 * np.pi * 0.3 * times + 2)], -1)
    R = CANONICAL_TO_IMAGE @ axis_angle_to_rotation_matrix(torch.from_numpy(aa)).numpy()
    t = np.stack([180 + 10 * np.sin(times), 144 + 5 * np.cos(times), 0 * times], -1)
    verts = (tmpl + torch.einsum("tk,kvc->tvc", torch.from_numpy(C), fm64.shapes)).numpy()
    img = SCALE * np.einsum("tij,tvj->tvi", R, verts) + t[:, None]
    lm = np.concatenate([img, img[:, 468 - 10:468]], 1) + rng.normal(0, noise, (T, 478, 3))
    return {"lm": lm.astype(np.float32), "times": times, "C": C, "R": R, "t": t,
            "verts": verts, "tmpl": tmpl.numpy()}


def lip_motion_error(fm, d: dict, fit) -> float:
    """RMS error of the lip motion (vertices − template) relative to the true motion's RMS."""
    lips = fm.regions["lips"]
    true = d["verts"][:, lips] - d["tmpl"][lips]
    got = fit.vertices[:, lips] - fit.template[lips]
    return float(np.sqrt(((true - got) ** 2).mean()) / np.sqrt((true**2).mean()))


def test_device_names_like_every_command(fm, device):
    """``device="auto"`` (and the test run's --device) is resolved like everywhere else, the
    same fit as on the CPU; an unknown name is the one-line --device error."""
    d = synth()
    cpu = fit_track(d["lm"], None, d["times"], fm)
    for name in ("auto", device):
        got = fit_track(d["lm"], None, d["times"], fm, device=name)
        np.testing.assert_allclose(got.vertices, cpu.vertices, atol=1e-4)
    with pytest.raises(InputError, match="--device"):
        fit_track(d["lm"], None, d["times"], fm, device="tpu")


def test_closed_loop_pose_scale_lips(fm):
    d = synth()
    fit = fit_track(d["lm"], None, d["times"], fm)
    err = rotation_angle_deg(torch.from_numpy(fit.rotation), torch.from_numpy(d["R"])).numpy()
    assert err.max() < 1.0
    assert fit.scale == pytest.approx(SCALE, rel=0.01)
    assert np.abs(fit.translation[:, :2] - d["t"][:, :2]).max() < 1.5
    assert lip_motion_error(fm, d, fit) < 0.2
    # the vertical inner-lip gap (the closed-loop benchmark's measure): the fit works in the
    # image's x, y (z weighted 0.01), so the depth part of |v13 - v14| is the least certain
    gap = fit.vertices[:, 13, 1] - fit.vertices[:, 14, 1]
    gap_true = d["verts"][:, 13, 1] - d["verts"][:, 14, 1]
    assert np.corrcoef(gap, gap_true)[0, 1] > 0.99
    jaw = fm.shape_index("jawOpen")
    assert np.abs(fit.coefficients[:, jaw] - d["C"][:, jaw]).mean() < 0.05
    assert np.median(fit.rmse_px) < 1.0  # noise 0.3 px per coordinate
    # the pose matrix is the documented camera: s R p + t reproduces the landmarks
    rig = fit.template + np.einsum("tk,kvc->tvc", fit.coefficients, fm.shapes.numpy())
    proj = np.einsum("tij,tvj->tvi", fit.pose[:, :3, :3], rig) + fit.pose[:, None, :3, 3]
    rmse = np.sqrt(((proj[..., :2] - d["lm"][:, :468, :2]) ** 2).sum(-1).mean(-1))
    np.testing.assert_allclose(rmse, fit.rmse_px, atol=1e-3)
    assert np.allclose(fit.pose[:, 3], [0, 0, 0, 1])


def test_closed_loop_other_identity(fm):
    """A speaker unlike the template: the pose is known up to the template's own (fixed)
    orientation, so the frame-to-frame rotation must still be exact."""
    d = synth(identity=True, seed=1)
    fit = fit_track(d["lm"], None, d["times"], fm)
    def relative(R: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(R[1:] @ R[:1].transpose(0, 2, 1))

    rel = rotation_angle_deg(relative(fit.rotation), relative(d["R"]))
    assert float(rel.max()) < 1.0
    assert lip_motion_error(fm, d, fit) < 0.25


def test_smoothing_reduces_jitter(fm):
    """The smoothness term acts on the rig's mesh motion (what it penalises). With the
    default ridge (0.05) the coefficients are already regularised (their jitter is 0.034
    without smoothing vs 0.089 at ridge 1e-3), so the smoothing's own effect is measured on
    the lip vertices; on these kinked curves (clipped sines) it costs a little accuracy."""
    d = synth(noise=0.6, seed=2)
    lips = fm.regions["lips"]
    raw = fit_track(d["lm"], None, d["times"], fm, FitOptions(smooth_hz=None))
    smooth = fit_track(d["lm"], None, d["times"], fm)
    jitter = [float(np.abs(np.diff(f.vertices[:, lips], 2, axis=0)).mean()) for f in (raw, smooth)]
    assert jitter[1] < 0.9 * jitter[0]
    # the smoothed curve is not much worse against the truth
    err = [float(np.abs(f.coefficients - d["C"]).mean()) for f in (raw, smooth)]
    assert err[1] <= 1.1 * err[0]
    # with the old weak ridge, smoothing also reduces the coefficients' own jitter
    weak = [fit_track(d["lm"], None, d["times"], fm, FitOptions(ridge=1e-3, smooth_hz=h))
            for h in (None, 10.0)]
    jc = [float(np.abs(np.diff(f.coefficients, 2, axis=0)).mean()) for f in weak]
    assert jc[1] < 0.8 * jc[0]


def test_vertex_groups_match_one_metric(fm):
    """The lips' own data metric (``lip_axis_weights``): two groups with the same weights give
    the single-metric fit; dropping the lips' z changes the fit only a little here (exact
    landmarks: their z agrees with x, y)."""
    d = synth(T=40, noise=0.3)
    one = fit_track(d["lm"], None, d["times"], fm, FitOptions(lip_axis_weights=(1.0, 1.0, 1.0)))
    two = fit_track(d["lm"], None, d["times"], fm,
                    FitOptions(lip_axis_weights=(1.0, 1.0, 1.0 + 1e-9)))
    np.testing.assert_allclose(two.coefficients, one.coefficients, atol=1e-5)
    np.testing.assert_allclose(two.template, one.template, atol=1e-7)
    no_z = fit_track(d["lm"], None, d["times"], fm)
    assert FitOptions().lip_axis_weights == (1.0, 1.0, 0.0)
    assert np.abs(no_z.vertices - one.vertices).max() < 1e-3  # < 1 mm
    assert lip_motion_error(fm, d, no_z) < 0.25


def test_coefficients_bounded_and_residual_flag(fm):
    d = synth(T=40, noise=0.3)
    fit = fit_track(d["lm"], None, d["times"], fm)
    assert fit.residual is None
    assert fit.coefficients.min() >= 0.0 and fit.coefficients.max() <= 1.0
    # rest-face rule: every shape at its lower bound in at least one frame
    assert np.allclose(fit.coefficients.min(0), 0.0, atol=1e-6)
    with_res = fit_track(d["lm"], None, d["times"], fm, FitOptions(residual=True))
    assert with_res.residual is not None
    np.testing.assert_allclose(with_res.rmse_px, fit.rmse_px)  # RMSE never includes residual
    assert np.abs(with_res.residual).max() < 0.003  # small: metres


def test_invalid_frames_and_single_frame(fm):
    d = synth(T=30)
    valid = np.ones(30, bool)
    valid[10:14] = False
    d["lm"][10:14] = d["lm"][9]  # what the landmark stage's interpolation would look like
    fit = fit_track(d["lm"], valid, d["times"], fm)
    assert np.isfinite(fit.vertices).all()
    with pytest.raises(ValueError, match="single frame"):
        fit_track(d["lm"][:1], None, d["times"][:1], fm)


def test_resample_plan_irregular_times():
    times = np.array([0.0, 1 / 30, 3 / 30, 4 / 30, 6 / 30, 0.25])
    i0, i1, w = resample_plan(times, 30.0)
    assert len(i0) == int(np.floor(0.25 * 30 + 1e-9)) + 1 == 8
    u = np.arange(8) / 30
    np.testing.assert_allclose((1 - w) * times[i0] + w * times[i1], u, atol=1e-12)
    assert w[0] == 0 and w[1] == 0 and w[3] == 0  # coincident samples use one frame
    assert i0[2] == 1 and i1[2] == 2 and w[2] == pytest.approx(0.5)
    # linear motion in time is reproduced exactly
    x = 3.0 * times + 1.0
    np.testing.assert_allclose((1 - w) * x[i0] + w * x[i1], 3.0 * u + 1.0, atol=1e-12)


def test_interpolate_poses_slerp():
    ang = np.deg2rad([[0, 0, 0], [0, 40, 0]])
    R = axis_angle_to_rotation_matrix(torch.from_numpy(ang)).numpy()
    P = np.zeros((2, 4, 4))
    P[:, :3, :3] = 800.0 * R
    P[:, :3, 3] = [[0, 0, 0], [10, 20, 0]]
    P[:, 3, 3] = 1
    out = interpolate_poses(P, np.array([0, 0, 1]), np.array([1, 1, 1]),
                            np.array([0.5, 0.25, 0.0]))
    Rm = torch.from_numpy(out[:, :3, :3].astype(np.float64) / 800.0)
    assert torch.allclose(Rm @ Rm.transpose(1, 2), torch.eye(3, dtype=torch.float64),
                          atol=1e-5)
    angle = rotation_angle_deg(Rm).numpy()
    np.testing.assert_allclose(angle, [20.0, 10.0, 40.0], atol=1e-3)
    np.testing.assert_allclose(out[0, :3, 3], [5, 10, 0], atol=1e-5)
    np.testing.assert_array_equal(out[2], P[1].astype(np.float32))


# ------------------------------------------------------------------------------ bad input

def test_bad_inputs_pass_through_as_input_error(tmp_path, device):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video at all\n" * 20)
    for p in (empty, text, tmp_path / "missing.mp4"):
        with pytest.raises(InputError):
            reconstruct_video(p, device=device)
        out = tmp_path / f"{p.stem}.npz"
        with pytest.raises(InputError):
            reconstruct_to_file(p, out, report_path=tmp_path / f"{p.stem}.json", device=device)
        assert not out.exists() and not (tmp_path / f"{p.stem}.json").exists()
    with pytest.raises(InputError, match="--fps"):
        reconstruct_video(text, fps=0.0)
    with pytest.raises(InputError, match="--device"):
        reconstruct_video(text, device="tpu")


def _one_frame_video(path) -> None:
    import skimage.data

    face = cv2.resize(np.ascontiguousarray(skimage.data.astronaut()[20:240, 115:335]),
                      (200, 200), interpolation=cv2.INTER_AREA)
    frame = np.full((288, 360, 3), 128, np.uint8)
    frame[44:244, 80:280] = face
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (360, 288))
    w.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    w.release()


def _face_video(path, n: int, fourcc: str = "MJPG") -> None:
    """n frames at 25 fps of the astronaut's face drifting over noise (so that every coded
    frame takes about the same share of the file)."""
    import skimage.data

    face = cv2.resize(np.ascontiguousarray(skimage.data.astronaut()[20:240, 115:335]),
                      (200, 200), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(0)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25.0, (360, 288))
    for i in range(n):
        frame = rng.integers(0, 255, (288, 360, 3), dtype=np.uint8)
        x = 70 + i % 20
        frame[44:244, x:x + 200] = face
        w.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    w.release()


def test_video_cut_short_is_warned(tmp_path, device):
    from typer.testing import CliRunner

    from stylespeaker.cli.main import app

    full = tmp_path / "full.avi"  # avi: the header declares 75 frames (3 s)
    _face_video(full, 75)
    data = full.read_bytes()
    cut = tmp_path / "cut.avi"  # cut in the middle of the stream: 20 of 75 frames decode
    cut.write_bytes(data[: len(data) * 27 // 100])
    seq, report = reconstruct_to_file(cut, tmp_path / "cut.npz", report_path=tmp_path / "c.json",
                                      device=device)
    n = report["source_frames"]
    assert 10 < n < 30 and report["detection_rate"] == 1.0
    note = (f"the video ends early: only {n} of the 75 frames its container declares could be "
            f"decoded ({n / 25:.2f} of 3.00 s); the file may be truncated or damaged, and only "
            "the decoded part is used")
    assert report["warnings"] == [note]
    assert json.loads((tmp_path / "c.json").read_text())["warnings"] == [note]
    r = CliRunner().invoke(app, ["reconstruct", str(cut), "-o", str(tmp_path / "cli.npz")])
    assert r.exit_code == 0, r.output
    assert r.stderr.splitlines() == [f"warning: {note}"]
    # the whole file: nothing to warn about
    _, report = reconstruct_video(full, device=device, fps=25.0)
    assert report["source_frames"] == 75 and report["warnings"] == []


def test_two_faces_side_by_side_reconstruct(tmp_path, device):
    import skimage.data

    # two people side by side in a wide frame, each face under 1/10 of its width
    photo = cv2.resize(skimage.data.astronaut(), (480, 480), interpolation=cv2.INTER_AREA)
    path = tmp_path / "pair.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (960, 480))
    for _ in range(6):
        w.write(cv2.cvtColor(np.hstack([photo, photo]), cv2.COLOR_RGB2BGR))
    w.release()
    seq, report = reconstruct_video(path, device=device)
    assert report["n_faces"] == 2 and report["detection_rate"] == 1.0
    assert report["warnings"][0].startswith("several faces seen (up to 2 in a frame)")
    assert "the face is small in the frame" in report["warnings"][1]
    assert (seq.landmarks[..., 0].mean(1) > 480).all()  # the more central face throughout
    assert report["reprojection_rmse_px"]["median"] < 1.5


def test_single_frame_video_is_refused(tmp_path, device):
    video = tmp_path / "one.mp4"
    _one_frame_video(video)
    out = tmp_path / "one.npz"
    with pytest.raises(InputError, match="a single frame: cannot estimate a neutral face"):
        reconstruct_to_file(video, out, device=device)
    assert not out.exists()


def test_existing_output_refused_before_work(tmp_path):
    out = tmp_path / "x.npz"
    out.write_bytes(b"keep")
    with pytest.raises(InputError, match="exists"):
        reconstruct_to_file(tmp_path / "missing.mp4", out)
    assert out.read_bytes() == b"keep"


# ------------------------------------------------------------------------------ real clips

@pytest.mark.real
def test_talk_1_reconstructs(real_dir, tmp_path, device):
    clip = real_dir / "video" / "talk_1.mp4"
    calls: list[str] = []
    seq, report = reconstruct_to_file(clip, tmp_path / "t.npz", report_path=tmp_path / "t.json",
                                      device=device, progress=lambda s, d, n: calls.append(s))
    assert report["source_frames"] == 135
    assert report["duration_s"] == pytest.approx(6.1, abs=0.05)
    assert seq.fps == 30.0 and seq.num_frames == report["frames"] == 183
    assert seq.num_frames / seq.fps == pytest.approx(6.1, abs=0.05)
    assert report["detection_rate"] == 1.0 and report["n_faces"] == 1
    rm = report["reprojection_rmse_px"]
    assert 0 < rm["median"] < 2.5 and rm["median_at_360x288"] < 1.5
    assert len(rm["per_frame"]) == len(rm["times_s"]) == 135
    assert {"landmarks", "fit", "resample"} <= set(calls)
    assert set(report["timings_s"]) == {"decode", "landmarks", "fit", "resample", "total"}
    loaded = load_mesh_sequence(tmp_path / "t.npz")
    assert loaded.vertices.shape == (183, 468, 3) and loaded.landmarks.shape == (183, 478, 3)
    assert loaded.pose.shape == (183, 4, 4) and loaded.coefficients.shape[0] == 183
    assert loaded.valid.all() and loaded.meta["face_model"] == report["face_model"]
    assert json.loads((tmp_path / "t.json").read_text())["frames"] == 183
    with pytest.raises(InputError, match="exists"):
        write_report(report, tmp_path / "t.json")
    # the inner lips open and close (13 = upper, 14 = lower inner lip centre)
    gap = np.linalg.norm(seq.vertices[:, 13] - seq.vertices[:, 14], axis=-1)
    assert gap.max() - gap.min() > 0.003


@pytest.mark.real
@pytest.mark.slow
def test_every_real_clip_reconstructs(real_dir, device):
    from stylespeaker.reconstruction.landmarks import FaceLandmarker

    clips = sorted(p for p in (real_dir / "video").iterdir() if p.suffix in (".mpg", ".mp4"))
    with FaceLandmarker() as lmk:
        for clip in clips:
            seq, report = reconstruct_video(clip, device=device, landmarker=lmk)
            assert report["detection_rate"] == 1.0, clip.name
            assert report["reprojection_rmse_px"]["median_at_360x288"] <= 1.5, clip.name
            assert seq.num_frames == int(np.floor((report["duration_s"]
                                                   - 1 / report["source_fps"]) * 30 + 1e-9)) + 1
