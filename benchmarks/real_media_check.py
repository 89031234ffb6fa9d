"""Style from real video (issues 6 and 13): does a real person's style survive the trip?

For each talking clip in ``../shared/data/real/video/`` (people the model never saw): the front
end reconstructs the whole clip; its **first half** (video only) is the style reference; the
**second half's audio** is animated with every clip's style; the front end's reconstruction of
the second half is the pseudo ground truth (as 3D-MEAD does). The held-out sentences of
``../shared/data/grid_s1`` (``grid.validation_ids``, never trained on) are scored the same way
as a *seen* speaker, with the 12 clips' styles as the others.

Reported per clip: LVE (metrics.lve on the lips, motion = vertices − own template, mm) with the
own style and the mean over the other styles, the own style's rank among all references (1 =
best), the inner-lip gap correlation (vertex 13 − 14, vertical) and the loudness envelope's,
and two **statistics-matching baselines** (no learned style): the model's motion for the mean
training style, rescaled per region (lower face, upper face) and axis so that its amplitude
matches the reference's (*amplitude*), and also shifted so that its per-vertex mean matches
the reference's (*amplitude + rest*). Then ``inspect``'s nearest training speaker and
dominant primitive for each real reference, and the spread of the real styles against the
training speakers'. How sure the per-clip bars are: a bootstrap over the clips (``uncertainty``:
intervals of the margin and the best-quarter share, the share of draws meeting each bar) and
the spread with any one reference left out.

Reference rule: the reference is the first half of the clip, whatever its length (the real
clips are 1.5–5 s, far below the 60 s reference window); a clip with fewer than
``2 * MIN_REFERENCE_FRAMES`` frames is skipped and listed.

    .venv/bin/python benchmarks/real_media_check.py [--checkpoint CKPT] [--out DIR]
    # writes docs/benchmarks/real_media.{md,json}
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench
from lipsync_check import grid_s1_validation_ids

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import extract_style, load_model
from stylespeaker.adapt.inspect import inspect_styles
from stylespeaker.model import metrics as M
from stylespeaker.model.corpus.pseudo_speakers import region_masks
from stylespeaker.model.sync import estimate_av_offset
from stylespeaker.reconstruction.audio import Audio
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.video import extract_audio

REAL_ALIGN = _bench.REAL / "align"

SEEN_CLIPS = ("grid_bbaf2n.mpg",)
"""Clips of ``real/video`` by the training speaker (``../shared/data/real/README.md``: grid_bbaf2n
is GRID speaker s1, one of the held-out sentences); the bars are also given without them."""

MIN_REFERENCE_FRAMES = 30
"""A reference shorter than 1 s (30 frames) is not used: the clip is skipped and listed."""


def gap(v: np.ndarray) -> np.ndarray:
    return v[:, 13, 1] - v[:, 14, 1]


def loudness_db(samples: np.ndarray, sr: int, frames: int, fps: float,
                t0: float = 0.0) -> np.ndarray:
    """(frames,) RMS loudness (dB) of ``samples`` in 40 ms windows centred at the frame times
    ``t0 + t / fps`` (s; a negative ``t0`` puts the first windows before the samples); −100
    where a window falls wholly outside the samples."""
    x = samples.astype(np.float64)
    half = int(0.02 * sr)
    env = []
    for t in range(frames):
        c = int(round((t0 + t / fps) * sr))
        # a window ending before sample 0 is empty (a negative stop would count from the end)
        w = x[max(0, c - half): c + half] if c + half > 0 else x[:0]
        env.append(10 * np.log10(np.mean(w ** 2) + 1e-10) if len(w) else -100.0)
    return np.asarray(env)


def loudness_r(speech: Audio, gap_gt: np.ndarray, fps: float) -> float:
    """Pearson r of the speech's RMS loudness (:func:`loudness_db`) with the pseudo ground
    truth's inner-lip gap."""
    env = loudness_db(speech.samples, speech.sample_rate, len(gap_gt), fps)
    if env.std() == 0 or gap_gt.std() == 0:
        return float("nan")
    return float(np.corrcoef(env, gap_gt)[0, 1])


@dataclasses.dataclass
class Case:
    """One clip: its reference half's style and motion, the second half's speech and truth."""

    name: str
    group: str
    style: Any
    reference: np.ndarray      # (T_r, V, 3) motion of the first half
    speech: Audio
    truth: Any                 # MeshSequence of the second half
    offset_frames: int = 0     # the audio's offset removed (> 0: the file's audio is late)
    bilabial_offset: int | None = None   # the forced alignment's check of it (model-free)
    offset_curve: tuple[float, ...] = ()  # r at each lag of the offset search (sync only)


def bilabial_offset(video: Path, seq: Any, max_frames: int = 12) -> int | None:
    """A model-free check of the AV offset: the shift k (frames; > 0 = audio late) at which the
    reconstruction's mouth is most closed during the forced alignment's /p b m/ phones
    (``real/align/<clip>.json``, made from the audio alone); None without an alignment."""
    path = REAL_ALIGN / f"{video.stem}.json"
    if not path.is_file():
        return None
    phones = [(s, e) for p, s, e in json.loads(path.read_text())["phones"]
              if p in ("P", "B", "M")]
    g = gap(seq.vertices)
    best: tuple[float, int] | None = None
    for k in range(-max_frames, max_frames + 1):
        mins = []
        for s, e in phones:   # the phone heard at [s, e] was seen k frames earlier
            a, b = int(s * seq.fps) - k, int(np.ceil(e * seq.fps)) - k
            a, b = max(a, 0), min(b, len(g))
            if b > a:
                mins.append(g[a:b].min())
        if mins and (best is None or np.mean(mins) < best[0]):
            best = (float(np.mean(mins)), k)
    return None if best is None else best[1]


# Each clip is split three ways (in sync, halves swapped, as the file is): its reconstruction,
# audio, /p b m/ check and offset are computed once per run, not once per way.
_CLIPS: dict[str, tuple[Any, np.ndarray, int, int | None]] = {}
_OFFSETS: dict[tuple[str, int], Any] = {}


def clip_inputs(video: Path) -> tuple[Any, np.ndarray, int, int | None]:
    """(reconstruction at 30 fps, audio from the container's start, its rate, the /p b m/
    check) of ``video``, read once per run."""
    key = str(video)
    if key not in _CLIPS:
        seq = _bench.reconstruct(video, 30.0)
        samples, sr = extract_audio(video, sr=16000)
        _CLIPS[key] = (seq, samples, sr, bilabial_offset(video, seq))
    return _CLIPS[key]


def clip_offset(video: Path, lm: Any) -> Any:
    """:func:`estimate_av_offset` of ``video`` with ``lm``, found once per run."""
    key = (str(video), id(lm))
    if key not in _OFFSETS:
        seq, samples, sr, _ = clip_inputs(video)
        _OFFSETS[key] = estimate_av_offset(seq, samples, sr, lm)
    return _OFFSETS[key]


def split_clip(video: Path, name: str, group: str, lm: Any, sync: bool = True,
               swap: bool = False) -> Case | None:
    """First half → style, second half → speech + truth; None for a too-short clip.

    ``sync``: the audio–video offset of the whole clip (:func:`estimate_av_offset`, the
    mean training style as the lip reader, so no style being compared has a say) is removed
    from the scored half's speech; False scores the file as it is. ``swap``: the other way
    round (second half → style, first half scored), the benchmark's second look."""
    seq, samples, sr, pbm = clip_inputs(video)
    half = seq.num_frames // 2
    if half < MIN_REFERENCE_FRAMES:
        return None
    first, second = seq.slice(0, half), seq.slice(half, seq.num_frames)
    ref, scored, t0 = (second, first, 0) if swap else (first, second, half)
    off = clip_offset(video, lm) if sync else None
    k = off.frames if off is not None else 0
    # the audio from the container's start (frame 0 is the first video frame; only talk_1's
    # video starts later, 33 ms, which the found k then includes); frame t is heard at
    # t / fps + k / fps_model
    shift = off.offset_s if off is not None else 0.0
    start, n = int(round((t0 / seq.fps + shift) * sr)), int(round(scored.duration * sr))
    x = samples[max(0, start):start + n]
    if start < 0:
        x = np.concatenate([np.zeros(-start, x.dtype), x])
    speech = Audio(samples=x, sample_rate=sr, source=str(video))
    style = extract_style([ref], lm, name=name)
    return Case(name, group, style, ref.vertices - ref.template, speech, scored, k,
                pbm, off.curve if off is not None else ())


def group_of(name: str) -> str:
    return "grid_s1 (seen)" if name.startswith("s1_") else \
        "GRID" if name.startswith("grid_") else "MEAD" if name.startswith("mead_") else "web"


class Baseline:
    """Statistics matching without a learned style (issue 13, item 1).

    m0 = the model's motion with S_r = the mean training centre (the speaker-independent
    motion); per region (lower / upper face, smooth masks) and axis, its deviations from its own
    per-vertex mean are scaled by RMS(reference deviations) / RMS(m0 deviations), clipped to
    [0.25, 4]; *rest* also replaces m0's per-vertex mean by the reference's."""

    def __init__(self, fm: Any, lm: Any) -> None:
        self.masks = list(region_masks(fm))
        self.lm = lm
        self.mean_style = lm.checkpoint.centres.double().mean(0).numpy()

    def neutral(self, style: Any) -> Any:
        pi = self.lm.primitive_weights(self.mean_style)
        return dataclasses.replace(style, name="mean training style",
                                   speaker_style=self.mean_style, primitive_weights=pi)

    def adapt(self, m0: np.ndarray, ref: np.ndarray, rest: bool) -> np.ndarray:
        """m0 (T, V, 3), ref (T_r, V, 3) motion → the baseline's (T, V, 3)."""
        mean0, mref = m0.mean(0), ref.mean(0)
        d0, dref = m0 - mean0, ref - mref
        field = np.ones(m0.shape[1:])
        for w in self.masks:
            sel = w > 0.5
            for a in range(3):
                s = np.sqrt(np.mean(dref[:, sel, a] ** 2)) / max(
                    np.sqrt(np.mean(d0[:, sel, a] ** 2)), 1e-12)
                field[:, a] += w * (float(np.clip(s, 0.25, 4.0)) - 1.0)
        return (mref if rest else mean0) + d0 * field


def score(case: Case, styles: list[Any], lm: Any, lips: np.ndarray,
          baseline: Baseline) -> dict[str, Any]:
    """LVE and gap r of ``case`` with each of ``styles`` (index 0 = its own) and the
    baselines."""
    gt = case.truth
    gm = gt.vertices - gt.template
    g_gt = gap(gt.vertices)
    lves, rs = [], []
    for st in styles:
        pred = animate(case.speech, [st], lm, on_warning=lambda m: None)
        T = min(pred.num_frames, gt.num_frames)
        lves.append(M.lve(gm[:T] * 1000, (pred.vertices[:T] - pred.template) * 1000, lips))
        g = gap(pred.vertices[:T])
        rs.append(float(np.corrcoef(g, g_gt[:T])[0, 1]) if g.std() > 0 else float("nan"))
    m0 = animate(case.speech, [baseline.neutral(case.style)], lm, on_warning=lambda m: None)
    T = min(m0.num_frames, gt.num_frames)
    m0m = m0.vertices[:T] - m0.template
    row = {"clip": case.name, "group": case.group, "frames": gt.num_frames,
           "av_offset_frames": case.offset_frames, "bilabial_offset": case.bilabial_offset,
           "reference_frames": int(case.reference.shape[0]),
           "own_lve_mm": lves[0], "other_lve_mm": float(np.mean(lves[1:])),
           "own_rank": 1 + int(sum(v < lves[0] for v in lves[1:])), "references": len(lves),
           "own_gap_r": rs[0], "other_gap_r": float(np.nanmean(rs[1:])),
           "loudness_gap_r": loudness_r(case.speech, g_gt, gt.fps),
           "mean_style_lve_mm": M.lve(gm[:T] * 1000, m0m * 1000, lips)}
    for key, rest in (("baseline_amplitude_lve_mm", False), ("baseline_rest_lve_mm", True)):
        row[key] = M.lve(gm[:T] * 1000, baseline.adapt(m0m, case.reference, rest) * 1000, lips)
    return row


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


def pairwise(X: np.ndarray) -> float:
    """Mean Euclidean distance over the pairs of rows of X."""
    return float(np.mean([np.linalg.norm(a - b) for i, a in enumerate(X) for b in X[i + 1:]]))


def style_space(cases: list[Case], lm: Any) -> dict[str, Any]:
    """Where the real references land: ``inspect`` rows and their spread vs the centres."""
    ck = lm.checkpoint
    rows = inspect_styles([c.style for c in cases], lm, top=3)
    S = np.array([c.style.speaker_style for c in cases])
    mu = ck.centres.double().numpy()
    synth = np.array([not n.startswith("grid_") for n in ck.speakers])
    dom = lm.network.primitive_weights(ck.centres).argmax(1).numpy()
    real_dom = [r["top_primitives"][0]["index"] for r in rows]
    out = {"real_norm": float(np.linalg.norm(S, axis=1).mean()),
           "centre_norm": float(np.linalg.norm(mu, axis=1).mean()),
           "real_pairwise": pairwise(S), "centre_pairwise": pairwise(mu),
           "synthetic_centre_pairwise": pairwise(mu[synth]) if synth.sum() > 1 else None,
           "real_dominant_primitives": sorted(set(real_dom)),
           "centre_dominant_primitives": sorted({int(i) for i in dom}),
           "references": [{"clip": c.name, "nearest": r["nearest_speakers"][0]["speaker"],
                           "distance": r["nearest_speakers"][0]["distance"],
                           "top_primitive": r["top_primitives"][0]["index"],
                           "top_weight": r["top_primitives"][0]["weight"],
                           "norm": r["style_norm"]} for c, r in zip(cases, rows, strict=True)]}
    out["spread_ratio"] = out["real_pairwise"] / out["centre_pairwise"]
    out["spread_leave_one_out"] = spread_leave_one_out(S, mu)
    return out


def consistency(names: list[str], first: np.ndarray, second: np.ndarray) -> dict[str, Any]:
    """Is the style a property of the person? The two halves' S_r of the same clips.

    Args:
        names: the N clips. first, second: (N, d_s) S_r of each clip's first / second half.
    Returns:
        ``same_clip`` (mean ‖S₁ᵢ − S₂ᵢ‖), ``other_clip`` (mean ‖S₁ᵢ − S₂ⱼ‖, i ≠ j), their
        ratio, ``reidentified`` (clips whose second-half style is nearer to their own first
        half's than to any other clip's; chance ≈ N / N = 1 clip) and each clip's ``rank``
        (1 = own first half nearest).
    """
    d = np.linalg.norm(second[:, None] - first[None], axis=-1)          # (N, N)
    n = len(names)
    off = ~np.eye(n, dtype=bool)
    ranks = [int((d[i] < d[i, i]).sum()) + 1 for i in range(n)]
    return {"same_clip": float(np.diag(d).mean()), "other_clip": float(d[off].mean()),
            "ratio": float(np.diag(d).mean() / d[off].mean()),
            "reidentified": int(sum(r == 1 for r in ranks)), "clips": n,
            "ranks": dict(zip(names, ranks, strict=True))}


def uncertainty(clusters: list[list[dict[str, Any]]], draws: int = 2000, seed: int = 0
                ) -> dict[str, Any]:
    """How sure are the two per-clip bars? A bootstrap over the clips.

    Twelve short clips decide the bars (four seeds of one recipe: 3-8/12 in the best quarter).
    The clips are resampled with replacement (each cluster, e.g. a clip's two halves, is drawn
    whole, so a clip is never split); each draw pools its rows as ``summary`` does.

    Args:
        clusters: C lists of rows (``own_lve_mm``, ``other_lve_mm``, ``own_rank``,
            ``references``). draws: bootstrap draws. seed: the generator's seed (fixed, so a
            re-run on the same rows gives the same numbers).
    Returns:
        ``margin_interval`` (5th and 95th percentile of 1 − own/other), ``p_margin_bar`` (the
        share of draws with a margin ≥ 5 %), ``quarter_interval`` (the same percentiles of the
        best-quarter share), ``p_quarter_bar`` (share of draws with ≥ half in the best
        quarter), ``clusters``, ``draws``.
    """
    own = np.array([sum(r["own_lve_mm"] for r in c) for c in clusters])
    other = np.array([sum(r["other_lve_mm"] for r in c) for c in clusters])
    quarter = np.array([sum(map(in_best_quarter, c)) for c in clusters], dtype=float)
    size = np.array([len(c) for c in clusters], dtype=float)
    idx = np.random.default_rng(seed).integers(0, len(clusters), (draws, len(clusters)))
    # the margin of pooled means: a ratio of sums (the row counts cancel), as ``summary``'s
    margin = 1 - own[idx].sum(1) / other[idx].sum(1)
    share = quarter[idx].sum(1) / size[idx].sum(1)
    return {"margin_interval": [float(x) for x in np.percentile(margin, [5, 95])],
            "p_margin_bar": float((margin >= 0.05).mean()),
            "quarter_interval": [float(x) for x in np.percentile(share, [5, 95])],
            "p_quarter_bar": float((share >= 0.5).mean()),
            "clusters": len(clusters), "draws": draws}


def spread_leave_one_out(S: np.ndarray, mu: np.ndarray) -> list[float]:
    """The spread ratio's range when one real reference is left out.

    Args:
        S: (N, d_s) the real references' S_r. mu: (K, d_s) the training centres.
    Returns:
        [min, max] of pairwise(S without row i) / pairwise(mu) over i.
    """
    c = pairwise(mu)
    r = [pairwise(np.delete(S, i, axis=0)) / c for i in range(len(S))]
    return [float(min(r)), float(max(r))]


def in_best_quarter(row: dict[str, Any]) -> bool:
    """Does the row's own style rank in the best quarter of its references (at least rank 1)?"""
    return row["own_rank"] <= max(1, row["references"] // 4)


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def mean(k: str) -> float:
        return float(np.nanmean([r[k] for r in rows]))

    n = len(rows)
    quarter = [in_best_quarter(r) for r in rows]
    own, other = mean("own_lve_mm"), mean("other_lve_mm")
    return {"clips": n, "own_lve_mm": own, "other_lve_mm": other,
            "own_below_other": 1 - own / other, "own_better": int(sum(
                r["own_lve_mm"] < r["other_lve_mm"] for r in rows)),
            "best_quarter": int(sum(quarter)), "own_gap_r": mean("own_gap_r"),
            "loudness_gap_r": mean("loudness_gap_r"), "mean_style_lve_mm": mean(
                "mean_style_lve_mm"),
            "baseline_amplitude_lve_mm": mean("baseline_amplitude_lve_mm"),
            "baseline_rest_lve_mm": mean("baseline_rest_lve_mm")}


def group_table(groups: dict[str, Any], s: dict[str, Any]) -> list[str]:
    """The per-group means as markdown table lines (the 12 real clips last)."""
    lines = ["| group | clips | LVE own | LVE other | own below other | own better | "
             "best quarter | baseline amp. | baseline + rest | gap r own | loudness r |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g, x in list(groups.items()) + [(f"**all {s['clips']} real clips**", s)]:
        lines.append(f"| {g} | {x['clips']} | {x['own_lve_mm']:.2f} | {x['other_lve_mm']:.2f} "
                     f"| {x['own_below_other']:.1%} | {x['own_better']}/{x['clips']} | "
                     f"{x['best_quarter']}/{x['clips']} | {x['baseline_amplitude_lve_mm']:.2f} "
                     f"| {x['baseline_rest_lve_mm']:.2f} | {x['own_gap_r']:.3f} | "
                     f"{x['loudness_gap_r']:.3f} |")
    return lines


def markdown(res: dict[str, Any]) -> str:
    s, sp = res["summary"], res["style_space"]
    lines = ["# Style from real video", "",
             _bench.generated_by("benchmarks/real_media_check.py", res["date"], res["machine"])
             + f"; checkpoint `{res['checkpoint']}`.", "",
             "Per clip: first half (video) → style; second half's audio → animation; the "
             "front end's reconstruction of the second half is the pseudo ground truth (LVE on "
             "the lips, mm). *own* = the clip's own style; *other* = the mean over the other "
             "references' styles (the other real clips; for the grid_s1 rows, the 12 real "
             "clips); *rank* = the own style's place among all references (1 = best); "
             "*mean style* = the model with the mean training style; *baseline amp.* / "
             "*+ rest* = statistics matching without a learned style (the mean-style motion "
             "rescaled per region and axis to the reference's amplitude; + its per-vertex "
             "mean moved to the reference's); *loudness r* = the loudness envelope's "
             "correlation with the truth's inner-lip gap (the scale a model must beat). "
             f"Reference rule: the first half, whatever its length; clips under "
             f"{2 * MIN_REFERENCE_FRAMES} frames are skipped"
             + (f" ({', '.join(res['skipped'])})" if res["skipped"] else " (none were)") + ".",
             "",
             "",
             "Audio–video offset: each clip's offset is found once with `model.sync."
             "estimate_av_offset` (the model with the *mean training style* as the lip reader, "
             "searched over ±400 ms, so none of the compared styles has a say) and removed from "
             "the second half's speech (*AV offset*: frames at 30 fps, > 0 = the file's audio "
             "is late). The MEAD samples' audio is 5 frames (167 ms) behind their picture; "
             "scored as the files are, every style is out of step with the truth there. A "
             "model-free check where `real/align` has the clip's phones: the shift at which "
             "the reconstructed mouth is most closed during the forced alignment's /p b m/ "
             "(*/p b m/ check*). The uncorrected results follow the bars. The search's "
             "curves: [av_offsets.png](av_offsets.png).",
             "",
             "| clip | frames | AV offset | /p b m/ check | LVE own | LVE other | own rank | "
             "mean style | baseline amp. | baseline + rest | gap r own | loudness r |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        b = r["bilabial_offset"]
        lines.append(f"| {r['clip']} | {r['frames']} | {r['av_offset_frames']:+d} | "
                     f"{'–' if b is None else f'{b:+d}'} | "
                     f"{r['own_lve_mm']:.2f} | "
                     f"{r['other_lve_mm']:.2f} | {r['own_rank']}/{r['references']} | "
                     f"{r['mean_style_lve_mm']:.2f} | {r['baseline_amplitude_lve_mm']:.2f} | "
                     f"{r['baseline_rest_lve_mm']:.2f} | {r['own_gap_r']:.3f} | "
                     f"{r['loudness_gap_r']:.3f} |")
    lines += ["", "Per group (means):", "", *group_table(res["groups"], s)]
    b = res["bars"]

    def met(k: str) -> str:
        return "**met**" if b[k] else "**not met**"

    unseen = [r for r in res["rows"] if r["group"] != "grid_s1 (seen)"
              and r["clip"] not in SEEN_CLIPS]
    u = summary(unseen) if unseen else None
    lines += ["", f"Bars (the {s['clips']} real clips)"
              + (f"; {s['clips'] - u['clips']} of them (`"
                 + "`, `".join(r["clip"] for r in res["rows"][: s["clips"]]
                              if r not in unseen) + "`) is speaker s1 (a sentence of the "
                 "held-out split; real/README.md), the seen speaker; without it: own "
                 f"{u['own_lve_mm']:.2f} vs other {u['other_lve_mm']:.2f} mm "
                 f"({u['own_below_other']:.1%}), best quarter {u['best_quarter']}/{u['clips']}"
                 if u is not None and u["clips"] < s["clips"] else "") + ":", "",
              f"- own-style LVE ≥ 5 % below other: {s['own_below_other']:.1%} — "
              f"{met('own_5pct_below_other')}",
              f"- own style in the best quarter (rank ≤ {res['quarter_rank']}) for at least "
              f"half of the clips: {s['best_quarter']}/{s['clips']} — {met('best_quarter')}",
              f"- learned style beats the statistics-matching baselines: own "
              f"{s['own_lve_mm']:.2f} mm vs amplitude {s['baseline_amplitude_lve_mm']:.2f} / "
              f"+ rest {s['baseline_rest_lve_mm']:.2f} mm — {met('beats_baseline')}",
              f"- real styles spread ≥ 70 % of the training speakers', > 2 dominant "
              f"primitives: {sp['spread_ratio']:.0%} of all {res['num_centres']} training "
              f"speakers' centres" + (
                  f" ({sp['real_pairwise'] / sp['synthetic_centre_pairwise']:.0%} of the "
                  "synthetic speakers' alone; the bar is read against all)"
                  if sp["synthetic_centre_pairwise"] else "")
              + f", {len(sp['real_dominant_primitives'])} "
              f"({sp['real_dominant_primitives']}) — {met('spread')}",
              f"- (issue 6) mean inner-lip gap r ≥ 0.35: {s['own_gap_r']:.3f} — "
              f"{met('gap_r')}", ""]
    sure = res.get("uncertainty")
    if sure:
        f, bh = sure["reference_first_half"], sure["both_halves"]
        loo = sp.get("spread_leave_one_out")
        lines += [f"How sure (a bootstrap over the clips, {f['draws']} draws, `uncertainty`): "
                  f"own below other, 90 % interval {f['margin_interval'][0]:.1%} to "
                  f"{f['margin_interval'][1]:.1%}, ≥ 5 % in {f['p_margin_bar']:.0%} of the "
                  f"draws; best-quarter share {f['quarter_interval'][0]:.0%} to "
                  f"{f['quarter_interval'][1]:.0%}, ≥ half in {f['p_quarter_bar']:.0%}. Both "
                  f"halves in turn (each clip drawn with both its halves): "
                  f"{bh['margin_interval'][0]:.1%} to {bh['margin_interval'][1]:.1%} "
                  f"(≥ 5 % in {bh['p_margin_bar']:.0%}), best-quarter share "
                  f"{bh['quarter_interval'][0]:.0%} to {bh['quarter_interval'][1]:.0%} (≥ half "
                  f"in {bh['p_quarter_bar']:.0%})."
                  + (f" The spread with any one reference left out: {loo[0]:.0%} to "
                     f"{loo[1]:.0%}." if loo else ""), ""]
    sw = res["swapped"]
    a, bo = sw["summary"], sw["both"]
    lines += ["### A second look: the other half as the reference", "",
              "The same 12 clips with the halves swapped (second half → style, first half's "
              "speech scored against the first half; offsets removed), to see how much the "
              "bars above depend on which half is the reference: own "
              f"{a['own_lve_mm']:.2f} vs other {a['other_lve_mm']:.2f} mm "
              f"({a['own_below_other']:.1%}), best quarter {a['best_quarter']}/{a['clips']}, "
              f"own better {a['own_better']}/{a['clips']}; both halves in turn "
              f"({bo['clips']} cases): {bo['own_below_other']:.1%} below other, best quarter "
              f"{bo['best_quarter']}/{bo['clips']}. Per clip own / other, rank: " + "; ".join(
                  f"{r['clip']} {r['own_lve_mm']:.2f} / {r['other_lve_mm']:.2f}, "
                  f"{r['own_rank']}" for r in sw["rows"]) + ".", ""]
    co = sw.get("consistency")
    if co:
        lines += ["Is the style the person's? The two halves' styles of the same clip lie "
                  f"{co['same_clip']:.2f} apart in style space, a half of another clip "
                  f"{co['other_clip']:.2f} (ratio {co['ratio']:.2f}; 1 = no better than "
                  "another person); the second half's style is nearest to its own first "
                  f"half's for {co['reidentified']}/{co['clips']} clips (chance about 1). "
                  "Rank of the own first half per clip: " + ", ".join(
                      f"{k} {v}" for k, v in co["ranks"].items()) + ".", ""]
    un = res["unsynced"]
    us, ub = un["summary"], un["bars"]
    lines += ["### As the files are (no offset removed)", "",
              "Per clip own / other LVE, own rank: " + "; ".join(
                  f"{r['clip']} {r['own_lve_mm']:.2f} / {r['other_lve_mm']:.2f}, "
                  f"{r['own_rank']}" for r in un["rows"]) + ".", "",
              *group_table(un["groups"], us), "",
              f"Bars as the files are: own {us['own_below_other']:.1%} below other ("
              f"{'met' if ub['own_5pct_below_other'] else 'not met'}), best quarter "
              f"{us['best_quarter']}/{us['clips']} ("
              f"{'met' if ub['best_quarter'] else 'not met'}), baselines "
              f"{us['baseline_amplitude_lve_mm']:.2f} / {us['baseline_rest_lve_mm']:.2f} vs own "
              f"{us['own_lve_mm']:.2f} mm ({'met' if ub['beats_baseline'] else 'not met'}), "
              f"gap r {us['own_gap_r']:.3f}.", "",
              "## The real references in style space (`inspect`)", "",
              f"S_r of the {len(sp['references'])} real references: mean norm "
              f"{sp['real_norm']:.2f} (the {res['num_centres']} training centres μ: "
              f"{sp['centre_norm']:.2f}); mean pairwise distance {sp['real_pairwise']:.2f} vs "
              f"{sp['centre_pairwise']:.2f} between the centres"
              + (f" ({sp['synthetic_centre_pairwise']:.2f} between the synthetic ones)"
                 if sp["synthetic_centre_pairwise"] is not None else "")
              + f"; dominant primitives of the real references {sp['real_dominant_primitives']}"
              f", of the centres {sp['centre_dominant_primitives']}.", "",
              "| reference | nearest training speaker | distance | top primitive (π) | "
              "‖S_r‖ |", "|---|---|---|---|---|"]
    for r in sp["references"]:
        lines.append(f"| {r['clip']} | {r['nearest']} | {r['distance']:.2f} | "
                     f"{r['top_primitive']} ({r['top_weight']:.2f}) | {r['norm']:.2f} |")
    t = res["timing_s"]
    lines += ["", "Wall time (API): " + ", ".join(
        f"{k} {v:.1f} s" for k, v in t.items() if not k.startswith("cli_"))
        + (" (front-end reconstructions read from `$STYLESPEAKER_RECON_CACHE`)"
           if res.get("recon_cache") else ""), "",
        "Wall time of each CLI command (a fresh process each, one clip, `"
        + res["cli_clip"] + "`): " + ", ".join(
            f"`{k[4:-2]}` {v:.1f} s" for k, v in t.items() if k.startswith("cli_")), ""]
    return "\n".join(lines)


def prepare(clips: list[Path], seen_ids: list[str], lm: Any, sync: bool
            ) -> tuple[list[Case], list[Case], list[str]]:
    """The real clips' and the held-out grid_s1 sentences' cases, and the skipped names."""
    cases, seen, skipped = [], [], []
    for clip in clips:
        c = split_clip(clip, clip.name, group_of(clip.name), lm, sync)
        (cases.append(c) if c is not None else skipped.append(clip.name))
    for cid in seen_ids:
        c = split_clip(_bench.GRID_S1 / "video" / f"{cid}.mpg", f"s1_{cid}", "grid_s1 (seen)",
                       lm, sync)
        (seen.append(c) if c is not None else skipped.append(f"s1_{cid}"))
    return cases, seen, skipped


def score_all(cases: list[Case], seen: list[Case], lm: Any, lips: np.ndarray,
              baseline: Baseline) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows of the real clips (the others' styles as the others) and of the seen sentences
    (the real clips' styles as the others)."""
    rows = [score(c, [c.style, *[o.style for o in cases if o is not c]], lm, lips, baseline)
            for c in cases]
    seen_rows = [score(c, [c.style, *[o.style for o in cases]], lm, lips, baseline)
                 for c in seen]
    return rows, seen_rows


def group_summaries(rows: list[dict[str, Any]], seen_rows: list[dict[str, Any]]
                    ) -> dict[str, Any]:
    groups: dict[str, Any] = {}
    for g in ("GRID", "MEAD", "web"):
        sel = [r for r in rows if r["group"] == g]
        if sel:
            groups[g] = summary(sel)
    if seen_rows:
        groups["grid_s1 held-out (seen)"] = summary(seen_rows)
    return groups


def bars_of(s: dict[str, Any], sp: dict[str, Any]) -> dict[str, bool]:
    return {"own_5pct_below_other": s["own_below_other"] >= 0.05,
            "best_quarter": s["best_quarter"] * 2 >= s["clips"],
            "beats_baseline": s["own_lve_mm"] < min(s["baseline_amplitude_lve_mm"],
                                                    s["baseline_rest_lve_mm"]),
            "spread": sp["spread_ratio"] >= 0.7 and len(sp["real_dominant_primitives"]) > 2,
            "gap_r": s["own_gap_r"] >= 0.35}


def plot_offsets(cases: list[Case], png: Path) -> None:
    """The offset search's r-vs-lag curve of each real clip (its maximum marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=110)
    for c in cases:
        r = np.asarray(c.offset_curve)
        lags = (np.arange(len(r)) - (len(r) - 1) // 2) / 30.0 * 1000
        line, = ax.plot(lags, r, lw=1.4 if c.group == "MEAD" else 0.9,
                        ls="-" if c.group != "web" else "--", label=c.name)
        ax.plot(lags[np.nanargmax(r)], np.nanmax(r), "o", color=line.get_color(), ms=4)
    ax.axvline(0, color="grey", lw=0.6)
    ax.set_xlabel("audio offset (ms; > 0 = the file's audio is late)")
    ax.set_ylabel("inner-lip gap r (model vs reconstruction)")
    ax.set_title("Audio–video offset search on the real videos (model.sync)")
    ax.legend(fontsize=6.5, ncol=2, loc="lower left")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True)
    ap.add_argument("--grid-s1", type=int, default=50,
                    help="held-out grid_s1 sentences to score as the seen speaker (0 = none)")
    ap.add_argument("--no-cli", action="store_true", help="skip the CLI timings")
    args = ap.parse_args()
    args.checkpoint = _bench.checkpoint_or_default(args.checkpoint)
    _bench.set_threads(1)
    lm = load_model(args.checkpoint, "cpu")
    fm = load_face_model()
    lips = fm.regions["lips"]
    baseline = Baseline(fm, lm)
    t0 = time.time()
    clips = _bench.real_clips()
    seen_ids = grid_s1_validation_ids()[: args.grid_s1]
    cases, seen, skipped = prepare(clips, seen_ids, lm, sync=True)
    t_prep = time.time() - t0
    plot_offsets(cases, Path(args.out) / "av_offsets.png")
    rows, seen_rows = score_all(cases, seen, lm, lips, baseline)
    groups = group_summaries(rows, seen_rows)
    s = summary(rows)
    sp = style_space(cases, lm)
    quarter = max(1, len(cases) // 4)
    bars = bars_of(s, sp)
    # the second look: the other half as the reference (the real clips only)
    swapped = [c for c in (split_clip(clip, clip.name, group_of(clip.name), lm, swap=True)
                           for clip in clips) if c is not None]
    sw_rows, _ = score_all(swapped, [], lm, lips, baseline)
    both = summary(rows + sw_rows)
    firsts = {c.name: c.style.speaker_style for c in cases}
    paired = [c for c in swapped if c.name in firsts]
    by_clip = {r["clip"]: [r] for r in rows}
    for r in sw_rows:
        by_clip.setdefault(r["clip"], []).append(r)
    sure = {"reference_first_half": uncertainty([[r] for r in rows]),
            "both_halves": uncertainty(list(by_clip.values()))}
    cons = consistency([c.name for c in paired], np.array([firsts[c.name] for c in paired]),
                       np.array([c.style.speaker_style for c in paired]))
    # the same with the files' audio as it is (no offset removed): given beside
    raw_cases, raw_seen, _ = prepare(clips, seen_ids, lm, sync=False)
    raw_rows, raw_seen_rows = score_all(raw_cases, raw_seen, lm, lips, baseline)
    unsynced = {"groups": group_summaries(raw_rows, raw_seen_rows), "summary": summary(
        raw_rows), "bars": bars_of(summary(raw_rows), sp),
        "rows": [{k: r[k] for k in ("clip", "own_lve_mm", "other_lve_mm", "own_rank")}
                 for r in raw_rows]}
    timing = {"reconstruct+extract_s": t_prep, "score_s": time.time() - t0 - t_prep}
    if not args.no_cli:
        timing.update(cli_commands(clips[-1], args.checkpoint))
    res = {"date": _bench.timestamp(), "checkpoint": args.checkpoint,
           "machine": f"{_bench.machine_torch()}, 1 thread", "rows": rows + seen_rows,
           "groups": groups, "summary": s, "bars": bars, "style_space": sp,
           "uncertainty": sure, "unsynced": unsynced, "swapped": {
               "rows": [{k: r[k] for k in ("clip", "own_lve_mm", "other_lve_mm", "own_rank")}
                        for r in sw_rows], "summary": summary(sw_rows), "both": both,
               "consistency": cons},
           "quarter_rank": quarter, "num_centres": int(len(lm.checkpoint.speakers)),
           "skipped": skipped, "timing_s": timing, "cli_clip": clips[-1].name,
           "recon_cache": bool(os.environ.get(_bench.RECON_CACHE_ENV)),
           "wall_s": time.time() - t0}
    text = markdown(res)
    _bench.write_report(args.out, "real_media", text, res, indent=1, newline=False)
    print(text)


if __name__ == "__main__":
    main()
