"""Phonemes → visemes → rig coefficient curves, under a speaker style and a speech condition.

Pipeline of :func:`articulate` (details, parameter ranges and measured numbers in
``docs/articulation.md``):

1. Each phone segment is looked up in the one phoneme table (``phonemes.lookup``, espeak or
   ARPAbet) and becomes four articulatory targets — jaw opening, lip rounding, lip spreading,
   labiodental contact — scaled by stress (vowels only).
2. **Coarticulation** (Cohen & Massaro style): every segment *s* exerts, on each target feature
   *p*, a dominance ``D_sp(t) = α_p(viseme) · exp(−d/τ)`` where *d* is the distance from *t* to
   the segment's core (its central half) and τ is the style's anticipation time constant before
   the segment and its carry-over constant after it. A feature's curve is the
   dominance-weighted mean of the targets, ``F_p(t) = Σ_s D_sp T_sp / (Σ_s D_sp + ε)``, so
   weak segments (h, k) take the shape of strong neighbours (rounding spreads across
   consonants) and short segments under fast speech undershoot.
3. Features → ARKit-style rig weights with the style's gains and the condition's amplitude.
4. **Bilabial closure**: around the centre of every p/b/m the lips are driven *through*
   contact: opening shapes are faded out, and ``mouthClose`` (then, if that is not enough,
   less ``jawOpen``) is solved from the rig's own geometry so the inner-lip gap (vertex 13 minus
   vertex 14, vertical, with the speaker's identity) reaches a small negative value.
5. Mouth-corner habit, smile/frown bias, slow noise, blinks and brow raises on stressed
   syllables; everything clipped to the rig's bounds.

All timing is in seconds of the audio; frame *i* is at ``i / fps`` and shows the mouth for the
audio at ``i / fps + lead`` (the style's visual lead). Vectorised over frames (arrays of
segments × frames); only the per-segment set-up loops in Python.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import read_json

from .phonemes import lookup
from .styles import SpeakerStyle, SpeechCondition
from .tts import PhoneSegment

log = logging.getLogger(__name__)

FEATURES = ("jaw", "round", "spread", "labio")
"""Articulatory features blended by dominance (relative units, 0..~1.3)."""

# Dominance magnitude α of each viseme on (jaw, round, spread, labio). High = the segment
# insists on its target (s needs a nearly closed jaw, w needs round lips); low = it inherits
# its neighbours' shape (h takes the next vowel's mouth, k/g leave the lips free).
DOMINANCE: dict[str, tuple[float, float, float, float]] = {
    "sil": (0.5, 0.3, 0.3, 0.5),
    "PP": (0.7, 0.3, 0.6, 0.8),
    "FF": (0.9, 0.3, 0.4, 1.0),
    "TH": (0.9, 0.15, 0.2, 0.6),
    "DD": (0.6, 0.1, 0.15, 0.6),
    "KK": (0.3, 0.1, 0.1, 0.6),
    "HH": (0.1, 0.05, 0.05, 0.6),
    "CH": (1.0, 0.9, 0.6, 0.6),
    "SS": (1.3, 0.3, 0.6, 0.6),
    "RR": (0.4, 0.7, 0.4, 0.6),
    "WW": (0.7, 1.0, 0.8, 0.6),
    "AA": (1.0, 0.5, 0.5, 0.6),
    "EH": (0.8, 0.4, 0.5, 0.6),
    "IY": (0.8, 0.6, 0.9, 0.6),
    "XX": (0.3, 0.2, 0.2, 0.6),
}

CORE_FRACTION = 0.5
"""Central fraction of a segment where its dominance is at full strength (flat top)."""
JAW_SCALE = 0.55
"""jawOpen weight per unit of the jaw feature (AA's 0.8 → 0.44 ≈ 8.6 mm of jaw lip gap)."""
CLOSURE_HALF_WIDTH = 0.4
"""Lips are fully closed for ±0.4·duration around a p/b/m centre (at least ±half a frame,
so the frame nearest the centre is always closed)."""
CLOSURE_RAMP_S = 0.03
"""Closing/opening ramp (raised cosine) outside the full-closure zone, seconds."""
REFRACTORY_S = 0.8
"""Minimum time between two blinks."""
NOISE_SIGMA_S = 0.15
"""Time scale (Gaussian std) of the slow random motion."""
ACTIVITY_SIGMA_S = 0.12
"""Smoothing of the speech-activity envelope that drives mouth-corner habits."""
_EPS = 1e-9  # rest weight: far from every segment the curves relax to neutral

LIP_GAP_VERTICES = (13, 14)
"""Upper / lower inner-lip centre vertices of the default (MediaPipe-topology) face model."""


def frame_count(duration_s: float, fps: float) -> int:
    """Number of frames covering ``[0, duration_s)`` at ``fps``: ceil(duration·fps), ≥ 1."""
    return max(1, int(math.ceil(duration_s * fps - 1e-6)))


@dataclass(frozen=True)
class LipGeometry:
    """The rig's inner-lip gap as a linear function of the coefficients (millimetres).

    ``gap(c) = neutral_mm + Σ_k c_k · per_shape_mm[k]``, vertical (upper minus lower inner-lip
    centre, y), exact because the rig is linear. Negative = lips pressed past contact.
    """

    neutral_mm: float
    per_shape_mm: np.ndarray  # (K,) in the order of the requested shape names


def lip_geometry(shape_names: Sequence[str], identity: Sequence[float] | None = None,
                 face_model: Any = None,
                 vertices: tuple[int, int] = LIP_GAP_VERTICES) -> LipGeometry:
    """Inner-lip gap geometry of ``face_model`` (default: the default face model).

    Args:
        shape_names: the K coefficient names of the output; names the face model lacks get 0.
        identity: (J,) identity coefficients of the speaker (empty/None = template).
        face_model: a FaceModel (only ``.arrays`` is read) or None.
        vertices: (upper, lower) inner-lip vertex indices.
    """
    if face_model is None:
        from ...reconstruction.face_model import build_face_model_arrays

        arrays = build_face_model_arrays()
    else:
        arrays = face_model.arrays
    up, lo = vertices
    shapes = arrays.shapes.astype(np.float64)
    per = (shapes[:, up, 1] - shapes[:, lo, 1]) * 1000.0
    index = {n: i for i, n in enumerate(arrays.shape_names)}
    per_shape = np.array([per[index[n]] if n in index else 0.0 for n in shape_names])
    neutral = float(arrays.template[up, 1] - arrays.template[lo, 1]) * 1000.0
    if identity is not None and len(identity):
        ident = np.asarray(identity, dtype=np.float64)
        if ident.shape != (arrays.identity.shape[0],):
            raise ValueError(f"identity has {ident.size} coefficients, the face model "
                             f"{arrays.identity.shape[0]}")
        basis = arrays.identity.astype(np.float64)
        neutral += float(ident @ (basis[:, up, 1] - basis[:, lo, 1])) * 1000.0
    return LipGeometry(neutral, per_shape)


def _default_shape_names() -> tuple[str, ...]:
    from ...reconstruction.face_model import build_face_model_arrays

    return build_face_model_arrays().shape_names


@dataclass
class _Segments:
    """Per-segment arrays (S segments), in audio seconds."""

    start: np.ndarray
    end: np.ndarray
    target: np.ndarray  # (S, P)
    alpha: np.ndarray  # (S, P)
    bilabial: np.ndarray  # (S,) bool
    press: np.ndarray  # (S,) press amount of a bilabial (p, b > m)
    speech: np.ndarray  # (S,) bool: not silence
    stressed_vowel: np.ndarray  # (S,) bool: primary-stressed vowel


def _segments(phonemes: Sequence[PhoneSegment], alphabet: str,
              style: SpeakerStyle) -> _Segments:
    n = len(phonemes)
    start, end = np.zeros(n), np.zeros(n)
    target, alpha = np.zeros((n, len(FEATURES))), np.zeros((n, len(FEATURES)))
    bilabial, speech, stressed = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    press = np.zeros(n)
    unknown: set[str] = set()
    e = style.stress_emphasis
    for i, seg in enumerate(phonemes):
        if not (math.isfinite(seg.start_s) and math.isfinite(seg.end_s)) \
                or seg.end_s < seg.start_s:
            raise ValueError(f"phoneme {i} ({seg.symbol!r}) has a bad span "
                             f"{seg.start_s}..{seg.end_s}")
        info = lookup(seg.symbol, alphabet)
        if not info.known:
            unknown.add(seg.symbol)
        v = info.viseme
        stress = seg.stress or info.stress
        amp = 1.0
        if info.vowel:  # stress lives on the syllable nucleus
            amp = 1.0 + e if stress == 1 else (1.0 + e / 3 if stress == 2 else 1.0 - e / 2)
            stressed[i] = stress == 1
        start[i], end[i] = seg.start_s, seg.end_s
        target[i] = (v.jaw_open * amp, v.lip_round * amp, v.lip_spread * amp,
                     1.0 if v.labiodental else 0.0)
        alpha[i] = DOMINANCE.get(v.name, DOMINANCE["XX"])
        bilabial[i] = v.bilabial_closure
        # p/b are pressed harder than m (air pressure builds behind the lips).
        press[i] = 0.5 if info.symbol.lower() == "m" else 0.8
        speech[i] = v.name != "sil"
    if unknown:
        log.warning("articulate: %d unknown %s symbol(s) used the fallback viseme: %s",
                    len(unknown), alphabet, " ".join(sorted(unknown)))
    return _Segments(start, end, target, alpha, bilabial, press, speech, stressed)


def _dominance(t: np.ndarray, seg: _Segments, tau_ant: float, tau_car: float) -> np.ndarray:
    """(S, T) dominance shape exp(−d/τ) of each segment at audio times ``t`` (T,)."""
    centre = 0.5 * (seg.start + seg.end)
    half_core = 0.5 * CORE_FRACTION * (seg.end - seg.start)
    x = t[None, :] - centre[:, None]  # > 0: after the segment (carry-over)
    d = np.maximum(np.abs(x) - half_core[:, None], 0.0)
    return np.exp(-d / np.where(x > 0, tau_car, tau_ant))


def _blend(t: np.ndarray, seg: _Segments, style: SpeakerStyle) -> np.ndarray:
    """(T, P) dominance-weighted feature curves at audio times ``t``."""
    tau_ant, tau_car = style.anticipation_ms / 1000.0, style.carryover_ms / 1000.0
    if len(seg.start) == 0:
        return np.zeros((len(t), len(FEATURES)))
    shape = _dominance(t, seg, tau_ant, tau_car)
    out = np.empty((len(t), len(FEATURES)))
    for p in range(len(FEATURES)):
        w = shape * seg.alpha[:, p:p + 1]
        out[:, p] = (w * seg.target[:, p:p + 1]).sum(0) / (w.sum(0) + _EPS)
    return out


def _raised_cosine_window(t: np.ndarray, centre: np.ndarray, half: np.ndarray,
                          ramp: float) -> np.ndarray:
    """(T,) max over events of a plateau of half-width ``half`` with raised-cosine ramps."""
    if len(centre) == 0:
        return np.zeros_like(t)
    d = np.abs(t[None, :] - centre[:, None]) - half[:, None]
    u = np.clip(d / ramp, 0.0, 1.0)
    return (0.5 * (1.0 + np.cos(np.pi * u))).max(0)


def _smooth_noise(rng: np.random.Generator, n: int, streams: int, fps: float) -> np.ndarray:
    """(n, streams) unit-std Gaussian noise low-passed at :data:`NOISE_SIGMA_S`."""
    sigma = max(NOISE_SIGMA_S * fps, 0.5)
    pad = int(4 * sigma) + 1  # filter a longer stretch so the ends are as smooth as the middle
    raw = rng.standard_normal((n + 2 * pad, streams))
    delta = np.zeros(2 * pad + 1)
    delta[pad] = 1.0
    gain = math.sqrt(float(np.sum(gaussian_filter1d(delta, sigma) ** 2)))
    return gaussian_filter1d(raw, sigma, axis=0)[pad:pad + n] / gain


def _blinks(rng: np.random.Generator, t: np.ndarray, style: SpeakerStyle,
            duration: float) -> np.ndarray:
    """(T,) eyelid closure 0..1: Poisson blinks (mean rate ``blink_rate_per_min``, refractory
    :data:`REFRACTORY_S`), fast closing (35 %) and slower opening (65 %)."""
    rate = max(style.blink_rate_per_min, 1e-3) / 60.0
    mean_gap = max(1.0 / rate - REFRACTORY_S, 0.05)
    starts = []
    s = rng.uniform(0.0, 1.0 / rate)  # the first blink is not locked to the start
    while s < duration:
        starts.append(s)
        s += REFRACTORY_S + rng.exponential(mean_gap)
    if not starts:
        return np.zeros_like(t)
    t0 = np.asarray(starts)
    dur = style.blink_duration_ms / 1000.0 * rng.uniform(0.85, 1.15, len(t0))
    depth = rng.uniform(0.85, 1.0, len(t0))
    close = 0.35 * dur
    x = t[None, :] - t0[:, None]
    closing = np.sin(0.5 * np.pi * np.clip(x / close[:, None], 0, 1)) ** 2
    opening = np.cos(0.5 * np.pi * np.clip((x - close[:, None]) / (dur - close)[:, None], 0, 1))
    shape = np.where(x < close[:, None], closing, opening ** 2)
    shape[(x < 0) | (x > dur[:, None])] = 0.0
    return (shape * depth[:, None]).max(0)


def _brow_raises(rng: np.random.Generator, t: np.ndarray, seg: _Segments, style: SpeakerStyle,
                 condition: SpeechCondition, lead: float) -> np.ndarray:
    """(T,) brow-raise weight: on a primary-stressed vowel with probability
    ``brow_raise_prob``, a raise that starts 0.15 s before the vowel, holds over it and decays
    over 0.3 s; amplitude ``brow_raise_amp``·expressiveness·loudness, ±30 % per raise."""
    idx = np.flatnonzero(seg.stressed_vowel)
    draws = rng.uniform(size=len(idx))
    jitter = rng.uniform(0.7, 1.3, size=len(idx))
    keep = draws < style.brow_raise_prob
    idx, jitter = idx[keep], jitter[keep]
    if len(idx) == 0:
        return np.zeros_like(t)
    on, off = seg.start[idx] - lead, seg.end[idx] - lead
    rise, fall = 0.15, 0.3
    x = t[None, :]
    up = np.clip((x - (on[:, None] - rise)) / rise, 0, 1)
    down = np.clip((x - off[:, None]) / fall, 0, 1)
    shape = np.sin(0.5 * np.pi * up) ** 2 * np.cos(0.5 * np.pi * down) ** 2
    amp = style.brow_raise_amp * style.expressiveness * condition.brow_scale() * jitter
    return (shape * amp[:, None]).max(0)


class _RigCurves:
    """(T, K) rig weights assembled by shape name; names the output lacks are skipped.

    ``put_pair`` writes a Left/Right pair with the style's lip asymmetry (Left × (1 + a),
    Right × (1 − a)).
    """

    def __init__(self, names: Sequence[str], frames: int, asymmetry: float) -> None:
        self.col = {n: i for i, n in enumerate(names)}
        self.c = np.zeros((frames, len(names)))
        self.side = {"Left": 1.0 + asymmetry, "Right": 1.0 - asymmetry}

    def put(self, name: str, value: np.ndarray | float) -> None:
        if name in self.col:
            self.c[:, self.col[name]] += value

    def put_pair(self, stem: str, value: np.ndarray | float) -> None:
        for s, g in self.side.items():
            self.put(stem + s, np.asarray(value) * g)


def _with_rest(seg: _Segments, duration_s: float, lead: float,
               style: SpeakerStyle) -> _Segments:
    """``seg`` plus rest segments before the first and after the last phone, so the mouth
    closes at the ends (the blend relaxes to the rest shape there, not to the last phone)."""
    if not len(seg.start):
        return seg
    lo, hi = float(seg.start.min()), float(seg.end.max())
    pad = _segments([PhoneSegment("_", lo - 1.0, lo, False, -1),
                     PhoneSegment("_", hi, max(hi, duration_s + lead) + 1.0, False, -1)],
                    "espeak", style)
    return _Segments(*(np.concatenate([a, b]) for a, b in
                       zip(vars(seg).values(), vars(pad).values(), strict=True)))


def _activity(seg: _Segments, t: np.ndarray, lead: float, fps: float) -> np.ndarray:
    """(T,) smoothed speech activity 0..1 at visual times ``t`` (drives the corner habit)."""
    speaking = np.zeros(len(t))
    for s0, s1 in zip(seg.start[seg.speech] - lead, seg.end[seg.speech] - lead, strict=True):
        speaking[(t >= s0) & (t < s1)] = 1.0
    return np.clip(gaussian_filter1d(speaking, max(ACTIVITY_SIGMA_S * fps, 0.5)), 0, 1)


def _put_mouth(rig: _RigCurves, features: np.ndarray, style: SpeakerStyle,
               condition: SpeechCondition, activity: np.ndarray, noise: np.ndarray) -> None:
    """Features (T, P) → jaw, lip and mouth-corner weights, plus the brow bias."""
    jaw_f, round_f, spread_f, labio_f = features.T
    jaw = jaw_f * style.jaw_gain * condition.jaw_scale()
    lip = style.lip_gain * condition.lip_scale()
    rnd = round_f * lip * style.rounding_gain
    spr = spread_f * lip * style.spread_gain
    rig.put("jawOpen", JAW_SCALE * jaw + noise[:, 0])
    rig.put("mouthPucker", 0.7 * rnd + noise[:, 1])
    rig.put("mouthFunnel", 0.35 * rnd)
    rig.put_pair("mouthStretch", 0.5 * spr + noise[:, 2])
    rig.put_pair("mouthSmile", 0.15 * spr + max(style.smile_bias, 0.0))
    rig.put_pair("mouthFrown", max(-style.smile_bias, 0.0))
    rig.put_pair("mouthDimple", style.corner_pull * style.expressiveness * activity)
    # Lips part a little beyond the jaw on open and spread vowels; f/v raise the upper lip a
    # touch and tuck the lower lip up and back under the upper teeth (no lower-lip drop).
    rig.put_pair("mouthUpperUp", 0.12 * spr + 0.06 * jaw_f * lip + 0.15 * labio_f)
    rig.put_pair("mouthLowerDown", (0.2 * spr + 0.25 * jaw_f * lip) * (1.0 - labio_f))
    rig.put("mouthRollLower", 0.65 * labio_f)
    if style.brow_bias >= 0:
        rig.put("browInnerUp", style.brow_bias)
    else:
        rig.put_pair("browDown", -style.brow_bias)


def _put_brows_and_blinks(rig: _RigCurves, rng: np.random.Generator, t: np.ndarray,
                          seg: _Segments, style: SpeakerStyle, condition: SpeechCondition,
                          lead: float, noise: np.ndarray, fps: float) -> None:
    """Brow raises on stressed vowels and blinks (draws from ``rng`` in that order)."""
    a = style.lip_asymmetry
    brow = _brow_raises(rng, t, seg, style, condition, lead) + noise[:, 3]
    rig.put("browInnerUp", brow * style.brow_inner_ratio)
    outer = brow * (1.0 - style.brow_inner_ratio)
    rig.put("browOuterUpLeft", outer * (1.0 + 0.5 * a))  # brows share half the lip asymmetry
    rig.put("browOuterUpRight", outer * (1.0 - 0.5 * a))
    blink = _blinks(rng, t, style, len(t) / fps)
    rig.put("eyeBlinkLeft", blink)
    rig.put("eyeBlinkRight", blink)


def _shape_bounds(names: Sequence[str], face_model: Any) -> np.ndarray:
    """(K, 2) [lower, upper] of each output shape: the face model's bounds, else [0, 1]."""
    bounds = np.tile([0.0, 1.0], (len(names), 1))
    if face_model is not None:
        b_index = {nm: i for i, nm in enumerate(face_model.shape_names)}
        for k, nm in enumerate(names):
            if nm in b_index:
                bounds[k] = face_model.arrays.shape_bounds[b_index[nm]]
    return bounds


def articulate(phonemes: Sequence[PhoneSegment], style: SpeakerStyle,
               condition: SpeechCondition | None = None, *, fps: float = 30.0,
               duration_s: float | None = None,
               rng: np.random.Generator | int | None = None,
               face_model_shape_names: Sequence[str] | None = None,
               alphabet: str = "espeak", face_model: Any = None) -> np.ndarray:
    """Rig coefficient curves for a timed phoneme sequence.

    Args:
        phonemes: segments in seconds of the audio (``tts.synthesize(...).phonemes`` or
            :func:`load_phone_json`); gaps between segments are allowed, order is not required.
        style: the speaker's :class:`SpeakerStyle` (its identity is used for lip closure).
        condition: the utterance's :class:`SpeechCondition` (default: the speaker's norm).
        fps: output frame rate; frame *i* is at ``i / fps`` seconds.
        duration_s: length of the output (default: the last segment's end); frames past the
            phonemes relax to rest.
        rng: generator or seed for blinks, brow raises and noise (None = seed 0): the same
            inputs and seed give the same curves.
        face_model_shape_names: the K output columns (default: the default face model's
            shapes, in order). Names this function does not drive stay 0.
        alphabet: ``"espeak"`` (tts) or ``"arpabet"`` (``*.phone.json`` alignments).
        face_model: the FaceModel whose lip geometry the closure is solved on (default: the
            default face model).

    Returns:
        (T, K) float32 rig weights in [0, 1], T = :func:`frame_count` (duration_s, fps).

    Raises:
        ValueError: fps ≤ 0, a segment ending before it starts, no phonemes and no duration,
            an unknown alphabet or an identity of the wrong length.
    """
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    condition = condition or SpeechCondition()
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(0 if rng is None else rng)
    names = tuple(face_model_shape_names or (
        face_model.shape_names if face_model is not None else _default_shape_names()))
    seg = _segments(phonemes, alphabet, style)
    if duration_s is None:
        if len(seg.end) == 0:
            raise ValueError("no phonemes: give duration_s")
        duration_s = float(seg.end.max())
    n = frame_count(duration_s, fps)
    t = np.arange(n) / fps  # visual time of each frame
    lead = style.lead_ms / 1000.0
    # t + lead: the audio time each frame shows
    features = _blend(t + lead, _with_rest(seg, duration_s, lead, style), style)
    rig = _RigCurves(names, n, style.lip_asymmetry)
    activity = _activity(seg, t, lead, fps)
    # rng order (part of the seed contract): noise, brow raises, blinks
    noise = _smooth_noise(rng, n, 5, fps) * style.noise_amp
    _put_mouth(rig, features, style, condition, activity, noise)
    bounds = _shape_bounds(names, face_model)
    rig.c = np.clip(rig.c, bounds[:, 0], bounds[:, 1])
    _close_lips(rig.c, rig.col, t, seg, style, lead, fps,
                lip_geometry(names, style.identity, face_model))
    _put_brows_and_blinks(rig, rng, t, seg, style, condition, lead, noise, fps)
    return np.clip(rig.c, bounds[:, 0], bounds[:, 1]).astype(np.float32)


def _close_lips(c: np.ndarray, col: dict[str, int], t: np.ndarray, seg: _Segments,
                style: SpeakerStyle, lead: float, fps: float, geo: LipGeometry) -> None:
    """Drive the lips through contact around each p/b/m (in place on ``c`` (T, K)).

    Within the closure window w(t) (1 over the central ±40 % of the segment, raised-cosine
    ramps of :data:`CLOSURE_RAMP_S`), lip-opening shapes fade out, press/roll-in shapes fade
    in, and mouthClose is solved so the linear inner-lip gap reaches the target (−0.3 to
    −0.8 mm, firmer with ``closure_strength``); what mouthClose ≤ 1 cannot cover is taken
    off jawOpen.
    """
    idx = np.flatnonzero(seg.bilabial)
    if len(idx) == 0 or "mouthClose" not in col:
        return
    dur = seg.end[idx] - seg.start[idx]
    centre = 0.5 * (seg.start[idx] + seg.end[idx]) - lead
    half = np.maximum(CLOSURE_HALF_WIDTH * dur, 0.5 / fps + 1e-6)
    w = _raised_cosine_window(t, centre, half, CLOSURE_RAMP_S)
    # Which bilabial dominates each frame decides the press amount (p/b firmer than m).
    near = np.argmin(np.abs(t[None, :] - centre[:, None]), axis=0)
    k = style.closure_strength
    press = seg.press[idx][near] * k * w
    a = style.lip_asymmetry
    for name in ("mouthFunnel", "mouthLowerDownLeft", "mouthLowerDownRight",
                 "mouthUpperUpLeft", "mouthUpperUpRight", "mouthShrugUpper"):
        if name in col:
            c[:, col[name]] *= 1.0 - w
    for name, g in (("mouthPressLeft", 1 + a), ("mouthPressRight", 1 - a),
                    ("mouthRollUpper", 0.3), ("mouthRollLower", 0.3)):
        if name in col:
            c[:, col[name]] = np.clip(c[:, col[name]] + press * g, 0.0, 1.0)
    close = col["mouthClose"]
    per = geo.per_shape_mm
    target = -0.3 - 0.5 * k
    gap_open = geo.neutral_mm + c @ per - c[:, close] * per[close]
    closing = -per[close]  # mm of gap removed per unit mouthClose (> 0 for a sane rig)
    if closing <= 0:
        return
    need = (gap_open - target) / closing
    if "jawOpen" in col and per[col["jawOpen"]] > 0:
        excess_mm = np.maximum(need - 1.0, 0.0) * closing
        c[:, col["jawOpen"]] = np.maximum(c[:, col["jawOpen"]]
                                          - w * excess_mm / per[col["jawOpen"]], 0.0)
    c[:, close] = (1.0 - w) * c[:, close] + w * np.clip(need, 0.0, 1.0)


def inner_lip_gap_mm(coefficients: np.ndarray, shape_names: Sequence[str],
                     identity: Sequence[float] | None = None, face_model: Any = None,
                     vertices: tuple[int, int] = LIP_GAP_VERTICES) -> np.ndarray:
    """(T,) vertical inner-lip gap in mm measured on the mesh (the face model run forward).

    Args:
        coefficients: (T, K) rig weights named by ``shape_names`` (names the face model lacks
            are ignored).
        identity: (J,) identity coefficients (None/empty = template).
        face_model: FaceModel (default: ``load_face_model()``).
        vertices: (upper, lower) inner-lip vertices; gap = y(upper) − y(lower).
    """
    import torch

    if face_model is None:
        from ...reconstruction.face_model import load_face_model

        face_model = load_face_model()
    full = np.zeros((len(coefficients), face_model.num_shapes), np.float32)
    for k, name in enumerate(shape_names):
        if name in face_model.shape_names:
            full[:, face_model.shape_index(name)] = coefficients[:, k]
    ident = None
    if identity is not None and len(identity):
        ident = torch.as_tensor(np.asarray(identity, np.float32))
    with torch.no_grad():
        v = face_model(torch.from_numpy(full), identity=ident)
    up, lo = vertices
    return ((v[:, up, 1] - v[:, lo, 1]) * 1000.0).numpy().astype(np.float64)


def segment_frames(phonemes: Sequence[PhoneSegment], fps: float, lead_ms: float = 0.0,
                   n_frames: int | None = None) -> np.ndarray:
    """(S,) int64 index of the frame nearest each segment's centre as it appears on screen
    (the centre minus the style's lead); −1 where that falls before frame 0 or, given
    ``n_frames``, after the last frame (e.g. an utterance-initial /b/ with a visual lead)."""
    centre = np.array([0.5 * (p.start_s + p.end_s) for p in phonemes]) - lead_ms / 1000.0
    idx = np.rint(centre * fps).astype(np.int64)
    out = (idx < 0) | (centre < -0.5 / fps)
    if n_frames is not None:
        out |= idx >= n_frames
    return np.where(out, -1, idx)


# ----------------------------------------------------------------------------- alignments

_SILENT_WORDS = ("<", "[")  # <sil>, <s>, </s>, [NOISE]... : non-speech tokens


def _num(x: Any, what: str, path: Path) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0:
        raise InputError(path, f"{what} must be a non-negative number, got {x!r}")
    return float(x)


def load_phone_json(path: str | os.PathLike[str]) -> list[PhoneSegment]:
    """Read a pocketsphinx-style phone alignment (``*.phone.json``) as ARPAbet segments.

    Format: ``{"b": start, "d": duration, "t": text, "w": [word, ...]}``, each word
    ``{"b", "d", "t", "w": [phone, ...]}`` and each phone ``{"b", "d", "t": "AE", ...}``
    (seconds; ``p`` probabilities are ignored). Words such as ``<sil>`` are silence
    (word_index −1); other words are numbered from 0. Articulate the result with
    ``alphabet="arpabet"``.

    Stress: ARPAbet digits (``IY1``) are used when present; alignments without digits (like
    the shared real speech) get an estimate: in each word the longest vowel is primary-stressed.

    Raises:
        InputError: missing file, invalid JSON, missing keys, non-numeric or negative times,
            a word without phones, phones out of time order, or no phones at all.
    """
    p = Path(path)
    data = read_json(p)
    if not isinstance(data, dict) or not isinstance(data.get("w"), list):
        raise InputError(p, "expected an object with a 'w' list of words")
    out: list[PhoneSegment] = []
    word_index = 0
    for i, word in enumerate(data["w"]):
        if not isinstance(word, dict) or not isinstance(word.get("t"), str):
            raise InputError(p, f"word {i} has no text 't'")
        text = word["t"]
        silent = text.startswith(_SILENT_WORDS)
        phones = word.get("w")
        if phones is None and silent:
            b, d = _num(word.get("b"), f"word {i} 'b'", p), _num(word.get("d"), f"word {i} 'd'", p)
            phones = [{"b": b, "d": d, "t": "SIL"}]
        if not isinstance(phones, list) or not phones:
            raise InputError(p, f"word {i} ({text!r}) has no phones")
        segs: list[tuple[str, float, float, int]] = []
        for j, ph in enumerate(phones):
            if not isinstance(ph, dict) or not isinstance(ph.get("t"), str) or not ph["t"]:
                raise InputError(p, f"word {i} phone {j} has no symbol 't'")
            b = _num(ph.get("b"), f"word {i} phone {j} 'b'", p)
            d = _num(ph.get("d"), f"word {i} phone {j} 'd'", p)
            sym = ph["t"].strip()
            digit = int(sym[-1]) if sym[-1:] in ("0", "1", "2") else -1
            segs.append((sym, b, b + d, digit))
        stresses = [max(s[3], 0) for s in segs]
        if not silent and all(s[3] < 0 for s in segs):
            vowels = [k for k, s in enumerate(segs) if lookup(s[0], "arpabet").vowel]
            if vowels:
                stresses[max(vowels, key=lambda k: segs[k][2] - segs[k][1])] = 1
        for (sym, b, e, _), st in zip(segs, stresses, strict=True):
            out.append(PhoneSegment(sym, b, e, st == 1, -1 if silent else word_index, st))
        if not silent:
            word_index += 1
    if not out:
        raise InputError(p, "no phones")
    for k in range(1, len(out)):
        if out[k].start_s < out[k - 1].start_s - 1e-6:
            raise InputError(p, f"phones out of time order at {out[k].start_s:.3f} s")
    return out
