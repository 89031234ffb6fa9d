"""The project's own sentence grammar."""

from __future__ import annotations

import pytest

from stylespeaker.model.corpus.text import sentences


def test_deterministic_and_seed_dependent() -> None:
    assert sentences(30, seed=4) == sentences(30, seed=4)
    assert sentences(30, seed=4) != sentences(30, seed=5)
    assert sentences(10, seed=4) == sentences(30, seed=4)[:10]


def test_shape_of_sentences() -> None:
    ss = sentences(300, seed=0)
    assert len(set(ss)) == 300
    lengths = [len(s.split()) for s in ss]
    assert min(lengths) >= 5 and max(lengths) <= 15 and max(lengths) - min(lengths) >= 6
    questions = sum(s.endswith("?") for s in ss)
    assert 0.1 * len(ss) < questions < 0.5 * len(ss)
    text = " ".join(ss).lower()
    for needle in ("p", "b", "m", "f", "v", "w", "oo", "th", "sh", "ch"):
        assert needle in text


def test_coverage_counts_classes() -> None:
    pytest.importorskip("espeakng_loader")
    from stylespeaker.model.corpus.text import coverage

    cov = coverage(sentences(20, seed=1))
    for cls in ("bilabial", "labiodental", "rounded", "open_vowel", "front_vowel", "silence"):
        assert cov.get(cls, 0) > 5, cls
