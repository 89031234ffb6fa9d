"""Video and audio reading with frame times taken from the container's timestamps.

Decoding goes through OpenCV's FFmpeg backend (in-process, ~0.2 ms per 360x288 frame here).
Frame times are each frame's presentation timestamp (``CAP_PROP_POS_MSEC`` after ``read``),
never ``index / nominal fps``: ``talk_1.mp4`` declares 30 fps (r_frame_rate) but holds 135
frames with irregular 33/67 ms gaps over 6.1 s, which a nominal-rate reader squeezes to 4.5 s.
Measured: these timestamps equal FFmpeg's ``showinfo`` pts (minus the first one) on every clip in
``../shared/data/real/video`` and on variable-rate mp4, mov, mkv, webm (VP8/VP9) and mpg files.

Time origin: ``times[0] == 0`` is the first decoded video frame. A container whose video starts
later (``talk_1.mp4``: first pts 0.033 s) therefore has its times shifted by that offset relative
to the audio track; :func:`extract_audio` starts at the container's time 0.

Decisions for unusual input (each bad case raises :class:`InputError`, one line):
- missing, empty, a folder, text or any non-video data, an audio-only file: refused;
- a still image (png, jpg, bmp, tiff, webp): refused as ``a still image, not a video``;
- an mp4/mov whose index is cut off: refused; one whose frames stop before the count its index
  declares (truncated after a ``faststart`` index): refused at the end of decoding;
- a stream that opens but yields no frame (undecodable or unsupported codec): refused;
- a stream whose frames stop well before the frame count / duration its container declares
  (avi, mkv, webm cut short in the middle): accepted with a warning in
  :attr:`VideoReader.warnings` (``the video ends early: ...``), since the frames that did
  decode are sound. A cut-off mpg is not seen: its "declared" length is itself estimated
  from the file's size;
- a one-frame video: accepted (``times == [0.0]``); the front end decides whether it suffices;
- rotation metadata (phone videos) is applied, as FFmpeg does, so frames are upright.
Audio tracks are ignored by the frame readers.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

# OpenCV prints FFmpeg's own log lines ("moov atom not found") on stderr, which would break the
# one-line error contract; quiet them unless the user asked for a level. Read by OpenCV when its
# FFmpeg backend starts, so this must precede the first VideoCapture.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from stylespeaker.common.errors import InputError  # noqa: E402
from stylespeaker.common.media import VIDEO_SUFFIXES  # noqa: E402

__all__ = [
    "VIDEO_SUFFIXES",
    "VideoInfo",
    "VideoReader",
    "extract_audio",
    "ffmpeg_exe",
    "iter_frames",
    "probe_video",
    "read_video",
]

# Magic numbers of still images; FFmpeg would happily decode them as a one-frame "video".
_IMAGE_MAGIC: tuple[tuple[int, bytes, str], ...] = (
    (0, b"\x89PNG\r\n\x1a\n", "png"),
    (0, b"\xff\xd8\xff", "jpeg"),
    (0, b"BM", "bmp"),
    (0, b"II*\x00", "tiff"),
    (0, b"MM\x00*", "tiff"),
)
_CV_LOG_ERROR = 2  # cv::utils::logging::LOG_LEVEL_ERROR
_ISO_BMFF_BOXES = (b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip")


@dataclass(frozen=True)
class VideoInfo:
    """What the container declares about its first video stream (nothing is decoded).

    Attributes:
        path: the file.
        width, height: frame size in pixels after applying rotation metadata.
        fps: the nominal rate OpenCV reports (FFmpeg's average frame rate; ``talk_1.mp4``: 22.13,
            while its r_frame_rate is 30). Informative only: use the decoded times.
        frame_count: frames declared by the index (mp4, mov, avi: exact) or estimated from
            duration x rate (mpg, mkv, webm: may be off by a few frames); 0 if unknown.
        duration_s: ``frame_count / fps`` in seconds, 0.0 if unknown.
        codec: the stream's FourCC as text (e.g. ``"h264"``, ``"FMP4"``, ``"PIM1"``).
    """

    path: str
    width: int
    height: int
    fps: float
    frame_count: int
    duration_s: float
    codec: str


def _sniff(path: Path) -> bytes:
    """Check that ``path`` is a non-empty regular file and return its first 16 bytes."""
    if not path.exists():
        raise InputError(path, "file not found")
    if path.is_dir():
        raise InputError(path, "is a folder, not a video file")
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    if not head:
        raise InputError(path, "empty file")
    return head


def _is_iso_bmff(head: bytes) -> bool:
    return head[4:8] in _ISO_BMFF_BOXES


def _refuse_unopenable(path: Path, head: bytes) -> InputError:
    """The most helpful error for a file FFmpeg could not open as a video."""
    if head[:4] == b"RIFF" and head[8:12] == b"WAVE":
        return InputError(path, "an audio file without a video stream")
    if head[:4] in (b"fLaC", b"ID3\x03", b"ID3\x04") or head[:2] in (b"\xff\xfb", b"\xff\xf3"):
        return InputError(path, "an audio file without a video stream")
    if _is_iso_bmff(head):
        return InputError(path, "damaged or truncated video (its index cannot be read)")
    return InputError(path, "not a video file (unknown format, no video stream or damaged)")


def _still_image_kind(head: bytes) -> str | None:
    for off, magic, kind in _IMAGE_MAGIC:
        if head[off:off + len(magic)] == magic:
            return kind
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    return None


def _open(path: Path) -> tuple[cv2.VideoCapture, bytes]:
    """Open ``path`` with the FFmpeg backend, refusing non-videos with an InputError."""
    head = _sniff(path)
    if _still_image_kind(head) is not None:
        raise InputError(path, "a still image, not a video")
    # Force FFmpeg: the default backend list includes CAP_IMAGES, which reads image sequences.
    # OpenCV logs a WARN line when FFmpeg fails to open; silence it for the duration of open.
    level = cv2.getLogLevel()
    cv2.setLogLevel(_CV_LOG_ERROR)
    try:
        cap = cv2.VideoCapture(os.fspath(path), cv2.CAP_FFMPEG)
    finally:
        cv2.setLogLevel(level)
    if not cap.isOpened():
        cap.release()
        raise _refuse_unopenable(path, head)
    # Apply rotation metadata like FFmpeg does (off by default in OpenCV's FFmpeg backend).
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
    return cap, head


def _info(path: Path, cap: cv2.VideoCapture) -> VideoInfo:
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    fps = fps if np.isfinite(fps) and fps > 0 else 0.0
    count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    count = int(count) if np.isfinite(count) and 0 < count < 2**31 else 0
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
    codec = fourcc.to_bytes(4, "little").decode("latin-1").strip("\x00 ") if fourcc > 0 else ""
    return VideoInfo(
        path=os.fspath(path),
        width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        fps=fps,
        frame_count=count,
        duration_s=count / fps if fps > 0 else 0.0,
        codec=codec,
    )


def probe_video(path: str | os.PathLike[str]) -> VideoInfo:
    """Describe a video without decoding it (a few ms).

    Raises:
        InputError: missing, empty, still image, or not a readable video.
    """
    p = Path(path)
    cap, _ = _open(p)
    try:
        return _info(p, cap)
    finally:
        cap.release()


def _ends_early(info: VideoInfo, n: int, decoded_s: float, step: float) -> str | None:
    """A warning when a stream's decoded frames stop well short of what its container declares.

    Both must fall short by more than the slack of the mp4 check (2 frames or 2 %): the frame
    count (exact in avi, duration x rate in mkv/webm) and the time span, so a variable-rate
    file whose estimated count is off, or a duration off by a frame or two, is not warned
    about.

    Args:
        info: the container's declaration.
        n: frames decoded.
        decoded_s: time span of the decoded frames (last frame time + one nominal period), s.
        step: the nominal frame period (s).
    """
    declared = info.frame_count
    slack = max(2, declared // 50)
    if declared <= 0 or n + slack >= declared or decoded_s + slack * step >= info.duration_s:
        return None
    return (f"the video ends early: only {n} of the {declared} frames its container declares "
            f"could be decoded ({decoded_s:.2f} of {info.duration_s:.2f} s); the file may be "
            "truncated or damaged, and only the decoded part is used")


class VideoReader:
    """Streaming decoder: iterate to get ``(time_s, frame)`` pairs; use as a context manager.

    ``frame`` is RGB uint8 of shape (H, W, 3), a fresh array per frame (safe to keep).
    ``time_s`` is the frame's presentation time in seconds, 0.0 for the first frame, strictly
    increasing: a frame whose timestamp does not advance (missing or repeated pts) is placed one
    nominal frame period after the previous one.

    Errors found only while decoding (no frame at all, an mp4/mov cut short of its declared
    frame count) are raised as :class:`InputError` from the iteration, after the frames that
    did decode.

    Attributes:
        warnings: after the iteration, human-readable notes on what was decoded (a stream
            that ends well before the length its container declares); empty before.
    """

    def __init__(self, path: str | os.PathLike[str], max_frames: int | None = None) -> None:
        self.path = Path(path)
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be >= 1 or None, got {max_frames}")
        self.max_frames = max_frames
        self._cap, head = _open(self.path)
        self.info = _info(self.path, self._cap)
        self._exact_count = _is_iso_bmff(head)  # the mp4/mov index counts frames exactly
        self.warnings: list[str] = []

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Release the decoder (idempotent)."""
        self._cap.release()

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        cap = self._cap
        step = 1.0 / self.info.fps if self.info.fps > 0 else 1.0 / 25.0
        n = 0
        t0 = 0.0
        prev = -np.inf
        limit = self.max_frames if self.max_frames is not None else -1
        self.warnings = []
        while n != limit:
            ok, bgr = cap.read()
            if not ok:
                break
            t = cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3
            if n == 0:
                t0 = t
            t -= t0
            if not t > prev:  # missing or repeated pts (also catches NaN)
                t = prev + step
            prev = t
            n += 1
            yield t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        self.close()
        if n == 0:
            raise InputError(self.path, "no decodable video frame (unsupported codec or damaged)")
        declared = self.info.frame_count
        # Small slack: edit lists and decoder delay can drop a frame or two legitimately.
        if n != limit and self._exact_count and n + max(2, declared // 50) < declared:
            raise InputError(self.path, f"truncated or damaged: decoded {n} of the {declared} "
                                        "frames its index declares")
        if n != limit:
            short = _ends_early(self.info, n, prev + step, step)
            if short:
                self.warnings.append(short)


def iter_frames(path: str | os.PathLike[str],
                max_frames: int | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """Yield ``(time_s, frame RGB uint8 (H, W, 3))`` for each decoded frame; see VideoReader.

    The file is opened (and bad input refused) on the first ``next()``.
    """
    with VideoReader(path, max_frames) as reader:
        yield from reader


def read_video(path: str | os.PathLike[str],
               max_frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Decode a whole video (or its first ``max_frames`` frames) into memory.

    Returns:
        frames: uint8 (T, H, W, 3), RGB.
        times: float64 (T,), presentation times in seconds, ``times[0] == 0`` (first frame).

    Raises:
        InputError: see the module docstring for each refused case.
    """
    frames: list[np.ndarray] = []
    times: list[float] = []
    with VideoReader(path, max_frames) as reader:
        for t, frame in reader:
            times.append(t)
            frames.append(frame)
    return np.stack(frames), np.asarray(times, dtype=np.float64)


def ffmpeg_exe() -> str:
    """Path of the FFmpeg binary bundled with imageio-ffmpeg."""
    import imageio_ffmpeg  # lazy: only the audio path needs the binary

    return imageio_ffmpeg.get_ffmpeg_exe()


def extract_audio(path: str | os.PathLike[str], sr: int = 16000) -> tuple[np.ndarray, int]:
    """Decode the first audio stream of a video (or audio) file as mono float32.

    Channels are averaged and resampled by FFmpeg. Time 0 is the container's start, which can
    precede the first video frame (see the module docstring).

    Returns:
        samples: float32 (N,), nominally in [-1, 1].
        sr: the sample rate in Hz (as requested).

    Raises:
        InputError: missing/empty file, no audio stream, or undecodable audio.
    """
    p = Path(path)
    _sniff(p)
    if sr <= 0:
        raise InputError(p, f"sample rate must be positive, got {sr}")
    cmd = [ffmpeg_exe(), "-nostdin", "-hide_banner", "-v", "error", "-i", os.fspath(p),
           "-map", "0:a:0", "-vn", "-ac", "1", "-ar", str(int(sr)), "-f", "f32le", "pipe:1"]
    try:
        proc = subprocess.run(cmd, capture_output=True, check=False)
    except OSError as e:
        raise InputError(p, f"cannot run ffmpeg: {e.strerror or e}") from None
    err = proc.stderr.decode("utf-8", "replace")
    if proc.returncode != 0:
        if "matches no streams" in err:
            raise InputError(p, "no audio stream")
        lines = [ln.strip() for ln in err.splitlines() if ln.strip()]
        raise InputError(p, f"cannot decode audio: {lines[-1] if lines else 'ffmpeg failed'}")
    samples = np.frombuffer(proc.stdout, dtype="<f4").astype(np.float32)
    if samples.size == 0:
        raise InputError(p, "the audio stream is empty")
    return samples, int(sr)

