"""Adaptation on real media (issue 6's gating check).

For each talking clip in ``../shared/data/real/video/``: the front end reconstructs the whole
clip; its first half (video only) is the style reference; the second half's audio is animated
with (a) the clip's own style and (b) the next clip's style; the front end's reconstruction
of the second half is the pseudo ground truth (as 3D-MEAD does). Reported per clip: the
correlation of the inner-lip gap (vertex 13 − 14, vertical) between prediction and pseudo
ground truth, and ``lve_mm`` (metrics.lve on motion = vertices − own template).

    .venv/bin/python benchmarks/real_media_check.py [--checkpoint CKPT]
    # writes docs/benchmarks/real_media.{md,json}
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import extract_style, load_model
from stylespeaker.model import metrics as M
from stylespeaker.reconstruction.audio import Audio
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.reconstruct import reconstruct_video
from stylespeaker.reconstruction.video import extract_audio


def gap(v: np.ndarray) -> np.ndarray:
    return v[:, 13, 1] - v[:, 14, 1]


def loudness_r(speech: Audio, gap_gt: np.ndarray, fps: float) -> float:
    """Pearson r of the speech's RMS loudness (40 ms windows at the frame times, dB) with the
    pseudo ground truth's inner-lip gap."""
    x, sr = speech.samples.astype(np.float64), speech.sample_rate
    half = int(0.02 * sr)
    env = []
    for t in range(len(gap_gt)):
        c = int(round(t / fps * sr))
        w = x[max(0, c - half): c + half]
        env.append(10 * np.log10(np.mean(w ** 2) + 1e-10) if len(w) else -100.0)
    env = np.asarray(env)
    if env.std() == 0 or gap_gt.std() == 0:
        return float("nan")
    return float(np.corrcoef(env, gap_gt)[0, 1])


def cli_commands(clip: Path | None, checkpoint: str) -> dict[str, float]:
    """Wall time of each CLI command on one clip, each a fresh process (start-up included)."""
    if clip is None:
        return {}
    exe = str(Path(sys.executable).with_name("stylespeaker"))
    ck = ["--checkpoint", checkpoint]
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as d:
        wav = Path(d) / "speech.wav"
        samples, sr = extract_audio(clip, sr=16000)
        sf.write(wav, samples, sr)
        steps = [("reconstruct", ["reconstruct", str(clip), "-o", f"{d}/ref.npz"]),
                 ("extract-style", ["extract-style", f"{d}/ref.npz", "-o", f"{d}/style.json",
                                    *ck]),
                 ("animate (.npz)", ["animate", str(wav), "--style", f"{d}/style.json", "-o",
                                     f"{d}/out.npz", *ck]),
                 ("animate (.mp4)", ["animate", str(wav), "--style", f"{d}/style.json", "-o",
                                     f"{d}/out.mp4", *ck]),
                 ("inspect", ["inspect", f"{d}/style.json", "--plot", f"{d}/p.png", *ck])]
        for name, argv in steps:
            t = time.time()
            subprocess.run([exe, *argv, "-q"], check=True, capture_output=True)
            out[f"cli_{name}_s"] = time.time() - t
    return out


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True)
    args = ap.parse_args()
    args.checkpoint = _bench.checkpoint_or_default(args.checkpoint)
    _bench.set_threads(1)
    lm = load_model(args.checkpoint, "cpu")
    fm = load_face_model()
    lips = fm.regions["lips"]
    clips = _bench.real_clips()
    t0 = time.time()
    halves = {}
    timing: dict[str, float] = {"reconstruct_s": 0.0, "extract_s": 0.0, "animate_s": 0.0}
    for clip in clips:
        t = time.time()
        seq, _ = reconstruct_video(clip, fps=30.0)
        timing["reconstruct_s"] += time.time() - t
        half = seq.num_frames // 2
        first, second = seq.slice(0, half), seq.slice(half, seq.num_frames)
        samples, sr = extract_audio(clip, sr=16000)
        # extract_audio starts at the container's time 0; the first video frame may be later
        start = int(round(half / seq.fps * sr))
        speech = Audio(samples=samples[start:start + int(round(second.duration * sr))],
                       sample_rate=sr, source=str(clip))
        t = time.time()
        style = extract_style([first], lm, name=clip.stem)
        timing["extract_s"] += time.time() - t
        halves[clip.name] = (style, speech, second)
    rows = []
    names = list(halves)
    for name in names:
        style, speech, gt = halves[name]
        row: dict = {"clip": name, "frames": gt.num_frames}
        others = []
        for j, other_name in enumerate([name] + [n for n in names if n != name]):
            st = halves[other_name][0]
            t = time.time()
            pred = animate(speech, [st], lm, on_warning=lambda m: None)
            timing["animate_s"] += time.time() - t
            T = min(pred.num_frames, gt.num_frames)
            pm = pred.vertices[:T] - pred.template
            gm = gt.vertices[:T] - gt.template
            g_pred, g_gt = gap(pred.vertices[:T]), gap(gt.vertices[:T])
            r = float(np.corrcoef(g_pred, g_gt)[0, 1]) if g_pred.std() > 0 else float("nan")
            lve = M.lve(gm * 1000, pm * 1000, lips)
            if j == 0:
                row["own_gap_r"], row["own_lve_mm"] = r, lve
                row["loudness_gap_r"] = loudness_r(speech, g_gt, gt.fps)
            else:
                others.append((r, lve))
        row["other_gap_r"] = float(np.nanmean([o[0] for o in others]))
        row["other_lve_mm"] = float(np.mean([o[1] for o in others]))
        row["own_rank"] = 1 + sum(o[1] < row["own_lve_mm"] for o in others)
        rows.append(row)
    own_r = float(np.nanmean([r["own_gap_r"] for r in rows]))
    own_lve = float(np.mean([r["own_lve_mm"] for r in rows]))
    other_lve = float(np.mean([r["other_lve_mm"] for r in rows]))
    loud_r = float(np.nanmean([r["loudness_gap_r"] for r in rows]))
    timing.update(cli_commands(clips[-1] if clips else None, args.checkpoint))
    # where the real references land in the style space, against the training centres
    S = np.array([halves[n][0].speaker_style for n in names])
    P = np.array([halves[n][0].primitive_weights for n in names])
    mu = lm.checkpoint.centres.numpy()

    def pair(X: np.ndarray) -> float:
        return float(np.mean([np.linalg.norm(a - b) for i, a in enumerate(X)
                              for b in X[i + 1:]]))

    space = {"real_norm": float(np.linalg.norm(S, axis=1).mean()),
             "centre_norm": float(np.linalg.norm(mu, axis=1).mean()),
             "real_pairwise": pair(S), "centre_pairwise": pair(mu),
             "real_dominant_primitives": sorted({int(i) for i in P.argmax(1)}),
             "centre_dominant_primitives": len({int(i) for i in
                                                lm.network.primitive_weights(
                                                    lm.checkpoint.centres).argmax(1)})}
    result = {"date": _bench.timestamp(), "checkpoint": args.checkpoint,
              "machine": f"{_bench.machine_torch()}, 1 thread",
              "rows": rows, "mean_own_gap_r": own_r, "mean_own_lve_mm": own_lve,
              "mean_other_lve_mm": other_lve, "mean_loudness_gap_r": loud_r,
              "style_space": space,
              "bar_gap_r": own_r >= 0.35,
              "bar_own_below_other": own_lve < other_lve, "timing_s": timing,
              "wall_s": time.time() - t0}
    lines = ["# Adaptation on real media", "",
             _bench.generated_by("benchmarks/real_media_check.py", result["date"],
                                 result["machine"]) + f"; checkpoint `{args.checkpoint}`.", "",
             "Per clip: first half (video) → style; second half's audio → animation; the "
             "front end's reconstruction of the second half is the pseudo ground truth. "
             "*own* = the clip's own style; *other* = the mean over the styles of the "
             f"{len(names) - 1} other clips; *rank* = the own style's place among all "
             f"{len(names)} styles by LVE (1 = best); *loudness r* = the correlation of the "
             "speech's RMS loudness envelope with the pseudo ground truth's gap (the "
             "scale a model must beat).", "",
             "| clip | frames | gap r (own) | gap r (other) | loudness r | LVE mm (own) | "
             "LVE mm (other) | own rank |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['clip']} | {r['frames']} | {r['own_gap_r']:.3f} | "
                     f"{r['other_gap_r']:.3f} | {r['loudness_gap_r']:.3f} | "
                     f"{r['own_lve_mm']:.2f} | {r['other_lve_mm']:.2f} | {r['own_rank']} |")
    lines += ["", f"Mean inner-lip gap correlation (own style): **{own_r:.3f}** (bar ≥ 0.35: "
              f"**{'met' if own_r >= 0.35 else 'not met'}**). Mean LVE own {own_lve:.2f} mm vs "
              f"other {other_lve:.2f} mm (bar own < other: "
              f"**{'met' if own_lve < other_lve else 'not met'}**).", "",
              f"Loudness alone: mean r = {loud_r:.3f}.", "",
              "Style space: the real references' S_r have mean norm "
              f"{space['real_norm']:.2f} (training speakers' centres μ: "
              f"{space['centre_norm']:.2f}) and lie {space['real_pairwise']:.2f} apart on "
              f"average (centres: {space['centre_pairwise']:.2f}); their dominant primitives: "
              f"{space['real_dominant_primitives']} (the 36 centres use "
              f"{space['centre_dominant_primitives']} different ones): the real styles are "
              f"{space['real_pairwise'] / space['centre_pairwise']:.0%} as spread as the "
              "training speakers'"
              + (" and lie outside their region" if space["real_norm"]
                 > 1.2 * space["centre_norm"] else "")
              + ".", "",
              "Wall time (API, all clips): " + ", ".join(
                  f"{k} {v:.1f} s" for k, v in timing.items() if not k.startswith("cli_")),
              "", "Wall time of each CLI command (a fresh process each, one clip, "
              "`" + (clips[-1].name if clips else "-") + "`): " + ", ".join(
                  f"`{k[4:-2]}` {v:.1f} s" for k, v in timing.items() if k.startswith("cli_")),
              ""]
    _bench.write_report(args.out, "real_media", "\n".join(lines), result, indent=1,
                        newline=False)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
