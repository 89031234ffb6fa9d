"""Evidence that the synthetic corpus has the properties issue 4 item 8 asks for.

    .venv/bin/python benchmarks/corpus_evidence.py            # default corpus (36 + 8 × 40)
    .venv/bin/python benchmarks/corpus_evidence.py --small    # 4 + 2 × 6, a quick look
    .venv/bin/python benchmarks/corpus_evidence.py --corpus DIR   # measure an existing corpus

A corpus is generated (seeded) into a temporary folder and measured:

1. **Styles are recoverable.** Per speaker, motion statistics of that speaker's sentences
   (:func:`utterance_stats`: mesh lip gap, region RMS, mouth-corner offsets, left/right
   asymmetry, rig-weight levels, blink rate and duration, brow activity, smoothness, lip-audio
   lag by cross-correlation with the audio envelope) are regressed onto every scalar
   :class:`~stylespeaker.model.corpus.styles.SpeakerStyle` parameter with ridge regression,
   cross-validated leave-one-speaker-out (:func:`style_regression`); R² with a speaker
   bootstrap 95 % CI against a permutation null. FFE (paper eq. 13) between sequences of the
   same speaker vs of different speakers (:func:`ffe_within_between`).
2. **Audio conditions change motion within a speaker.** The same sentences re-synthesised and
   re-articulated at −6 / 0 / +6 dB and rate 0.8 / 1 / 1.25 (:func:`condition_sweep`); lip
   distance over time (the paper's Figure 5) and amplitude per condition.
3. **Lips close on p/b/m.** Inner-lip gap on the mesh (vertices 13/14) at each phone's centre,
   shifted by the speaker's visual lead, per phone class (:func:`closure_by_class`).
4. **Synthetic vs real speech.** Phone durations per class, speaking rate, pitch (YIN, numpy)
   and loudness dynamics of the real recordings vs the synthetic utterances
   (:func:`speech_comparison`).

Writes ``docs/benchmarks/corpus_evidence.json``, ``docs/images/corpus_*.png`` and
``docs/corpus_evidence.md``. Everything random is seeded; the numbers are reproducible on the
same software stack.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from stylespeaker.model.corpus import tts  # noqa: E402
from stylespeaker.model.corpus.articulation import (  # noqa: E402
    LIP_GAP_VERTICES,
    articulate,
    load_phone_json,
)
from stylespeaker.model.corpus.layout import read_wav  # noqa: E402
from stylespeaker.model.corpus.phonemes import lookup  # noqa: E402
from stylespeaker.model.corpus.styles import (  # noqa: E402
    STYLE_RANGES,
    SpeakerStyle,
    SpeechCondition,
)
from stylespeaker.model.corpus.synth import BASE_RATE_WPM, BASE_VOLUME, synth_corpus  # noqa: E402
from stylespeaker.model.corpus.tts import PhoneSegment  # noqa: E402
from stylespeaker.model.datasets import DatasetIndex, open_dataset  # noqa: E402
from stylespeaker.reconstruction.face_model import load_face_model  # noqa: E402

REAL_SPEECH = _bench.REAL_SPEECH
FFE_BINS = 20
"""FFE uses rfft bins 0..19 (ARCHITECTURE.md, Metrics)."""
CLOSED_MM = 0.5
"""A phone counts as "lips closed" when the mesh's inner-lip gap is at most this (mm)."""
PHONE_CLASSES = ("bilabial", "labiodental", "rounded", "open_vowel", "other")
"""Classes of the closure table (phonemes.Viseme.phone_class; the rest is "other")."""
DURATION_CLASSES = ("bilabial", "labiodental", "rounded", "open_vowel", "other_vowel",
                    "other_consonant")
"""Classes of the phone-duration comparison (vowels and consonants split in "other")."""
LOUDNESS_DB = (-6.0, 0.0, 6.0)
RATES = (0.8, 1.0, 1.25)


# ----------------------------------------------------------------------------- helpers

def _ci(values: np.ndarray, rng: np.random.Generator, n_boot: int = 2000,
        stat: Any = np.mean) -> tuple[float, float]:
    """Percentile bootstrap 95 % CI of ``stat`` over the first axis of ``values``."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) < 2:
        x = float(stat(v)) if len(v) else float("nan")
        return x, x
    idx = rng.integers(0, len(v), size=(n_boot, len(v)))
    boots = np.array([stat(v[i]) for i in idx])
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(lo), float(hi)


def _r(x: float, nd: int = 3) -> float:
    return float(round(float(x), nd))


def _side_masks(template: np.ndarray, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of ``region`` on the subject's left (x > 0) and right (x < 0)."""
    x = template[region, 0]
    return region[x > 1e-4], region[x < -1e-4]


@dataclass(frozen=True)
class Geometry:
    """Vertex sets the statistics use (from the face model's regions and template)."""

    lips: np.ndarray
    jaw: np.ndarray
    upper_face: np.ndarray
    eyebrows: np.ndarray
    lips_left: np.ndarray
    lips_right: np.ndarray
    corner_left: int
    corner_right: int


def face_geometry(face_model: Any = None) -> Geometry:
    """Regions of the default face model; mouth corners = lip vertices of extreme x."""
    fm = face_model or load_face_model()
    tpl = fm.arrays.template.astype(np.float64)
    lips = fm.regions["lips"]
    left, right = _side_masks(tpl, lips)
    return Geometry(lips=lips, jaw=fm.regions["jaw"], upper_face=fm.regions["upper_face"],
                    eyebrows=fm.regions["eyebrows"], lips_left=left, lips_right=right,
                    corner_left=int(lips[np.argmax(tpl[lips, 0])]),
                    corner_right=int(lips[np.argmin(tpl[lips, 0])]))


def lip_gap_mm(vertices: np.ndarray) -> np.ndarray:
    """(T,) inner-lip gap on the mesh, mm: y(vertex 13) − y(vertex 14) of (T, V, 3) metres."""
    up, lo = LIP_GAP_VERTICES
    return (vertices[:, up, 1] - vertices[:, lo, 1]).astype(np.float64) * 1000.0


def audio_envelope_db(audio: np.ndarray, sr: int, n_frames: int, fps: float,
                      win_s: float = 0.03) -> np.ndarray:
    """(n_frames,) RMS level in dB of ``win_s`` windows centred at each frame's time."""
    half = int(win_s * sr / 2)
    centres = (np.arange(n_frames) / fps * sr).astype(np.int64)
    pad = np.pad(audio.astype(np.float64), (half, half + 1))
    c2 = np.concatenate([[0.0], np.cumsum(pad ** 2)])
    lo = np.clip(centres, 0, len(pad) - 1)
    hi = np.clip(centres + 2 * half, 0, len(pad) - 1)
    ms = (c2[hi] - c2[lo]) / max(2 * half, 1)
    return 10.0 * np.log10(ms + 1e-10)


def xcorr_curve(motion: np.ndarray, envelope: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised cross-correlation c[k] = corr(motion[i], envelope[i + k]), k = −L..L.

    A positive peak lag means the motion happens *before* the sound (a visual lead).
    """
    m = (motion - motion.mean()) / (motion.std() + 1e-9)
    e = (envelope - envelope.mean()) / (envelope.std() + 1e-9)
    n = len(m)
    out = np.zeros(2 * max_lag + 1)
    for j, k in enumerate(range(-max_lag, max_lag + 1)):
        if k >= 0:
            a, b = m[:n - k], e[k:]
        else:
            a, b = m[-k:], e[:n + k]
        out[j] = float(np.mean(a * b)) if len(a) > 2 else 0.0
    return out


def peak_lag(curve: np.ndarray) -> float:
    """Lag (frames, sub-frame by parabolic interpolation) of the maximum of a curve over
    lags −L..L."""
    L = (len(curve) - 1) // 2
    j = int(np.argmax(curve))
    off = 0.0
    if 0 < j < len(curve) - 1:
        a, b, c = curve[j - 1], curve[j], curve[j + 1]
        den = a - 2 * b + c
        off = 0.5 * (a - c) / den if den < 0 else 0.0
    return float(j - L + off)


# ----------------------------------------------------------------------------- 1. styles

def utterance_stats(vertices: np.ndarray, template: np.ndarray, coeffs: np.ndarray,
                    shape_names: Sequence[str], audio: np.ndarray, sr: int, fps: float,
                    geo: Geometry) -> dict[str, Any]:
    """Motion statistics of one utterance (mm for the mesh, rig weights for coefficients).

    Returns a dict of scalar statistics plus ``_xcorr`` (gap/envelope cross-correlation over
    ±6 frames), ``_blinks`` (blink count) and ``_blink_frames`` (frames with eyelids > 0.25),
    which :func:`speaker_stats` pools over a speaker's sentences.
    """
    col = {n: i for i, n in enumerate(shape_names)}

    def c(name: str) -> np.ndarray:
        return coeffs[:, col[name]].astype(np.float64)

    disp = (vertices.astype(np.float64) - template[None].astype(np.float64)) * 1000.0  # mm
    gap = lip_gap_mm(vertices)
    env = audio_envelope_db(audio, sr, len(gap), fps)
    quiet = env < env.max() - 35.0

    def rms(idx: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum(disp[:, idx] ** 2, axis=-1))))

    def dyn(idx: np.ndarray) -> float:  # motion about its own mean (removes constant habits)
        d = disp[:, idx] - disp[:, idx].mean(0, keepdims=True)
        return float(np.sqrt(np.mean(np.sum(d ** 2, axis=-1))))

    cl, cr = disp[:, geo.corner_left], disp[:, geo.corner_right]
    ll, lr = dyn(geo.lips_left), dyn(geo.lips_right)
    jaw = c("jawOpen")
    stretch_l, stretch_r = c("mouthStretchLeft"), c("mouthStretchRight")
    press = c("mouthPressLeft") + c("mouthPressRight")
    brow_in, brow_out = c("browInnerUp"), c("browOuterUpLeft") + c("browOuterUpRight")
    brow = brow_in + brow_out
    brow_dyn = brow - np.percentile(brow, 10)
    blink = c("eyeBlinkLeft")
    above = blink > 0.5
    blinks = int(np.sum(above[1:] & ~above[:-1]) + int(above[0]))
    dj = np.diff(jaw)
    peaks = jaw[1:-1][(jaw[1:-1] > jaw[:-2]) & (jaw[1:-1] >= jaw[2:]) & (jaw[1:-1] > 0.05)]
    s: dict[str, Any] = {
        "gap_mean_mm": float(gap.mean()),
        "gap_p95_mm": float(np.percentile(gap, 95)),
        "gap_std_mm": float(gap.std()),
        "gap_min_mm": float(np.percentile(gap, 2)),
        "lips_rms_mm": rms(geo.lips),
        "lips_dyn_mm": dyn(geo.lips),
        "jaw_dyn_mm": dyn(geo.jaw),
        "upper_face_dyn_mm": dyn(geo.upper_face),
        "brows_dyn_mm": dyn(geo.eyebrows),
        "brows_mean_y_mm": float(disp[:, geo.eyebrows, 1].mean()),
        "corner_y_mm": float(0.5 * (cl[:, 1] + cr[:, 1]).mean()),
        "corner_out_mm": float(0.5 * (cl[:, 0] - cr[:, 0]).mean()),
        "corner_z_mm": float(0.5 * (cl[:, 2] + cr[:, 2]).mean()),
        "lip_protrusion_p95_mm": float(np.percentile(disp[:, geo.lips, 2].mean(1), 95)),
        "asym_lips": float((ll - lr) / (ll + lr + 1e-9)),
        "asym_corner_x_mm": float((cl[:, 0] + cr[:, 0]).mean()),
        "jaw_mean": float(jaw.mean()),
        "jaw_p95": float(np.percentile(jaw, 95)),
        "pucker_p95": float(np.percentile(c("mouthPucker"), 95)),
        "funnel_p95": float(np.percentile(c("mouthFunnel"), 95)),
        "stretch_p95": float(np.percentile(stretch_l + stretch_r, 95)),
        "stretch_asym": float((stretch_l.sum() - stretch_r.sum())
                              / (stretch_l.sum() + stretch_r.sum() + 1e-9)),
        "smile_mean": float((c("mouthSmileLeft") + c("mouthSmileRight")).mean()),
        "smile_min": float((c("mouthSmileLeft") + c("mouthSmileRight")).min()),
        "frown_mean": float((c("mouthFrownLeft") + c("mouthFrownRight")).mean()),
        "dimple_p95": float(np.percentile(c("mouthDimpleLeft") + c("mouthDimpleRight"), 95)),
        "press_max": float(press.max()),
        "press_p99": float(np.percentile(press, 99)),
        "close_p95": float(np.percentile(c("mouthClose"), 95)),
        "brow_down_mean": float((c("browDownLeft") + c("browDownRight")).mean()),
        "brow_inner_p10": float(np.percentile(brow_in, 10)),
        "brow_dyn_p95": float(np.percentile(brow_dyn, 95)),
        "brow_active_frac": float(np.mean(brow_dyn > 0.05)),
        "brow_inner_share": float(np.sum(np.maximum(brow_in - np.percentile(brow_in, 10), 0))
                                  / (np.sum(np.maximum(brow_dyn, 0)) + 1e-6)),
        "jaw_smoothness": float(dj.std() / (jaw.std() + 1e-9)),
        "gap_rise_fall_skew": float(np.mean(np.diff(gap) ** 3) / (np.diff(gap).std() ** 3
                                                                    + 1e-9)),
        "jaw_peak_cv": float(peaks.std() / (peaks.mean() + 1e-9)) if len(peaks) > 2 else 0.0,
        "quiet_jaw_std": float(jaw[quiet].std()) if quiet.sum() > 3 else 0.0,
        "quiet_pucker_mean": float(c("mouthPucker")[quiet].mean()) if quiet.sum() > 3 else 0.0,
        "_xcorr": xcorr_curve(gap, env, 6),
        "_blinks": blinks,
        "_blink_frames": int(np.sum(blink > 0.25)),
        "_frames": len(gap),
    }
    return s


def speaker_stats(utts: list[dict[str, Any]], fps: float) -> dict[str, float]:
    """Pool one speaker's utterance statistics: means of the scalars, blink rate
    (blinks/min), mean blink duration (ms) and lip-audio lag (ms, positive = motion leads)."""
    keys = [k for k in utts[0] if not k.startswith("_")]
    out = {k: float(np.mean([u[k] for u in utts])) for k in keys}
    frames = sum(u["_frames"] for u in utts)
    blinks = sum(u["_blinks"] for u in utts)
    out["blink_rate_per_min"] = blinks / (frames / fps / 60.0)
    out["blink_duration_ms"] = (sum(u["_blink_frames"] for u in utts) / max(blinks, 1)
                                * 1000.0 / fps)
    curve = np.mean([u["_xcorr"] for u in utts], axis=0)
    out["lip_audio_lag_ms"] = peak_lag(curve) * 1000.0 / fps
    return out


def _ridge_loo_alpha(X: np.ndarray, Y: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """Per column of Y, the alpha of ``alphas`` with the smallest closed-form leave-one-out
    error of ridge on (centred) X; returns (n_targets,) alphas."""
    U, s, _ = np.linalg.svd(X, full_matrices=False)
    best = np.full(Y.shape[1], np.inf)
    out = np.zeros(Y.shape[1])
    Uy = U.T @ Y
    for a in alphas:
        d = s ** 2 / (s ** 2 + a)
        fit = U @ (d[:, None] * Uy)
        h = (U ** 2) @ d + 1.0 / len(X)  # + intercept
        err = np.mean(((Y - fit) / (1.0 - h)[:, None]) ** 2, axis=0)
        better = err < best
        best[better], out[better] = err[better], a
    return out


def cv_ridge_predictions(X: np.ndarray, Y: np.ndarray,
                         alphas: np.ndarray | None = None) -> np.ndarray:
    """Leave-one-speaker-out predictions of every column of Y (n × m) from X (n × p).

    In each fold the features are standardised on the training speakers, the ridge penalty is
    chosen per target by closed-form LOO on the training speakers, and the held-out speaker is
    predicted. Rows are speakers, so this is leave-speakers-out cross-validation.
    """
    alphas = np.logspace(-2, 4, 13) if alphas is None else alphas
    n = len(X)
    pred = np.zeros_like(Y, dtype=np.float64)
    for i in range(n):
        tr = np.arange(n) != i
        mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-9
        Xt = (X[tr] - mu) / sd
        ym = Y[tr].mean(0)
        Yt = Y[tr] - ym
        a_best = _ridge_loo_alpha(Xt, Yt, alphas)
        xi = (X[i] - mu) / sd
        for a in np.unique(a_best):
            cols = a_best == a
            W = np.linalg.solve(Xt.T @ Xt + a * np.eye(Xt.shape[1]), Xt.T @ Yt[:, cols])
            pred[i, cols] = xi @ W + ym[cols]
    return pred


def r2(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """Out-of-sample R² per column: 1 − SSE / SST (SST about the mean of y)."""
    y = y.reshape(len(y), -1)
    yhat = yhat.reshape(len(y), -1)
    return 1.0 - ((y - yhat) ** 2).sum(0) / (((y - y.mean(0)) ** 2).sum(0) + 1e-12)


def style_targets(styles: list[SpeakerStyle]) -> tuple[list[str], np.ndarray]:
    """(names, n × m) style parameters in their sampling space (log for log-uniform)."""
    names = list(STYLE_RANGES)
    Y = np.array([[math.log(getattr(s, k)) if STYLE_RANGES[k][2] == "log" else getattr(s, k)
                   for k in names] for s in styles])
    return names, Y


def style_regression(X: np.ndarray, Y: np.ndarray, names: Sequence[str], seed: int = 0,
                     n_perm: int = 200, n_boot: int = 2000) -> dict[str, Any]:
    """Ridge from speaker statistics X (n × p) to style parameters Y (n × m), LOSO CV.

    Returns per parameter: R², speaker-bootstrap 95 % CI of R², the permutation null (mean and
    95th percentile of R² with the targets shuffled across speakers, same CV) and its p-value.
    """
    rng = np.random.default_rng([seed, 11])
    n, m = Y.shape
    pred = cv_ridge_predictions(X, Y)
    obs = r2(Y, pred)
    perms = np.stack([Y[rng.permutation(n)] for _ in range(n_perm)], axis=1)  # n, P, m
    null = r2(perms.reshape(n, -1), cv_ridge_predictions(X, perms.reshape(n, -1)))
    null = null.reshape(n_perm, m)
    idx = rng.integers(0, n, size=(n_boot, n))
    boot = np.stack([r2(Y[i], pred[i]) for i in idx])  # n_boot × m
    out: dict[str, Any] = {}
    for j, k in enumerate(names):
        lo, hi = np.percentile(boot[:, j], [2.5, 97.5])
        out[k] = {"r2": _r(obs[j]), "ci95": [_r(lo), _r(hi)],
                  "chance_mean": _r(null[:, j].mean()),
                  "chance_p95": _r(np.percentile(null[:, j], 95)),
                  "p_value": _r((1 + np.sum(null[:, j] >= obs[j])) / (1 + n_perm), 4),
                  "space": "log" if STYLE_RANGES[k][2] == "log" else "linear"}
    return out


def ffe(a: np.ndarray, b: np.ndarray) -> float:
    """FFE (paper eq. 13) between two motions (T, N, 3) in mm, cropped to the shorter T.

    X = rfft(x)/T per coordinate channel, bins 0..19 (zero-padded if T is short), squared
    magnitude of the difference summed over the bins, mean over the N·3 channels (mm²).
    """
    T = min(len(a), len(b))
    x = a[:T].reshape(T, -1)
    y = b[:T].reshape(T, -1)
    n = max(T, 2 * (FFE_BINS - 1))
    X = np.fft.rfft(x, n=n, axis=0)[:FFE_BINS] / T
    Y = np.fft.rfft(y, n=n, axis=0)[:FFE_BINS] / T
    return float(np.mean(np.sum(np.abs(X - Y) ** 2, axis=0)))


def ffe_within_between(motions: dict[str, list[np.ndarray]], seed: int = 0,
                       pairs_per_speaker: int = 20, n_boot: int = 2000) -> dict[str, Any]:
    """Mean FFE of sequence pairs of the same speaker vs of different speakers.

    For every speaker, ``pairs_per_speaker`` random pairs of two of its sentences (within) and
    as many pairs of one of its sentences with a random sentence of another speaker (between).
    Means over speakers with speaker-bootstrap 95 % CIs; ``ratio`` = between / within.
    """
    rng = np.random.default_rng([seed, 12])
    spk = sorted(motions)
    within, between = [], []
    for s in spk:
        seqs = motions[s]
        w, b = [], []
        for _ in range(pairs_per_speaker):
            i, j = rng.choice(len(seqs), 2, replace=False)
            w.append(ffe(seqs[i], seqs[j]))
            other = spk[int(rng.integers(len(spk) - 1))]
            other = other if other != s else spk[-1]
            oseqs = motions[other]
            b.append(ffe(seqs[int(rng.integers(len(seqs)))],
                         oseqs[int(rng.integers(len(oseqs)))]))
        within.append(np.mean(w))
        between.append(np.mean(b))
    w_arr, b_arr = np.array(within), np.array(between)
    brng = np.random.default_rng([seed, 13])
    idx = brng.integers(0, len(spk), size=(n_boot, len(spk)))
    ratios = b_arr[idx].mean(1) / w_arr[idx].mean(1)
    return {"within_mm2": _r(w_arr.mean(), 4), "within_ci95": [_r(x, 4) for x in
                                                                _ci(w_arr, brng, n_boot)],
            "between_mm2": _r(b_arr.mean(), 4), "between_ci95": [_r(x, 4) for x in
                                                                  _ci(b_arr, brng, n_boot)],
            "ratio": _r(b_arr.mean() / w_arr.mean()),
            "ratio_ci95": [_r(x) for x in np.percentile(ratios, [2.5, 97.5])],
            "speakers_between_gt_within": int(np.sum(b_arr > w_arr)),
            "speakers": len(spk), "pairs_per_speaker": pairs_per_speaker}


# ----------------------------------------------------------------------------- loading

@dataclass
class CorpusData:
    """What the evidence needs from a corpus, loaded once."""

    index: DatasetIndex
    meta: dict[str, Any]
    shape_names: list[str]
    stats: dict[str, list[dict[str, Any]]]  # subject -> per-utterance stats
    motions: dict[str, list[np.ndarray]]  # subject -> (T, V, 3) mm
    gaps: dict[str, np.ndarray]  # sequence id -> (T,) mesh lip gap mm
    phones: dict[str, list[PhoneSegment]]  # sequence id -> espeak segments
    words: dict[str, int]  # sequence id -> number of words
    fps: float


def load_corpus(root: Path, geo: Geometry) -> CorpusData:
    """Read every sequence once: statistics, motion (mm), lip gaps, phone timings."""
    ds = open_dataset(root)
    meta = ds.metadata or {}
    names = list(meta["face_model"]["shape_names"])
    stats: dict[str, list[dict[str, Any]]] = {}
    motions: dict[str, list[np.ndarray]] = {}
    gaps: dict[str, np.ndarray] = {}
    phones: dict[str, list[PhoneSegment]] = {}
    words: dict[str, int] = {}
    for seq in ds.sequences:
        smp = ds.load(seq)
        coeffs = np.load(root / "coefficients" / f"{seq.id}.npy")
        stats.setdefault(seq.subject, []).append(
            utterance_stats(smp.vertices, smp.template, coeffs, names, smp.audio,
                            smp.sample_rate, ds.fps, geo))
        motions.setdefault(seq.subject, []).append(
            ((smp.vertices - smp.template[None]) * 1000.0).astype(np.float32))
        gaps[seq.id] = lip_gap_mm(smp.vertices)
        pj = json.loads((root / "phonemes" / f"{seq.id}.json").read_text(encoding="utf-8"))
        phones[seq.id] = [PhoneSegment(p["symbol"], p["start_s"], p["end_s"], p["stress"] == 1,
                                       p["word_index"], p["stress"]) for p in pj["phonemes"]]
        words[seq.id] = len(pj["words"])
    return CorpusData(ds, meta, names, stats, motions, gaps, phones, words, ds.fps)


def styles_of(meta: dict[str, Any]) -> dict[str, SpeakerStyle]:
    """Subject -> its generator style, from ``metadata.json``."""
    return {s: SpeakerStyle.from_dict(v["style"]) for s, v in meta["speakers"].items()}


def style_evidence(data: CorpusData, seed: int, n_perm: int = 200) -> dict[str, Any]:
    """Item 1: regression R² per style parameter and FFE within vs between speakers."""
    subjects = sorted(data.stats)
    per = [speaker_stats(data.stats[s], data.fps) for s in subjects]
    feat = list(per[0])
    X = np.array([[p[k] for k in feat] for p in per])
    styles = styles_of(data.meta)
    names, Y = style_targets([styles[s] for s in subjects])
    reg = style_regression(X, Y, names, seed=seed, n_perm=n_perm)
    direct = {"blink_rate_per_min": "blink_rate_per_min", "blink_duration_ms": "blink_duration_ms",
              "lead_ms": "lip_audio_lag_ms"}
    raw = {}
    for param, stat in direct.items():
        y = np.array([getattr(styles[s], param) for s in subjects])
        x = np.array([p[stat] for p in per])
        raw[param] = {"statistic": stat, "pearson_r": _r(np.corrcoef(x, y)[0, 1]),
                      "mean_abs_error": _r(np.mean(np.abs(x - y)), 2)}
    return {"speakers": len(subjects), "features": feat, "regression": reg,
            "direct_measures": raw, "ffe": ffe_within_between(data.motions, seed=seed)}


# ----------------------------------------------------------------------------- 2. conditions

def _speaker_utterance(meta: dict[str, Any], subject: str, j: int) -> tuple[str, dict, int]:
    utt = [u for k, u in meta["utterances"].items() if u["subject"] == subject]
    utt.sort(key=lambda u: u["sentence"])
    u = utt[j]
    return u["text"], meta["speakers"][subject]["voice"], int(u.get("espeak_seed", 0))


def condition_sweep(meta: dict[str, Any], subjects: Sequence[str], sentences: int,
                    seed: int = 0, fps: float = 30.0,
                    face_model: Any = None) -> dict[str, Any]:
    """Re-synthesise and re-articulate the same sentences under loudness and rate conditions.

    For each subject and its first ``sentences`` sentences: loudness −6 / 0 / +6 dB at rate 1,
    and rate 0.8 / 1 / 1.25 at 0 dB (``tts.synthesize`` at 175·rate wpm and volume
    50·10^(dB/20), ``articulate`` with that :class:`SpeechCondition` and one generator seed per
    sentence for every condition, so blinks, brow raises and noise are the same draws).
    Measured on the mesh: lip-gap p95 (mm) and jaw-region motion RMS (mm).

    Returns ``{"runs": [...], "summary": {...}, "curves": {...}}``; ``curves`` holds the lip gap
    of the first sentence of the first subject under each condition (for the plot).
    """
    fm = face_model or load_face_model()
    styles = styles_of(meta)
    jaw_idx = fm.regions["jaw"]
    conds = [("loudness", f"{db:+.0f} dB", SpeechCondition(db, 1.0)) for db in LOUDNESS_DB] + \
        [("rate", f"rate {r:g}", SpeechCondition(0.0, r)) for r in RATES]
    runs: list[dict[str, Any]] = []
    curves: dict[str, list[float]] = {}
    for si, subject in enumerate(subjects):
        style = styles[subject]
        ident = torch.tensor(style.identity, dtype=torch.float32)
        template = fm.neutral(ident)
        for j in range(sentences):
            text, voice, espeak_seed = _speaker_utterance(meta, subject, j)
            for axis, label, cond in conds:
                params = tts.VoiceParams(
                    voice=voice["voice"], variant=voice["variant"],
                    rate_wpm=int(round(BASE_RATE_WPM * cond.rate)), pitch=voice["pitch"],
                    pitch_range=voice["pitch_range"],
                    volume=int(round(BASE_VOLUME * 10 ** (cond.loudness_db / 20.0))))
                utt = tts.synthesize(text, params, seed=espeak_seed)
                co = articulate(utt.phonemes, style, cond, fps=fps, duration_s=utt.duration_s,
                                rng=np.random.default_rng([seed, 3, si, j]), face_model=fm)
                with torch.no_grad():
                    v = fm(expression=torch.from_numpy(co), template=template).numpy()
                gap = lip_gap_mm(v)
                disp = (v - template.numpy()[None]) * 1000.0
                d = disp[:, jaw_idx] - disp[:, jaw_idx].mean(0, keepdims=True)
                a = utt.audio.astype(np.float64)
                runs.append({"subject": subject, "sentence": j, "axis": axis, "label": label,
                             "loudness_db": cond.loudness_db, "rate": cond.rate,
                             "duration_s": _r(utt.duration_s),
                             "audio_rms_dbfs": _r(10 * np.log10(np.mean(a ** 2) + 1e-12), 2),
                             "gap_p95_mm": _r(np.percentile(gap, 95)),
                             "gap_mean_mm": _r(gap.mean()),
                             "jaw_rms_mm": _r(np.sqrt(np.mean(np.sum(d ** 2, -1))))})
                if si == 0 and j == 0:
                    curves[label] = [round(float(x), 3) for x in gap]
    return {"subjects": list(subjects), "sentences_per_subject": sentences,
            "runs": runs, "summary": _condition_summary(runs, seed), "curves": curves}


def _condition_summary(runs: list[dict[str, Any]], seed: int) -> dict[str, Any]:
    """Per condition: means with CIs over (subject, sentence) and the ratio to normal."""
    rng = np.random.default_rng([seed, 14])
    out: dict[str, Any] = {}
    labels = list(dict.fromkeys(r["label"] for r in runs))
    normal = {(r["subject"], r["sentence"], r["axis"]): r for r in runs
              if r["loudness_db"] == 0.0 and r["rate"] == 1.0}
    for lab in labels:
        rs = [r for r in runs if r["label"] == lab]
        row: dict[str, Any] = {"axis": rs[0]["axis"], "n": len(rs)}
        for key in ("gap_p95_mm", "jaw_rms_mm", "audio_rms_dbfs", "duration_s"):
            v = np.array([r[key] for r in rs])
            row[key] = _r(v.mean())
            row[key + "_ci95"] = [_r(x) for x in _ci(v, rng)]
        ratio = np.array([r["gap_p95_mm"] / normal[(r["subject"], r["sentence"], r["axis"])]
                          ["gap_p95_mm"] for r in rs])
        row["gap_p95_ratio"] = _r(ratio.mean())
        row["gap_p95_ratio_ci95"] = [_r(x) for x in _ci(ratio, rng)]
        out[lab] = row
    return out


def plot_conditions(sweep: dict[str, Any], fps: float, path_curves: Path,
                    path_bars: Path) -> None:
    """The Figure 5 analogue (lip distance over time) and amplitude bars with 95 % CIs."""
    curves = sweep["curves"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, keys, title in ((axes[0], [f"{d:+.0f} dB" for d in LOUDNESS_DB], "loudness"),
                            (axes[1], [f"rate {r:g}" for r in RATES], "rate")):
        for k, color in zip(keys, ("tab:blue", "tab:gray", "tab:red"), strict=True):
            y = np.asarray(curves[k])
            ax.plot(np.arange(len(y)) / fps, y, color=color, label=k, lw=1.4)
        ax.set_title(f"{sweep['subjects'][0]}, sentence 1: {title}")
        ax.set_xlabel("time (s)")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("inner-lip distance (mm)")
    fig.tight_layout()
    fig.savefig(path_curves, dpi=110)
    plt.close(fig)

    summ = sweep["summary"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key, ylabel in ((axes[0], "gap_p95_mm", "lip gap p95 (mm)"),
                            (axes[1], "jaw_rms_mm", "jaw-region motion RMS (mm)")):
        labels = list(summ)
        m = np.array([summ[k][key] for k in labels])
        lo = np.array([summ[k][key + "_ci95"][0] for k in labels])
        hi = np.array([summ[k][key + "_ci95"][1] for k in labels])
        colors = ["tab:blue", "tab:gray", "tab:red"] * 2
        ax.bar(range(len(labels)), m, yerr=[m - lo, hi - m], color=colors, capsize=3)
        ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=8)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
    n = summ[next(iter(summ))]["n"]
    fig.suptitle(f"same sentences under each condition (n = {n}, 95 % CI)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path_bars, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- 3. closure

def phone_class(symbol: str, alphabet: str = "espeak") -> str:
    """Closure-table class of a phone: bilabial, labiodental, rounded, open_vowel, other
    (silence → "silence")."""
    cls = lookup(symbol, alphabet).viseme.phone_class
    if cls == "silence":
        return "silence"
    return cls if cls in PHONE_CLASSES else "other"


def closure_by_class(data: CorpusData, seed: int = 0) -> dict[str, Any]:
    """Per phone class: how often the mesh's lips are closed (gap ≤ :data:`CLOSED_MM`) at the
    phone's centre frame (centre − the speaker's lead), median / IQR of the gap there."""
    styles = styles_of(data.meta)
    gaps_by: dict[str, list[float]] = {c: [] for c in (*PHONE_CLASSES, "silence")}
    for sid, segs in data.phones.items():
        seq = data.index.get(sid)
        lead = styles[seq.subject].lead_ms / 1000.0
        gap = data.gaps[sid]
        for p in segs:
            centre = 0.5 * (p.start_s + p.end_s) - lead
            f = int(round(centre * data.fps))
            if 0 <= f < len(gap):
                gaps_by[phone_class(p.symbol)].append(float(gap[f]))
    rng = np.random.default_rng([seed, 15])
    out: dict[str, Any] = {"closed_if_gap_mm_le": CLOSED_MM}
    for c, g in gaps_by.items():
        v = np.array(g)
        if not len(v):
            continue
        closed = (v <= CLOSED_MM).astype(np.float64)
        q1, med, q3 = np.percentile(v, [25, 50, 75])
        out[c] = {"n": len(v), "closure_rate": _r(closed.mean(), 4),
                  "closure_rate_ci95": [_r(x, 4) for x in _ci(closed, rng, 500)],
                  "closure_rate_at_0mm": _r(np.mean(v <= 0.0), 4),
                  "gap_median_mm": _r(med, 2), "gap_iqr_mm": [_r(q1, 2), _r(q3, 2)]}
    return out


# ----------------------------------------------------------------------------- 4. speech

def yin_f0(audio: np.ndarray, sr: int, fmin: float = 60.0, fmax: float = 400.0,
           frame_s: float = 0.064, hop_s: float = 0.01,
           threshold: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """YIN pitch (de Cheveigné & Kawahara 2002), numpy, vectorised over frames.

    Difference function over an integration window of ``frame − τ_max`` samples via FFT,
    cumulative mean normalised, first dip below ``threshold`` (then its local minimum),
    parabolic interpolation. Frames quieter than 35 dB below the loudest are unvoiced.

    Returns:
        (f0 Hz per frame, NaN where unvoiced), (frame RMS dB).
    """
    x = audio.astype(np.float64)
    N, hop = int(frame_s * sr), int(hop_s * sr)
    tmax, tmin = int(sr / fmin), max(int(sr / fmax), 2)
    W = N - tmax
    if len(x) < N:
        x = np.pad(x, (0, N - len(x)))
    n_frames = 1 + (len(x) - N) // hop
    idx = np.arange(N)[None, :] + hop * np.arange(n_frames)[:, None]
    fr = x[idx]
    fr = fr - fr.mean(1, keepdims=True)
    nfft = 1 << int(math.ceil(math.log2(2 * N)))
    A = np.fft.rfft(fr[:, :W], nfft)
    B = np.fft.rfft(fr, nfft)
    r = np.fft.irfft(np.conj(A) * B, nfft)[:, :tmax + 1]  # r[τ] = Σ_j<W x_j x_{j+τ}
    c2 = np.concatenate([np.zeros((n_frames, 1)), np.cumsum(fr ** 2, axis=1)], axis=1)
    taus = np.arange(tmax + 1)
    e0 = c2[:, W][:, None]
    et = c2[:, taus + W] - c2[:, taus]
    d = np.maximum(e0 + et - 2 * r, 0.0)
    cum = np.cumsum(d[:, 1:], axis=1)
    dn = np.ones_like(d)
    dn[:, 1:] = d[:, 1:] * taus[1:][None] / (cum + 1e-12)
    rms_db = 10 * np.log10(np.mean(fr ** 2, axis=1) + 1e-12)
    f0 = np.full(n_frames, np.nan)
    loud = rms_db > rms_db.max() - 35.0
    for i in np.flatnonzero(loud):
        row = dn[i]
        below = np.flatnonzero(row[tmin:tmax] < threshold)
        if not len(below):
            continue
        t = tmin + int(below[0])
        while t + 1 < tmax and row[t + 1] < row[t]:
            t += 1
        a, b, c = row[t - 1], row[t], row[t + 1]
        den = a - 2 * b + c
        tt = t + (0.5 * (a - c) / den if den > 0 else 0.0)
        f0[i] = sr / tt
    return f0, rms_db


def voice_measures(audio: np.ndarray, sr: int) -> dict[str, float]:
    """Pitch (median Hz, 5–95 % range and std in semitones over voiced frames) and loudness
    dynamics (std and 10–90 % range of frame dB over frames within 35 dB of the loudest)."""
    f0, db = yin_f0(audio, sr)
    v = f0[np.isfinite(f0)]
    loud = db[db > db.max() - 35.0]
    if len(v) < 5:
        return {"f0_median_hz": float("nan"), "f0_range_st": float("nan"),
                "f0_std_st": float("nan"), "voiced_frac": 0.0,
                "level_std_db": float(loud.std()),
                "level_range_db": float(np.subtract(*np.percentile(loud, [90, 10])))}
    st = 12 * np.log2(v / np.median(v))
    p5, p95 = np.percentile(v, [5, 95])
    return {"f0_median_hz": float(np.median(v)), "f0_range_st": float(12 * np.log2(p95 / p5)),
            "f0_std_st": float(st.std()), "voiced_frac": float(len(v) / len(f0)),
            "level_std_db": float(loud.std()),
            "level_range_db": float(np.subtract(*np.percentile(loud, [90, 10])))}


def _duration_class(symbol: str, alphabet: str) -> str | None:
    info = lookup(symbol, alphabet)
    cls = info.viseme.phone_class
    if cls == "silence":
        return None
    if cls in ("bilabial", "labiodental", "rounded", "open_vowel"):
        return cls
    return "other_vowel" if info.vowel else "other_consonant"


def timing_measures(segs: Sequence[PhoneSegment], n_words: int,
                    alphabet: str) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Phone durations (s) per class and rates of one utterance.

    Rates over the speech span (first to last non-silent phone): phones/s, words/s; pause
    fraction = silent time inside that span / span.
    """
    durs: dict[str, list[float]] = {c: [] for c in DURATION_CLASSES}
    speech = [p for p in segs if _duration_class(p.symbol, alphabet) is not None]
    for p in speech:
        durs[_duration_class(p.symbol, alphabet) or "other_consonant"].append(p.end_s - p.start_s)
    if not speech:
        return durs, {}
    span = max(p.end_s for p in speech) - min(p.start_s for p in speech)
    voiced_time = sum(p.end_s - p.start_s for p in speech)
    return durs, {"phones_per_s": len(speech) / span, "words_per_s": n_words / span,
                  "pause_frac": max(0.0, 1.0 - voiced_time / span)}


def _summ(v: Sequence[float], nd: int = 3) -> dict[str, Any]:
    a = np.asarray(v, dtype=np.float64)
    a = a[np.isfinite(a)]
    if not len(a):
        return {"n": 0}
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    return {"n": len(a), "median": _r(med, nd), "iqr": [_r(q1, nd), _r(q3, nd)],
            "mean": _r(a.mean(), nd), "cv": _r(a.std() / (a.mean() + 1e-12), nd)}


def speech_comparison(data: CorpusData, real_dir: Path = REAL_SPEECH,
                      synth_per_speaker: int = 2) -> dict[str, Any]:
    """Item 4: the real recordings vs the synthetic utterances (durations, rates, pitch,
    loudness). Durations and rates use every synthetic utterance; pitch and loudness the first
    ``synth_per_speaker`` sentences of every speaker."""
    out: dict[str, Any] = {}
    groups: dict[str, dict[str, list[Any]]] = {}
    real = sorted(real_dir.glob("*.phone.json")) if real_dir.is_dir() else []
    # real
    g: dict[str, list[Any]] = {"dur": [], "rate": [], "voice": []}
    for pj in real:
        segs = load_phone_json(pj)
        n_words = len({p.word_index for p in segs if p.word_index >= 0})
        g["dur"].append(timing_measures(segs, n_words, "arpabet")[0])
        g["rate"].append(timing_measures(segs, n_words, "arpabet")[1])
        wav = pj.with_name(pj.name.replace(".phone.json", ".wav"))
        audio, sr = read_wav(wav, 16000)
        g["voice"].append(voice_measures(audio, sr))
    groups["real"] = g
    # synthetic
    g = {"dur": [], "rate": [], "voice": []}
    by_subject: dict[str, int] = {}
    for sid, segs in sorted(data.phones.items()):
        d, r = timing_measures(segs, data.words[sid], "espeak")
        g["dur"].append(d)
        g["rate"].append(r)
        seq = data.index.get(sid)
        by_subject[seq.subject] = by_subject.get(seq.subject, 0) + 1
        if by_subject[seq.subject] <= synth_per_speaker:
            audio, sr = read_wav(seq.wav, 16000)
            g["voice"].append(voice_measures(audio, sr))
    groups["synthetic"] = g
    for name, g in groups.items():
        if not g["dur"]:
            out[name] = {"utterances": 0}
            continue
        res: dict[str, Any] = {"utterances": len(g["dur"]), "voice_utterances": len(g["voice"])}
        res["duration_s"] = {c: _summ([x for d in g["dur"] for x in d[c]])
                             for c in DURATION_CLASSES}
        res["duration_s"]["all"] = _summ([x for d in g["dur"] for c in d for x in d[c]])
        for k in ("phones_per_s", "words_per_s", "pause_frac"):
            res[k] = _summ([r[k] for r in g["rate"] if r])
        for k in ("f0_median_hz", "f0_range_st", "f0_std_st", "voiced_frac", "level_std_db",
                  "level_range_db"):
            res[k] = _summ([v[k] for v in g["voice"]], 2)
        out[name] = res
    out["real_files"] = [p.name.replace(".phone.json", "") for p in real]
    return out


# ----------------------------------------------------------------------------- plots

def plot_regression(reg: dict[str, Any], path: Path) -> None:
    """R² per style parameter with bootstrap CIs and the permutation 95th percentile."""
    names = list(reg)
    m = np.array([reg[k]["r2"] for k in names])
    lo = np.array([reg[k]["ci95"][0] for k in names])
    hi = np.array([reg[k]["ci95"][1] for k in names])
    ch = np.array([reg[k]["chance_p95"] for k in names])
    fig, ax = plt.subplots(figsize=(10, 3.8))
    x = np.arange(len(names))
    ax.bar(x, m, yerr=[m - lo, hi - m], capsize=3, color="tab:blue", label="R² (LOSO CV)")
    ax.scatter(x, ch, color="tab:red", marker="_", s=200, zorder=3,
               label="chance (permutation 95th pct)")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(x, names, rotation=55, ha="right", fontsize=8)
    ax.set_ylabel("R²")
    ax.set_ylim(min(-0.5, float(lo.min()) - 0.05), 1.0)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_closure(cl: dict[str, Any], path: Path) -> None:
    """Distribution of the mesh lip gap at phone centres per class."""
    classes = [c for c in (*PHONE_CLASSES, "silence") if c in cl]
    fig, ax = plt.subplots(figsize=(7, 3.4))
    data = [np.array([cl[c]["gap_median_mm"]]) for c in classes]
    meds = [d[0] for d in data]
    q1 = [cl[c]["gap_iqr_mm"][0] for c in classes]
    q3 = [cl[c]["gap_iqr_mm"][1] for c in classes]
    x = np.arange(len(classes))
    ax.bar(x, meds, yerr=[np.subtract(meds, q1), np.subtract(q3, meds)], capsize=4,
           color=["tab:red", "tab:orange", "tab:purple", "tab:green", "tab:gray", "k"][:len(x)])
    ax.axhline(CLOSED_MM, color="k", ls="--", lw=0.8, label=f"closed ≤ {CLOSED_MM} mm")
    for i, c in enumerate(classes):
        ax.text(i, q3[i] + 0.2, f"{100 * cl[c]['closure_rate']:.1f} %", ha="center",
                fontsize=8)
    ax.set_xticks(x, classes, fontsize=8)
    ax.set_ylabel("inner-lip gap at phone centre (mm)\nmedian, IQR; text: closure rate")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- report

def run_evidence(corpus: Path, seed: int, condition_speakers: int = 3,
                 condition_sentences: int = 4, n_perm: int = 200,
                 images: Path | None = None) -> dict[str, Any]:
    """Measure everything on ``corpus``; write the plots into ``images`` if given."""
    t0 = time.perf_counter()
    fm = load_face_model()
    geo = face_geometry(fm)
    data = load_corpus(corpus, geo)
    t_load = time.perf_counter() - t0
    res: dict[str, Any] = {"styles": style_evidence(data, seed, n_perm=n_perm)}
    subjects = sorted(data.stats)[:condition_speakers]
    res["conditions"] = condition_sweep(data.meta, subjects, condition_sentences, seed=seed,
                                        fps=data.fps, face_model=fm)
    res["closure"] = closure_by_class(data, seed)
    res["speech"] = speech_comparison(data)
    res["timing_s"] = {"load_and_stats": _r(t_load, 1),
                       "total": _r(time.perf_counter() - t0, 1)}
    if images is not None:
        images.mkdir(parents=True, exist_ok=True)
        plot_regression(res["styles"]["regression"], images / "corpus_style_r2.png")
        plot_conditions(res["conditions"], data.fps, images / "corpus_conditions_lipgap.png",
                        images / "corpus_conditions_bars.png")
        plot_closure(res["closure"], images / "corpus_closure.png")
    return res


WHY_HARD: dict[str, str] = {
    "noise_amp": "a 0.005–0.03 rig-weight slow wobble, clipped at 0 and buried under speech "
                 "motion; a style encoder cannot be expected to see it either.",
    "stress_emphasis": "scales stressed vs unstressed vowels by ±5–35 %, confounded with "
                       "which words each sentence has (the permutation test beats chance, "
                       "the bootstrap CI reaches it).",
    "carryover_ms": "only reshapes the fall of each coarticulation ramp (tens of ms, at "
                    "30 fps about one frame).",
    "anticipation_ms": "only reshapes the rise of each coarticulation ramp (tens of ms, at "
                       "30 fps about one frame).",
}
"""Why a style parameter is hard to recover from motion statistics (used in the report)."""


def _ci_s(ci: Sequence[float], nd: int = 2) -> str:
    return f"[{ci[0]:.{nd}f}, {ci[1]:.{nd}f}]"


def _med_iqr(d: dict[str, Any], nd: int = 3, scale: float = 1.0) -> str:
    if not d.get("n"):
        return "—"
    q1, q3 = d["iqr"]
    return f"{d['median'] * scale:.{nd}f} ({q1 * scale:.{nd}f}–{q3 * scale:.{nd}f})"


def render_markdown(res: dict[str, Any]) -> str:
    """``docs/corpus_evidence.md`` from the results of :func:`run_evidence` (all numbers are
    read from ``res``; the prose states which claims hold, computed here too)."""
    st, cond, cl, sp = res["styles"], res["conditions"], res["closure"], res["speech"]
    reg, f = st["regression"], st["ffe"]
    sett, env = res["settings"], res["environment"]
    beats = [k for k, v in reg.items() if v["ci95"][0] > v["chance_p95"]]
    fails = [k for k, v in reg.items() if k not in beats]
    opts = sett["corpus_options"]
    L: list[str] = [
        "# Corpus evidence: styles, speech conditions, lip closure, synthetic vs real speech",
        "",
        _bench.generated_by("benchmarks/corpus_evidence.py") + " (numbers in",
        "`docs/benchmarks/corpus_evidence.json`); do not edit the numbers by hand. Regenerate:",
        "",
        "```",
        ".venv/bin/python benchmarks/corpus_evidence.py            # default corpus, ~2 min",
        ".venv/bin/python benchmarks/corpus_evidence.py --small    # quick look (not committed)",
        "```",
        "",
        f"**Settings.** Date {env['date']}; corpus generated into a temporary folder with "
        f"`synth_corpus(speakers={opts['speakers']}, unseen={opts['unseen']}, "
        f"sentences={opts['sentences']}, seed={sett['seed']})` (generator version "
        f"{sett['generator']['version']}, {sett['fps']:g} fps, "
        f"{opts['speakers'] + opts['unseen']} speakers × {opts['sentences']} sentences); all "
        f"bootstraps and permutations seeded from the same seed. Python {env['python']}, numpy "
        f"{env['numpy']}, torch {env['torch']}, {env['cpu_count']} CPUs. Timing: "
        + ", ".join(f"{k} {v:g} s" for k, v in res["timing_s"].items()) + ".",
        "",
        "## 1. Styles are recoverable from motion",
        "",
        f"Per speaker ({st['speakers']} speakers, seen and unseen), {len(st['features'])} motion "
        "statistics are averaged over its sentences (`utterance_stats`, `speaker_stats`): on the",
        "mesh, inner-lip gap (vertices 13/14: mean, p95, std, p2), lips / jaw / upper-face / brow",
        "region motion RMS, mouth-corner offsets (y, outward x, z), lip protrusion, left-vs-right",
        "lip motion asymmetry; on the rig coefficients, levels of jaw, pucker, funnel, stretch,",
        "smile, frown, dimple, press, close, brow shapes, the brow-raise share of the inner brow",
        "and how often brows are raised, jaw smoothness (|Δ|/σ), the skew of the gap's frame-to-",
        "frame change (rise vs fall), jaw peak variability, motion in quiet frames; blink rate",
        "(eyelid crossings of 0.5) and blink width (frames > 0.25); the lip-audio lag (peak of",
        "the cross-correlation of the lip gap with the 30 ms audio RMS envelope in dB, ±6 frames,",
        "parabolic sub-frame peak, curves averaged over the speaker's sentences).",
        "",
        "Ridge regression from those statistics to each scalar `SpeakerStyle` parameter (targets",
        "in their sampling space: log for the log-uniform gains/ratio), **leave-one-speaker-out",
        "cross-validation** (standardisation and the ridge penalty — closed-form LOO over",
        "10^-2…10^4 — chosen on the training speakers only). R² is out-of-fold; the 95 % CI",
        "bootstraps speakers (2000 resamples); chance = the same CV with the targets shuffled",
        f"across speakers ({sett['permutations']} permutations): its mean and 95th percentile;",
        "p = permutation p-value.",
        "",
        "| parameter | R² | 95 % CI | chance mean | chance p95 | p |",
        "|---|---|---|---|---|---|",
    ]
    for k, v in reg.items():
        L.append(f"| {k} | {v['r2']:.3f} | {_ci_s(v['ci95'])} | {v['chance_mean']:.3f} | "
                 f"{v['chance_p95']:.3f} | {v['p_value']:.3f} |")
    dm = st["direct_measures"]
    L += [
        "",
        f"**Holds for {len(beats)} of {len(reg)} parameters** (lower CI bound above the chance "
        f"95th percentile): {', '.join(beats)}.",
        f"Not recovered by that criterion: {', '.join(fails) or 'none'}"
        + (" (permutation p: " + ", ".join(f"{k} {reg[k]['p_value']:.3f}" for k in fails) + ")."
           if fails else "."),
        *[f"* `{k}`: {WHY_HARD[k]}" for k in fails if k in WHY_HARD],
        "",
        "Three parameters have a direct physical measure (no regression): "
        + "; ".join(f"`{k}` vs `{v['statistic']}`: Pearson r = {v['pearson_r']:.3f}, "
                    f"mean |error| = {v['mean_abs_error']:g}" for k, v in dm.items())
        + " (the blink width counts frames above 0.25, so it is shorter than the full",
        "close-open duration; the correlation is what matters).",
        "",
        "![R² per style parameter](images/corpus_style_r2.png)",
        "",
        "**FFE between vs within speakers** (paper eq. 13 on vertex motion = vertices − the",
        "speaker's template, mm; ARCHITECTURE.md's definition, both sequences cropped to the",
        f"shorter length so the bins are the same frequencies). For every speaker "
        f"{f['pairs_per_speaker']} random pairs of",
        "two of its sentences (within) and as many pairs of one of its sentences with a random",
        "sentence of another speaker (between); means over speakers, speaker-bootstrap CIs.",
        "",
        "| | mean FFE (mm²) | 95 % CI |",
        "|---|---|---|",
        f"| within speaker | {f['within_mm2']:.3f} | {_ci_s(f['within_ci95'], 3)} |",
        f"| between speakers | {f['between_mm2']:.3f} | {_ci_s(f['between_ci95'], 3)} |",
        f"| ratio between / within | {f['ratio']:.3f} | {_ci_s(f['ratio_ci95'], 3)} |",
        "",
        f"Between > within: **{'holds' if f['ratio_ci95'][0] > 1 else 'does not hold'}** "
        f"(ratio CI above 1); per speaker, between > within for "
        f"{f['speakers_between_gt_within']} of {f['speakers']} speakers. The margin is modest "
        "because",
        "FFE's low bins are dominated by what is said (different sentences in both kinds of",
        f"pair); the style adds a {100 * (f['ratio'] - 1):.0f} % excess on top.",
        "",
        "## 2. Audio conditions change motion within a speaker",
        "",
        f"Speakers {', '.join(cond['subjects'])}, their first {cond['sentences_per_subject']} "
        "sentences each, re-synthesised with `tts.synthesize` (175·rate wpm, volume",
        "50·10^(dB/20), the corpus's espeak seed) and re-articulated with `articulate(..., "
        "SpeechCondition(dB, rate))` — one generator seed per sentence for every condition, so",
        "blinks, brow raises and noise are the same draws and only the condition differs. On the",
        "mesh: inner-lip gap p95 and jaw-region motion RMS; means over the "
        f"{cond['summary'][next(iter(cond['summary']))]['n']} (speaker, sentence) units with",
        "bootstrap CIs, and the per-sentence ratio to the normal condition.",
        "",
        "| condition | audio RMS (dBFS) | duration (s) | lip gap p95 (mm) | ratio to normal |"
        " jaw RMS (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for lab, v in cond["summary"].items():
        L.append(f"| {lab} | {v['audio_rms_dbfs']:.1f} | {v['duration_s']:.2f} | "
                 f"{v['gap_p95_mm']:.2f} {_ci_s(v['gap_p95_mm_ci95'])} | "
                 f"{v['gap_p95_ratio']:.3f} {_ci_s(v['gap_p95_ratio_ci95'], 3)} | "
                 f"{v['jaw_rms_mm']:.2f} {_ci_s(v['jaw_rms_mm_ci95'])} |")
    s = cond["summary"]
    loud_ok = s["+6 dB"]["gap_p95_ratio_ci95"][0] > 1 > s["-6 dB"]["gap_p95_ratio_ci95"][1]
    rate_ok = s["rate 0.8"]["gap_p95_ratio_ci95"][0] > 1 > s["rate 1.25"]["gap_p95_ratio_ci95"][1]
    L += [
        "",
        f"Loud > normal > quiet lip opening: **{'holds' if loud_ok else 'does not hold'}**; "
        f"slow > normal > fast (articulatory undershoot, and the same sentence takes "
        f"{s['rate 0.8']['duration_s']:.2f} / {s['rate 1']['duration_s']:.2f} / "
        f"{s['rate 1.25']['duration_s']:.2f} s): **{'holds' if rate_ok else 'does not hold'}**.",
        "The per-sentence ratios have narrow CIs because the generator's condition gain is",
        "deterministic (`SpeechCondition.jaw_scale`, `lip_scale`); what the mesh adds is the",
        "rig's geometry and the lip-closure solve. Like the paper's Figure 5, the same speaker's",
        "lip distance curve for the same words is larger or smaller with the speech:",
        "",
        "![lip distance over time under loudness and rate conditions]"
        "(images/corpus_conditions_lipgap.png)",
        "",
        "![amplitude per condition](images/corpus_conditions_bars.png)",
        "",
        "## 3. Lips close on p/b/m",
        "",
        "Every phone of every utterance: the inner-lip gap on the generated **mesh** (y of",
        "vertex 13 − vertex 14, the stored vertices) at the frame nearest the phone's centre minus",
        f"the speaker's `lead_ms`; closed = gap ≤ {cl['closed_if_gap_mm_le']} mm (the table also",
        "gives ≤ 0 mm). CI: bootstrap over phones (500).",
        "",
        "| class | phones | closure rate | 95 % CI | rate at ≤ 0 mm | gap median (IQR) mm |",
        "|---|---|---|---|---|---|",
    ]
    for c in (*PHONE_CLASSES, "silence"):
        if c in cl:
            v = cl[c]
            L.append(f"| {c} | {v['n']} | {v['closure_rate']:.4f} | "
                     f"{_ci_s(v['closure_rate_ci95'], 4)} | {v['closure_rate_at_0mm']:.4f} | "
                     f"{v['gap_median_mm']:.2f} ({v['gap_iqr_mm'][0]:.2f}–"
                     f"{v['gap_iqr_mm'][1]:.2f}) |")
    b = cl["bilabial"]["closure_rate"]
    L += [
        "",
        f"p/b/m closure rate ≈ 1: **{'holds' if b >= 0.99 else 'does not hold'}** ({b:.4f}); "
        f"open vowels open: **{'holds' if cl['open_vowel']['closure_rate'] < 0.01 else 'no'}** "
        f"(median gap {cl['open_vowel']['gap_median_mm']:.1f} mm). Classes: phone classes of "
        "`phonemes.py` (bilabial = PP, labiodental = FF, rounded = WW incl. /w/, open vowel =",
        "AA, other = every other non-silent phone). f/v do not close (the lower lip tucks under",
        "the upper teeth). The few closed \"other\" phones are presumably short phones next to",
        "a p/b/m whose closure window (±40 % of the bilabial plus a 30 ms ramp) reaches their",
        "centre frame (not checked one by one).",
        "",
        "![lip gap per phone class](images/corpus_closure.png)",
        "",
        "## 4. Synthetic vs real speech",
        "",
        f"Real: the {len(sp['real_files'])} recordings in `../shared/data/real/speech/` (one "
        "LibriVox reader, *Sense and Sensibility*), phone timings from their `.phone.json`",
        "(ARPAbet, pocketsphinx alignment, 10 ms resolution). Synthetic: every corpus utterance",
        f"for durations and rates ({sp['synthetic']['utterances']}), the first 2 sentences of "
        f"every speaker for pitch and loudness ({sp['synthetic']['voice_utterances']}). Phone "
        "classes from the same phoneme table for both alphabets; silence excluded. Rates over",
        "the speech span (first to last non-silent phone). Pitch: YIN (numpy, 64 ms frames, 10",
        "ms hop, 60–400 Hz, threshold 0.15) over voiced frames; per utterance the median f0,",
        "the 5–95 % range in semitones and the std in semitones. Loudness: frame RMS (64 ms)",
        "over frames within 35 dB of the loudest, std and 10–90 % range in dB. Cells: median",
        "(IQR) over phones or utterances.",
        "",
        "| measure | real | synthetic |",
        "|---|---|---|",
    ]
    R, S = sp["real"], sp["synthetic"]
    if R.get("utterances"):
        for c in (*DURATION_CLASSES, "all"):
            L.append(f"| duration {c} (ms) | {_med_iqr(R['duration_s'][c], 0, 1000)} "
                     f"(n {R['duration_s'][c].get('n', 0)}) | "
                     f"{_med_iqr(S['duration_s'][c], 0, 1000)} "
                     f"(n {S['duration_s'][c].get('n', 0)}) |")
        L.append(f"| duration CV, all phones | {R['duration_s']['all']['cv']:.2f} | "
                 f"{S['duration_s']['all']['cv']:.2f} |")
        for k, lab, nd in (("phones_per_s", "phones / s", 2), ("words_per_s", "words / s", 2),
                           ("pause_frac", "pause fraction in span", 3),
                           ("f0_median_hz", "f0 median (Hz)", 1),
                           ("f0_range_st", "f0 5–95 % range (semitones)", 2),
                           ("f0_std_st", "f0 std (semitones)", 2),
                           ("voiced_frac", "voiced frame fraction", 2),
                           ("level_std_db", "level std (dB)", 2),
                           ("level_range_db", "level 10–90 % range (dB)", 2)):
            L.append(f"| {lab} | {_med_iqr(R[k], nd)} | {_med_iqr(S[k], nd)} |")
        ratio_range = R["f0_range_st"]["median"] / max(S["f0_range_st"]["median"], 1e-9)
        rr, rcv = R["f0_range_st"]["median"], R["duration_s"]["all"]["cv"]
        L += [
            "",
            "**The gap a model trained on this corpus must cross.**",
            "",
            f"* **Prosody is flatter.** The real reader's pitch spans {rr:.1f}"
            f" semitones (5–95 %) per utterance, the synthetic voices "
            f"{S['f0_range_st']['median']:.1f} (×{ratio_range:.1f} narrower), even though the",
            "  corpus draws espeak's pitch range per speaker (20–80). espeak's intonation is a",
            "  rule-based contour per clause; real read speech has declination, pitch accents",
            "  and phrase-final falls of several semitones. The loudness dynamics are closer",
            f"  ({R['level_std_db']['median']:.1f} vs {S['level_std_db']['median']:.1f} dB std).",
            f"* **Durations are more regular.** All-phone duration CV {rcv:.2f}"
            f" real vs {S['duration_s']['all']['cv']:.2f} synthetic; open vowels are longer in the",
            f"  synthetic speech ({S['duration_s']['open_vowel']['median'] * 1000:.0f} vs "
            f"{R['duration_s']['open_vowel']['median'] * 1000:.0f} ms median) and consonants",
            "  shorter. Real vowels are reduced in unstressed positions and stretched phrase-",
            "  finally; espeak applies fixed rules. The real alignment has a 10 ms grid and",
            "  forced-alignment errors, so part of its spread is measurement noise.",
            f"* **Rate.** {S['phones_per_s']['median']:.1f} phones/s and "
            f"{S['words_per_s']['median']:.2f} words/s synthetic (rate drawn 0.8–1.25 × 175 "
            f"wpm) vs {R['phones_per_s']['median']:.1f} and {R['words_per_s']['median']:.2f} "
            "real: comparable, so",
            "  the motion's temporal scale is right; internal pauses are rarer in the synthetic",
            "  speech (espeak pauses only at punctuation).",
            "* **Voice quality** (not measured here): espeak is a formant synthesiser — no",
            "  breath noise, room, microphone colouring or jitter; the voiced-frame fraction",
            f"  differs ({R['voiced_frac']['median']:.2f} real vs "
            f"{S['voiced_frac']['median']:.2f}; YIN's fixed 0.15 threshold, so this is partly",
            "  a property of the detector on each kind of audio).",
            "  This is why the corpus offers audio augmentation (`--augment`: noise, reverb,",
            "  band-limit, codec, gain) and why the audio encoder should be a pretrained speech",
            "  model whose features are robust to such differences.",
            "",
            "Five utterances of one reader are a small sample (a single voice, read speech): the",
            "real column is an indication of the direction of the gap, not a population estimate.",
        ]
    else:
        L.append("| (real speech not available) | | |")
    L.append("")
    return "\n".join(L)


def main(argv: Sequence[str] | None = None) -> int:
    ap = _bench.parser(__doc__)
    ap.add_argument("--small", action="store_true", help="4 + 2 speakers × 6 sentences")
    ap.add_argument("--speakers", type=int, default=36)
    ap.add_argument("--unseen", type=int, default=8)
    ap.add_argument("--sentences", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--corpus", type=Path, default=None, help="measure an existing corpus")
    ap.add_argument("--permutations", type=int, default=200)
    ap.add_argument("--json", type=Path, default=_bench.DOCS / "corpus_evidence.json")
    ap.add_argument("--images", type=Path, default=_bench.IMAGES)
    ap.add_argument("--markdown", type=Path, default=_bench.ROOT / "docs" / "corpus_evidence.md")
    args = ap.parse_args(argv)
    settings = {"seed": args.seed, "small": args.small, "speakers": args.speakers,
                "unseen": args.unseen, "sentences": args.sentences,
                "permutations": args.permutations}
    with tempfile.TemporaryDirectory(prefix="corpus_evidence_") as tmp:
        corpus = args.corpus
        gen_s = None
        if corpus is None:
            corpus = Path(tmp) / "corpus"
            t0 = time.perf_counter()
            synth_corpus(corpus, speakers=args.speakers, unseen=args.unseen,
                         sentences=args.sentences, seed=args.seed, small=args.small)
            gen_s = time.perf_counter() - t0
        else:
            settings["corpus"] = str(corpus)
        res = run_evidence(corpus, args.seed, n_perm=args.permutations, images=args.images)
        meta = json.loads((corpus / "metadata.json").read_text(encoding="utf-8"))
    res["settings"] = {**settings, "corpus_options": meta["options"],
                       "generator": meta["generator"], "fps": meta["fps"]}
    res["environment"] = _bench.machine_info("date", "python", "numpy", "torch", "platform",
                                             "cpu_count")
    if gen_s is not None:
        res["timing_s"]["generate"] = _r(gen_s, 1)
    _bench.write_json(args.json, res, indent=1)
    if args.markdown:
        _bench.write_text(args.markdown, render_markdown(res))
    print(json.dumps({k: res[k] for k in ("timing_s", "settings")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
