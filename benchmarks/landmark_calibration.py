"""Could a learned correction of MediaPipe's lip landmarks meet issue 3's lip bar? (diagnostic)

Usage: ``python benchmarks/landmark_calibration.py [--train 60] [--test 6] [--seconds 5]
[--workers 2] [--cache DIR] [--out docs/benchmarks]``

Renders ``--train`` closed-loop clips (seeds 1000…, the generator of
``bench_closed_loop.py``) and ``--test`` clips (seeds 0…, the benchmark's own clips), runs
MediaPipe with mirror averaging on each, fits the face model, and learns one linear map from
the landmarks to the *true* projected lip points on the training clips:

- coordinates: each frame's lip landmarks (80 points, x, y px) in the head's image frame,
  u = M_t⁻¹ (x − c_t), with M_t the fitted pose's 2 × 2 image part (scale, roll,
  foreshortening) and c_t its image origin;
- features: u centred on its mean, the same × the fitted yaw and pitch terms (R₀₂, R₁₂) and
  × |R₀₂|, the pose terms themselves and 1 (≈ 640 numbers per frame); target: the true
  projection's u minus MediaPipe's (160 numbers); ridge regression on the standardised
  features (λ = 1e-3 × frames).

The test clips' lip landmarks are then corrected (x += M_t Δu) and fitted again. The page
reports, per test clip, the landmark image error and the fit's lip motion error before and
after, next to the fit on the exact projection of the truth (the fit's floor). The
correction is learned from the renderer's own images of the same face texture: it measures
how far any landmark correction can take this fit, not something to ship for real video.
Writes ``landmark_calibration.md`` and ``landmark_calibration.json``.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.closed_loop import Truth


def _clip_data(seed: int, folder: str, seconds: float) -> str:
    """Render one clip, run the mirrored landmarks; save truth + landmarks to an .npz."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported in this worker
    _bench.set_threads(1)
    from stylespeaker.model.corpus.synthetic_video import render_clip
    from stylespeaker.reconstruction.face_model import load_face_model
    from stylespeaker.reconstruction.landmarks import FaceLandmarker, detect_landmarks

    out = Path(folder) / f"clip_{seed}.npz"
    if out.exists():
        return str(out)
    fm = load_face_model()
    with tempfile.TemporaryDirectory() as tmp:
        clip = render_clip(Path(tmp) / "c.mp4", seed, duration_s=seconds, fm=fm, force=True)
        with FaceLandmarker(mirror=True) as lmk:
            track = detect_landmarks(clip.video, landmarker=lmk)
    np.savez(out, landmarks=track.landmarks, valid=track.valid, times=track.times,
             pose=clip.pose, vertices=clip.vertices, template=clip.template,
             scale=clip.motion.scale, px_per_m=np.float64(clip.px_per_m))
    return str(out)


def _load(path: str) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["clip"] = Truth(vertices=d["vertices"], template=d["template"], pose=d["pose"],
                      scale=d["scale"], px_per_m=float(d["px_per_m"]))
    return d


def _prepare(d: dict[str, Any], fm: Any, lips: np.ndarray) -> dict[str, Any]:
    """The fit on MediaPipe's landmarks, and the lip points in its head-aligned image frame."""
    from stylespeaker.reconstruction.fitting import fit_track

    fit = fit_track(d["landmarks"], d["valid"], d["times"], fm)
    P = fit.pose.astype(np.float64)
    M, c = P[:, :2, :2], P[:, :2, 3]
    Mi = np.linalg.inv(M)
    R = P[:, :3, :3] / np.cbrt(np.linalg.det(P[:, :3, :3]))[:, None, None]
    L = d["landmarks"].astype(np.float64)
    u = np.einsum("tij,tvj->tvi", Mi, L[:, lips, :2] - c[:, None])
    q = d["clip"].projected()
    ut = np.einsum("tij,tvj->tvi", Mi, q[:, lips, :2] - c[:, None])
    return {"fit": fit, "M": M, "R": R, "u": u, "ut": ut}


def _features(p: dict[str, Any]) -> np.ndarray:
    u = p["u"]
    T = u.shape[0]
    x = (u - u.mean(1, keepdims=True)).reshape(T, -1)
    yaw, pitch = p["R"][:, 0, 2][:, None], p["R"][:, 1, 2][:, None]
    return np.concatenate([x, x * yaw, x * pitch, x * np.abs(yaw), yaw, pitch, np.abs(yaw),
                           yaw * yaw, np.ones((T, 1))], 1)


def _scores(d: dict[str, Any], fit: Any, landmarks: np.ndarray) -> dict[str, float]:
    from stylespeaker.reconstruction.closed_loop import compare_reconstruction

    m = compare_reconstruction(d["clip"], fit.vertices, fit.template, fit.pose, d["valid"],
                               landmarks=landmarks)
    return {"lip_motion_error": m["lip_motion_error"],
            "lip_motion_error_centred": m["lip_motion_error_centred"],
            "lip_gap_r": m["lip_gap_r"],
            "rotation_error_deg": m["rotation_error_deg"]["median"],
            "landmark_lip_motion_error_image": m["landmark_lip_motion_error_image"],
            "landmark_lip_gap_r_image": m["landmark_lip_gap_r_image"]}


def main(argv: list[str] | None = None) -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS, from_json="landmark_calibration.md")
    ap.add_argument("--train", type=int, default=60)
    ap.add_argument("--test", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ridge", type=float, default=1e-3)
    ap.add_argument("--cache", default=None, help="keep the per-clip .npz files here")
    a = ap.parse_args(argv)
    if a.from_json:
        _bench.page_from_json(a.from_json, a.out / "landmark_calibration.md",
                              lambda d: markdown(d["clips"], d["median"], d["settings"]))
        return 0
    from stylespeaker.model.corpus.synthetic_video import true_landmarks
    from stylespeaker.reconstruction.face_model import load_face_model
    from stylespeaker.reconstruction.fitting import fit_track

    _bench.set_threads(1)
    fm = load_face_model()
    lips = np.asarray(fm.regions["lips"])
    train_seeds = [1000 + i for i in range(a.train)]
    test_seeds = list(range(a.test))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(a.cache) if a.cache else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        with ProcessPoolExecutor(max_workers=a.workers) as ex:
            paths = list(ex.map(_clip_data, train_seeds + test_seeds,
                                [str(folder)] * (a.train + a.test),
                                [a.seconds] * (a.train + a.test)))
        data = [_load(p) for p in paths]
    train, test = data[:a.train], data[a.train:]
    preps = [_prepare(d, fm, lips) for d in train]
    X = np.concatenate([_features(p)[d["valid"]] for p, d in zip(preps, train, strict=True)])
    Y = np.concatenate([(p["ut"] - p["u"]).reshape(len(p["u"]), -1)[d["valid"]]
                        for p, d in zip(preps, train, strict=True)])
    sd = X.std(0) + 1e-9
    sd[-1] = 1.0
    Xs = X / sd
    W = np.linalg.solve(Xs.T @ Xs + a.ridge * len(X) * np.eye(X.shape[1]), Xs.T @ Y)
    train_resid = float(np.sqrt(((Y - Xs @ W) ** 2).mean() / (Y ** 2).mean()))
    print(f"train: {a.train} clips, {len(X)} frames, {X.shape[1]} features, residual "
          f"{train_resid:.3f} of the correction's RMS", file=sys.stderr)

    rows = []
    for seed, d in zip(test_seeds, test, strict=True):
        p = _prepare(d, fm, lips)
        corr = ((_features(p) / sd) @ W).reshape(-1, len(lips), 2)
        L2 = d["landmarks"].astype(np.float64).copy()
        L2[:, lips, :2] += np.einsum("tij,tvj->tvi", p["M"], corr)
        L2 = L2.astype(np.float32)
        fit2 = fit_track(L2, d["valid"], d["times"], fm)
        exact = true_landmarks(d["clip"])
        fit3 = fit_track(exact, None, d["times"], fm)
        row = {"seed": seed, "mediapipe": _scores(d, p["fit"], d["landmarks"]),
               "corrected": _scores(d, fit2, L2), "exact": _scores(d, fit3, exact)}
        rows.append(row)
        print(f"seed {seed}: lip err {row['mediapipe']['lip_motion_error']:.3f} → "
              f"{row['corrected']['lip_motion_error']:.3f} (exact "
              f"{row['exact']['lip_motion_error']:.3f})", file=sys.stderr)
    keys = rows[0]["mediapipe"].keys()
    summary = {name: {key: float(np.median([r[name][key] for r in rows])) for key in keys}
               for name in ("mediapipe", "corrected", "exact")}
    settings = {**_bench.machine_info("date", "machine", "torch"),
                "train_clips": a.train, "test_clips": a.test,
                "seconds": a.seconds, "train_frames": int(len(X)),
                "features": int(X.shape[1]), "ridge": a.ridge,
                "train_residual": train_resid}
    _bench.write_report(a.out, "landmark_calibration", markdown(rows, summary, settings),
                        {"settings": settings, "median": summary, "clips": rows})
    print(json.dumps(summary, indent=2))
    return 0


def markdown(rows: list[dict[str, Any]], summary: dict[str, Any], s: dict[str, Any]) -> str:
    def cell(x: dict[str, float], lm: bool = True) -> str:
        out = (f"{100 * x['lip_motion_error']:.0f} % / "
               f"{100 * x['lip_motion_error_centred']:.0f} % / {x['lip_gap_r']:.3f}")
        if lm:
            out = f"{100 * x['landmark_lip_motion_error_image']:.0f} % | " + out
        return out  # two table columns when lm

    lines = [
        "# Diagnostic: a learned correction of MediaPipe's lip landmarks", "",
        _bench.generated_by("benchmarks/landmark_calibration.py", s["date"],
                            f"{s['machine']}, torch {s['torch']}")
        + f". Trained on {s['train_clips']} rendered closed-loop clips "
        f"(seeds 1000…, {s['train_frames']} frames, {s['features']} features, ridge "
        f"{s['ridge']:g}; the correction's training residual is "
        f"{100 * s['train_residual']:.0f} % of its RMS); tested on the {s['test_clips']} clips "
        f"of `bench_closed_loop.py` (seeds 0…, {s['seconds']:g} s each). Landmarks: MediaPipe "
        "with mirror averaging (the front end's default). The correction is learned from the "
        "renderer's images of the same face texture: it shows how far a landmark correction "
        "can take this fit, not a model for real video, and is not shipped.", "",
        "Columns: landmark image error (MediaPipe's lip motion against the true projection's, "
        "in the image, centred) | the fit's lip motion error (the bar's number, ≤ 20 %) / "
        "centred / inner-lip gap r (≥ 0.95).", "",
        "| seed | MediaPipe: landmarks | MediaPipe: fit | corrected: landmarks | corrected: "
        "fit | exact landmarks: fit |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['seed']} | {cell(r['mediapipe'])} | {cell(r['corrected'])} | "
                     f"{cell(r['exact'], False)} |")
    lines.append(f"| **median** | {cell(summary['mediapipe'])} | {cell(summary['corrected'])} "
                 f"| {cell(summary['exact'], False)} |")
    m, c, e = summary["mediapipe"], summary["corrected"], summary["exact"]
    lines += [
        "",
        f"- The correction cuts the landmarks' image error from "
        f"{100 * m['landmark_lip_motion_error_image']:.0f} % to "
        f"{100 * c['landmark_lip_motion_error_image']:.0f} % and the fit's lip motion error "
        f"from {100 * m['lip_motion_error']:.0f} % to {100 * c['lip_motion_error']:.0f} %.",
        f"- Even the exact projection of the true mesh leaves the fit at "
        f"{100 * e['lip_motion_error']:.0f} % (centred {100 * e['lip_motion_error_centred']:.0f} "
        "%). That floor is the split between the speaker's neutral face and the expression: "
        "the rendered speakers hold constant expression offsets, and the face model's identity "
        "basis spans most of the expression shapes' displacement (e.g. 89 % of mouthPucker's "
        "and 66 % of jawOpen's), so the landmarks of one video cannot separate a held "
        "expression from the face's shape.",
        "",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
