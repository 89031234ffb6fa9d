"""The phoneme -> viseme table."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from stylespeaker.model.corpus import phonemes as ph

DOC = Path(__file__).resolve().parents[1] / "docs" / "phonemes.md"


def test_bilabial_labiodental_rounded_open() -> None:
    for alphabet, syms in (("espeak", ["p", "b", "m"]), ("arpabet", ["P", "B1", "m"])):
        for s in syms:
            v = ph.to_viseme(s, alphabet)
            assert v.bilabial_closure and v.phone_class == "bilabial"
    assert ph.to_viseme("f").labiodental and ph.to_viseme("V", "arpabet").labiodental
    assert ph.to_viseme("u:").lip_round > 0.5 and ph.to_viseme("OW1", "arpabet").lip_round > 0.5
    assert ph.to_viseme("'aU").jaw_open > 0.6 and ph.to_viseme("AA1", "arpabet").jaw_open > 0.6
    assert ph.to_viseme("AH0", "arpabet").name == "EH"
    assert ph.to_viseme("_:").name == "sil" and ph.to_viseme("SIL", "arpabet").name == "sil"
    # both alphabets agree on the same sounds
    for esp, arp in (("S", "SH"), ("s", "S"), ("T", "TH"), ("N", "NG"), ("i:", "IY"), ("r", "R")):
        assert ph.to_viseme(esp) == ph.to_viseme(arp, "arpabet")


def test_unknown_symbol_falls_back_with_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        v = ph.to_viseme("@@zz")
    assert v is ph.FALLBACK and "unknown espeak phoneme" in caplog.text
    assert ph.to_viseme("QQ9", "arpabet") is ph.FALLBACK
    assert ph.lookup("'aU").stress == 1 and ph.lookup("IY2", "arpabet").stress == 2
    with pytest.raises(ValueError):
        ph.to_viseme("p", "ipa")


def test_every_espeak_symbol_of_generated_speech_is_known() -> None:
    pytest.importorskip("espeakng_loader")
    from stylespeaker.model.corpus.text import sentences
    from stylespeaker.model.corpus.tts import VoiceParams, synthesize

    seen: set[str] = set()
    for voice in ("en-us", "en-gb", "en-gb-scotland"):
        for s in sentences(50, seed=11):
            seen |= {p.symbol for p in synthesize(s, VoiceParams(voice)).phonemes}
    unknown = sorted(s for s in seen if not ph.lookup(s).known)
    assert not unknown
    assert len(seen) > 40


def test_every_arpabet_symbol_of_real_alignments_is_known(real_dir: Path) -> None:
    files = sorted((real_dir / "speech").glob("*.phone.json"))
    assert files
    seen: set[str] = set()
    for f in files:
        for word in json.loads(f.read_text())["w"]:
            seen |= {p["t"] for p in word.get("w", [])}
    assert not sorted(s for s in seen if not ph.lookup(s, "arpabet").known)


def test_doc_matches_code() -> None:
    text = DOC.read_text(encoding="utf-8")
    generated = text.split(ph.NOTES_MARKER)[0].rstrip("\n")
    assert generated == ph.markdown_table().rstrip("\n"), "run phonemes.write_doc()"
