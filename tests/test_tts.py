"""espeak-ng synthesis with phoneme timings (skipped without the optional `tts` extra)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("espeakng_loader")

from stylespeaker.common.errors import InputError  # noqa: E402
from stylespeaker.model.corpus import tts  # noqa: E402

TEXT = "The baker bought some orange juice by the harbour!"


def _f0(audio: np.ndarray, sr: int) -> float:
    """Median autocorrelation f0 (Hz) over loud frames."""
    frame, hop, out = int(0.04 * sr), int(0.01 * sr), []
    lo, hi = int(sr / 400), int(sr / 60)
    for i in range(0, len(audio) - frame, hop):
        x = audio[i : i + frame] - audio[i : i + frame].mean()
        if np.sqrt(np.mean(x**2)) < 0.02:
            continue
        c = np.correlate(x, x, "full")[frame - 1 :]
        k = lo + int(np.argmax(c[lo:hi]))
        if c[k] > 0.5 * c[0]:
            out.append(sr / k)
    return float(np.median(out))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) if x.size else 0.0


def test_voices_have_several_accents() -> None:
    voices = tts.list_voices()
    for v in ("en-us", "en-gb", "en-gb-x-rp", "en-gb-scotland", "en-029"):
        assert v in voices
    assert {"m3", "f2"} <= set(tts.list_variants())
    assert "en-us+m3" in tts.list_voices(with_variants=True)


def test_synthesis_audio_and_timings() -> None:
    u = tts.synthesize(TEXT)
    assert u.sample_rate == 16000 and u.audio.dtype == np.float32 and u.audio.ndim == 1
    assert 1.0 < u.duration_s < 5.0
    starts = [p.start_s for p in u.phonemes]
    assert starts == sorted(starts) and starts[0] == 0.0
    for a, b in zip(u.phonemes, u.phonemes[1:], strict=False):
        assert a.end_s == b.start_s  # contiguous
    assert u.phonemes[-1].end_s == pytest.approx(u.duration_s)
    assert all(0.0 <= p.start_s <= p.end_s <= u.duration_s for p in u.phonemes)
    assert any(p.stressed for p in u.phonemes)
    assert [w.text for w in u.words][:3] == ["The", "baker", "bought"]
    sr = u.sample_rate
    seg = lambda p: u.audio[int(p.start_s * sr) : int(p.end_s * sr)]  # noqa: E731
    vowels = [p for p in u.phonemes if p.symbol in {"eI", "O:", "u:", "A@", "V", "@", "i"}]
    assert vowels
    loud = np.median([_rms(seg(p)) for p in vowels])
    assert loud > 0.02
    # silence before the first phoneme and after the last one ends
    real = [p for p in u.phonemes if not p.symbol.startswith("_")]
    assert _rms(u.audio[: int(real[0].start_s * sr)]) < 1e-3
    assert _rms(u.audio[int(real[-1].end_s * sr) + 80 :]) < 0.05 * loud
    # a voiceless stop's segment starts with its (silent) closure
    stops = [p for p in real if p.symbol in {"p", "t", "k"} and p.end_s - p.start_s > 0.03]
    assert stops and all(_rms(seg(p)[: int(0.01 * sr)]) < 1e-3 for p in stops)


def test_rate_changes_duration() -> None:
    slow = tts.synthesize(TEXT, tts.VoiceParams(rate_wpm=120)).duration_s
    fast = tts.synthesize(TEXT, tts.VoiceParams(rate_wpm=220)).duration_s
    assert fast < 0.75 * slow


def test_pitch_changes_f0() -> None:
    lo = _f0(tts.synthesize(TEXT, tts.VoiceParams(pitch=15)).audio, 16000)
    hi = _f0(tts.synthesize(TEXT, tts.VoiceParams(pitch=85)).audio, 16000)
    assert hi > 1.4 * lo


def test_deterministic_regardless_of_history() -> None:
    p = tts.VoiceParams("en-gb", "m3", rate_wpm=160, pitch=40)
    a = tts.synthesize(TEXT, p)
    tts.synthesize("Something else in between.", tts.VoiceParams("en-us", "f2", pitch=90))
    b = tts.synthesize(TEXT, p)
    assert np.array_equal(a.audio, b.audio)
    assert a.phonemes == b.phonemes


def test_variant_and_accent_change_audio() -> None:
    a = tts.synthesize(TEXT, tts.VoiceParams("en-us")).audio
    b = tts.synthesize(TEXT, tts.VoiceParams("en-us", "f2")).audio
    c = tts.synthesize(TEXT, tts.VoiceParams("en-gb-scotland")).audio
    assert not np.array_equal(a[: len(b)], b[: len(a)]) and not np.array_equal(a[:1000], c[:1000])


def test_bad_input() -> None:
    with pytest.raises(InputError, match="no-such-voice: unknown voice"):
        tts.synthesize(TEXT, tts.VoiceParams("no-such-voice"))
    with pytest.raises(InputError, match="unknown voice variant"):
        tts.synthesize(TEXT, tts.VoiceParams("en-us", "nosuchvariant"))
    with pytest.raises(InputError, match="<text>: empty text"):
        tts.synthesize("   \n")
    with pytest.raises(InputError, match="pitch"):
        tts.synthesize(TEXT, tts.VoiceParams(pitch=150))


def test_female_variant_is_reproducible_across_seconds():
    """espeak seeds its noise generator from the clock; synthesize(seed=) pins it."""
    import time

    pytest.importorskip("espeakng_loader")
    p = tts.VoiceParams(voice="en-us", variant="f3")
    a = tts.synthesize("Peter picked a peck of pickled peppers.", p, seed=5).audio
    time.sleep(1.1)
    b = tts.synthesize("Peter picked a peck of pickled peppers.", p, seed=5).audio
    assert np.array_equal(a, b)
