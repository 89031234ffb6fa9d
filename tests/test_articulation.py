"""Articulation: phonemes → rig curves with coarticulation, closure, style and condition."""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus import articulation as A
from stylespeaker.model.corpus.phonemes import lookup
from stylespeaker.model.corpus.styles import SpeakerStyle, SpeechCondition, sample_style
from stylespeaker.model.corpus.tts import PhoneSegment
from stylespeaker.reconstruction.face_model import load_face_model

HAS_TTS = importlib.util.find_spec("espeakng_loader") is not None
needs_tts = pytest.mark.skipif(not HAS_TTS, reason="espeakng_loader (tts extra) missing")
FPS = 30.0


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


@pytest.fixture(scope="module")
def names(fm) -> tuple[str, ...]:
    return fm.shape_names


@pytest.fixture(scope="module")
def utterances():
    if not HAS_TTS:
        pytest.skip("espeakng_loader (tts extra) missing")
    from stylespeaker.model.corpus import text, tts

    return [tts.synthesize(s) for s in text.sentences(12, seed=11)]


def _seg(sym: str, a: float, b: float, stress: int = 0) -> PhoneSegment:
    return PhoneSegment(sym, a, b, stress == 1, 0, stress)


# "mama papa" in espeak symbols, hand-timed
HAND = [_seg("_", 0.0, 0.2), _seg("m", 0.2, 0.28), _seg("A:", 0.28, 0.45, 1),
        _seg("m", 0.45, 0.52), _seg("A:", 0.52, 0.65), _seg("p", 0.65, 0.74),
        _seg("A:", 0.74, 0.9, 1), _seg("p", 0.9, 0.98), _seg("A:", 0.98, 1.15),
        _seg("_", 1.15, 1.5)]


def _col(names, name: str) -> int:
    return names.index(name)


def test_shapes_bounds_and_determinism(names) -> None:
    style = SpeakerStyle()
    c = A.articulate(HAND, style, fps=FPS, rng=5)
    assert c.shape == (A.frame_count(1.5, FPS), len(names)) and c.dtype == np.float32
    assert c.min() >= 0.0 and c.max() <= 1.0 and np.isfinite(c).all()
    assert np.array_equal(c, A.articulate(HAND, style, fps=FPS, rng=5))
    assert not np.array_equal(c, A.articulate(HAND, style, fps=FPS, rng=6))  # noise, blinks
    sub = A.articulate(HAND, style, fps=FPS, rng=5, face_model_shape_names=["jawOpen", "x"])
    assert sub.shape == (c.shape[0], 2) and np.all(sub[:, 1] == 0)
    assert A.articulate(HAND, style, duration_s=3.0, fps=60).shape[0] == 180


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        A.articulate(HAND, SpeakerStyle(), fps=0)
    with pytest.raises(ValueError):
        A.articulate([_seg("a", 1.0, 0.5)], SpeakerStyle())
    with pytest.raises(ValueError):
        A.articulate([], SpeakerStyle())  # no phonemes and no duration
    with pytest.raises(ValueError):
        A.articulate(HAND, SpeakerStyle(), alphabet="ipa")


def _closure_and_open(utts, styles, fm) -> tuple[float, float, float]:
    """(closure rate on p/b/m, mean AA gap, mean gap of close-jaw consonants), mesh-measured."""
    closed, aa, close_c = [], [], []
    for i, (u, st) in enumerate(zip(utts, styles, strict=True)):
        c = A.articulate(u.phonemes, st, fps=FPS, duration_s=u.duration_s, rng=i)
        gap = A.inner_lip_gap_mm(c, fm.shape_names, st.identity, fm)
        gap0 = A.inner_lip_gap_mm(c, fm.shape_names, None, fm)  # template: comparable sizes
        frames = A.segment_frames(u.phonemes, FPS, st.lead_ms, len(c))
        for p, f in zip(u.phonemes, frames, strict=True):
            v = lookup(p.symbol).viseme
            if f < 0:  # shown before the first frame (visual lead at the very start)
                continue
            if v.bilabial_closure and p.end_s - p.start_s >= 0.03:
                closed.append(gap[f] < 1.0)
            elif v.name == "AA":
                aa.append(gap0[f])
            elif not v.bilabial_closure and v.jaw_open <= 0.15 and v.name != "sil":
                close_c.append(gap0[f])
    assert len(closed) >= 15 and len(aa) >= 15
    return float(np.mean(closed)), float(np.mean(aa)), float(np.mean(close_c))


@needs_tts
def test_lips_close_on_bilabials_and_open_on_vowels(utterances, fm) -> None:
    rng = np.random.default_rng(0)
    styles = [sample_style(rng) for _ in utterances]  # identities and leads vary
    rate, aa, close_c = _closure_and_open(utterances, styles, fm)
    assert rate >= 0.95
    assert aa > 5.0 and aa / close_c >= 2.0


def test_hand_timed_closure_and_labiodental(fm, names) -> None:
    style = SpeakerStyle(lead_ms=0.0, noise_amp=0.0)
    c = A.articulate(HAND, style, fps=100)
    gap = A.inner_lip_gap_mm(c, names, None, fm)
    for p in HAND:
        f = round(50 * (p.start_s + p.end_s))
        if p.symbol in "mp":
            assert -2.0 < gap[f] < 1.0, p
        elif p.symbol == "A:":
            assert gap[f] > 6.0, p
    fv = [_seg("_", 0, 0.2), _seg("f", 0.2, 0.32), _seg("aI", 0.32, 0.5, 1),
          _seg("v", 0.5, 0.6), _seg("_", 0.6, 0.9)]
    c = A.articulate(fv, style, fps=100)
    roll = c[:, _col(names, "mouthRollLower")]
    assert roll[26] > 0.4 and roll[55] > 0.4 and roll[41] < roll[26]  # f, v tuck the lower lip
    w = [_seg("_", 0, 0.2), _seg("w", 0.2, 0.3), _seg("u:", 0.3, 0.5, 1), _seg("_", 0.5, 0.8)]
    c = A.articulate(w, style, fps=100)
    assert c[40, _col(names, "mouthPucker")] > 0.4 and c[40, _col(names, "mouthFunnel")] > 0.2


@needs_tts
def test_loudness_and_rate_change_amplitude(utterances, names) -> None:
    from stylespeaker.model.corpus import tts

    j = _col(names, "jawOpen")
    style = SpeakerStyle()

    def jaw(phonemes, cond, dur) -> np.ndarray:
        return A.articulate(phonemes, style, cond, duration_s=dur, rng=0)[:, j]

    u = utterances[0]
    loud = jaw(u.phonemes, SpeechCondition(6.0, 1.0), u.duration_s)
    quiet = jaw(u.phonemes, SpeechCondition(-6.0, 1.0), u.duration_s)
    assert loud.mean() > 1.3 * quiet.mean() and loud.std() > 1.3 * quiet.std()
    # Same text spoken faster (timings and condition): the jaw moves less.
    fast = tts.synthesize(u.text, tts.VoiceParams(rate_wpm=int(175 * 1.25)))
    slow = tts.synthesize(u.text, tts.VoiceParams(rate_wpm=int(175 * 0.8)))
    f = jaw(fast.phonemes, SpeechCondition(0.0, 1.25), fast.duration_s)
    s = jaw(slow.phonemes, SpeechCondition(0.0, 0.8), slow.duration_s)
    assert f.std() < 0.8 * s.std()
    # Shorter segments alone (no undershoot factor) already reduce amplitude: coarticulation.
    f1 = jaw(fast.phonemes, SpeechCondition(), fast.duration_s)
    s1 = jaw(slow.phonemes, SpeechCondition(), slow.duration_s)
    assert f1.std() < s1.std()


def _stats(c: np.ndarray, names) -> np.ndarray:
    k = {n: _col(names, n) for n in names}
    jaw, puck = c[:, k["jawOpen"]], c[:, k["mouthPucker"]]
    sl, sr = c[:, k["mouthStretchLeft"]], c[:, k["mouthStretchRight"]]
    smile = c[:, k["mouthSmileLeft"]] - c[:, k["mouthFrownLeft"]]
    brow = c[:, k["browInnerUp"]] + c[:, k["browOuterUpLeft"]]
    return np.array([jaw.mean(), jaw.std(), puck.std(), sl.mean() + sr.mean(),
                     (sl - sr).mean(), smile.mean(), c[:, k["mouthDimpleLeft"]].mean(),
                     brow.mean(), brow.std()])


@needs_tts
def test_styles_differ_between_speakers_not_between_sentences(utterances, names) -> None:
    rng = np.random.default_rng(1)
    styles = [sample_style(rng) for _ in range(5)]

    def stats(style, utts, seed) -> np.ndarray:
        cs = [A.articulate(u.phonemes, style, duration_s=u.duration_s, rng=seed + i)
              for i, u in enumerate(utts)]
        return _stats(np.concatenate(cs), names)

    a = np.array([stats(s, utterances[:6], 0) for s in styles])
    b = np.array([stats(s, utterances[6:], 100) for s in styles])
    scale = np.concatenate([a, b]).std(0) + 1e-9
    within = np.linalg.norm((a - b) / scale, axis=1).mean()
    between = np.mean([np.linalg.norm((a[i] - b[j]) / scale)
                       for i in range(5) for j in range(5) if i != j])
    assert between > 2.0 * within  # measured 3.3 (seed 1), 2.5-3.7 over seeds 2-5


def test_timing_lead_shifts_the_curves(names) -> None:
    j = _col(names, "jawOpen")
    a = A.articulate(HAND, SpeakerStyle(lead_ms=0.0, noise_amp=0.0), fps=100, duration_s=2)
    b = A.articulate(HAND, SpeakerStyle(lead_ms=80.0, noise_amp=0.0), fps=100, duration_s=2)
    err = {lag: float(np.abs(a[30 + lag:-30 + lag, j] - b[30:-30, j]).mean())
           for lag in range(-20, 21)}
    assert min(err, key=err.get) == 8  # 80 ms earlier at 100 fps
    assert err[8] < 1e-4


def test_blinks_follow_the_style_rate(names) -> None:
    for rate in (8.0, 24.0):
        style = SpeakerStyle(blink_rate_per_min=rate, blink_duration_ms=150.0)
        c = A.articulate([], style, duration_s=150.0, rng=2)
        lid = c[:, _col(names, "eyeBlinkLeft")]
        count = int(np.sum((lid[1:] > 0.4) & (lid[:-1] <= 0.4)))
        assert 0.7 * rate * 2.5 <= count <= 1.3 * rate * 2.5, (rate, count)
        assert np.array_equal(lid, c[:, _col(names, "eyeBlinkRight")])


def test_brow_raises_on_stressed_syllables(names) -> None:
    never = A.articulate(HAND, SpeakerStyle(brow_raise_prob=0.0, noise_amp=0.0), rng=1)
    always = A.articulate(HAND, SpeakerStyle(brow_raise_prob=1.0, noise_amp=0.0), rng=1)
    b = _col(names, "browInnerUp")
    assert never[:, b].max() == 0.0 and always[:, b].max() > 0.1


# ------------------------------------------------------------------ real ARPAbet alignments


def test_real_alignments_articulate_without_fallback(real_dir, fm, caplog) -> None:
    files = sorted((real_dir / "speech").glob("*.phone.json"))
    if not files:
        pytest.skip("no .phone.json files")
    closed = []
    style = SpeakerStyle()
    with caplog.at_level(logging.WARNING):
        for path in files:
            segs = A.load_phone_json(path)
            assert all(lookup(s.symbol, "arpabet").known for s in segs)
            assert any(s.stressed for s in segs)  # stress estimated per word
            c = A.articulate(segs, style, alphabet="arpabet", rng=0)
            gap = A.inner_lip_gap_mm(c, fm.shape_names, None, fm)
            for s, f in zip(segs, A.segment_frames(segs, FPS, style.lead_ms, len(c)),
                            strict=True):
                if s.symbol in ("M", "B", "P") and s.end_s - s.start_s >= 0.03 and f >= 0:
                    closed.append(gap[f] < 1.0)
    assert not [r for r in caplog.records if "fallback" in r.getMessage()]
    assert len(closed) >= 10 and np.mean(closed) >= 0.95


def _write(tmp_path: Path, data) -> Path:
    p = tmp_path / "x.phone.json"
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return p


def test_load_phone_json(tmp_path: Path) -> None:
    ok = {"b": 0, "d": 1, "t": "mama", "w": [
        {"b": 0.0, "d": 0.2, "t": "<sil>"},
        {"b": 0.2, "d": 0.3, "t": "mama", "w": [
            {"b": 0.2, "d": 0.05, "t": "M"}, {"b": 0.25, "d": 0.1, "t": "AA1"},
            {"b": 0.35, "d": 0.05, "t": "M"}, {"b": 0.4, "d": 0.1, "t": "AH0"}]}]}
    segs = A.load_phone_json(_write(tmp_path, ok))
    assert [s.symbol for s in segs] == ["SIL", "M", "AA1", "M", "AH0"]
    assert segs[0].word_index == -1 and segs[1].word_index == 0
    assert segs[2].stressed and not segs[4].stressed
    assert segs[1].end_s == pytest.approx(0.25)


@pytest.mark.parametrize("bad", [
    "{not json", [], {"w": 3}, {"w": [{"b": 0, "d": 1}]},
    {"w": [{"b": 0, "d": 1, "t": "cat"}]},
    {"w": [{"b": 0, "d": 1, "t": "cat", "w": [{"b": -1, "d": 0.1, "t": "K"}]}]},
    {"w": [{"b": 0, "d": 1, "t": "cat", "w": [{"b": 0.1, "d": "x", "t": "K"}]}]},
    {"w": [{"b": 0, "d": 1, "t": "cat", "w": [{"b": 0.5, "d": 0.1, "t": "K"},
                                               {"b": 0.1, "d": 0.1, "t": "AE"}]}]},
    {"w": []},
])
def test_load_phone_json_rejects_malformed(tmp_path: Path, bad) -> None:
    with pytest.raises(InputError):
        A.load_phone_json(_write(tmp_path, bad))
    with pytest.raises(InputError, match="not found"):
        A.load_phone_json(tmp_path / "missing.phone.json")
