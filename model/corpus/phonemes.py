"""One phoneme table: espeak-ng English mnemonics and ARPAbet -> visemes with articulation targets.

The motion generator turns phone segments into mouth shapes through this table. Both alphabets
map to the same :class:`Viseme` groups, so synthetic speech (espeak's PHONEME events) and real
speech (ARPAbet alignments such as ``../shared/data/real/speech/*.phone.json``) drive the face
the same way.

* espeak symbols are the mnemonics of espeak-ng 1.52's PHONEME events for its English voices
  (enumerated by synthesising the project's sentences and probe words with en-us, en-us-nyc,
  en-gb, en-gb-x-rp, en-gb-scotland, en-gb-x-gbclan, en-gb-x-gbcwmd and en-029). They are
  case-sensitive (``s`` vs ``S``). Leading stress marks ``'`` (primary) and ``,`` (secondary)
  are ignored for the lookup.
* ARPAbet symbols are case-insensitive and may carry a stress digit (``AH0``, ``IY1``); the
  digit is ignored except that unstressed ``AH0`` (schwa) maps to the mid-vowel group while
  ``AH``/``AH1``/``AH2`` (the vowel of "cut") map to the open group. ``SIL``/``SP``/``SPN``
  are silence.
* An unknown symbol never raises: it maps to :data:`FALLBACK` (a neutral, slightly open mouth)
  and a warning is logged once per symbol.

``docs/phonemes.md`` is generated from this module by :func:`markdown_table` (a test checks that
the file and the code agree): regenerate it with
``python -c "from stylespeaker.model.corpus.phonemes import write_doc; write_doc()"``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Viseme:
    """A mouth-shape group and the articulation targets the motion generator aims for.

    Attributes:
        name: group id (``"PP"``, ``"AA"``...).
        phone_class: coarse class of its phones (``"bilabial"``, ``"open_vowel"``...).
        jaw_open: jaw opening target, 0 (closed) .. 1 (widest for speech).
        lip_round: lip rounding / protrusion, 0 .. 1.
        lip_spread: lip spreading (mouth corners pulled sideways), 0 .. 1.
        bilabial_closure: the lips must touch (p b m).
        labiodental: lower lip against the upper teeth (f v).
        description: examples, for people.
    """

    name: str
    phone_class: str
    jaw_open: float
    lip_round: float
    lip_spread: float
    bilabial_closure: bool
    labiodental: bool
    description: str


def _v(name: str, cls: str, jaw: float, rnd: float, spr: float, desc: str,
       closure: bool = False, labio: bool = False) -> Viseme:
    return Viseme(name, cls, jaw, rnd, spr, closure, labio, desc)


# Targets are relative articulation amounts, not metres: the generator scales them per speaker.
VISEMES: dict[str, Viseme] = {v.name: v for v in (
    _v("sil", "silence", 0.0, 0.0, 0.0, "pause, silence: mouth at rest"),
    _v("PP", "bilabial", 0.0, 0.1, 0.0, "p b m: lips pressed together", closure=True),
    _v("FF", "labiodental", 0.1, 0.0, 0.1, "f v: lower lip to upper teeth", labio=True),
    _v("TH", "dental", 0.15, 0.0, 0.1, "th (thin, this): tongue between the teeth"),
    _v("DD", "alveolar", 0.2, 0.0, 0.1, "t d n l: tongue tip on the ridge, jaw slightly open"),
    _v("KK", "velar", 0.25, 0.0, 0.05, "k g ng: tongue back, jaw slightly open"),
    _v("HH", "glottal", 0.3, 0.0, 0.0, "h, glottal stop: neutral open mouth"),
    _v("CH", "postalveolar", 0.15, 0.5, 0.0, "ch j sh zh: lips protruded, teeth close"),
    _v("SS", "sibilant", 0.1, 0.0, 0.35, "s z: teeth close, lips slightly spread"),
    _v("RR", "rhotic", 0.2, 0.45, 0.0, "r: lips slightly rounded"),
    _v("WW", "rounded", 0.25, 0.9, 0.0, "w uw ow uh oy: rounded, protruded lips"),
    _v("AA", "open_vowel", 0.8, 0.05, 0.15, "aa ae ah ao aw ay: jaw wide open"),
    _v("EH", "mid_vowel", 0.45, 0.0, 0.3, "eh er schwa: jaw half open"),
    _v("IY", "front_vowel", 0.2, 0.0, 0.7, "iy ih ey y: jaw nearly closed, lips spread"),
)}

FALLBACK = _v("XX", "unknown", 0.3, 0.0, 0.0, "unknown symbol: neutral, slightly open")
"""What an unknown symbol maps to (logged once per symbol)."""

# espeak-ng English mnemonics (stress marks stripped) -> (viseme, is_vowel)
ESPEAK: dict[str, tuple[str, bool]] = {
    # pauses
    "_": ("sil", False), "_:": ("sil", False), "_!": ("sil", False), "_^_": ("sil", False),
    # bilabial, labiodental, dental
    "p": ("PP", False), "b": ("PP", False), "m": ("PP", False),
    "f": ("FF", False), "v": ("FF", False),
    "T": ("TH", False), "D": ("TH", False),
    # alveolar: t variants are espeak's flap (t#), unreleased (t2) and dental (t[) t
    "t": ("DD", False), "d": ("DD", False), "n": ("DD", False), "l": ("DD", False),
    "t#": ("DD", False), "t2": ("DD", False), "t[": ("DD", False), "d#": ("DD", False),
    "n-": ("DD", False), "l/": ("DD", False),
    # velar, glottal
    "k": ("KK", False), "g": ("KK", False), "N": ("KK", False), "x": ("KK", False),
    "h": ("HH", False), "?": ("HH", False),
    # post-alveolar and sibilant
    "tS": ("CH", False), "dZ": ("CH", False), "S": ("CH", False), "Z": ("CH", False),
    "s": ("SS", False), "z": ("SS", False),
    # approximants: w# is Scottish "wh"; ';' is espeak's linking glide (the_y_old)
    "r": ("RR", False), "r-": ("RR", False),
    "w": ("WW", False), "w#": ("WW", False), "W": ("WW", False),
    "j": ("IY", False), ";": ("IY", False),
    # rounded vowels
    "u:": ("WW", True), "U": ("WW", True), "U@": ("WW", True), "oU": ("WW", True),
    "OI": ("WW", True), "o@": ("WW", True), "o:": ("WW", True), "O2": ("WW", True),
    # open vowels (includes the open rounded 0 and O: of "lot", "thought")
    "a": ("AA", True), "a#": ("AA", True), "aa": ("AA", True), "A:": ("AA", True),
    "A@": ("AA", True), "V": ("AA", True), "VR": ("AA", True), "0": ("AA", True),
    "0#": ("AA", True), "O:": ("AA", True), "O@": ("AA", True), "aI": ("AA", True),
    "aI2": ("AA", True), "aI3": ("AA", True), "aI@": ("AA", True), "aU": ("AA", True),
    "aU@": ("AA", True),
    # mid vowels, schwas and r-coloured vowels
    "E": ("EH", True), "e@": ("EH", True), "e": ("EH", True), "3": ("EH", True),
    "3:": ("EH", True), "@": ("EH", True), "@2": ("EH", True), "@5": ("EH", True),
    "@L": ("EH", True), "IR": ("EH", True),
    # close front vowels
    "i": ("IY", True), "i:": ("IY", True), "I": ("IY", True), "I#": ("IY", True),
    "I2": ("IY", True), "i@": ("IY", True), "i@3": ("IY", True), "I@": ("IY", True),
    "eI": ("IY", True),
}

# ARPAbet (CMUdict / pocketsphinx set; stress digits stripped) -> (viseme, is_vowel)
ARPABET: dict[str, tuple[str, bool]] = {
    "SIL": ("sil", False), "SP": ("sil", False), "SPN": ("sil", False),
    "P": ("PP", False), "B": ("PP", False), "M": ("PP", False),
    "F": ("FF", False), "V": ("FF", False),
    "TH": ("TH", False), "DH": ("TH", False),
    "T": ("DD", False), "D": ("DD", False), "N": ("DD", False), "L": ("DD", False),
    "DX": ("DD", False), "EL": ("DD", False), "EN": ("DD", False),
    "K": ("KK", False), "G": ("KK", False), "NG": ("KK", False),
    "HH": ("HH", False),
    "CH": ("CH", False), "JH": ("CH", False), "SH": ("CH", False), "ZH": ("CH", False),
    "S": ("SS", False), "Z": ("SS", False),
    "R": ("RR", False),
    "W": ("WW", False), "Y": ("IY", False),
    "UW": ("WW", True), "UH": ("WW", True), "OW": ("WW", True), "OY": ("WW", True),
    "AA": ("AA", True), "AE": ("AA", True), "AH": ("AA", True), "AO": ("AA", True),
    "AW": ("AA", True), "AY": ("AA", True),
    "EH": ("EH", True), "ER": ("EH", True), "AX": ("EH", True), "AXR": ("EH", True),
    "IY": ("IY", True), "IH": ("IY", True), "EY": ("IY", True), "IX": ("IY", True),
}

ALPHABETS = ("espeak", "arpabet")
_warned: set[tuple[str, str]] = set()


@dataclass(frozen=True)
class PhoneInfo:
    """A looked-up phone: its normalised symbol, viseme, vowel flag and stress (0, 1, 2)."""

    symbol: str
    viseme: Viseme
    vowel: bool
    stress: int
    known: bool


def lookup(symbol: str, alphabet: str = "espeak") -> PhoneInfo:
    """Look ``symbol`` up in ``alphabet`` (``"espeak"`` or ``"arpabet"``); never raises for
    an unknown symbol (returns :data:`FALLBACK`, ``known=False``, and logs a warning once)."""
    if alphabet not in ALPHABETS:
        raise ValueError(f"alphabet must be one of {ALPHABETS}, got {alphabet!r}")
    sym = symbol.strip()
    stress = 0
    if alphabet == "espeak":
        while sym[:1] in ("'", ","):
            stress = stress or (1 if sym[0] == "'" else 2)
            sym = sym[1:]
        entry = ESPEAK.get(sym)
    else:
        sym = sym.upper()
        if sym[-1:] in ("0", "1", "2"):
            stress = {"0": 0, "1": 1, "2": 2}[sym[-1]]
            if sym == "AH0":  # unstressed AH is schwa, not the open vowel of "cut"
                return PhoneInfo("AH0", VISEMES["EH"], True, 0, True)
            sym = sym[:-1]
        entry = ARPABET.get(sym)
    if entry is None:
        if (alphabet, sym) not in _warned:
            _warned.add((alphabet, sym))
            log.warning("unknown %s phoneme %r: using the neutral fallback viseme", alphabet,
                        symbol)
        return PhoneInfo(sym, FALLBACK, False, stress, False)
    return PhoneInfo(sym, VISEMES[entry[0]], entry[1], stress, True)


def to_viseme(symbol: str, alphabet: str = "espeak") -> Viseme:
    """The viseme of one phone symbol (see :func:`lookup`); unknown -> :data:`FALLBACK`."""
    return lookup(symbol, alphabet).viseme


def markdown_table() -> str:
    """The documentation page ``docs/phonemes.md``, generated from the tables above."""
    lines = [
        "# Phoneme → viseme table",
        "",
        "Generated from `model/corpus/phonemes.py` by `markdown_table()`; do not edit by hand",
        "(`tests/test_phonemes.py` checks that this file and the code agree). Regenerate with",
        '`python -c "from stylespeaker.model.corpus.phonemes import write_doc; write_doc()"`.',
        "",
        "espeak symbols are espeak-ng 1.52 PHONEME-event mnemonics of its English voices,",
        "case-sensitive, stress marks (`'` primary, `,` secondary) stripped. ARPAbet is",
        "case-insensitive; stress digits are stripped, except that `AH0` (schwa) maps to `EH`.",
        "Targets are relative amounts (0..1) that the motion generator scales per speaker.",
        f"Unknown symbols map to `{FALLBACK.name}` ({FALLBACK.description}) with a logged warning.",
        "",
        "| viseme | class | jaw | round | spread | closure | labiodental | espeak | ARPAbet |"
        " description |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in (*VISEMES.values(), FALLBACK):
        esp = " ".join(f"`{s}`" for s, (g, _) in ESPEAK.items() if g == v.name)
        arp = " ".join(f"`{s}`" for s, (g, _) in ARPABET.items() if g == v.name)
        if v.name == "EH":
            arp = (arp + " `AH0`").strip()
        esp = esp.replace("|", "\\|") or "—"
        lines.append(
            f"| {v.name} | {v.phone_class} | {v.jaw_open:.2f} | {v.lip_round:.2f} | "
            f"{v.lip_spread:.2f} | {'yes' if v.bilabial_closure else ''} | "
            f"{'yes' if v.labiodental else ''} | {esp} | {arp or '—'} | {v.description} |"
        )
    lines.append("")
    return "\n".join(lines)


def write_doc(path: str | Path | None = None) -> Path:
    """Write :func:`markdown_table` to ``docs/phonemes.md`` (or ``path``) and return the path.

    The generated table is followed by the hand-written notes already below the
    ``<!-- notes -->`` marker in the existing file, which are kept.
    """
    target = Path(path) if path else Path(__file__).resolve().parents[2] / "docs" / "phonemes.md"
    notes = ""
    if target.exists():
        old = target.read_text(encoding="utf-8")
        if NOTES_MARKER in old:
            notes = old[old.index(NOTES_MARKER):]
    target.write_text(markdown_table() + ("\n" + notes if notes else ""), encoding="utf-8")
    return target


NOTES_MARKER = "<!-- notes -->"
"""Everything after this line in ``docs/phonemes.md`` is hand-written and not checked."""
