"""A phonetically rich English sentence source written by this project.

Sentences come from a small phrase grammar over the project's own vocabulary (no sentence is
taken from TIMIT, the Harvard lists or any other corpus). The vocabulary is chosen so that every
viseme group appears often: bilabials (p b m), labiodentals (f v), rounded sounds (w, oo, oh,
oy), open vowels (father, cat, cow, eye), dentals (th), sibilants and post-alveolars (s z sh ch
j), r and l. About a quarter of the sentences are questions, which change espeak's intonation.

Output is deterministic by seed: the same ``(n, seed)`` gives the same list on every platform
(``random.Random`` with an integer seed is stable across Python versions).
"""

from __future__ import annotations

import random
from collections import Counter
from collections.abc import Sequence

# --- vocabulary (ours) ------------------------------------------------------------------------
# Nouns carry their own article so that "a"/"an" and plurals stay grammatical without rules.
_PEOPLE = [
    "the baker", "my brother", "the old farmer", "a young pilot", "the map maker",
    "our neighbour", "the violin teacher", "a busy mother", "the fisherman", "my cousin Paula",
    "the quiet boy", "a tall woman", "the shop owner", "the ferry captain", "Uncle Bob",
    "the new nurse", "a thoughtful judge", "the wool merchant", "my father", "the choir leader",
]
_THINGS = [
    "the purple boat", "a box of plums", "the broken umbrella", "a warm woollen jumper",
    "the blue balloon", "a heavy vase", "five fresh muffins", "the copper pot", "a bowl of soup",
    "the movie tickets", "a bag of apples", "the wooden spoon", "a shiny coin", "the garden hose",
    "a jar of honey", "the yellow envelope", "a map of the valley", "the silver watch",
    "a loaf of brown bread", "the marble statue", "some orange juice", "a pair of boots",
    "the paper fan", "a cup of coffee", "the toy robot", "a basket of figs",
]
_PLACES = [
    "by the harbour", "in the market", "under the bridge", "near the farmhouse",
    "on the porch", "behind the mill", "at the bus stop", "across the meadow", "in the attic",
    "beside the pool", "at the top of the hill", "inside the barn", "along the avenue",
    "through the window", "over the fence", "down by the river",
]
_TIMES = [
    "this morning", "before lunch", "every Thursday", "after the storm", "last November",
    "at midnight", "on Monday", "yesterday", "in the autumn", "twice a week", "at dawn",
    "when the bell rang", "before the movie", "all through July",
]
_ADVERBS = [
    "very slowly", "with great care", "without a word", "quite proudly", "by mistake",
    "in a hurry", "far too quickly", "with both hands", "for the first time", "on purpose",
]
_ADJECTIVES = [
    "huge", "smooth", "bumpy", "soft", "awful", "lovely", "brave", "cheap", "proud", "foggy",
    "bright", "vivid", "gloomy", "noisy", "rough", "marvellous", "pale", "quiet", "warm",
]
# (past tense, base form) of transitive verbs
_VERBS = [
    ("bought", "buy"), ("found", "find"), ("moved", "move"), ("pushed", "push"),
    ("threw", "throw"), ("fixed", "fix"), ("carried", "carry"), ("painted", "paint"),
    ("borrowed", "borrow"), ("dropped", "drop"), ("wrapped", "wrap"), ("polished", "polish"),
    ("washed", "wash"), ("chose", "choose"), ("saved", "save"), ("opened", "open"),
    ("showed", "show"), ("brought", "bring"), ("weighed", "weigh"), ("packed", "pack"),
    ("judged", "judge"), ("touched", "touch"), ("shared", "share"), ("loved", "love"),
]
_INTRANSITIVE = [
    ("laughed", "laugh"), ("waved", "wave"), ("whispered", "whisper"), ("paused", "pause"),
    ("shouted", "shout"), ("yawned", "yawn"), ("frowned", "frown"), ("bowed", "bow"),
    ("hummed", "hum"), ("sighed", "sigh"),
]
_WH = ["why", "when", "where", "how"]
_AUX_Q = ["did", "will", "could", "should", "would"]


def _cap(s: str) -> str:
    return s[0].upper() + s[1:]


def _statement(r: random.Random) -> str:
    subj = r.choice(_PEOPLE)
    kind = r.randrange(5)
    if kind == 0:
        past, _ = r.choice(_VERBS)
        s = f"{subj} {past} {r.choice(_THINGS)} {r.choice(_PLACES)}"
    elif kind == 1:
        past, _ = r.choice(_VERBS)
        s = f"{r.choice(_TIMES)} {subj} {past} {r.choice(_THINGS)} {r.choice(_ADVERBS)}"
        s = s.replace(f" {subj}", f", {subj}", 1)
    elif kind == 2:
        past, _ = r.choice(_INTRANSITIVE)
        s = f"{subj} {past} {r.choice(_ADVERBS)} {r.choice(_PLACES)}"
    elif kind == 3:
        s = f"{r.choice(_THINGS)} looked {r.choice(_ADJECTIVES)} {r.choice(_TIMES)}"
    else:
        past, _ = r.choice(_VERBS)
        other = r.choice(_PEOPLE)
        s = f"{subj} {past} {r.choice(_THINGS)} while {other} {r.choice(_INTRANSITIVE)[0]}"
    return _cap(s) + r.choice([".", ".", ".", "!"])


def _question(r: random.Random) -> str:
    subj = r.choice(_PEOPLE)
    kind = r.randrange(4)
    if kind == 0:
        _, base = r.choice(_VERBS)
        s = f"{r.choice(_AUX_Q)} {subj} {base} {r.choice(_THINGS)} {r.choice(_PLACES)}"
    elif kind == 1:
        _, base = r.choice(_VERBS)
        s = f"{r.choice(_WH)} did {subj} {base} {r.choice(_THINGS)} {r.choice(_TIMES)}"
    elif kind == 2:
        _, base = r.choice(_INTRANSITIVE)
        s = f"{r.choice(_WH)} would {subj} {base} {r.choice(_ADVERBS)}"
    else:
        s = f"is {r.choice(_THINGS)} really {r.choice(_ADJECTIVES)} {r.choice(_PLACES)}"
    return _cap(s) + "?"


def sentences(n: int, seed: int = 0, min_words: int = 5, max_words: int = 15) -> list[str]:
    """Return ``n`` distinct English sentences, deterministic for a given ``seed``.

    Args:
        n: number of sentences (>= 0).
        seed: any integer; different seeds give different lists.
        min_words, max_words: inclusive word-count bounds (the grammar yields about 5-15).

    Returns:
        ``n`` sentences, statements ending in ``.`` or ``!`` and questions ending in ``?``.
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    r = random.Random(seed)
    out: list[str] = []
    seen: set[str] = set()
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n + 1000:  # the grammar has ~10^7 sentences; this never triggers
            raise RuntimeError("the sentence grammar could not produce enough distinct sentences")
        s = _question(r) if r.random() < 0.25 else _statement(r)
        words = len(s.split())
        if not min_words <= words <= max_words or s in seen:
            continue
        seen.add(s)
        out.append(s)
    return out


def coverage(texts: Sequence[str], voice: str = "en-us") -> dict[str, int]:
    """Count phones per phone class (viseme group) when ``texts`` are spoken by ``voice``.

    Needs the optional ``tts`` extra (espeak-ng). Pauses count as ``silence``.

    Returns:
        ``{phone_class: count}`` over all texts, e.g. ``{"bilabial": 412, "open_vowel": 380}``.
    """
    from .phonemes import to_viseme
    from .tts import VoiceParams, synthesize

    counts: Counter[str] = Counter()
    params = VoiceParams(voice=voice)
    for t in texts:
        for ph in synthesize(t, params).phonemes:
            counts[to_viseme(ph.symbol).phone_class] += 1
    return dict(sorted(counts.items()))
