"""Benchmark of the video → mesh front end on the real clips (issue 3's quality and speed bar).

Usage: ``python benchmarks/bench_frontend.py [--repeat 3] [--out docs/benchmarks]``

For every clip of ``../shared/data/real/video``:
- detection rate (bar: a face in 100 % of frames);
- median landmark reprojection RMSE of the rig fit (template + rig, no residual, through the
  fitted scaled-orthographic pose; 468 points, x and y), in pixels and scaled to 360x288 by
  sqrt(360·288 / (W·H)) (bar: ≤ 1.5 px);
- correlation of the inner-lip gap |v13 − v14| (30 fps output) with the audio energy envelope
  (RMS of the clip's own audio in a 2-frame window centred on each frame time, the video's
  start offset in the container applied); Pearson r at lag 0 and the best r within ±100 ms;
- end-to-end frames/s = decoded frames / (decode + landmarks + fit + resample), best of
  ``--repeat`` runs with one reused FaceLandmarker and face model (their one-off start-up,
  ~0.3 s, is not counted), and the fit's ms/frame alone (bar: ≥ 100 frames/s at 360x288).
Writes ``frontend.md`` and ``frontend.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.landmarks import FaceLandmarker
from stylespeaker.reconstruction.reconstruct import reconstruct_video
from stylespeaker.reconstruction.video import extract_audio

LAG_S = 0.1


def video_start_s(path: Path) -> float:
    """Container time of the first video frame (audio time 0 = container time 0)."""
    cap = cv2.VideoCapture(str(path))
    try:
        ok, _ = cap.read()
        return cap.get(cv2.CAP_PROP_POS_MSEC) * 1e-3 if ok else 0.0
    finally:
        cap.release()


def energy_envelope(samples: np.ndarray, sr: int, times: np.ndarray, win_s: float) -> np.ndarray:
    """RMS of ``samples`` in windows of ``win_s`` centred on ``times`` (s)."""
    half = int(round(win_s * sr / 2))
    c = np.rint(times * sr).astype(int)
    sq = np.concatenate([[0.0], np.cumsum(samples.astype(np.float64) ** 2)])
    lo = np.clip(c - half, 0, len(samples))
    hi = np.clip(c + half, 0, len(samples))
    n = np.maximum(hi - lo, 1)
    return np.sqrt((sq[hi] - sq[lo]) / n)


def lip_audio_correlation(path: Path, gap: np.ndarray, fps: float) -> dict[str, float]:
    samples, sr = extract_audio(path, 16000)
    t = np.arange(len(gap)) / fps + video_start_s(path)
    best_r, best_lag = -2.0, 0.0
    r0 = float("nan")
    for lag in np.arange(-LAG_S, LAG_S + 1e-9, 1.0 / fps):
        env = energy_envelope(samples, sr, t + lag, 2.0 / fps)
        r = float(np.corrcoef(gap, env)[0, 1])
        if abs(lag) < 1e-9:
            r0 = r
        if r > best_r:
            best_r, best_lag = r, float(lag)
    return {"r_lag0": r0, "r_best": best_r, "best_lag_s": best_lag}


def bench_clip(path: Path, lmk: FaceLandmarker, fm, repeat: int) -> dict:
    runs = []
    for _ in range(repeat):
        seq, rep = reconstruct_video(path, device="cpu", landmarker=lmk, face_model=fm)
        runs.append(rep)
    rep = min(runs, key=lambda r: r["timings_s"]["total"])
    tm = rep["timings_s"]
    n = rep["source_frames"]
    gap = np.linalg.norm(seq.vertices[:, 13] - seq.vertices[:, 14], axis=-1)
    rm = rep["reprojection_rmse_px"]
    return {
        "clip": path.name,
        "size": rep["image_size"],
        "source_frames": n,
        "frames_30fps": rep["frames"],
        "duration_s": rep["duration_s"],
        "detection_rate": rep["detection_rate"],
        "rmse_px_median": rm["median"],
        "rmse_px_p95": rm["p95"],
        "rmse_360x288_median": rm["median_at_360x288"],
        "lip_gap_range_mm": float(gap.max() - gap.min()) * 1000,
        "audio": lip_audio_correlation(path, gap, seq.fps),
        "fps_end_to_end": n / tm["total"],
        "decode_ms_per_frame": 1000 * tm["decode"] / n,
        "landmarks_ms_per_frame": 1000 * tm["landmarks"] / n,
        "fit_ms_per_frame": 1000 * tm["fit"] / n,
        "head_rotation_deg_max": rep["head_rotation_deg"]["max"],
        "warnings": rep["warnings"],
    }


def main() -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    clips = _bench.real_clips()
    fm = load_face_model()
    with FaceLandmarker() as lmk:
        rows = [bench_clip(p, lmk, fm, args.repeat) for p in clips]
    grid = [r for r in rows if tuple(r["size"]) == (360, 288)]
    ok_rmse = all(r["rmse_360x288_median"] <= 1.5 for r in rows)
    ok_det = all(r["detection_rate"] == 1.0 for r in rows)
    grid_fps = float(np.median([r["fps_end_to_end"] for r in grid])) if grid else float("nan")
    info = _bench.machine_info("date", "machine", "torch")
    result = {
        "date": info["date"],
        "machine": f"{info['machine']}, torch {info['torch']}, "
                   f"load average {_bench.load_average()[0]:.1f}",
        "face_model": fm.model_id,
        "bars": {"detection_100": ok_det, "rmse_360x288_le_1.5": ok_rmse,
                 "grid_fps_ge_100": bool(grid_fps >= 100)},
        "grid_fps_end_to_end_median": grid_fps,
        "clips": rows,
    }
    lines = [
        "# Benchmark: video → mesh front end on the real clips",
        "",
        _bench.generated_by("benchmarks/bench_frontend.py", result["date"], result["machine"])
        + f"; face model `{fm.model_id}`; best of {args.repeat} runs per clip (other jobs share "
        "these cores, single runs vary by ±30 %).",
        "",
        "RMSE: reprojection of template + rig (no residual) through the fitted pose onto the "
        "468 landmarks' x, y; median over frames; scaled to 360x288 by sqrt(360·288/(W·H)). "
        "Lip–audio r: Pearson correlation of the inner-lip gap |v13 − v14| (30 fps) with the "
        "audio RMS in a 2-frame window, at lag 0 and the best lag within ±100 ms (positive "
        "lag = audio later). End to end = decoded frames / (decode + landmarks + fit + "
        "resample), one reused FaceLandmarker.",
        "",
        "| clip | size | frames (30 fps out) | duration s | face in | RMSE px | RMSE @360x288 "
        "| RMSE p95 px | lip gap range mm | lip–audio r (lag 0 / best @ lag) | end to end "
        "frames/s | landmarks ms/frame | fit ms/frame |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        a = r["audio"]
        lines.append(
            f"| {r['clip']} | {r['size'][0]}x{r['size'][1]} | {r['source_frames']} "
            f"({r['frames_30fps']}) | {r['duration_s']:.2f} | {100 * r['detection_rate']:.0f} % "
            f"| {r['rmse_px_median']:.2f} | {r['rmse_360x288_median']:.2f} | "
            f"{r['rmse_px_p95']:.2f} | {r['lip_gap_range_mm']:.1f} | {a['r_lag0']:.2f} / "
            f"{a['r_best']:.2f} @ {round(1000 * a['best_lag_s']):+d} ms | "
            f"{r['fps_end_to_end']:.0f} | "
            f"{r['landmarks_ms_per_frame'] + r['decode_ms_per_frame']:.2f} | "
            f"{r['fit_ms_per_frame']:.2f} |")
    lines += [
        "",
        f"Bars: face in 100 % of frames: **{'yes' if ok_det else 'no'}**; median RMSE ≤ 1.5 px "
        f"at 360x288 on every clip: **{'yes' if ok_rmse else 'no'}**; end to end at 360x288 "
        f"(GRID, median): **{grid_fps:.0f} frames/s** "
        f"({'meets' if grid_fps >= 100 else 'misses'} ≥ 100).",
        "",
    ]
    _bench.write_report(args.out, "frontend", "\n".join(lines), result)
    print("\n".join(lines))
    return 0 if ok_det and ok_rmse else 2


if __name__ == "__main__":
    sys.exit(main())
