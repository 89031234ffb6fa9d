"""Streaming H.264 mp4 writer on imageio-ffmpeg's bundled ffmpeg, with optional AAC audio.

Frames are piped to ffmpeg as raw RGB as they come (a long video is never held in memory) and
encoded with libx264 (yuv420p, ``+faststart``). Audio (a file of any format ffmpeg reads, or an
in-memory ``(samples, sample_rate)`` pair) is muxed as AAC with audio t = 0 at video frame 0:
ffmpeg's mp4 muxer writes edit lists that hide both the AAC encoder priming (1024 samples) and
the x264 B-frame reordering delay; ``tests/test_render.py`` checks the alignment end to end.

The output is atomic (:func:`~.fileio.atomic_path`): on any failure nothing is left under the
final name, and failures are :class:`~.errors.InputError` with ffmpeg's last useful line.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import IO, Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path, check_output

#: a file path, or (samples (N,) or (N, channels), sample_rate in Hz)
AudioInput = str | os.PathLike | tuple[Any, int]
_AUDIO_LABEL = "<audio array>"


def ffmpeg_exe() -> str:
    """Path of imageio-ffmpeg's bundled ffmpeg binary."""
    import imageio_ffmpeg  # imported lazily: only the mp4 paths need it

    return imageio_ffmpeg.get_ffmpeg_exe()


def _last_line(text: str) -> str:
    """The most useful line of ffmpeg's stderr: the last one that is not a generic trailer."""
    generic = ("conversion failed", "error while", "error opening output files",
               "exiting normally")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    useful = [ln for ln in lines if not ln.lower().startswith(generic)]
    return (useful or lines or ["no message"])[-1][:300]


def fps_fraction(fps: float) -> Fraction:
    """``fps`` as a rational ffmpeg understands exactly (29.97 -> 30000/1001)."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    return Fraction(fps).limit_denominator(1001)


def probe_audio(path: str | os.PathLike[str]) -> None:
    """Check that ``path`` holds a decodable audio stream (decodes it once with ffmpeg).

    Raises:
        InputError: missing file, no audio stream, or undecodable data.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "audio file not found")
    # decode it all (mono, 8 kHz to keep the pipe small): truncated or garbage data fails
    # here, before any rendering, and a stream that yields no sample at all is refused too
    r = subprocess.run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-v", "error", "-i", str(p),
                        "-map", "0:a:0", "-ac", "1", "-ar", "8000", "-f", "s16le", "-"],
                       capture_output=True)
    if r.returncode != 0 or not r.stdout:
        msg = _last_line(r.stderr.decode(errors="replace")) if r.stderr else "no audio samples"
        raise InputError(p, f"cannot decode audio: {msg}")


def _write_audio_array(audio: tuple[Any, int], folder: Path) -> Path:
    """Write ``(samples, sample_rate)`` to a wav in ``folder`` (soundfile)."""
    import soundfile as sf

    try:
        samples, rate = audio
    except (TypeError, ValueError):
        raise InputError(_AUDIO_LABEL, "audio must be a path or (samples, sample_rate)") from None
    a = samples.detach().cpu().numpy() if hasattr(samples, "detach") else np.asarray(samples)
    if not isinstance(rate, (int, np.integer)) or not 1000 <= int(rate) <= 384000:
        raise InputError(_AUDIO_LABEL, f"bad sample rate {rate!r}")
    if a.ndim not in (1, 2) or a.shape[0] == 0 or (a.ndim == 2 and not 1 <= a.shape[1] <= 8):
        raise InputError(_AUDIO_LABEL, f"samples must be (N,) or (N, channels), got {a.shape}")
    if a.dtype.kind == "f":
        if not np.isfinite(a).all():
            raise InputError(_AUDIO_LABEL, "samples hold NaN or infinity")
        a, subtype = np.clip(a, -1.0, 1.0).astype(np.float32), "FLOAT"
    elif a.dtype == np.int16:
        subtype = "PCM_16"
    elif a.dtype == np.int32:
        subtype = "PCM_32"
    else:
        raise InputError(_AUDIO_LABEL, f"unsupported sample dtype {a.dtype}")
    out = folder / "audio.wav"
    sf.write(out, a, int(rate), subtype=subtype)
    return out


class Mp4Writer:
    """Context manager that streams RGB frames into an H.264 (+ AAC) mp4.

    Example::

        with Mp4Writer("out.mp4", fps=30, size=(512, 512), audio="speech.wav") as w:
            for frame in frames:          # (H, W, 3) uint8 or batches (N, H, W, 3)
                w.write(frame)

    Args:
        path: output .mp4; refused if it exists unless ``force``.
        fps: frame rate (frame i is shown at t = i / fps).
        size: (width, height) of the frames; odd sizes are padded to even (yuv420p) with the
            last row/column repeated.
        audio: optional path or ``(samples, sample_rate)``; checked before anything is written.
        force: overwrite an existing output.
        crf, preset: libx264 quality (lower = better; 18 is visually lossless) and speed.
        audio_bitrate: AAC bitrate.
    Raises:
        InputError: from ``__enter__`` (existing/unwritable output, bad audio) and from
            ``write``/``__exit__`` (ffmpeg failure, no frames written).
    """

    def __init__(self, path: str | os.PathLike[str], fps: float, size: tuple[int, int], *,
                 audio: AudioInput | None = None, force: bool = False, crf: int = 18,
                 preset: str = "veryfast", audio_bitrate: str = "128k") -> None:
        self.path = Path(path)
        self.fps = fps_fraction(float(fps))
        self.width, self.height = (int(s) for s in size)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"bad frame size {size}")
        self.audio = audio
        self.force = force
        self.crf = int(crf)
        self.preset = preset
        self.audio_bitrate = audio_bitrate
        self.frames_written = 0
        self._proc: subprocess.Popen[bytes] | None = None
        self._stderr: IO[bytes] | None = None
        self._cm: contextlib.AbstractContextManager[Mp4Writer] | None = None

    # -- context management ------------------------------------------------------------------
    def __enter__(self) -> Mp4Writer:
        self._cm = self._session()
        return self._cm.__enter__()

    def __exit__(self, *exc: Any) -> bool | None:
        assert self._cm is not None
        cm, self._cm = self._cm, None
        return cm.__exit__(*exc)

    @contextlib.contextmanager
    def _session(self) -> Iterator[Mp4Writer]:
        check_output(self.path, self.force)  # fail before decoding audio or rendering
        tmpdir = Path(tempfile.mkdtemp(prefix="stylespeaker-mp4-"))
        try:
            audio_path = self._prepare_audio(tmpdir)
            with atomic_path(self.path, self.force) as tmp:
                self._start(tmp, audio_path)
                try:
                    yield self
                except BaseException:
                    self._abort()
                    raise
                self._finish()
        finally:
            if self._stderr is not None:
                self._stderr.close()
                self._stderr = None
            shutil.rmtree(tmpdir, ignore_errors=True)

    def _prepare_audio(self, tmpdir: Path) -> Path | None:
        if self.audio is None:
            return None
        if isinstance(self.audio, (str, os.PathLike)):
            probe_audio(self.audio)
            return Path(self.audio)
        return _write_audio_array(self.audio, tmpdir)  # type: ignore[arg-type]

    def _command(self, tmp: Path, audio_path: Path | None) -> list[str]:
        cmd = [ffmpeg_exe(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{self.width}x{self.height}",
               "-framerate", str(self.fps), "-i", "pipe:0"]
        if audio_path is not None:
            cmd += ["-i", str(audio_path)]
        cmd += ["-map", "0:v:0"]
        if audio_path is not None:
            cmd += ["-map", "1:a:0"]
        if self.width % 2 or self.height % 2:
            cmd += ["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2:0:0:color=black"]
        cmd += ["-c:v", "libx264", "-preset", self.preset, "-crf", str(self.crf),
                "-pix_fmt", "yuv420p", "-r", str(self.fps)]
        if audio_path is not None:
            cmd += ["-c:a", "aac", "-b:a", self.audio_bitrate]
        cmd += ["-movflags", "+faststart", "-f", "mp4", str(tmp)]
        return cmd

    def _start(self, tmp: Path, audio_path: Path | None) -> None:
        self._stderr = tempfile.TemporaryFile()  # a file, not a pipe: ffmpeg never blocks on it
        try:
            self._proc = subprocess.Popen(self._command(tmp, audio_path), stdin=subprocess.PIPE,
                                          stdout=subprocess.DEVNULL, stderr=self._stderr)
        except OSError as e:
            raise InputError(self.path, f"cannot start ffmpeg: {e.strerror or e}") from None

    def _stderr_text(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace")

    def _fail(self) -> InputError:
        assert self._proc is not None
        with contextlib.suppress(Exception):
            self._proc.wait(timeout=30)
        return InputError(self.path, f"ffmpeg failed: {_last_line(self._stderr_text())}")

    def _abort(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(Exception):
            proc.kill()
        with contextlib.suppress(Exception):
            proc.stdin.close()  # type: ignore[union-attr]
        with contextlib.suppress(Exception):
            proc.wait(timeout=30)

    def _finish(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdin is not None
        if self.frames_written == 0:
            self._abort()
            raise InputError(self.path, "no frames to write")
        try:
            proc.stdin.close()
        except OSError:
            pass  # a broken pipe is reported through the exit status below
        rc = proc.wait()
        self._proc = None
        if rc != 0:
            raise InputError(self.path, f"ffmpeg failed: {_last_line(self._stderr_text())}")

    # -- frames --------------------------------------------------------------------------------
    def write(self, frames: Any) -> None:
        """Append one frame (H, W, 3) or a batch (N, H, W, 3) of uint8 RGB (numpy or torch)."""
        if self._proc is None or self._proc.stdin is None:
            raise RuntimeError("Mp4Writer.write outside its with-block")
        a = frames.detach().cpu().numpy() if hasattr(frames, "detach") else np.asarray(frames)
        if a.ndim == 3:
            a = a[None]
        if a.ndim != 4 or a.shape[1:] != (self.height, self.width, 3):
            raise ValueError(f"frames must be (N, {self.height}, {self.width}, 3), "
                             f"got {a.shape}")
        if a.dtype != np.uint8:
            raise ValueError(f"frames must be uint8, got {a.dtype}")
        a = np.ascontiguousarray(a)
        try:
            self._proc.stdin.write(memoryview(a).cast("B"))
        except (BrokenPipeError, OSError):
            raise self._fail() from None
        self.frames_written += a.shape[0]


__all__ = ["AudioInput", "Mp4Writer", "ffmpeg_exe", "fps_fraction", "probe_audio"]
