"""Speaker styles and speech conditions for the synthetic corpus.

The paper's premise (StyleSpeaker §1, Fig. 2 and Fig. 5): speaking style differs *between*
speakers (inherent habits: upper-face motion, lip symmetry, how wide the jaw opens) and *within*
a speaker with the speech (a loud utterance opens the mouth further than a quiet one). The
generator therefore draws one :class:`SpeakerStyle` per speaker and one :class:`SpeechCondition`
per utterance; :func:`stylespeaker.model.corpus.articulation.articulate` turns phonemes into rig
coefficients under both. ``docs/articulation.md`` explains every parameter.

Ranges (:data:`STYLE_RANGES`, :data:`CONDITION_RANGES`) are wide on purpose: two speakers drawn
at random must be told apart from their motion statistics alone. Ratios and gains are drawn
log-uniformly (a gain of 0.7 is as far from 1 as 1.43), everything else uniformly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

STYLE_VERSION = 1
"""Version of the :meth:`SpeakerStyle.to_dict` layout."""

# name -> (low, high, "log" | "lin"): the sampling range of each scalar style parameter.
STYLE_RANGES: dict[str, tuple[float, float, str]] = {
    "expressiveness": (0.75, 1.35, "log"),
    "jaw_lip_ratio": (0.6, 1.65, "log"),
    "rounding_gain": (0.6, 1.6, "log"),
    "spread_gain": (0.5, 1.7, "log"),
    "closure_strength": (0.2, 1.0, "lin"),
    "stress_emphasis": (0.05, 0.35, "lin"),
    "lip_asymmetry": (-0.25, 0.25, "lin"),
    "smile_bias": (-0.15, 0.3, "lin"),
    "corner_pull": (0.0, 0.35, "lin"),
    "brow_bias": (-0.12, 0.15, "lin"),
    "brow_raise_prob": (0.05, 0.75, "lin"),
    "brow_raise_amp": (0.1, 0.6, "lin"),
    "brow_inner_ratio": (0.0, 1.0, "lin"),
    "blink_rate_per_min": (6.0, 30.0, "lin"),
    "blink_duration_ms": (120.0, 320.0, "lin"),
    "lead_ms": (-30.0, 70.0, "lin"),
    "anticipation_ms": (25.0, 75.0, "lin"),
    "carryover_ms": (20.0, 55.0, "lin"),
    "noise_amp": (0.005, 0.03, "lin"),
}

# name -> (low, high): the sampling range of each speech-condition parameter.
CONDITION_RANGES: dict[str, tuple[float, float]] = {
    "loudness_db": (-6.0, 6.0),
    "rate": (0.8, 1.25),
}

# How a condition scales motion (see SpeechCondition): exp(k * dB) and rate ** -k.
JAW_PER_DB = 0.055
"""Jaw amplitude grows by exp(0.055·dB): +6 dB → ×1.39, −6 dB → ×0.72."""
LIP_PER_DB = 0.025
"""Lip (rounding, spreading) amplitude grows by exp(0.025·dB): +6 dB → ×1.16."""
BROW_PER_DB = 0.04
"""Brow-raise amplitude grows by exp(0.04·dB)."""
RATE_UNDERSHOOT = 0.6
"""Target amplitude is scaled by rate ** −0.6: 1.25× faster → ×0.87 (articulatory undershoot)."""


@dataclass
class SpeakerStyle:
    """One speaker's habits, drawn once per speaker by :func:`sample_style`.

    Gains multiply the viseme targets of ``phonemes.VISEMES`` (relative units); ``*_ms`` are
    milliseconds; left/right mean the subject's own left/right (the rig's ``...Left`` shapes).

    Attributes:
        expressiveness: overall motion gain (jaw, lips, brows, corners), 0.75-1.35.
        jaw_lip_ratio: jaw gain / lip gain; jaw gain = expressiveness·√ratio, lip gain =
            expressiveness/√ratio. > 1: a "jaw talker", < 1: a "lip talker". 0.6-1.65.
        rounding_gain: extra gain on rounding (pucker, funnel) for w/uw/ow/sh/r, 0.6-1.6.
        spread_gain: extra gain on spreading (stretch, slight smile) for iy/s/eh, 0.5-1.7.
        closure_strength: how firmly the lips press on p/b/m (mouthPress, lip roll-in and how
            far past contact the lips are driven), 0.2-1.0. Contact itself is always reached.
        stress_emphasis: a primary-stressed vowel's targets ×(1 + e), an unstressed one's
            ×(1 − e/2), 0.05-0.35.
        lip_asymmetry: left gain 1 + a, right gain 1 − a on the left/right lip shapes,
            −0.25..0.25 (one side of the mouth moves more).
        smile_bias: constant mouth-corner offset: > 0 adds mouthSmile, < 0 adds mouthFrown,
            −0.15..0.3 (rig weight).
        corner_pull: mouth-corner habit while speaking: mouthDimple weight during speech
            (follows a smoothed speech-activity envelope), 0-0.35.
        brow_bias: constant brow posture: > 0 browInnerUp (worried), < 0 browDown (stern),
            −0.12..0.15.
        brow_raise_prob: probability that a primary-stressed syllable gets a brow raise, 0.05-0.75.
        brow_raise_amp: peak rig weight of such a raise, 0.1-0.6.
        brow_inner_ratio: share of a raise on browInnerUp vs browOuterUp L/R, 0-1.
        blink_rate_per_min: mean blink rate (Poisson with a 0.8 s refractory gap), 6-30 /min.
        blink_duration_ms: full close-open duration of a blink, 120-320 ms (closing takes 35 %).
        lead_ms: visual lead: motion happens ``lead_ms`` before the sound (negative = lag),
            −30..70 ms.
        anticipation_ms: coarticulation time constant toward the *next* segments (how early a
            target starts to pull the mouth), 25-75 ms; larger = smoother, more anticipation.
        carryover_ms: time constant of a segment's influence on *later* frames, 20-55 ms.
        noise_amp: std (rig weight) of slow random motion added to lips, jaw and brows,
            0.005-0.03.
        identity: identity coefficients of the face model's identity basis (units of the basis,
            ~N(0, identity_std²), clipped at 2.5σ); the speaker's neutral face.
    """

    expressiveness: float = 1.0
    jaw_lip_ratio: float = 1.0
    rounding_gain: float = 1.0
    spread_gain: float = 1.0
    closure_strength: float = 0.6
    stress_emphasis: float = 0.2
    lip_asymmetry: float = 0.0
    smile_bias: float = 0.0
    corner_pull: float = 0.1
    brow_bias: float = 0.0
    brow_raise_prob: float = 0.3
    brow_raise_amp: float = 0.3
    brow_inner_ratio: float = 0.5
    blink_rate_per_min: float = 15.0
    blink_duration_ms: float = 200.0
    lead_ms: float = 20.0
    anticipation_ms: float = 50.0
    carryover_ms: float = 37.0
    noise_amp: float = 0.015
    identity: list[float] = field(default_factory=list)

    @property
    def jaw_gain(self) -> float:
        """Jaw amplitude gain: expressiveness·√(jaw_lip_ratio)."""
        return self.expressiveness * math.sqrt(self.jaw_lip_ratio)

    @property
    def lip_gain(self) -> float:
        """Lip amplitude gain: expressiveness/√(jaw_lip_ratio)."""
        return self.expressiveness / math.sqrt(self.jaw_lip_ratio)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (floats and a list of floats) with a ``version`` key."""
        d = asdict(self)
        d = {k: ([float(x) for x in v] if k == "identity" else float(v)) for k, v in d.items()}
        return {"version": STYLE_VERSION, **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpeakerStyle:
        """Inverse of :meth:`to_dict`.

        Raises:
            ValueError: unknown or missing keys, a wrong version or non-numeric values.
        """
        return _from_dict(cls, d, with_version=True)


@dataclass
class SpeechCondition:
    """How one utterance is spoken relative to the speaker's norm.

    Attributes:
        loudness_db: level relative to the speaker's usual level, −6..+6 dB. Louder speech
            opens the jaw further (×exp(0.055·dB)) and moves the lips and brows a little more
            (×exp(0.025·dB), ×exp(0.04·dB)): the paper's Fig. 5 (one speaker, larger and
            smaller lip distances under two speech conditions).
        rate: speaking rate relative to the speaker's norm, 0.8-1.25. The phoneme timings
            already carry the rate (synthesise the audio at this rate); ``articulate`` adds the
            undershoot of fast speech: targets ×rate^−0.6, while the coarticulation time
            constants stay in absolute time, so shorter segments overlap more (more
            coarticulation, less amplitude). Slow speech does the reverse.
    """

    loudness_db: float = 0.0
    rate: float = 1.0

    def jaw_scale(self) -> float:
        """Multiplier on jaw targets for this condition."""
        return math.exp(JAW_PER_DB * self.loudness_db) * self.rate ** -RATE_UNDERSHOOT

    def lip_scale(self) -> float:
        """Multiplier on lip targets (rounding, spreading, lip opening) for this condition."""
        return math.exp(LIP_PER_DB * self.loudness_db) * self.rate ** -RATE_UNDERSHOOT

    def brow_scale(self) -> float:
        """Multiplier on brow-raise amplitude for this condition."""
        return math.exp(BROW_PER_DB * self.loudness_db)

    def to_dict(self) -> dict[str, float]:
        """JSON-safe dict."""
        return {"loudness_db": float(self.loudness_db), "rate": float(self.rate)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpeechCondition:
        """Inverse of :meth:`to_dict` (ValueError on unknown/missing keys or bad values)."""
        return _from_dict(cls, d, with_version=False)


def _from_dict(cls: Any, d: dict[str, Any], with_version: bool) -> Any:
    if not isinstance(d, dict):
        raise ValueError(f"{cls.__name__}: expected a dict, got {type(d).__name__}")
    d = dict(d)
    if with_version:
        version = d.pop("version", None)
        if version != STYLE_VERSION:
            raise ValueError(f"{cls.__name__}: version {version!r}, expected {STYLE_VERSION}")
    names = {f.name for f in fields(cls)}
    unknown, missing = sorted(set(d) - names), sorted(names - set(d))
    if unknown or missing:
        raise ValueError(f"{cls.__name__}: unknown keys {unknown}, missing keys {missing}")
    out: dict[str, Any] = {}
    for k, v in d.items():
        try:
            out[k] = [float(x) for x in v] if k == "identity" else float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{cls.__name__}: {k} is not numeric: {v!r}") from None
        vals = out[k] if k == "identity" else [out[k]]
        if not all(math.isfinite(x) for x in vals):
            raise ValueError(f"{cls.__name__}: {k} is not finite")
    return cls(**out)


def _draw(rng: np.random.Generator, lo: float, hi: float, kind: str) -> float:
    if kind == "log":
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    return float(rng.uniform(lo, hi))


def sample_style(rng: np.random.Generator, identity_std: np.ndarray | None = None,
                 clip: float = 2.5) -> SpeakerStyle:
    """Draw one speaker's style.

    Args:
        rng: numpy generator; the same generator state gives the same style.
        identity_std: (J,) std of the face model's identity coefficients; default: the default
            face model's (``load_face_model().arrays.identity_std``). An empty array gives no
            identity (the template face).
        clip: identity coefficients are N(0, std²) clipped at ``clip``·std.

    Returns:
        A :class:`SpeakerStyle` with every scalar drawn from :data:`STYLE_RANGES`.
    """
    values = {k: _draw(rng, lo, hi, kind) for k, (lo, hi, kind) in STYLE_RANGES.items()}
    if identity_std is None:
        from ...reconstruction.face_model import build_face_model_arrays

        identity_std = build_face_model_arrays().identity_std
    std = np.asarray(identity_std, dtype=np.float64)
    z = np.clip(rng.standard_normal(std.shape[0]), -clip, clip)
    return SpeakerStyle(**values, identity=[float(x) for x in z * std])


def sample_condition(rng: np.random.Generator) -> SpeechCondition:
    """Draw one utterance's condition uniformly from :data:`CONDITION_RANGES`."""
    lo_db, hi_db = CONDITION_RANGES["loudness_db"]
    lo_r, hi_r = CONDITION_RANGES["rate"]
    return SpeechCondition(loudness_db=float(rng.uniform(lo_db, hi_db)),
                           rate=float(math.exp(rng.uniform(math.log(lo_r), math.log(hi_r)))))
