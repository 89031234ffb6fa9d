"""The corpus-evidence functions run on a --small corpus and the key claims hold in direction.

The full numbers are in ``docs/corpus_evidence.md`` (``benchmarks/corpus_evidence.py`` on the
default corpus); here a 4 + 2 speaker × 6 sentence corpus checks that between-speaker FFE
exceeds within-speaker FFE, that p/b/m close the lips on the mesh and that loud speech opens
the mouth further than quiet speech.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("espeakng_loader")


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "corpus_evidence", ROOT / "benchmarks" / "corpus_evidence.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while being created
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def ev() -> ModuleType:
    return _bench()


@pytest.fixture(scope="module")
def small(ev: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> Any:
    from stylespeaker.model.corpus.synth import synth_corpus

    root = synth_corpus(tmp_path_factory.mktemp("evidence") / "corpus", small=True, seed=3)
    return ev.load_corpus(root, ev.face_geometry())


def test_styles_and_ffe(ev: ModuleType, small: Any) -> None:
    res = ev.style_evidence(small, seed=0, n_perm=5)
    assert res["speakers"] == 6
    reg = res["regression"]
    assert set(reg) >= {"jaw_lip_ratio", "lip_asymmetry", "blink_rate_per_min", "lead_ms"}
    assert all(np.isfinite(v["r2"]) and v["ci95"][0] <= v["ci95"][1] for v in reg.values())
    f = res["ffe"]
    assert f["between_mm2"] > f["within_mm2"] > 0


def test_bilabial_closure(ev: ModuleType, small: Any) -> None:
    cl = ev.closure_by_class(small)
    assert cl["bilabial"]["n"] > 10
    assert cl["bilabial"]["closure_rate"] >= 0.9
    assert cl["open_vowel"]["closure_rate"] < 0.1


def test_loud_opens_more_than_quiet(ev: ModuleType, small: Any) -> None:
    sw = ev.condition_sweep(small.meta, ["S01"], 1, seed=0, fps=small.fps)
    s = sw["summary"]
    assert s["+6 dB"]["gap_p95_mm"] > s["+0 dB"]["gap_p95_mm"] > s["-6 dB"]["gap_p95_mm"]
    assert s["+6 dB"]["jaw_rms_mm"] > s["-6 dB"]["jaw_rms_mm"]
    assert s["rate 1.25"]["duration_s"] < s["rate 0.8"]["duration_s"]
    assert set(sw["curves"]) == set(s)


def test_ffe_definition(ev: ModuleType) -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 5, 3))
    assert ev.ffe(a, a) == 0.0
    # A constant offset c on every channel shows only in bin 0: |c|^2.
    assert ev.ffe(a, a + 2.0) == pytest.approx(4.0)
    # Short sequences are zero-padded to 38 samples (20 bins), so the offset leaks into bins > 0.
    expected = float(np.sum(np.abs(np.fft.rfft(np.ones(10), n=38)[:20] / 10) ** 2))
    assert ev.ffe(a[:10], a[:10] + 1.0) == pytest.approx(expected)


def test_yin_recovers_a_tone(ev: ModuleType) -> None:
    sr = 16000
    t = np.arange(sr) / sr
    x = 0.3 * np.sign(np.sin(2 * np.pi * 140.0 * t)) * np.hanning(sr) ** 0.1
    f0, _ = ev.yin_f0(x, sr)
    v = f0[np.isfinite(f0)]
    assert len(v) > 50
    assert np.median(v) == pytest.approx(140.0, rel=0.01)


def test_speech_comparison_runs(ev: ModuleType, small: Any, real_dir: Path) -> None:
    sp = ev.speech_comparison(small, real_dir / "speech", synth_per_speaker=1)
    assert sp["real"]["utterances"] == 5
    assert sp["synthetic"]["utterances"] == 36
    for g in ("real", "synthetic"):
        assert 4 < sp[g]["phones_per_s"]["median"] < 20
        assert 60 < sp[g]["f0_median_hz"]["median"] < 400
