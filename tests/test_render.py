"""Software renderer and mp4 writer (CPU, fast)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.render import (
    DEFAULT_BACKGROUND,
    Light,
    OrthographicCamera,
    PerspectiveCamera,
    apply_poses,
    frame_camera,
    random_light,
    rasterize,
    render_frames,
    render_mesh_sequence,
    render_sequence,
)
from stylespeaker.reconstruction.video_writer import Mp4Writer, ffmpeg_exe

BG = np.round(np.array(DEFAULT_BACKGROUND) * 255).astype(int)


def sphere(subdiv: int = 2, radius: float = 0.07) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def quad(z: float = 0.0, half: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A square facing +z (CCW seen from the viewer) with uv = (x, y) mapped to [0, 1]."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]],
                 np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    return v, f, uv


def covered(img: np.ndarray | torch.Tensor) -> np.ndarray:
    a = img.numpy() if isinstance(img, torch.Tensor) else img
    return np.abs(a.astype(int) - BG).sum(-1) > 6


def probe(path: Path) -> str:
    """ffmpeg's stream description (stderr of ``ffmpeg -i``)."""
    r = subprocess.run([ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True,
                       text=True)
    return r.stderr


def decode_video(path: Path) -> np.ndarray:
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return np.stack([np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen])


def video_pts(path: Path) -> np.ndarray:
    """Presentation time (s) of every decoded video frame, edit lists applied (showinfo)."""
    r = subprocess.run([ffmpeg_exe(), "-hide_banner", "-i", str(path), "-map", "0:v:0", "-vf",
                        "showinfo", "-f", "null", "-"], capture_output=True, text=True)
    return np.array([float(t) for t in re.findall(r"pts_time:\s*([-\d.]+)", r.stderr)])


def decode_audio(path: Path, rate: int = 16000) -> np.ndarray:
    r = subprocess.run([ffmpeg_exe(), "-v", "error", "-i", str(path), "-map", "0:a:0", "-ac",
                        "1", "-ar", str(rate), "-f", "s16le", "-"], capture_output=True,
                       check=True)
    return np.frombuffer(r.stdout, np.int16).astype(np.float32) / 32768


# ------------------------------------------------------------------------------------ images
def test_shape_dtype_single_batch_and_size():
    v, f = sphere()
    img = render_frames(v, f)
    assert img.shape == (512, 512, 3) and img.dtype == torch.uint8
    batch = render_frames(np.stack([v, v * 0.8]), f, size=(96, 64))
    assert batch.shape == (2, 64, 96, 3) and batch.dtype == torch.uint8
    assert covered(batch[0]).sum() > covered(batch[1]).sum()  # the same camera for both


def test_nearer_triangle_wins_in_any_order():
    far, f, _ = quad(z=0.0)
    near, _, _ = quad(z=0.01, half=0.03)
    verts = np.concatenate([far, near])
    colors = np.array([[1, 0, 0]] * 4 + [[0, 1, 0]] * 4, np.float32)
    flat = Light(ambient=1.0, diffuse=0.0, specular=0.0)
    for faces in (np.concatenate([f, f + 4]), np.concatenate([f + 4, f])):
        for cam in (OrthographicCamera(half_height=0.06), PerspectiveCamera(distance=0.3)):
            img = render_frames(verts, faces, vertex_colors=colors, light=flat, camera=cam,
                                size=64).numpy()
            assert tuple(img[32, 32]) == (0, 255, 0), cam  # centre: the near green square
            assert tuple(img[32, 9]) == (255, 0, 0), cam  # border: only the far red one


def test_z_order_with_fragments():
    # two coplanar-in-xy triangles at different depths: the fragment list names the nearer
    xy = torch.tensor([[[2.0, 2.0], [30.0, 2.0], [2.0, 30.0],
                        [2.0, 2.0], [30.0, 2.0], [2.0, 30.0]]])
    z = torch.tensor([[5.0, 5.0, 5.0, 1.0, 1.0, 1.0]])
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    fr = rasterize(xy, z, faces, 32, 32)
    assert fr.pixel.numel() > 300 and bool((fr.face == 1).all())
    assert len(set(fr.pixel.tolist())) == fr.pixel.numel()  # exactly one fragment per pixel


def test_smooth_shading_varies_and_is_smooth():
    v, f = sphere(3)
    img = render_frames(v, f, size=256).numpy().astype(float)
    mask = covered(img)
    lum = img.mean(-1)
    assert mask.mean() > 0.4
    inner = mask & np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) \
        & np.roll(mask, -1, 1)
    assert lum[inner].max() - lum[inner].min() > 60  # lit side vs shadow side
    # default light is upper right: the upper-right quadrant is brighter than the lower left
    ys, xs = np.nonzero(inner)
    ur = lum[inner][(xs > 128) & (ys < 128)].mean()
    ll = lum[inner][(xs < 128) & (ys > 128)].mean()
    assert ur > ll + 20
    # smooth (per-pixel normals), not faceted: neighbouring pixels differ only a little
    dx = np.abs(np.diff(lum, axis=1))[inner[:, 1:] & inner[:, :-1]]
    assert np.percentile(dx, 99.9) < 6


def test_light_is_configurable_per_frame():
    v, f = sphere()
    lights = [Light(direction=(-1, 0, 0.3)), Light(direction=(1, 0, 0.3)), random_light(3)]
    imgs = render_frames(np.stack([v] * 3), f, light=lights, size=64).numpy().astype(float)
    left, right = imgs[:, 32, 12].mean(-1), imgs[:, 32, 52].mean(-1)
    assert left[0] > right[0] + 40 and right[1] > left[1] + 40
    assert random_light(3) == random_light(3) and random_light(3) != random_light(4)
    red = render_frames(v, f, light=Light(color=(1, 0, 0), specular=0.0), size=64).numpy()
    assert red[32, 32, 0] > 100 and red[32, 32, 1] < 60  # coloured light (ambient stays grey)


def test_textured_colours_in_the_right_place():
    v, f, uv = quad()
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = (255, 0, 0)  # u < 0.5: red
    tex[:, 4:] = (0, 0, 255)  # u > 0.5: blue
    tex[:2, :, 1] = 255  # top rows of the image (v near 1) get green
    flat = Light(ambient=1.0, diffuse=0.0, specular=0.0)
    img = render_frames(v, f, uv=uv, texture=tex, light=flat,
                        camera=OrthographicCamera(half_height=0.05), size=64).numpy()
    assert tuple(img[40, 10]) == (255, 0, 0)  # left half, lower part
    assert tuple(img[40, 54]) == (0, 0, 255)  # right half
    assert tuple(img[3, 10]) == (255, 255, 0) and tuple(img[3, 54]) == (0, 255, 255)  # v up
    lit = render_frames(v, f, uv=uv, texture=tex, size=64).numpy().astype(int)
    assert lit[40, 10, 0] > 100 and lit[40, 10, 2] < 30  # still red when lit


def test_perspective_correct_texture():
    # a quad tilted in depth: its right edge is nearer. The texture's u = 0.5 boundary is at
    # x = 0, which projects to the image centre (col 32); affine (uncorrected) interpolation
    # would put it near the screen-space midpoint of the quad (col ~36)
    v, f, uv = quad()
    v[:, 2] = v[:, 0]  # z = x
    tex = np.zeros((4, 64, 3), np.uint8)
    tex[:, :32] = (255, 0, 0)
    tex[:, 32:] = (0, 0, 255)
    img = render_frames(v, f, uv=uv, texture=tex, light=Light(ambient=1, diffuse=0, specular=0),
                        camera=PerspectiveCamera(distance=0.3), size=64).numpy()
    row = img[32]
    assert tuple(row[30]) == (255, 0, 0) and tuple(row[34]) == (0, 0, 255)


def test_float64_and_float32_agree():
    v, f = sphere()
    a = render_frames(torch.tensor(v, dtype=torch.float32), f, size=128).numpy().astype(int)
    b = render_frames(torch.tensor(v, dtype=torch.float64), f, size=128).numpy().astype(int)
    assert np.abs(a - b).max() <= 3 and (np.abs(a - b) > 1).mean() < 0.01
    _, _, uv = quad()
    vq, fq, _ = quad()
    tex = np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)
    c = render_frames(vq.astype(np.float64), fq, uv=uv, texture=tex, size=64).numpy()
    d = render_frames(vq, fq, uv=uv, texture=tex, size=64).numpy()
    assert np.abs(c.astype(int) - d).max() <= 2


def test_poses_and_framing():
    v, f = sphere()
    cam = OrthographicCamera(half_height=0.2)
    base = covered(render_frames(v, f, camera=cam, size=100))
    shifted = covered(render_frames(v, f, camera=cam, size=100,
                                    poses=(np.eye(3), np.array([0.04, 0.0, 0.0]))))
    # 0.04 m at 50 px / 0.2 m = 10 px to the right
    assert np.nonzero(shifted)[1].mean() - np.nonzero(base)[1].mean() == pytest.approx(10, 0.1)
    # head turn: a 90 degree yaw of an elongated box changes its silhouette width
    box = trimesh.creation.box(extents=(0.15, 0.05, 0.02))
    bv, bf = np.asarray(box.vertices, np.float32), np.asarray(box.faces)
    yaw = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]], np.float32)
    imgs = render_frames(np.stack([bv, bv]), bf, poses=np.stack([np.eye(4), yaw]), camera=cam,
                         size=100)
    widths = [np.ptp(np.nonzero(covered(im))[1]) for im in imgs]
    assert widths[0] > 3 * widths[1]
    assert torch.allclose(apply_poses(torch.tensor(bv)[None], yaw[None])[0, :, 2],
                          -torch.tensor(bv)[:, 0])
    # automatic framing: the whole sequence fits with a margin, for both camera kinds
    seq = np.stack([v, v + np.array([0.05, 0.02, 0.0], np.float32)])
    for kind in ("orthographic", "perspective"):
        cam2 = frame_camera(seq, kind=kind, margin=0.1, size=80)
        m = covered(render_frames(seq, f, camera=cam2, size=80)).any(0)
        assert m.any() and not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


def test_culling_supersampling_and_hidden_vertices():
    v, f, _ = quad()
    back = f[:, ::-1].copy()  # clockwise seen from the viewer
    assert covered(render_frames(v, back, size=32)).sum() > 100  # two-sided by default
    assert covered(render_frames(v, back, size=32, cull_backfaces=True)).sum() == 0
    assert covered(render_frames(v, f, size=32, cull_backfaces=True)).sum() > 100
    vs, fs = sphere()
    ss = render_frames(vs, fs, size=64, supersample=2).numpy().astype(int)
    s1 = render_frames(vs, fs, size=64).numpy().astype(int)
    assert ss.shape == (64, 64, 3) and np.abs(ss - s1).mean() < 3
    nan = v.copy()
    nan[1] = np.nan  # a non-finite vertex hides its triangles instead of corrupting frames
    img = render_frames(np.stack([v, nan]), f, size=32, camera=OrthographicCamera(
        half_height=0.06))
    assert covered(img[0]).sum() > covered(img[1]).sum() > 0


# ------------------------------------------------------------------------------------- video
def test_mp4_streams_and_frame_count(tmp_path):
    v, f = sphere(1)
    T, fps = 12, 25.0
    seq = np.stack([v * (1 + 0.02 * i) for i in range(T)])
    audio = (0.1 * np.sin(np.linspace(0, 200, 16000 * T // 25)).astype(np.float32), 16000)
    calls = []
    out = render_sequence(seq, f, fps, tmp_path / "a.mp4", audio=audio, chunk=5,
                          progress=lambda d, n: calls.append((d, n)))
    assert out == tmp_path / "a.mp4" and out.is_file()
    info = probe(out)
    assert re.search(r"Video: h264.*yuv420p.*512x512", info), info
    assert re.search(r"Audio: aac", info), info
    assert re.search(r"start: 0\.0+,", info), info
    frames = decode_video(out)
    assert frames.shape == (T, 512, 512, 3)
    assert calls == [(5, T), (10, T), (T, T)]
    assert list(tmp_path.iterdir()) == [out]  # no temporary left behind
    # no audio, odd size: padded to even, duck-typed sequence object
    obj = SimpleNamespace(vertices=seq, faces=f, fps=30)
    out2 = render_mesh_sequence(obj, tmp_path / "b.mp4", size=(101, 75))
    info2 = probe(out2)
    assert "102x76" in info2 and "Audio" not in info2
    assert decode_video(out2).shape[0] == T


def test_audio_video_alignment(tmp_path):
    """The mesh appears only at frame k and the audio clicks at k / fps: both must agree."""
    v, f = sphere(1)
    fps, T, k, rate = 25.0, 40, 23, 16000
    seq = np.full((T, *v.shape), np.nan, np.float32)
    seq[k] = v  # invisible (non-finite) everywhere else
    wave = np.zeros(int(T / fps * rate), np.float32)
    c = int(round(k / fps * rate))
    wave[c:c + 16] = 0.9  # 1 ms click
    wav = tmp_path / "click.wav"
    import soundfile as sf

    sf.write(wav, wave, rate)
    for src, name in ((wav, "file.mp4"), ((wave, rate), "array.mp4")):
        out = render_sequence(seq, f, fps, tmp_path / name, audio=src, size=64,
                              camera=OrthographicCamera(half_height=0.1), device="auto")
        frames = decode_video(out)
        assert frames.shape[0] == T
        lit = np.nonzero(covered(frames).sum((1, 2)) > 50)[0]
        assert list(lit) == [k]
        pts = video_pts(out)  # frame i is presented at i / fps, frame 0 at t = 0
        assert pts.shape == (T,) and np.allclose(pts, np.arange(T) / fps, atol=1e-3), pts[:3]
        got = decode_audio(out, rate)
        t_click = np.argmax(np.abs(got)) / rate
        assert abs(t_click - k / fps) < 1 / fps, (t_click, k / fps)
        assert abs(t_click - k / fps) < 0.01  # in practice well under a frame


def test_bad_output_and_bad_audio_raise_and_leave_nothing(tmp_path):
    v, f = sphere(1)
    seq = np.stack([v, v])
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(InputError) as e:
        render_sequence(seq, f, 25, blocker / "out.mp4")
    assert str(blocker / "out.mp4") in str(e.value)

    existing = tmp_path / "exists.mp4"
    existing.write_bytes(b"keep")
    with pytest.raises(InputError, match="exists"):
        render_sequence(seq, f, 25, existing)
    assert existing.read_bytes() == b"keep"
    render_sequence(seq, f, 25, existing, force=True, size=32)
    assert existing.stat().st_size > 100

    missing = tmp_path / "nope.wav"
    with pytest.raises(InputError, match="not found") as e:
        render_sequence(seq, f, 25, tmp_path / "m.mp4", audio=missing)
    assert e.value.path == str(missing)
    junk = tmp_path / "junk.wav"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(InputError, match="cannot decode audio"):
        render_sequence(seq, f, 25, tmp_path / "j.mp4", audio=junk)
    with pytest.raises(InputError):
        render_sequence(seq, f, 25, tmp_path / "n.mp4", audio=(np.full(100, np.nan), 16000))
    with pytest.raises(InputError, match="faces index vertices"):
        render_sequence(seq, f + 1000, 25, tmp_path / "f.mp4")
    with pytest.raises(InputError, match="ffmpeg failed"):
        render_sequence(seq, f, 25, tmp_path / "p.mp4", size=32, preset="no-such-preset")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists.mp4", "file.txt", "junk.wav"]


def test_writer_rejects_bad_frames_and_cleans_up(tmp_path):
    out = tmp_path / "w.mp4"
    with pytest.raises(ValueError), Mp4Writer(out, 30, (32, 32)) as w:
        w.write(np.zeros((32, 32, 3), np.uint8))
        w.write(np.zeros((16, 32, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="no frames"), Mp4Writer(out, 30, (32, 32)):
        pass
    assert list(tmp_path.iterdir()) == []
    with Mp4Writer(out, 29.97, (32, 32)) as w:
        w.write(torch.zeros(3, 32, 32, 3, dtype=torch.uint8))
    assert "29.97 fps" in probe(out)
