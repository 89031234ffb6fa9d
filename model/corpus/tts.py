"""Speech with phoneme timings from espeak-ng (``espeakng-loader`` through ctypes).

espeak-ng is GPL-3, so it is the optional extra ``tts`` (``pip install 'stylespeaker[tts]'``)
and is imported only when first used. The library is process-global and not thread-safe: one
engine is initialised per process and every call into it holds :data:`_LOCK`.

Timings come from espeak's PHONEME events (type 7), whose ``audio_position`` is the phoneme's
start in milliseconds of the 22050 Hz output; the audio is resampled to 16 kHz (320/441), which
does not move times. The phoneme mnemonic in the event carries espeak's stress marks (``'``
primary, ``,`` secondary, e.g. ``'aU``); they are stripped from the symbol and kept as
``stress``. Measured alignment (``docs/phonemes.md``): event times agree with the audio to
within the 1 ms event resolution (speech energy starts at the first phoneme's event and stops
at the final pause's event), so no offset is applied.
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.signal import resample_poly

from stylespeaker.common.errors import InputError

SAMPLE_RATE = 16000
"""Sample rate (Hz) of every :class:`Utterance`."""

BASIC_VARIANTS = ("m1", "m2", "m3", "m4", "m5", "m6", "m7", "f1", "f2", "f3", "f4", "f5")
"""Plain male/female espeak variants (the others include whisper, croak, robots...)."""

# Voices listed by espeak for a language that are not accents of it.
_NOT_ACCENTS = {"en-shaw"}  # reads the Shavian alphabet, not Latin text

# speak_lib.h constants
_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INIT_PHONEME_EVENTS = 0x0001
_CHARS_UTF8 = 1
_POS_CHARACTER = 1
_EV_LIST_TERMINATED, _EV_WORD, _EV_PHONEME = 0, 1, 7
_P_RATE, _P_VOLUME, _P_PITCH, _P_RANGE = 1, 2, 3, 4
_EE_OK = 0
_STRESS_MARKS = {"'": 1, ",": 2}  # espeak mnemonic prefixes -> stress level
_QUIET_PCM = 2  # |int16| at or below this is espeak's digital silence
_MIN_CLOSURE_S = 0.010  # shorter silent gaps are glitches, not stop closures
_MIN_KEEP_S = 0.010  # a phone keeps at least this much when a closure is moved off it
PAUSES = ("_", "_:", "_!", "_^_")
"""espeak pause mnemonics (silence); a leading silence is reported as ``_``."""


class TTSUnavailableError(InputError):
    """espeak-ng (the ``tts`` extra) is not installed; shown as one ``error:`` line."""


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):  # espeak_EVENT
    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", _EventId),
    ]


class _Voice(ctypes.Structure):  # espeak_VOICE
    _fields_ = [
        ("name", ctypes.c_char_p),
        ("languages", ctypes.c_void_p),  # (priority byte, NUL-terminated string)* then 0
        ("identifier", ctypes.c_char_p),
        ("gender", ctypes.c_ubyte),
        ("age", ctypes.c_ubyte),
        ("variant", ctypes.c_ubyte),
        ("xx1", ctypes.c_ubyte),
        ("score", ctypes.c_int),
        ("spare", ctypes.c_void_p),
    ]


_CALLBACK = ctypes.CFUNCTYPE(
    ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event)
)


@dataclass
class VoiceParams:
    """How one utterance is spoken.

    Attributes:
        voice: espeak voice: a code from :func:`list_voices` (``"en-us"``, ``"en-gb-x-rp"``),
            an espeak voice name (``"English (America)"``) or ``"code+variant"``.
        variant: optional espeak variant from :func:`list_variants` (``"m3"``, ``"f2"``), or None.
        rate_wpm: speaking rate in words per minute, 80-450 (espeak default 175).
        pitch: base pitch, 0-100 (50 = the voice's normal).
        pitch_range: pitch range, 0-100 (0 = monotone, 50 = normal).
        volume: amplitude, 0-200 (100 = normal; above ~150 may clip).
    """

    voice: str = "en-us"
    variant: str | None = None
    rate_wpm: int = 175
    pitch: int = 50
    pitch_range: int = 50
    volume: int = 100


@dataclass(frozen=True)
class PhoneSegment:
    """One phoneme with its time span.

    Attributes:
        symbol: espeak mnemonic without stress marks (``"aU"``, ``"tS"``); pauses are ``_``/``_:``.
        start_s, end_s: span in seconds from the start of the audio, ``start_s <= end_s``.
        stressed: True for a syllable with primary stress (espeak ``'``).
        word_index: 0-based index of the word in the text, -1 for pauses.
        stress: 0 unstressed, 1 primary, 2 secondary.
    """

    symbol: str
    start_s: float
    end_s: float
    stressed: bool
    word_index: int
    stress: int = 0


@dataclass(frozen=True)
class WordSegment:
    """One word of the text with its time span (seconds) and character span in the text."""

    text: str
    start_s: float
    end_s: float
    char_start: int
    char_end: int


@dataclass
class Utterance:
    """Synthesised speech.

    Attributes:
        audio: float32 mono samples in [-1, 1], shape (N,), at ``sample_rate`` Hz.
        sample_rate: Hz (16000 unless asked otherwise).
        phonemes: contiguous phone segments covering ``[0, duration_s]`` (leading silence ``_``).
        words: the spoken words with their spans.
        text: the sentence as given.
        params: the voice parameters used.
    """

    audio: np.ndarray
    sample_rate: int
    phonemes: list[PhoneSegment]
    text: str
    params: VoiceParams
    words: list[WordSegment] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        """Audio duration in seconds."""
        return len(self.audio) / self.sample_rate


class _Engine:
    """The espeak-ng library of this process (use only while holding ``_LOCK``).

    espeak keeps synthesis state in C statics (glottal phase, pitch flutter position...) that
    survive ``espeak_Terminate``, so a second synthesis of the same text differs by a few
    samples. To make every call a pure function of its inputs the library is unloaded and
    loaded afresh before each synthesis (``dlclose`` + ``dlopen``, about 1-3 ms).
    """

    def __init__(self) -> None:
        try:
            import espeakng_loader
        except ImportError as err:
            raise TTSUnavailableError(
                "espeakng_loader",
                "not installed; speech synthesis needs the optional extra: "
                "pip install 'stylespeaker[tts]' (espeak-ng, GPL-3)",
            ) from err
        self.data_path = Path(espeakng_loader.get_data_path())
        self.lib_path = espeakng_loader.get_library_path()
        # per-call sinks, filled by the callback while the lock is held
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[int, int, int, int, Any]] = []
        self._callback = _CALLBACK(self._on_synth)  # keep a reference: ctypes does not
        self.lib: Any = None
        self.native_rate = 0
        self.reload()
        self.voices = self._list_voices()
        self.variants = sorted(
            p.name for p in (self.data_path / "voices" / "!v").iterdir() if p.is_file()
        )

    def seed(self, seed: int) -> None:
        """Seed the noise generator (after :meth:`reload`); a no-op on builds without it."""
        fn = getattr(self.lib, "espeak_ng_SetRandSeed", None)
        if fn is not None:
            fn.argtypes, fn.restype = [ctypes.c_long], None
            fn(int(seed))

    def reload(self) -> None:
        """Load a fresh copy of libespeak-ng (clean C state) and initialise it."""
        if self.lib is not None:
            self.lib.espeak_Terminate()
            import _ctypes  # CPython's dlclose; unloading resets the library's statics

            _ctypes.dlclose(self.lib._handle)
            self.lib = None
        lib = ctypes.CDLL(self.lib_path)
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_SetSynthCallback.argtypes = [_CALLBACK]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetVoiceByName.restype = ctypes.c_int
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_SetParameter.restype = ctypes.c_int
        lib.espeak_Synth.argtypes = [
            ctypes.c_char_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int, ctypes.c_uint,
            ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p,
        ]
        lib.espeak_Synth.restype = ctypes.c_int
        lib.espeak_Synchronize.restype = ctypes.c_int
        lib.espeak_ListVoices.argtypes = [ctypes.POINTER(_Voice)]
        lib.espeak_ListVoices.restype = ctypes.POINTER(ctypes.POINTER(_Voice))
        # the path argument is the folder that *contains* espeak-ng-data
        rate = lib.espeak_Initialize(
            _AUDIO_OUTPUT_SYNCHRONOUS, 0, str(self.data_path.parent).encode(), _INIT_PHONEME_EVENTS
        )
        if rate <= 0:
            raise TTSUnavailableError(str(self.data_path), "espeak-ng failed to initialise")
        lib.espeak_SetSynthCallback(self._callback)
        self.lib = lib
        self.native_rate = int(rate)  # 22050 Hz for espeak-ng 1.52

    def _on_synth(self, wav: Any, n: int, events: Any) -> int:
        if n > 0:
            self._chunks.append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
        i = 0
        while events[i].type != _EV_LIST_TERMINATED:
            ev = events[i]
            if ev.type == _EV_PHONEME:
                val: Any = bytes(ev.id.string).split(b"\0", 1)[0].decode("utf-8", "replace")
            else:
                val = int(ev.id.number)
            self._events.append((ev.type, ev.audio_position, ev.text_position, ev.length, val))
            i += 1
        return 0  # 0 = continue

    def _list_voices(self) -> list[tuple[str, str, list[str]]]:
        """All voices as (name, identifier, [language codes by priority])."""
        out = []
        arr = self.lib.espeak_ListVoices(None)
        i = 0
        while arr[i]:
            v = arr[i].contents
            langs: list[str] = []
            ptr = v.languages
            off = 0
            while ptr and ctypes.c_ubyte.from_address(ptr + off).value != 0:
                s = ctypes.string_at(ptr + off + 1)
                langs.append(s.decode("utf-8", "replace"))
                off += len(s) + 2
            out.append((v.name.decode(), v.identifier.decode(), langs))
            i += 1
        return out

    def set_voice(self, name: bytes) -> bool:
        return self.lib.espeak_SetVoiceByName(name) == _EE_OK

    def synth(self, text: bytes) -> tuple[np.ndarray, list[tuple[int, int, int, int, Any]]]:
        self._chunks, self._events = [], []
        err = self.lib.espeak_Synth(text, len(text) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8,
                                    None, None)
        if err != _EE_OK:
            raise RuntimeError(f"espeak_Synth failed with code {err}")
        self.lib.espeak_Synchronize()
        pcm = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        events, self._chunks, self._events = self._events, [], []
        return pcm, events


_LOCK = threading.RLock()
_ENGINE: _Engine | None = None


def _engine() -> _Engine:
    """The process's engine, created on first use (call with ``_LOCK`` held)."""
    global _ENGINE
    if _ENGINE is None:
        _ENGINE = _Engine()
    return _ENGINE


def list_voices(language: str = "en", with_variants: bool = False) -> list[str]:
    """espeak voices for ``language`` (a code prefix such as ``"en"`` or ``"en-gb"``).

    Args:
        language: language code prefix, case-insensitive.
        with_variants: also list every ``voice+variant`` combination with :data:`BASIC_VARIANTS`.

    Returns:
        Sorted voice codes usable as :attr:`VoiceParams.voice`, e.g. ``["en-029", "en-gb", ...]``
        (with variants: ``"en-us+m3"``...). Each voice appears under its own primary code.
    """
    lang = language.lower()
    with _LOCK:
        eng = _engine()
        codes = sorted({
            langs[0].lower() for _, ident, langs in eng.voices
            if langs and not ident.startswith("!v")
            and (langs[0].lower() == lang or langs[0].lower().startswith(lang + "-"))
            and langs[0].lower() not in _NOT_ACCENTS
        })
    if with_variants:
        codes += [f"{c}+{v}" for c in codes for v in BASIC_VARIANTS]
    return codes


def list_variants() -> list[str]:
    """All espeak voice variants (file names in ``espeak-ng-data/voices/!v``), sorted."""
    with _LOCK:
        return list(_engine().variants)


def _resolve_voice(eng: _Engine, params: VoiceParams) -> bytes:
    """Validate the voice and variant and return the espeak voice identifier to select.

    espeak_SetVoiceByName matches names and file names but not every language code (``en-gb``
    is the file ``gmw/en``), so codes and names are mapped to the voice's identifier here.
    """
    voice, variant = params.voice.strip(), params.variant
    if "+" in voice and variant is None:  # "en-us+m3" shorthand
        voice, variant = voice.split("+", 1)
    ident = None
    for name, vid, langs in eng.voices:
        if vid.startswith("!v"):
            continue
        if voice.lower() in {name.lower(), vid.lower()} or (langs and voice.lower() == langs[0]):
            ident = vid
            break
    if ident is None:
        raise InputError(voice or "<voice>", "unknown voice; see list_voices() for espeak's voices")
    if variant is not None and variant not in eng.variants:
        # espeak silently ignores an unknown variant, so check it here
        raise InputError(f"{voice}+{variant}", "unknown voice variant; see list_variants()")
    return (ident if variant is None else f"{ident}+{variant}").encode()


def _check_range(name: str, value: int, lo: int, hi: int) -> int:
    if not isinstance(value, (int, np.integer)) or not lo <= int(value) <= hi:
        raise InputError(f"<{name}>", f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def synthesize(text: str, params: VoiceParams | None = None,
               sample_rate: int = SAMPLE_RATE, seed: int = 0) -> Utterance:
    """Speak ``text`` with espeak-ng and return audio with phoneme and word timings.

    Args:
        text: one or more English sentences (UTF-8; no SSML).
        params: voice and prosody; default ``VoiceParams()`` (en-us, 175 wpm).
        sample_rate: output rate in Hz; 16000 (resampled 320/441 from espeak's 22050) or 22050.
        seed: seed of espeak's noise generator (used by breathy/female variants). espeak-ng
            seeds it from the clock at every initialisation, so without this the same input
            would not give the same audio from one second to the next.

    Returns:
        :class:`Utterance` with float32 mono audio and contiguous phone segments covering the
        whole audio (a leading ``_`` where espeak starts with a little silence).

    Raises:
        InputError: unknown voice or variant, out-of-range parameter, empty text.
        TTSUnavailableError: the ``tts`` extra is not installed.
    """
    params = params or VoiceParams()
    if not text or not text.strip():
        raise InputError("<text>", "empty text")
    rate = _check_range("rate_wpm", params.rate_wpm, 80, 450)
    pitch = _check_range("pitch", params.pitch, 0, 100)
    prange = _check_range("pitch_range", params.pitch_range, 0, 100)
    volume = _check_range("volume", params.volume, 0, 200)
    with _LOCK:
        eng = _engine()
        name = _resolve_voice(eng, params)
        eng.reload()  # fresh C state: identical input gives identical output
        eng.seed(seed)
        if not eng.set_voice(name):
            raise InputError(params.voice, "unknown voice; see list_voices() for espeak's voices")
        # selecting a voice resets prosody, so set it after the voice, every call
        for p, v in ((_P_RATE, rate), (_P_PITCH, pitch), (_P_RANGE, prange), (_P_VOLUME, volume)):
            eng.lib.espeak_SetParameter(p, v, 0)
        pcm, events = eng.synth(text.encode("utf-8"))
        native = eng.native_rate
    audio = pcm.astype(np.float32) / 32768.0
    if sample_rate != native:
        g = np.gcd(int(sample_rate), native)
        audio = resample_poly(audio, sample_rate // g, native // g).astype(np.float32)
        np.clip(audio, -1.0, 1.0, out=audio)
    duration = len(audio) / sample_rate
    phonemes, words = _segments(events, text, duration, pcm, native)
    return Utterance(audio=audio, sample_rate=int(sample_rate), phonemes=phonemes, text=text,
                     params=params, words=words)


def _closure_start(pcm: np.ndarray, rate: int, t: float, lo: float) -> float:
    """Start (s) of the digital silence that ends at time ``t``, not earlier than ``lo``.

    espeak reports a voiceless stop (p t k tS) at its release; the closure before it is exact
    zeros in the PCM and would otherwise belong to the previous phone.
    """
    end = min(int(round(t * rate)), len(pcm))
    start = max(int(np.ceil(lo * rate)), 0)
    if end - start < 1:
        return t
    loud = np.flatnonzero(np.abs(pcm[start:end].astype(np.int32)) > _QUIET_PCM)
    first_quiet = start + (int(loud[-1]) + 1 if loud.size else 0)
    if (end - first_quiet) / rate < _MIN_CLOSURE_S:
        return t
    return first_quiet / rate


def _segments(events: list[tuple[int, int, int, int, Any]], text: str, duration: float,
              pcm: np.ndarray, rate: int) -> tuple[list[PhoneSegment], list[WordSegment]]:
    """Turn espeak's event list into contiguous phone segments and word spans.

    ``pcm`` (int16 at ``rate`` Hz, espeak's own output) is used only to move the start of a
    phone back over a silent closure that espeak attributes to the previous phone.
    """
    raw: list[list[Any]] = []  # [start_s, symbol, stress, word index]
    word_starts: list[tuple[float, int, int]] = []  # (start_s, char_start, char_end)
    word = -1
    for etype, pos_ms, tpos, length, val in events:
        t = min(pos_ms / 1000.0, duration)
        if etype == _EV_WORD:
            word += 1
            # text_position is 1-based in characters
            word_starts.append((t, max(tpos - 1, 0), max(tpos - 1, 0) + length))
        elif etype == _EV_PHONEME:
            sym = str(val)
            stress = 0
            while sym and sym[0] in _STRESS_MARKS:
                stress = stress or _STRESS_MARKS[sym[0]]
                sym = sym[1:]
            if not sym:
                continue
            raw.append([t, sym, stress, -1 if sym.startswith("_") else word])
    if raw and raw[0][0] > 0.0:
        raw.insert(0, [0.0, "_", 0, -1])
    for i in range(1, len(raw)):
        prev, cur = raw[i - 1], raw[i]
        if not cur[1].startswith("_") and not prev[1].startswith("_"):
            cur[0] = _closure_start(pcm, rate, cur[0], prev[0] + _MIN_KEEP_S)
    phones: list[PhoneSegment] = []
    for i, (t, sym, stress, w) in enumerate(raw):
        end = raw[i + 1][0] if i + 1 < len(raw) else duration
        end = max(end, t)
        if end <= t and sym.startswith("_"):
            continue  # zero-length pause between clauses
        phones.append(PhoneSegment(sym, t, end, stress == 1, w, stress))
    words: list[WordSegment] = []
    for wi, (t, c0, c1) in enumerate(word_starts):
        own = [p for p in phones if p.word_index == wi]
        start = own[0].start_s if own else t
        end = own[-1].end_s if own else t
        words.append(WordSegment(text[c0:c1], start, end, c0, c1))
    return phones, words
