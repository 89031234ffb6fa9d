"""Speaker styles and speech conditions: sampling, ranges, JSON round trip, condition rules."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stylespeaker.model.corpus.styles import (
    CONDITION_RANGES,
    STYLE_RANGES,
    SpeakerStyle,
    SpeechCondition,
    sample_condition,
    sample_style,
)


def test_sampling_is_deterministic_and_in_range() -> None:
    a = sample_style(np.random.default_rng(7))
    b = sample_style(np.random.default_rng(7))
    c = sample_style(np.random.default_rng(8))
    assert a == b and a != c
    for name, (lo, hi, _) in STYLE_RANGES.items():
        assert lo <= getattr(a, name) <= hi, name
    assert len(a.identity) == 33 and any(x != 0 for x in a.identity)
    cond = sample_condition(np.random.default_rng(1))
    assert cond == sample_condition(np.random.default_rng(1))
    for name, (lo, hi) in CONDITION_RANGES.items():
        assert lo <= getattr(cond, name) <= hi


def test_json_round_trip() -> None:
    s = sample_style(np.random.default_rng(3))
    d = json.loads(json.dumps(s.to_dict()))
    assert SpeakerStyle.from_dict(d) == s
    c = SpeechCondition(loudness_db=3.5, rate=1.1)
    assert SpeechCondition.from_dict(json.loads(json.dumps(c.to_dict()))) == c


@pytest.mark.parametrize("change", [
    {"bogus": 1.0}, {"version": 99}, {"jaw_lip_ratio": "wide"}, {"lead_ms": float("nan")},
])
def test_from_dict_rejects_bad_dicts(change: dict) -> None:
    d = {**SpeakerStyle().to_dict(), **change}
    with pytest.raises(ValueError):
        SpeakerStyle.from_dict(d)
    d = SpeakerStyle().to_dict()
    del d["blink_rate_per_min"]
    with pytest.raises(ValueError, match="missing"):
        SpeakerStyle.from_dict(d)


def test_gains_and_condition_rules() -> None:
    s = SpeakerStyle(expressiveness=1.2, jaw_lip_ratio=1.44)
    assert s.jaw_gain == pytest.approx(1.44) and s.lip_gain == pytest.approx(1.0)
    loud, quiet = SpeechCondition(6.0, 1.0), SpeechCondition(-6.0, 1.0)
    assert loud.jaw_scale() > 1.3 and quiet.jaw_scale() < 0.75
    assert loud.jaw_scale() / loud.lip_scale() > 1.1  # the jaw reacts most to loudness
    fast, slow = SpeechCondition(0.0, 1.25), SpeechCondition(0.0, 0.8)
    assert fast.jaw_scale() < 1.0 < slow.jaw_scale()


def test_random_speakers_clearly_differ() -> None:
    rng = np.random.default_rng(0)
    styles = [sample_style(rng) for _ in range(20)]
    for name, (lo, hi, _) in STYLE_RANGES.items():
        vals = np.array([getattr(s, name) for s in styles])
        assert vals.std() > 0.15 * (hi - lo), name  # spread over the range, not clustered
