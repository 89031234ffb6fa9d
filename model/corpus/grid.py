"""The GRID audio-visual corpus: its 51-word grammar, word alignments and held-out split.

    words = read_align("grid_s1/align/bbaf2n.align")      # [("bin", 0.46, 0.7), ...]
    phones = word_phones(words)                            # ARPAbet PhoneSegments
    decode_name("bbaf2n")                      # ["bin", "blue", "at", "f", "two", "now"]
    held = validation_ids(all_ids)                         # the clips training must leave out

GRID sentences follow one grammar (command, colour, preposition, letter, digit, adverb); its
``.align`` files give word times in 1/25000 s (``sil``/``sp`` = silence). Used by the lip-sync
benchmark (``benchmarks/lipsync_check.py``) and by training on GRID reconstructions, which
must both use the same held-out split (:func:`validation_ids`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from stylespeaker.common.errors import InputError

from .tts import PhoneSegment

#: GRID ``.align`` times are in 1/25000 s
UNITS_PER_S = 25000.0
#: the held-out split: ids whose index in sorted order is a multiple of this (450 → 50)
HOLDOUT_EVERY = 9

#: the ARPAbet of the 51 GRID words (command, colour, preposition, letter, digit, adverb)
WORDS: dict[str, tuple[str, ...]] = {
    **{w: tuple(p.split()) for w, p in {
        "bin": "B IH N", "lay": "L EY", "place": "P L EY S", "set": "S EH T",
        "blue": "B L UW", "green": "G R IY N", "red": "R EH D", "white": "W AY T",
        "at": "AE T", "by": "B AY", "in": "IH N", "with": "W IH DH",
        "zero": "Z IH R OW", "one": "W AH N", "two": "T UW", "three": "TH R IY",
        "four": "F AO R", "five": "F AY V", "six": "S IH K S", "seven": "S EH V AH N",
        "eight": "EY T", "nine": "N AY N",
        "again": "AH G EH N", "now": "N AW", "please": "P L IY Z", "soon": "S UW N",
    }.items()},
    **{w: tuple(p.split()) for w, p in zip("abcdefghijklmnopqrstuvxyz", (
        "EY", "B IY", "S IY", "D IY", "IY", "EH F", "JH IY", "EY CH", "AY", "JH EY", "K EY",
        "EH L", "EH M", "EH N", "OW", "P IY", "K Y UW", "AA R", "EH S", "T IY", "Y UW", "V IY",
        "EH K S", "W AY", "Z IY"), strict=True)},
}

# file names spell the sentence by initials (digits as digits, zero also as z); no w letter
_SLOTS: tuple[dict[str, str], ...] = (
    {"b": "bin", "l": "lay", "p": "place", "s": "set"},
    {"b": "blue", "g": "green", "r": "red", "w": "white"},
    {"a": "at", "b": "by", "i": "in", "w": "with"},
    {c: c for c in "abcdefghijklmnopqrstuvxyz"},
    {**{str(i): w for i, w in enumerate(("zero", "one", "two", "three", "four", "five", "six",
                                          "seven", "eight", "nine"))}, "z": "zero"},
    {"a": "again", "n": "now", "p": "please", "s": "soon"},
)


def validation_ids(ids: Sequence[str]) -> list[str]:
    """The held-out clips of a GRID speaker: every :data:`HOLDOUT_EVERY`-th id in sorted order
    (index 0, 9, 18, …). Training must exclude exactly these; benchmarks score them."""
    return sorted(ids)[::HOLDOUT_EVERY]


def read_align(path: str | os.PathLike[str]) -> list[tuple[str, float, float]]:
    """Words of a GRID ``.align`` file as (word, start_s, end_s); silence left out.

    Raises:
        InputError: unreadable file, or a line that is not ``start end word``.
    """
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(p, f"cannot read the alignment ({e})") from None
    out = []
    for k, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 3 or not (parts[0].isdigit() and parts[1].isdigit()):
            raise InputError(p, f"line {k} is not 'start end word': {line.strip()!r}")
        if parts[2] not in ("sil", "sp"):
            out.append((parts[2], int(parts[0]) / UNITS_PER_S, int(parts[1]) / UNITS_PER_S))
    return out


def word_phones(words: Sequence[tuple[str, float, float]]) -> list[PhoneSegment]:
    """ARPAbet phones of timed GRID words: each word's phones (:data:`WORDS`) share its span
    equally (GRID gives word times only), so a word-initial /b p/ covers the word's first 1/n
    and the /m/ of the letter m its second half.

    Raises:
        KeyError: a word that is not one of the 51 GRID words.
    """
    out = []
    for w, (word, start, end) in enumerate(words):
        phones = WORDS[word.lower()]
        step = (end - start) / len(phones)
        out += [PhoneSegment(symbol=ph, start_s=start + i * step, end_s=start + (i + 1) * step,
                             stressed=False, word_index=w) for i, ph in enumerate(phones)]
    return out


def decode_name(stem: str) -> list[str]:
    """The sentence a GRID file name spells: ``"bbaf2n"`` → bin blue at f two now
    (a ``grid_`` prefix is ignored).

    Raises:
        ValueError: not a GRID sentence code.
    """
    code = stem.removeprefix("grid_")
    if len(code) != len(_SLOTS) or any(c not in slot for slot, c in zip(_SLOTS, code,
                                                                       strict=True)):
        raise ValueError(f"{stem}: not a GRID sentence code")
    return [slot[c] for slot, c in zip(_SLOTS, code, strict=True)]


__all__ = ["HOLDOUT_EVERY", "UNITS_PER_S", "WORDS", "decode_name", "read_align",
           "validation_ids", "word_phones"]
