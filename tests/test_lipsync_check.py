"""The pure parts of benchmarks/lipsync_check.py: GRID timings, the split, both closures."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "lipsync_check.py"
_spec = importlib.util.spec_from_file_location("lipsync_check", _PATH)
assert _spec is not None and _spec.loader is not None
lc = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = lc  # dataclasses look their module up while being created
_spec.loader.exec_module(lc)

FPS = 10.0


def test_grid_words_cover_the_grammar() -> None:
    # 4 commands, colours, prepositions and adverbs; 25 letters (no w); 10 digits
    assert len(lc.GRID_WORDS) == 51
    bilabial = sorted(w for w, ph in lc.GRID_WORDS.items() if set(ph) & {"P", "B", "M"})
    assert bilabial == ["b", "bin", "blue", "by", "m", "p", "place", "please"]


def test_decode_grid_name() -> None:
    assert lc.decode_grid_name("grid_bbaf2n") == ["bin", "blue", "at", "f", "two", "now"]
    assert lc.decode_grid_name("swwp2s") == ["set", "white", "with", "p", "two", "soon"]
    with pytest.raises(ValueError):
        lc.decode_grid_name("bbaf2")


def test_grid_word_phones_windows(tmp_path: Path) -> None:
    align = tmp_path / "x.align"
    # 1/25000 s: sil, "bin" 1.0-1.3 s, letter "m" 1.3-1.5 s, sil
    align.write_text("0 25000 sil\n25000 32500 bin\n32500 37500 m\n37500 75000 sil\n")
    words = lc.read_grid_align(align)
    assert words == [("bin", 1.0, 1.3), ("m", 1.3, 1.5)]
    ph = lc.grid_word_phones(words)
    assert [p.symbol for p in ph] == ["B", "IH", "N", "EH", "M"]
    b, m = ph[0], ph[4]
    assert (b.start_s, b.end_s) == pytest.approx((1.0, 1.1))  # word-initial: first 1/3
    assert (m.start_s, m.end_s) == pytest.approx((1.4, 1.5))  # letter m: second half
    with pytest.raises(KeyError):
        lc.grid_word_phones([("hello", 0.0, 1.0)])


def test_validation_split_is_every_ninth_sorted() -> None:
    ids = [f"id{i:03d}" for i in range(450)][::-1]
    held = lc.grid_s1_validation_ids(ids)
    assert len(held) == 50
    assert held[:3] == ["id000", "id009", "id018"]
    assert lc.grid_s1_validation_ids(ids) == held


def _curve(values: dict[int, float], base: float, n: int = 30) -> np.ndarray:
    o = np.full(n, base)
    for i, v in values.items():
        o[i] = v
    return o


def test_closure_definitions_on_hand_made_curves() -> None:
    P = lc.Phone
    # one B at 1.0-1.1 s (frame 10, window frames 9-12), one open vowel AA at 2.0-2.5 s
    phones = [P("B", 1.0, 1.1), P("AA", 2.0, 2.5)]
    # open vowel 10 mm; the B reaches 0.4 mm one frame early: closed by both definitions
    s = lc.closure_scores(_curve({9: 0.4} | {i: 10.0 for i in range(20, 25)}, 5.0), phones, FPS)
    assert (s["bilabials"], s["closed_abs"], s["closed_rel"]) == (1, 1, 1)
    # reaching 0.4 mm two frames early is outside the ± 1 frame window
    s = lc.closure_scores(_curve({8: 0.4} | {i: 10.0 for i in range(20, 25)}, 5.0), phones, FPS)
    assert (s["closed_abs"], s["closed_rel"]) == (0, 0)
    # 3 mm against a 10 mm open vowel: relatively closed (< 3.5 mm), not absolutely
    s = lc.closure_scores(_curve({10: 3.0} | {i: 10.0 for i in range(20, 25)}, 5.0), phones,
                          FPS)
    assert (s["closed_abs"], s["closed_rel"]) == (0, 1)
    assert s["closure_abs"] == 0.0 and s["closure_rel"] == 1.0
    # 0.45 mm against a 1 mm open vowel: absolutely closed, relatively not (≥ 0.35 mm)
    s = lc.closure_scores(_curve({10: 0.45} | {i: 1.0 for i in range(20, 25)}, 5.0), phones,
                          FPS)
    assert (s["closed_abs"], s["closed_rel"]) == (1, 0)
    # ratio: open 1 mm ÷ max(mean bilabial o over frame 10 = 0.45, 0.5) = 2
    assert s["open_closed_ratio"] == pytest.approx(2.0)


def test_closure_without_open_vowels_or_bilabials() -> None:
    s = lc.closure_scores(np.zeros(20), [lc.Phone("M", 0.5, 0.7)], FPS)
    assert s["closed_abs"] == 1 and math.isnan(s["closure_rel"])
    s = lc.closure_scores(np.zeros(20), [lc.Phone("AA", 0.5, 0.7)], FPS)
    assert s["bilabials"] == 0 and math.isnan(s["closure_abs"])


def test_group_summary_pools_bilabials() -> None:
    def clip(n: int, a: int, r: int, gap: float) -> dict:
        return {"gap_r": gap, "loudness_r": 0.5, "lip_error_mm": 2.0,
                "model": {"bilabials": n, "closed_abs": a, "closed_rel": r,
                          "open_closed_ratio": 2.0}}

    g = lc.group_summary([clip(1, 1, 1, 0.2), clip(3, 0, 3, 0.4)])
    assert g["model"]["closure_abs"] == pytest.approx(0.25)  # 1 of 4, not the mean of 1 and 0
    assert g["model"]["closure_rel"] == pytest.approx(1.0)
    assert g["gap_r"] == pytest.approx(0.3)
    assert g["reconstruction"]["bilabials"] == 0


def test_json_safe_replaces_nan() -> None:
    assert lc.json_safe({"a": [1.0, float("nan")], "b": {"c": float("nan")}, "d": "x"}) == \
        {"a": [1.0, None], "b": {"c": None}, "d": "x"}
