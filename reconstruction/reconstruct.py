"""The video → MeshSequence front end: decode, landmarks, fit, resample (see docs/frontend.md).

    seq, report = reconstruct_video("talk.mp4")          # 30 fps MeshSequence + report dict
    reconstruct_to_file("talk.mp4", "talk.npz", report_path="talk.json")

Frame times come from the container (irregular on some files); the fit runs at those source
frames and the result is resampled to the uniform target rate with the MeshSequence valid rule
(an output frame is valid only if every source frame it blends was detected).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.common.device import resolve_device
from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path, check_output
from stylespeaker.common.progress import Progress
from stylespeaker.common.validate import check_fps

from .face_model import FaceModel, load_face_model
from .fitting import FitOptions, FitResult, fit_track, interpolate_poses, resample_plan
from .landmarks import FaceLandmarker, LandmarkTrack, track_landmarks
from .mesh_sequence import MeshSequence
from .video import VideoReader

__all__ = ["REFERENCE_SIZE", "reconstruct_to_file", "reconstruct_video",
           "tool_version", "write_report"]

#: (width, height) the reprojection RMSE is also reported at (GRID's 360x288).
REFERENCE_SIZE = (360, 288)


SINGLE_FRAME = "a single frame: cannot estimate a neutral face (need at least 2 frames)"


def tool_version() -> str:
    """The installed stylespeaker version ("unknown" when run from an uninstalled tree)."""
    try:
        from importlib.metadata import version

        return version("stylespeaker")
    except Exception:  # noqa: BLE001 - metadata missing in odd installs
        return "unknown"


class _TimedFrames:
    """Wraps a VideoReader: measures decode time and reports per-frame progress."""

    def __init__(self, reader: VideoReader, progress: Progress | None) -> None:
        self.reader = reader
        self.progress = progress
        self.decode_s = 0.0
        self.total = int(reader.info.frame_count)

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        it = iter(self.reader)
        n = 0
        while True:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                self.decode_s += time.perf_counter() - t0
                return
            self.decode_s += time.perf_counter() - t0
            n += 1
            if self.progress is not None:
                self.progress("landmarks", n, max(self.total, n))
            yield item


def _track(path: str | os.PathLike[str], landmarker: FaceLandmarker | None,
           progress: Progress | None, mirror: bool = True
           ) -> tuple[LandmarkTrack, float, float]:
    """Landmarks of one face through the video; returns (track, decode_s, total_s)."""
    t0 = time.perf_counter()
    with VideoReader(path) as reader:
        frames = _TimedFrames(reader, progress)
        track = track_landmarks(frames, source=path, landmarker=landmarker, mirror=mirror)
    track.warnings = [*reader.warnings, *track.warnings]  # the decoder's (a file ending early)
    return track, frames.decode_s, time.perf_counter() - t0


def _resample(fit: FitResult, track: LandmarkTrack, fps: float, faces: np.ndarray,
              names: tuple[str, ...], meta: dict[str, Any]) -> MeshSequence:
    """The fit (at irregular source times) on a uniform ``fps`` grid."""
    i0, i1, w = resample_plan(track.times, fps)

    def lerp(a: np.ndarray) -> np.ndarray:
        ww = w.reshape((-1,) + (1,) * (a.ndim - 1))
        a64 = a.astype(np.float64)
        return (a64[i0] * (1.0 - ww) + a64[i1] * ww).astype(np.float32)

    valid = track.valid[i0] & ((w == 0) | track.valid[i1])
    return MeshSequence(
        vertices=lerp(fit.vertices), faces=faces, fps=fps, template=fit.template, units="m",
        valid=valid, pose=interpolate_poses(fit.pose, i0, i1, w),
        landmarks=lerp(track.landmarks), coefficients=lerp(fit.coefficients),
        coefficient_names=names, meta=meta)


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "max": float(x.max())}


def _fit(track: LandmarkTrack, fm: FaceModel, opt: FitOptions, dev: torch.device,
         progress: Progress | None) -> tuple[FitResult, float]:
    """The fit stage; returns (fit, seconds)."""
    t0 = time.perf_counter()
    if progress is not None:
        progress("fit", 0, 1)
    fit = fit_track(track.landmarks, track.valid, track.times, fm, opt, device=dev)
    fit_s = time.perf_counter() - t0
    if progress is not None:
        progress("fit", 1, 1)
    return fit, fit_s


def _output(fit: FitResult, track: LandmarkTrack, fps: float, fm: FaceModel, opt: FitOptions,
            path: str | os.PathLike[str], progress: Progress | None
            ) -> tuple[MeshSequence, float]:
    """The resample stage (with the output's meta); returns (sequence, seconds)."""
    t0 = time.perf_counter()
    meta = {"source": os.fspath(path), "face_model": fm.model_id, "tool": "stylespeaker",
            "tool_version": tool_version(), "image_size": list(track.image_size),
            "scale_px_per_m": fit.scale, "fit": opt.to_dict()}
    seq = _resample(fit, track, fps, fm.faces, tuple(fm.shape_names), meta)
    resample_s = time.perf_counter() - t0
    if progress is not None:
        progress("resample", 1, 1)
    return seq, resample_s


def _scale_check(track: LandmarkTrack, fit: FitResult,
                 opt: FitOptions) -> tuple[float, list[str]]:
    """The spread of the per-frame scales (p95 / p5 − 1) and the report's warnings: the
    landmark stage's, plus a size-change warning when one scale per video is used."""
    warnings = list(track.warnings)
    s_ok = fit.frame_scales[track.valid]
    spread = float(np.percentile(s_ok, 95) / np.percentile(s_ok, 5) - 1.0)
    if spread > 0.10 and not opt.frame_scale:
        warnings.append(f"the face's size in the image varies by {100 * spread:.0f} % "
                        "(the head moves toward or away from the camera); one scale per video "
                        "is used, so the fit is less accurate where the size differs most")
    return spread, warnings


def _rmse_report(fit: FitResult, track: LandmarkTrack) -> dict[str, Any]:
    """The report's ``reprojection_rmse_px`` (see docs/frontend.md)."""
    width, height = track.image_size
    ref = math.sqrt(REFERENCE_SIZE[0] * REFERENCE_SIZE[1] / max(1, width * height))
    rmse_valid = fit.rmse_px[track.valid]
    return {
        **_stats(rmse_valid),
        "median_at_360x288": float(np.median(rmse_valid)) * ref if rmse_valid.size
        else float("nan"),
        "reference_scale": ref,
        "times_s": [round(float(x), 6) for x in track.times],
        "per_frame": [float(x) for x in fit.rmse_px],
        "valid": [bool(x) for x in track.valid],
    }


def reconstruct_video(path: str | os.PathLike[str], fps: float = 30.0,
                      device: str | torch.device = "auto", progress: Progress | None = None,
                      *, options: FitOptions | None = None,
                      landmarker: FaceLandmarker | None = None,
                      face_model: FaceModel | None = None,
                      mirror: bool = True) -> tuple[MeshSequence, dict[str, Any]]:
    """Turn a video of one speaker into a MeshSequence in the canonical head frame.

    Args:
        path: video file (mp4, avi, mpg, mov, webm, mkv...). Audio tracks are ignored.
        fps: output frame rate (frames/s, > 0); frame j of the output is at j / fps seconds
            from the first video frame.
        device: "auto" (CUDA if available), "cpu" or "cuda" for the fit.
        progress: optional ``progress(stage, done, total)`` callback.
        options: fitting weights (:class:`~.fitting.FitOptions`).
        landmarker: an open :class:`~.landmarks.FaceLandmarker` to reuse across videos (it is
            reset, not closed); default: a new one for this call.
        face_model: default :func:`~.face_model.load_face_model`.
        mirror: average MediaPipe's landmarks of each frame and of its mirror image (see
            :class:`~.landmarks.FaceLandmarker`; ~2x the landmark time on one core). Used when
            no ``landmarker`` is given (a given one keeps its own setting).

    Returns:
        seq: MeshSequence at ``fps``: vertices (T, V, 3) metres = template + rig
            (+ residual if ``options.residual``), template, faces, pose (T, 4, 4) canonical
            metres → image pixels, valid, coefficients (T, K) with names, landmarks
            (T, 478, 3) in pixels, meta (source, face model id, tool version).
        report: JSON-serialisable dict; fields in ``docs/frontend.md`` (detection rate, gaps,
            faces, warnings, per-frame reprojection RMSE of the rig fit without residual in
            pixels at the source frames, its median / 95th percentile, timings per stage).

    Raises:
        InputError: everything the video and landmark stages refuse (missing, empty,
            truncated, still image, no face, face in < 50 % of frames...), and a one-frame
            video (``a single frame: cannot estimate a neutral face``).
        InputError: (``--fps``, ``--device``) a bad ``fps`` or ``device``.
    """
    fps = check_fps(fps)
    dev = resolve_device(device)
    opt = options or FitOptions()
    t_start = time.perf_counter()
    track, decode_s, track_s = _track(path, landmarker, progress, mirror)
    T = int(track.landmarks.shape[0])
    if T < 2:
        raise InputError(path, SINGLE_FRAME)

    fm = face_model if face_model is not None else load_face_model()
    fit, fit_s = _fit(track, fm, opt, dev, progress)
    seq, resample_s = _output(fit, track, fps, fm, opt, path, progress)
    spread, warnings = _scale_check(track, fit, opt)
    dt = float(np.median(np.diff(track.times)))
    width, height = track.image_size
    total_s = time.perf_counter() - t_start
    report: dict[str, Any] = {
        "source": os.fspath(path),
        "face_model": fm.model_id,
        "tool_version": tool_version(),
        "device": str(dev),
        "image_size": [int(width), int(height)],
        "source_frames": T,
        "source_fps": 1.0 / dt if dt > 0 else None,
        "frames": seq.num_frames,
        "fps": fps,
        "duration_s": float(track.times[-1] + dt),
        "valid_frames": int(seq.valid.sum()) if seq.valid is not None else seq.num_frames,
        "detection_rate": float(track.detection_rate),
        "gaps": [[float(a), float(b)] for a, b in track.gaps],
        "n_faces": int(track.n_faces_max),
        "mirror_landmarks": bool(landmarker.mirror if landmarker is not None else mirror),
        "warnings": warnings,
        "scale_px_per_m": fit.scale,
        "scale_spread": spread,
        "head_rotation_deg": _stats(fit.head_rotation_deg),
        "reprojection_rmse_px": _rmse_report(fit, track),
        "fit_options": opt.to_dict(),
        "timings_s": {"decode": decode_s, "landmarks": track_s - decode_s, "fit": fit_s,
                      "resample": resample_s, "total": total_s},
        "fit_ms_per_frame": 1000.0 * fit_s / T,
    }
    return seq, report


def write_report(report: dict[str, Any], path: str | os.PathLike[str],
                 force: bool = False) -> Path:
    """Write a reconstruction report as JSON (atomic; an existing file needs ``force``).

    Non-finite numbers are written as null (strict JSON).
    """
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    text = json.dumps(clean(report), indent=2, allow_nan=False)
    with atomic_path(path, force) as tmp:
        tmp.write_text(text + "\n", encoding="utf-8")
    return Path(path)


def reconstruct_to_file(video: str | os.PathLike[str], out: str | os.PathLike[str],
                        fps: float = 30.0, report_path: str | os.PathLike[str] | None = None,
                        force: bool = False, device: str | torch.device = "auto",
                        progress: Progress | None = None,
                        options: FitOptions | None = None,
                        mirror: bool = True) -> tuple[MeshSequence, dict[str, Any]]:
    """:func:`reconstruct_video` then save the ``.npz`` (and the JSON report), atomically.

    Outputs are checked before any work (existing without ``force``, unwritable folder), and
    nothing is written when reconstruction fails. This is what ``stylespeaker reconstruct``
    calls.
    """
    check_output(out, force)
    if report_path is not None:
        check_output(report_path, force)
    seq, report = reconstruct_video(video, fps=fps, device=device, progress=progress,
                                    options=options, mirror=mirror)
    seq.save(out, force=force)
    if report_path is not None:
        write_report(report, report_path, force=force)
    return seq, report
