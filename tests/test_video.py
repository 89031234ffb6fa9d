"""Video reading: container timestamps, real clips, every bad input."""

from __future__ import annotations

import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.video import (
    VideoReader,
    extract_audio,
    ffmpeg_exe,
    iter_frames,
    probe_video,
    read_video,
)


def ffmpeg(*args: str) -> None:
    subprocess.run([ffmpeg_exe(), "-y", "-nostdin", "-v", "error", *args], check=True)


def write_mp4v(path: Path, frames: list[np.ndarray], fps: float = 25.0) -> Path:
    """RGB uint8 frames -> an mp4v .mp4 through OpenCV (constant rate)."""
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert out.isOpened()
    for f in frames:
        out.write(np.ascontiguousarray(f[:, :, ::-1]))
    out.release()
    return path


def test_talk_1_uses_container_timestamps(real_dir: Path) -> None:
    path = real_dir / "video" / "talk_1.mp4"
    frames, times = read_video(path)
    assert frames.shape == (135, 700, 700, 3) and frames.dtype == np.uint8
    assert times.dtype == np.float64 and times[0] == 0.0
    # 135 frames over ~6.1 s; a nominal-30-fps reader would end at 134/30 = 4.47 s.
    assert times[-1] == pytest.approx(6.0667, abs=2e-3)
    gaps = np.diff(times)
    assert np.all(gaps > 0)
    # irregular: both 1/30 s and 2/30 s steps occur
    assert np.any(np.isclose(gaps, 1 / 30, atol=2e-3)) and np.any(np.isclose(gaps, 2 / 30,
                                                                            atol=2e-3))
    info = probe_video(path)
    assert (info.width, info.height, info.frame_count) == (700, 700, 135)
    assert info.duration_s == pytest.approx(6.1, abs=0.05)


def test_every_real_clip_reads(real_dir: Path) -> None:
    clips = sorted(p for p in (real_dir / "video").iterdir() if p.suffix in (".mp4", ".mpg"))
    assert len(clips) >= 8
    for clip in clips:
        info = probe_video(clip)
        n = 0
        prev = -1.0
        with VideoReader(clip) as reader:
            for t, frame in reader:
                assert t > prev
                assert frame.shape == (info.height, info.width, 3) and frame.dtype == np.uint8
                prev = t
                n += 1
        assert n == info.frame_count, clip.name
        assert reader.warnings == [], clip.name
        assert prev == pytest.approx(info.duration_s - 1 / info.fps, abs=0.05), clip.name


# frame n shown at (n + floor(n / 4)) / 25 s: every 4th frame slot is skipped (variable rate)
VFR_EXPR = "setpts='(N+floor(N/4))/25/TB'"
VFR_TIMES = np.array([(n + n // 4) / 25 for n in range(16)])


@pytest.mark.parametrize("suffix, codec", [
    (".mp4", ["-c:v", "libx264", "-pix_fmt", "yuv420p"]),
    (".mov", ["-c:v", "libx264", "-pix_fmt", "yuv420p"]),
    (".mkv", ["-c:v", "libx264", "-pix_fmt", "yuv420p"]),
    (".webm", ["-c:v", "libvpx", "-b:v", "200k"]),
    (".avi", ["-c:v", "mpeg4"]),
])
def test_variable_rate_containers(tmp_path: Path, suffix: str, codec: list[str]) -> None:
    path = tmp_path / f"vfr{suffix}"
    ffmpeg("-f", "lavfi", "-i", "testsrc=size=64x48:rate=25", "-frames:v", "16",
           "-vf", VFR_EXPR, "-fps_mode", "passthrough", *codec, str(path))
    with VideoReader(path) as r:
        times = np.array([t for t, _ in r])
    np.testing.assert_allclose(times, VFR_TIMES, atol=1.5e-3)
    assert r.warnings == []  # an estimated frame count off by a few frames is no short file
    frames, times = read_video(path)
    assert frames.shape == (16, 48, 64, 3)
    np.testing.assert_allclose(times, VFR_TIMES, atol=1.5e-3)


def test_mpg_and_max_frames(tmp_path: Path) -> None:
    path = tmp_path / "cfr.mpg"
    ffmpeg("-f", "lavfi", "-i", "testsrc=size=64x48:rate=25", "-frames:v", "20",
           "-c:v", "mpeg1video", str(path))
    frames, times = read_video(path)
    assert frames.shape[0] == 20
    np.testing.assert_allclose(times, np.arange(20) / 25, atol=1e-3)
    frames, times = read_video(path, max_frames=5)
    assert frames.shape[0] == 5 and times.shape == (5,)


def test_rotation_metadata_is_applied(tmp_path: Path) -> None:
    src = tmp_path / "src.mp4"
    ffmpeg("-f", "lavfi", "-i", "testsrc=size=64x48:rate=25", "-frames:v", "4",
           "-c:v", "libx264", "-pix_fmt", "yuv420p", str(src))
    rot = tmp_path / "rot.mp4"
    ffmpeg("-display_rotation", "90", "-i", str(src), "-c", "copy", str(rot))
    frames, _ = read_video(rot)
    assert frames.shape[1:] == (64, 48, 3)
    assert (probe_video(rot).width, probe_video(rot).height) == (48, 64)


def test_colour_order_is_rgb(tmp_path: Path) -> None:
    red = np.zeros((48, 64, 3), np.uint8)
    red[..., 0] = 220
    frames, _ = read_video(write_mp4v(tmp_path / "red.mp4", [red] * 3))
    mean = frames[0].reshape(-1, 3).mean(0)
    assert mean[0] > 150 and mean[1] < 60 and mean[2] < 60


def test_one_frame_video_is_accepted(tmp_path: Path) -> None:
    path = write_mp4v(tmp_path / "one.mp4", [np.full((48, 64, 3), 100, np.uint8)])
    frames, times = read_video(path)
    assert frames.shape == (1, 48, 64, 3)
    assert times.tolist() == [0.0]


def _bad(path: Path, problem: str) -> None:
    with pytest.raises(InputError) as e:
        read_video(path)
    assert e.value.path == str(path)
    assert problem in e.value.problem
    assert "\n" not in str(e.value)


def test_missing_empty_folder(tmp_path: Path) -> None:
    _bad(tmp_path / "nope.mp4", "file not found")
    (tmp_path / "empty.mp4").write_bytes(b"")
    _bad(tmp_path / "empty.mp4", "empty file")
    (tmp_path / "dir.mp4").mkdir()
    _bad(tmp_path / "dir.mp4", "is a folder")


def test_non_video_files(tmp_path: Path) -> None:
    text = tmp_path / "text.mp4"
    text.write_text("this is not a video\n" * 20)
    _bad(text, "not a video file")
    wav = tmp_path / "tone.wav"
    ffmpeg("-f", "lavfi", "-i", "sine=d=0.2", str(wav))
    _bad(wav, "audio file without a video stream")
    disguised = tmp_path / "tone.mp4"
    disguised.write_bytes(wav.read_bytes())
    _bad(disguised, "audio file without a video stream")


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_still_image_is_refused(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"still{suffix}"
    cv2.imwrite(str(path), np.full((32, 32, 3), 90, np.uint8))
    _bad(path, "a still image, not a video")
    renamed = tmp_path / "still_named.mp4"  # the content decides, not the suffix
    renamed.write_bytes(path.read_bytes())
    _bad(renamed, "a still image, not a video")
    with pytest.raises(InputError):
        probe_video(path)


def test_truncated_mp4(tmp_path: Path) -> None:
    frames = [np.full((48, 64, 3), 10 * i, np.uint8) for i in range(20)]
    full = write_mp4v(tmp_path / "full.mp4", frames)  # OpenCV puts the index at the end
    data = full.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    _bad(cut, "truncated")
    # index first (faststart), frames cut off: detected after decoding what is there
    fast = tmp_path / "fast.mp4"
    ffmpeg("-i", str(full), "-c", "copy", "-movflags", "+faststart", str(fast))
    data = fast.read_bytes()
    cut2 = tmp_path / "cut2.mp4"
    cut2.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(InputError, match="truncated or damaged: decoded"):
        read_video(cut2)
    # streaming: the frames before the cut come out first, then the error
    got = []
    with pytest.raises(InputError):
        for t, _ in iter_frames(cut2):
            got.append(t)
    assert 0 < len(got) < 20


def _moving(n: int, w: int = 96, h: int = 72) -> list[np.ndarray]:
    """n RGB frames of a bar sweeping across noise (incompressible enough that the coded
    frames spread over the whole file)."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        f = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        f[:, (i * 3) % w] = 255
        out.append(f)
    return out


@pytest.mark.parametrize("suffix, codec", [
    (".avi", ["-c:v", "mpeg4", "-q:v", "2"]),  # the header counts the frames exactly
    (".mkv", ["-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "10"]),  # count = duration x rate
])
def test_stream_cut_short_is_warned(tmp_path: Path, suffix: str, codec: list[str]) -> None:
    # a 3 s file cut in the middle of its stream: the container still declares 75 frames
    src = write_mp4v(tmp_path / "src.mp4", _moving(75))
    full = tmp_path / f"full{suffix}"
    ffmpeg("-i", str(src), *codec, str(full))
    with VideoReader(full) as r:
        assert len(list(r)) == 75 and r.info.frame_count == 75
    assert r.warnings == []  # a whole file: nothing to say
    data = full.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) * 3 // 10])
    with VideoReader(cut) as r:
        n = len(list(r))
    assert r.info.frame_count == 75 and 5 < n < 50
    assert r.warnings == [
        f"the video ends early: only {n} of the 75 frames its container declares could be "
        f"decoded ({n / 25:.2f} of 3.00 s); the file may be truncated or damaged, and only the "
        "decoded part is used"]
    with VideoReader(cut, max_frames=3) as r:  # stopping early on purpose is no warning
        assert len(list(r)) == 3 and r.warnings == []


def test_undecodable_stream(tmp_path: Path) -> None:
    fast = tmp_path / "fast.mp4"
    ffmpeg("-f", "lavfi", "-i", "testsrc=size=64x48:rate=25", "-frames:v", "10",
           "-c:v", "libx264", "-pix_fmt", "yuv420p", "-movflags", "+faststart", str(fast))
    data = bytearray(fast.read_bytes())
    i = data.find(b"mdat")
    size = int.from_bytes(data[i - 4:i], "big")
    data[i + 4:i - 4 + size] = bytes(size - 8)  # keep the index, zero every coded frame
    bad = tmp_path / "zeros.mp4"
    bad.write_bytes(bytes(data))
    _bad(bad, "no decodable video frame")


def test_reader_context_manager(tmp_path: Path) -> None:
    path = write_mp4v(tmp_path / "v.mp4", [np.zeros((16, 16, 3), np.uint8)] * 4)
    with VideoReader(path) as r:
        assert r.info.frame_count == 4
        assert len(list(r)) == 4
    with pytest.raises(ValueError):
        VideoReader(path, max_frames=0)


def test_extract_audio(tmp_path: Path) -> None:
    path = tmp_path / "av.mp4"
    ffmpeg("-f", "lavfi", "-i", "sine=frequency=440:duration=1", "-f", "lavfi", "-i",
           "testsrc=size=64x48:rate=25:duration=1", "-c:v", "libx264", "-pix_fmt", "yuv420p",
           "-c:a", "aac", "-shortest", str(path))
    samples, sr = extract_audio(path, sr=8000)
    assert sr == 8000 and samples.dtype == np.float32 and samples.ndim == 1
    assert abs(samples.size - 8000) < 800
    assert 0.05 < np.abs(samples).max() <= 1.0
    # the frames of the same file still read, audio ignored
    assert read_video(path)[0].shape[0] == 25


def test_extract_audio_errors(tmp_path: Path) -> None:
    silent = write_mp4v(tmp_path / "silent.mp4", [np.zeros((16, 16, 3), np.uint8)] * 3)
    with pytest.raises(InputError, match="no audio stream"):
        extract_audio(silent)
    text = tmp_path / "t.mp4"
    text.write_text("hello")
    with pytest.raises(InputError, match="cannot decode audio"):
        extract_audio(text)
    with pytest.raises(InputError, match="file not found"):
        extract_audio(tmp_path / "missing.wav")


def test_real_clip_audio(real_dir: Path) -> None:
    samples, sr = extract_audio(real_dir / "video" / "grid_bbaf2n.mpg")
    assert sr == 16000 and abs(samples.size / sr - 3.0) < 0.1
