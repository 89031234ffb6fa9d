"""Benchmark: video decoding + MediaPipe landmarks, frames per second, on the real clips.

Usage: ``python benchmarks/bench_landmarks.py [--repeat 3] [-o docs/benchmarks/landmarks.md]``

For each clip of ``../shared/data/real/video`` (GRID 360x288 mpg, talk_*.mp4) it measures
decode only (``iter_frames``), landmarks only (frames already decoded) and end to end
(``detect_landmarks`` with one reused FaceLandmarker), best of ``--repeat`` runs, and a
synthetic two-face 360x288 clip for the cost of multi-face tracking. Writes a Markdown table.
"""

from __future__ import annotations

import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.landmarks import FaceLandmarker, detect_landmarks
from stylespeaker.reconstruction.video import iter_frames, read_video


def best(fn: Callable[[], int], repeat: int) -> float:
    """Frames per second of the fastest of ``repeat`` runs of ``fn`` (returns a frame count)."""
    rates = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return max(rates)


def two_face_clip(folder: Path) -> Path:
    """360x288, 50 frames at 25 fps: two astronaut faces side by side."""
    import skimage.data

    face = cv2.resize(np.ascontiguousarray(skimage.data.astronaut()[20:240, 115:335]),
                      (170, 170), interpolation=cv2.INTER_AREA)
    frame = np.full((288, 360, 3), 128, np.uint8)
    frame[60:230, 5:175] = face
    frame[60:230, 185:355] = face
    path = folder / "two_faces.mp4"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (360, 288))
    for _ in range(50):
        out.write(np.ascontiguousarray(frame[:, :, ::-1]))
    out.release()
    return path


def main() -> int:
    ap = _bench.parser(__doc__)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("-o", "--output", type=Path, default=_bench.DOCS / "landmarks.md")
    args = ap.parse_args()
    clips = _bench.real_clips()
    rows = []
    with FaceLandmarker() as lmk, tempfile.TemporaryDirectory() as tmp:
        for clip in [*clips, two_face_clip(Path(tmp))]:
            frames, times = read_video(clip)
            T, H, W = frames.shape[:3]

            def decode(clip: Path = clip) -> int:
                return sum(1 for _ in iter_frames(clip))

            def landmarks(frames: np.ndarray = frames) -> int:
                lmk.reset()
                for f in frames:
                    lmk.process(f)
                return len(frames)

            def end_to_end(clip: Path = clip) -> int:
                return len(detect_landmarks(clip, landmarker=lmk).times)

            track = detect_landmarks(clip, landmarker=lmk)
            rows.append((clip.name if clip.parent == _bench.REAL_VIDEO else "synthetic two faces",
                         f"{W}x{H}", T, float(times[-1]), track.detection_rate,
                         track.n_faces_max, best(decode, args.repeat),
                         best(landmarks, args.repeat), best(end_to_end, args.repeat)))
            print(rows[-1], flush=True)

    import mediapipe as mp

    lines = [
        "# Benchmark: video decoding + face landmarks",
        "",
        _bench.generated_by("benchmarks/bench_landmarks.py", _bench.today())
        + f"; machine: {_bench.cpu_name()}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.machine()}, Python {platform.python_version()}, mediapipe {mp.__version__}, "
        f"OpenCV {cv2.__version__}, numpy {np.__version__}. Best of {args.repeat} runs; "
        f"load average at the end {_bench.load_average()[0]:.1f} (other jobs share these "
        "cores, so single runs vary by +-30 %).",
        "",
        "Decoding: OpenCV's FFmpeg backend, frames converted to RGB, container timestamps. "
        "Landmarks: MediaPipe face mesh, 478 points, tracking mode, one reused `FaceLandmarker` "
        "(face counter every 10 frames). End to end = `detect_landmarks` (decode + landmarks + "
        "track selection, gap filling). The issue's bar is >= 100 frames/s for decode + "
        "landmarks + the fit (done later), so decode + landmarks must leave room for the fit.",
        "",
        "| clip | size | frames | last time (s) | face in | faces | decode (frames/s) "
        "| landmarks (frames/s) | end to end (frames/s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, size, T, last, rate, nf, dec, lm, e2e in rows:
        lines.append(f"| {name} | {size} | {T} | {last:.3f} | {100 * rate:.0f} % | {nf} "
                     f"| {dec:.0f} | {lm:.0f} | {e2e:.0f} |")
    grid = [r[8] for r in rows if r[0].startswith("grid_")]
    if grid:
        lines += ["", f"GRID 360x288 end to end: median {np.median(grid):.0f} frames/s "
                  f"({1000 / np.median(grid):.2f} ms/frame)."]
    _bench.write_text(args.output, "\n".join(lines) + "\n")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
