"""The synthetic training corpus: ``stylespeaker corpus synth OUTDIR`` (see ``docs/corpus.md``).

For each speaker: a :class:`~.styles.SpeakerStyle` (motion habits and identity), a voice
(espeak accent, variant, pitch and pitch range), its own sentences. For each sentence: a
:class:`~.styles.SpeechCondition` (loudness, rate), speech synthesised at that rate and volume
with phoneme timings, rig curves from :func:`~.articulation.articulate`, vertices from the face
model with the speaker's identity. Written in the FaceFormer layout (:mod:`.layout`) with a
``metadata.json`` that records everything needed to regenerate or analyse the corpus.

Determinism: every random draw comes from ``numpy.random.default_rng([seed, 1, speaker])`` (the
speaker) or ``default_rng([seed, 2, speaker, sentence])`` (one utterance), and the sentences
from ``text.sentences(n, seed=seed * 1_000_003 + speaker)``; espeak is reloaded per synthesis
(``tts.py``), the vertices are computed in float64 and rounded to float32, and wavs are written
as PCM-16. espeak's own noise generator (breathiness of the female variants) is seeded per
utterance (``tts.synthesize(..., seed=)``, a seed drawn from the utterance's generator). The
same arguments therefore give byte-identical ``.npy``, ``.wav`` and ``metadata.json`` files
on the same software stack.
Single process: the default corpus takes well under the 10-minute bar on 2 cores
(``docs/benchmarks/corpus.md``), so no pool is needed.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir, check_output
from stylespeaker.common.progress import Progress, report

from ...reconstruction.face_model import load_face_model
from . import layout as L
from .articulation import articulate
from .augment import augment as augment_audio
from .styles import SpeakerStyle, SpeechCondition, sample_condition, sample_style
from .text import sentences as make_sentences

GENERATOR = "stylespeaker.model.corpus.synth"
GENERATOR_VERSION = 1
"""Bumped whenever the same seed would give different files."""

BASE_RATE_WPM = 175.0
"""A speaker's normal rate; an utterance is spoken at ``175 × condition.rate`` wpm."""
BASE_VOLUME = 50
"""espeak volume at 0 dB (its amplitude is linear in volume: 100 peaks near 0.9 full scale,
so +6 dB → 100 never clips; −6 dB → 25)."""
PITCH_RANGE = (25, 75)
"""espeak base pitch drawn per speaker (50 = the variant's normal)."""
PITCH_SPREAD_RANGE = (20, 80)
"""espeak pitch range drawn per speaker (0 monotone, 50 normal)."""
SMALL = {"speakers": 4, "unseen": 2, "sentences": 6}
"""``--small``: 4 seen + 2 unseen speakers × 6 sentences (36 utterances, a few seconds)."""
REFERENCE_SPLIT = (32, 4, 4)
"""Train / val / Test-A sentences per seen speaker at 40 sentences; scaled otherwise."""
TTS_CHOICES = ("espeak", "piper", "mixed")
"""``--tts``: every speaker by espeak-ng (default), by Piper, or every other one by Piper."""


def uses_piper(tts: str, seen: bool, index: int) -> bool:
    """Whether a speaker is voiced by Piper: ``index`` counts within the seen or the unseen
    speakers (0-based); ``mixed`` gives Piper to the odd ones (S02, S04…, U02, U04…)."""
    del seen  # the same rule for both groups, kept in the signature for clarity at call sites
    return tts == "piper" or (tts == "mixed" and index % 2 == 1)


def split_counts(sentences: int) -> tuple[int, int, int]:
    """Train/val/Test-A sentence counts of a seen speaker with ``sentences`` sentences.

    val = Test-A = round(sentences / 10) (half-up), at least 1 each; train = the rest (≥ 1).
    40 → (32, 4, 4); 6 → (4, 1, 1); 20 → (16, 2, 2); 3 → (1, 1, 1).

    Raises:
        InputError: fewer than 3 sentences (every split needs one).
    """
    if sentences < 3:
        raise InputError("<sentences>", f"need at least 3 sentences per speaker, got {sentences}")
    held = max(1, math.floor(sentences / 10 + 0.5))
    held = min(held, (sentences - 1) // 2)
    return sentences - 2 * held, held, held


def speaker_names(speakers: int, unseen: int) -> tuple[list[str], list[str]]:
    """Subject names: seen ``S01``…, unseen ``U01``… (width grows past 99)."""
    w = max(2, len(str(max(speakers, unseen, 1))))
    return ([f"S{i + 1:0{w}d}" for i in range(speakers)],
            [f"U{i + 1:0{w}d}" for i in range(unseen)])


def sentence_name(j: int, sentences: int) -> str:
    """``sentence01``… (VOCASET's convention, so ``<subject>_<sentence>`` splits on the last
    ``_sentence``)."""
    w = max(2, len(str(sentences)))
    return f"sentence{j + 1:0{w}d}"


def _voice_for(rng: np.random.Generator, voices: list[str]) -> dict[str, Any]:
    from .tts import BASIC_VARIANTS

    return {
        "voice": voices[int(rng.integers(len(voices)))],
        "variant": BASIC_VARIANTS[int(rng.integers(len(BASIC_VARIANTS)))],
        "pitch": int(rng.integers(PITCH_RANGE[0], PITCH_RANGE[1] + 1)),
        "pitch_range": int(rng.integers(PITCH_SPREAD_RANGE[0], PITCH_SPREAD_RANGE[1] + 1)),
        "base_rate_wpm": BASE_RATE_WPM,
        "base_volume": BASE_VOLUME,
    }


def _piper_voice(rng: np.random.Generator, piper: Any) -> dict[str, Any]:
    """A Piper voice (:func:`~.piper_tts.sample_params`) and its engine seed."""
    params = piper.sample_params(rng)
    return {"engine": "piper", "model": piper.VOICE_ID, **asdict(params),
            "pitch_factor": round(params.pitch_factor, 6),
            "engine_seed": int(rng.integers(2**31 - 1))}


def _phones_json(utt: Any) -> dict[str, Any]:
    return {
        "text": utt.text,
        "alphabet": "espeak",
        "phonemes": [{"symbol": p.symbol, "start_s": round(p.start_s, 6),
                      "end_s": round(p.end_s, 6), "stress": p.stress,
                      "word_index": p.word_index} for p in utt.phonemes],
        "words": [{"text": w.text, "start_s": round(w.start_s, 6), "end_s": round(w.end_s, 6)}
                  for w in utt.words],
    }


def _check_counts(speakers: int, unseen: int, sentences: int, fps: float) -> None:
    for name, v, lo in (("speakers", speakers, 1), ("unseen", unseen, 0),
                        ("sentences", sentences, 3)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise InputError(f"<{name}>", f"{name} must be an integer >= {lo}, got {v!r}")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) \
            or fps <= 0:
        raise InputError("<fps>", f"fps must be a positive number, got {fps!r}")


@dataclass(frozen=True)
class _Plan:
    """What every speaker and utterance of one :func:`synth_corpus` call shares."""

    seed: int
    fps: float
    sentences: int
    counts: tuple[int, int, int]  # train / val / test-a sentences of a seen speaker
    voices: str  # "speaker" or "utterance"
    augment: bool
    voice_names: list[str]
    fm: Any  # float64 face model: templates and vertices
    fm32: Any  # float32 face model: identity std, lip geometry, faces
    tts: Any  # the tts module (imported only once the arguments are checked)
    engines: str = "espeak"  # --tts: espeak | piper | mixed
    piper: Any = None  # the piper_tts module when some speaker uses it

    def rng(self, *key: int) -> np.random.Generator:
        """The generator of one stream (1: a speaker, 2: an utterance, 3: its own voice)."""
        return np.random.default_rng([self.seed % 2**63, *key])

    def split(self, seen: bool, j: int) -> str:
        """The split of sentence ``j`` (sentence order: train, then val, then test-a)."""
        if not seen:
            return "test-b"
        n_train, n_val, _ = self.counts
        return "train" if j < n_train else "val" if j < n_train + n_val else "test-a"


@dataclass
class _Collected:
    """Metadata gathered while writing: splits, per-speaker and per-utterance records."""

    splits: dict[str, list[str]] = field(default_factory=lambda: {s: [] for s in L.SPLITS})
    speakers: dict[str, Any] = field(default_factory=dict)
    utterances: dict[str, Any] = field(default_factory=dict)
    templates: dict[str, np.ndarray] = field(default_factory=dict)  # subject → (V, 3) float32


def synth_corpus(outdir: str | os.PathLike[str], speakers: int = 36, unseen: int = 8,
                 sentences: int = 40, seed: int = 0, small: bool = False, fps: float = 30.0,
                 augment: bool = False, force: bool = False,
                 progress: Progress | None = None, voices: str = "speaker",
                 tts: str = "espeak") -> Path:
    """Generate the synthetic corpus (what ``stylespeaker corpus synth`` calls).

    Args:
        outdir: output folder; built in a temporary sibling and renamed at the end.
        speakers: seen speakers (train / val / Test-A sentences, see :func:`split_counts`).
        unseen: unseen speakers; all their sentences form Test-B.
        sentences: sentences per speaker (default 40 → 32 / 4 / 4).
        seed: any integer; the same arguments give byte-identical files.
        small: use :data:`SMALL` (4 + 2 speakers × 6 sentences) instead of the counts.
        fps: motion frame rate (frames/s); frame i is at i / fps s of its wav.
        augment: degrade the stored audio with :func:`~.augment.augment` (noise, reverb,
            band-limit, codec, gain; drawn per utterance and recorded); motion is unchanged.
        force: replace an existing ``outdir``.
        progress: ``progress("utterances", done, total)`` after each utterance.
        voices: ``"speaker"``: one voice per speaker (like a real corpus); ``"utterance"``: a
            voice drawn per utterance, independent of the motion style, so that a model
            cannot recognise training speakers by their voice instead of using the style
            reference (the voice is recorded per utterance in metadata either way).
        tts: ``"espeak"`` (default; the corpus is byte-identical to before the option),
            ``"piper"`` (every speaker by the Piper voice, extra ``piper``) or ``"mixed"``
            (:func:`uses_piper`). Voices are recorded with an ``engine`` key unless espeak.

    Returns:
        ``outdir`` as a Path. Files: ``wav/`` 16 kHz mono PCM-16, ``vertices_npy/`` float32
        (T, V*3) metres, ``coefficients/`` float32 (T, K), ``phonemes/`` JSON, ``templates.pkl``,
        ``faces.npy``, ``template_mesh.obj``, ``metadata.json`` (``docs/corpus.md``).

    Raises:
        InputError: bad counts, an existing output without ``force``, espeak-ng missing
            (``tts`` extra) or Piper missing (``piper`` extra) when asked for.
    """
    if small:
        speakers, unseen, sentences = SMALL["speakers"], SMALL["unseen"], SMALL["sentences"]
    _check_counts(speakers, unseen, sentences, fps)
    if voices not in ("speaker", "utterance"):
        raise InputError("--voices", f"must be speaker or utterance, got {voices!r}")
    if tts not in TTS_CHOICES:
        raise InputError("--tts", f"must be one of {', '.join(TTS_CHOICES)}, got {tts!r}")
    counts = split_counts(int(sentences))
    out = check_output(outdir, force)
    from . import tts as espeak  # raises TTSUnavailableError (an InputError) without the extra

    piper = None
    if tts != "espeak":
        from . import piper_tts as piper

        piper.load_model()  # raises TTSUnavailableError without the piper extra
    plan = _Plan(seed=int(seed), fps=float(fps), sentences=int(sentences), counts=counts,
                 voices=voices, augment=augment, voice_names=espeak.list_voices("en"),
                 fm=load_face_model(dtype=torch.float64), fm32=load_face_model(), tts=espeak,
                 engines=tts, piper=piper)
    seen_names, unseen_names = speaker_names(int(speakers), int(unseen))
    total = (len(seen_names) + len(unseen_names)) * plan.sentences
    got = _Collected()
    with atomic_dir(out, force) as tmp:
        for d in (L.WAV_DIR, L.VERTICES_DIR, L.PHONEMES_DIR, L.COEFFICIENTS_DIR):
            (tmp / d).mkdir()
        for k, subject in enumerate(seen_names + unseen_names):
            seen = k < len(seen_names)
            by_piper = uses_piper(tts, seen, k if seen else k - len(seen_names))
            _synth_speaker(tmp, plan, got, k, subject, seen, by_piper, progress, total)
        L.write_templates(tmp / L.TEMPLATES, got.templates)
        L.write_faces(tmp, plan.fm32.faces, plan.fm32.arrays.template)
        meta = _metadata(seed, fps, plan.fm32, int(speakers), int(unseen), plan.sentences,
                         small, augment, seen_names, unseen_names, counts, got.splits,
                         got.speakers, got.utterances)
        if tts != "espeak":  # the default corpus's metadata stays as it was
            meta["options"]["tts"] = tts
        L.write_json(tmp / L.METADATA, meta)
    return out


def _synth_speaker(tmp: Path, plan: _Plan, got: _Collected, k: int, subject: str, seen: bool,
                   by_piper: bool, progress: Progress | None, total: int) -> None:
    """Speaker ``k``: style, voice and template from its own generator, then its sentences
    (each written as it is made; the vertices in one batch at the end). A Piper speaker's
    voice comes from its own stream ``[seed, 4, k]`` (one engine, seeded from it, for all its
    sentences), so its style, template and sentences are those of the espeak corpus."""
    srng = plan.rng(1, k)
    style = sample_style(srng, identity_std=plan.fm32.arrays.identity_std)
    voice = _voice_for(srng, plan.voice_names)
    engine = None
    if by_piper:
        voice = _piper_voice(plan.rng(4, k), plan.piper)
        engine = plan.piper.PiperEngine(voice["engine_seed"])
    elif plan.engines != "espeak":
        voice = {"engine": "espeak", **voice}
    ident = torch.tensor(style.identity, dtype=torch.float64)
    template = plan.fm.neutral(ident)  # (V, 3) float64 metres
    got.templates[subject] = template.numpy().astype(np.float32)
    texts = make_sentences(plan.sentences, seed=plan.seed * 1_000_003 + k)
    got.speakers[subject] = {"seen": seen, "index": k, "style": style.to_dict(),
                             "voice": voice if plan.voices == "speaker" else None}
    if plan.engines != "espeak":
        got.speakers[subject]["engine"] = "piper" if by_piper else "espeak"
    coeff_list: list[np.ndarray] = []
    ids: list[str] = []
    for j, text in enumerate(texts):
        sid = L.sequence_id(subject, sentence_name(j, plan.sentences))
        split = plan.split(seen, j)
        coeffs, got.utterances[sid] = _synth_utterance(tmp, plan, k, j, sid, subject, split,
                                                       text, style, voice, engine)
        coeff_list.append(coeffs)
        ids.append(sid)
        got.splits[split].append(sid)
        report(progress, "utterances", k * plan.sentences + j + 1, total)
    _write_vertices(tmp, plan.fm, template, ids, coeff_list)


def _speak(plan: _Plan, k: int, j: int, text: str, cond: SpeechCondition,
           voice: dict[str, Any], engine: Any, urng: np.random.Generator
           ) -> tuple[Any, Any, dict[str, Any]]:
    """Synthesise one sentence with the speaker's engine; returns (utterance, the exact
    parameters, extra metadata). Both engines draw one seed from ``urng`` (Piper does not
    use it) so that the draws after it stay in step."""
    tts_seed = int(urng.integers(2**31 - 1))
    if engine is not None:  # Piper: rate by length_scale, loudness by gain
        if plan.voices == "utterance":
            voice = _piper_voice(plan.rng(3, k, j), plan.piper)
        p = plan.piper.PiperParams(
            length_scale=round(voice["length_scale"] / cond.rate, 6),
            noise_scale=voice["noise_scale"], noise_w_scale=voice["noise_w_scale"],
            shift=voice["shift"], gain=voice["gain"])
        utt = engine.synthesize(text, p, loudness_db=cond.loudness_db)
        return utt, p, {"engine": "piper", "loudness_db": round(cond.loudness_db, 6)}
    if plan.voices == "utterance":  # own generator: the other draws stay as they are
        voice = _voice_for(plan.rng(3, k, j), plan.voice_names)
    params = plan.tts.VoiceParams(
        voice=voice["voice"], variant=voice["variant"],
        rate_wpm=int(round(BASE_RATE_WPM * cond.rate)), pitch=voice["pitch"],
        pitch_range=voice["pitch_range"],
        volume=int(round(BASE_VOLUME * 10 ** (cond.loudness_db / 20.0))))
    utt = plan.tts.synthesize(text, params, seed=tts_seed)
    extra = {} if plan.engines == "espeak" else {"engine": "espeak"}
    return utt, params, {**extra, "espeak_seed": tts_seed}


def _synth_utterance(tmp: Path, plan: _Plan, k: int, j: int, sid: str, subject: str,
                     split: str, text: str, style: SpeakerStyle, voice: dict[str, Any],
                     engine: Any = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Sentence ``j`` of speaker ``k``: condition, speech, rig curves, (augmented) audio.

    Writes its wav and phoneme JSON; returns (coefficients (T, K) float32, its metadata).
    Draws from the utterance's generator in this order: condition, espeak seed,
    articulation, augmentation. ``engine``: the speaker's Piper engine, None for espeak.
    """
    urng = plan.rng(2, k, j)
    cond = sample_condition(urng)
    utt, params, extra = _speak(plan, k, j, text, cond, voice, engine, urng)
    coeffs = articulate(utt.phonemes, style, cond, fps=plan.fps, duration_s=utt.duration_s,
                        rng=urng, face_model=plan.fm32)
    audio, applied = utt.audio, None
    if plan.augment:
        audio, applied = augment_audio(audio, utt.sample_rate, urng)
    L.write_wav(tmp / L.WAV_DIR / f"{sid}.wav", audio, utt.sample_rate)
    L.write_json(tmp / L.PHONEMES_DIR / f"{sid}.json", _phones_json(utt))
    meta = _utterance_meta(subject, j, plan.sentences, split, text, cond, params,
                           coeffs.shape[0], utt.duration_s, applied)
    meta.update(extra)
    return coeffs, meta


def _write_vertices(folder: Path, fm: Any, template: torch.Tensor, ids: list[str],
                    coeff_list: list[np.ndarray]) -> None:
    """One batched face-model call for all of a speaker's utterances; float64 → float32."""
    allc = torch.from_numpy(np.concatenate(coeff_list).astype(np.float64))
    with torch.no_grad():
        verts = fm(expression=allc, template=template).numpy().astype(np.float32)
    start = 0
    for sid, c in zip(ids, coeff_list, strict=True):
        n = c.shape[0]
        L.write_vertices(folder / L.VERTICES_DIR / f"{sid}.npy", verts[start:start + n])
        with open(folder / L.COEFFICIENTS_DIR / f"{sid}.npy", "wb") as fh:
            np.save(fh, np.ascontiguousarray(c, dtype=np.float32), allow_pickle=False)
        start += n


def _utterance_meta(subject: str, j: int, sentences: int, split: str, text: str,
                    cond: SpeechCondition, params: Any, frames: int, duration_s: float,
                    applied: dict[str, object] | None) -> dict[str, Any]:
    def js(v: Any) -> Any:
        return list(v) if isinstance(v, tuple) else v

    return {
        "subject": subject,
        "sentence": sentence_name(j, sentences),
        "split": split,
        "text": text,
        "condition": cond.to_dict(),
        "voice": asdict(params),
        "frames": int(frames),
        "duration_s": round(float(duration_s), 6),
        "augmentation": None if applied is None else {k: js(v) for k, v in applied.items()},
    }


def _metadata(seed: int, fps: float, fm: Any, speakers: int, unseen: int, sentences: int,
              small: bool, augment: bool, seen_names: list[str], unseen_names: list[str],
              counts: tuple[int, int, int], splits: dict[str, list[str]],
              speakers_meta: dict[str, Any], utterances: dict[str, Any]) -> dict[str, Any]:
    from .tts import SAMPLE_RATE

    return {
        "format": L.FORMAT,
        "version": L.FORMAT_VERSION,
        "kind": "synthetic",
        "generator": {"name": GENERATOR, "version": GENERATOR_VERSION,
                      "style_version": SpeakerStyle().to_dict()["version"]},
        "seed": int(seed),
        "options": {"speakers": speakers, "unseen": unseen, "sentences": sentences,
                    "small": bool(small), "augment": bool(augment)},
        "fps": float(fps),
        "units": "m",
        "sample_rate": int(SAMPLE_RATE),
        "face_model": {"id": fm.model_id, "num_vertices": fm.num_vertices,
                       "num_faces": int(len(fm.faces)), "fingerprint": fm.arrays.fingerprint(),
                       "shape_names": list(fm.shape_names)},
        "files": {"wav": L.WAV_DIR, "vertices": L.VERTICES_DIR, "templates": L.TEMPLATES,
                  "faces": L.FACES, "template_mesh": L.TEMPLATE_OBJ,
                  "phonemes": L.PHONEMES_DIR, "coefficients": L.COEFFICIENTS_DIR},
        "subjects": {"train": seen_names, "unseen": unseen_names},
        "split_rule": {"per_seen_speaker": {"train": counts[0], "val": counts[1],
                                            "test-a": counts[2]},
                       "order": "sentence order: first train, then val, then test-a",
                       "unseen": "every sentence of an unseen speaker is test-b"},
        "splits": splits,
        "speakers": speakers_meta,
        "utterances": utterances,
    }


__all__ = ["GENERATOR_VERSION", "SMALL", "speaker_names", "split_counts", "synth_corpus"]
