"""The offline demo: the whole adaptation workflow on media the demo makes itself.

    paths = run_demo("demo_out", checkpoint="runs/default/best")   # dict name -> Path

What :func:`run_demo` does (``stylespeaker demo`` is a thin call into it), all offline:

1. **Example media** (``<out>/examples/``), generated at run time, never shipped:
   ``reference.mp4``, a textured talking-face video of a synthetic speaker the training corpus
   never contains (:func:`~stylespeaker.model.corpus.synthetic_video.render_clip` with seed
   :data:`REFERENCE_SEED`; the corpus draws its speakers from ``default_rng([seed, 1, k])``
   streams, never from a plain integer seed), textured with the scikit-image astronaut photo
   and with its own TTS audio; and ``speech.wav``, espeak-ng speech of *other* sentences in
   another voice (:func:`make_speech`), with the words in ``speech.txt``.
2. **Reconstruction** of the reference video → ``reference.npz`` (MeshSequence) and
   ``reference.json`` (the front end's report), at the checkpoint's frame rate.
3. **Style extraction** from ``reference.npz`` → ``style.json`` (a StyleFile: S_r, π, the
   speaker's neutral face).
4. **Animation** of ``speech.wav`` in that style → ``animation.npz`` (MeshSequence),
   ``animation.mp4`` (rendered textured, 512×512, with the speech muxed) and
   ``animation.glb`` (glTF morph-target animation).
5. **Inspection** → ``inspect.png`` (π heatmap + style map), ``inspect.txt`` (the table
   ``stylespeaker inspect`` prints) and ``inspect.json`` (its rows).
6. ``demo.json``: seeds, texts, the checkpoint, frame counts and per-stage wall times.

The checkpoint defaults to the one shipped in the package (:func:`default_checkpoint`); any
compatible checkpoint works. Nothing is written when the output folder exists without
``force``, when no checkpoint can be found, or when the checkpoint is unusable.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.adapt.extract import load_model
from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path
from stylespeaker.common.progress import Progress, report, stage_counter
from stylespeaker.model.checkpoint import default_checkpoint
from stylespeaker.model.inference import CheckpointLike, InferenceModel

#: seed of the reference speaker (identity, style, sentences, head motion, light)
REFERENCE_SEED = 7_770_001
#: seed of the speech sentences (different sentences from the reference's)
SPEECH_SEED = 7_770_002
#: the speech's voice: another accent than the reference video's en-us TTS
SPEECH_VOICE = "en-gb"
#: default lengths (seconds) and render size
REFERENCE_S = 7.0
SPEECH_S = 8.0
RENDER_SIZE = 512

__all__ = ["REFERENCE_S", "REFERENCE_SEED", "RENDER_SIZE", "SPEECH_S", "SPEECH_SEED",
           "SPEECH_VOICE", "default_checkpoint", "make_speech", "run_demo"]


def make_speech(out_wav: str | os.PathLike[str], seconds: float = SPEECH_S,
                seed: int = SPEECH_SEED, avoid: str = "", voice: str = SPEECH_VOICE,
                force: bool = False) -> tuple[Path, str, float]:
    """Write a TTS speech wav (16 kHz mono PCM-16) of about ``seconds`` of whole sentences.

    Sentences come from :func:`~stylespeaker.model.corpus.text.sentences` with ``seed``
    (any sentence contained in ``avoid`` is skipped); sentences are added while the speech
    stays within ``seconds``. When even the first sentence is longer, the audio is cut at
    ``seconds`` with a 30 ms fade-out.

    Returns:
        (the wav path, the text spoken, its duration in seconds).

    Raises:
        TTSUnavailableError: the ``tts`` extra (espeak-ng) is not installed.
        InputError: unwritable output, existing output without ``force``.
    """
    import soundfile as sf

    from stylespeaker.model.corpus.text import sentences
    from stylespeaker.model.corpus.tts import VoiceParams, synthesize

    if not seconds > 0:
        raise InputError("speech", f"duration must be > 0 s, got {seconds}")
    params = VoiceParams(voice=voice, rate_wpm=165)
    pool = [s for s in sentences(12, seed=seed, min_words=6, max_words=12) if s not in avoid]
    chosen: list[str] = []
    utt = None
    for s in pool:
        cand = synthesize(" ".join([*chosen, s]), params, seed=seed)
        if chosen and cand.duration_s > seconds:
            break
        chosen.append(s)
        utt = cand
        if cand.duration_s > 0.8 * seconds:
            break
    assert utt is not None  # the pool is never empty
    audio = utt.audio
    n = int(round(seconds * utt.sample_rate))
    if len(audio) > n:
        audio = audio[:n].copy()
        k = min(n, int(0.03 * utt.sample_rate))
        audio[n - k:] *= np.linspace(1.0, 0.0, k, dtype=np.float32)
    with atomic_path(out_wav, force) as tmp:
        sf.write(tmp, audio, utt.sample_rate, subtype="PCM_16", format="WAV")
    return Path(out_wav), " ".join(chosen), len(audio) / utt.sample_rate


def _check_options(reference_s: float, speech_s: float, size: int) -> None:
    for name, val in (("reference_s", reference_s), ("speech_s", speech_s)):
        if not 0.5 <= float(val) <= 60.0:
            raise InputError(name, f"must be in [0.5, 60] s, got {val}")
    if not 64 <= int(size) <= 2048:
        raise InputError("size", f"must be in [64, 2048] px, got {size}")


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not force:
        raise InputError(out, "output exists (use --force to overwrite)")
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")


@dataclass
class _Demo:
    """One demo run: the model, where it writes, and what each step left for the next.

    Each step method writes its outputs, records them in ``paths`` (in the order written)
    and its wall time in ``times``.
    """

    im: InferenceModel
    out: Path
    force: bool
    progress: Progress | None
    paths: dict[str, Path] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)
    facts: dict[str, Any] = field(default_factory=dict)
    _clock: float = field(default_factory=time.perf_counter)

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.times[name] = round(now - self._clock, 2)
        self._clock = now

    def write_text(self, name: str, filename: str, text: str) -> None:
        with atomic_path(self.out / filename, self.force) as tmp:
            tmp.write_text(text)
        self.paths[name] = self.out / filename

    def examples(self, reference_s: float, speech_s: float) -> None:
        """1. The reference video of an unseen synthetic speaker and the TTS speech."""
        from stylespeaker.model.corpus.synthetic_video import render_clip

        ex = self.out / "examples"
        try:
            ex.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(self.out, f"cannot create the folder: {e.strerror or e}") from None
        report(self.progress, "examples", 0, 2)
        clip = render_clip(ex / "reference.mp4", REFERENCE_SEED, duration_s=float(reference_s),
                           fps=self.im.fps, max_yaw_deg=20.0, max_pitch_deg=8.0,
                           max_roll_deg=4.0, force=self.force)
        self.paths["reference_video"] = clip.video
        report(self.progress, "examples", 1, 2)
        wav, text, dur = make_speech(ex / "speech.wav", float(speech_s), avoid=clip.text,
                                     force=self.force)
        self.paths["speech"] = wav
        self.write_text("speech_text", "examples/speech.txt", text + "\n")
        report(self.progress, "examples", 2, 2)
        self.facts.update(clip=clip, speech_text=text, speech_s=dur)
        self.lap("examples")

    def reconstruct_and_extract(self) -> Any:
        """2–3. The reference video → reference.npz / .json → style.json."""
        from stylespeaker.adapt.extract import extract_style
        from stylespeaker.reconstruction.reconstruct import reconstruct_to_file

        ref_npz, ref_json = self.out / "reference.npz", self.out / "reference.json"
        seq, rep = reconstruct_to_file(self.paths["reference_video"], ref_npz, fps=self.im.fps,
                                       report_path=ref_json, force=self.force,
                                       device=self.im.device, progress=self.progress)
        self.paths["reference"], self.paths["reference_report"] = ref_npz, ref_json
        self.facts.update(reference_frames=int(seq.num_frames), report=rep)
        self.lap("reconstruct")
        style = extract_style([ref_npz], self.im, name="demo_speaker", progress=self.progress)
        self.paths["style"] = style.save(self.out / "style.json", force=self.force)
        self.lap("extract_style")
        return style

    def animate(self, style: Any, size: int, glb: bool) -> None:
        """4. The speech in that style → animation.npz, the textured mp4, the glb."""
        from stylespeaker.adapt.animate import animate
        from stylespeaker.adapt.exports import export
        from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model
        from stylespeaker.reconstruction.render import render_mesh_sequence

        warnings: list[str] = []
        wav = self.paths["speech"]
        seq = animate(wav, [style], self.im, progress=self.progress,
                      on_warning=warnings.append)
        self.paths["animation"] = export(seq, self.out / "animation.npz", force=self.force)
        self.lap("animate")
        kwargs: dict[str, Any] = {}
        fm = load_face_model()
        if seq.num_vertices == fm.num_vertices and len(seq.faces):
            kwargs.update(uv=fm.arrays.uv, texture=astronaut_texture())
        self.paths["video"] = render_mesh_sequence(
            seq, self.out / "animation.mp4", audio=wav, size=int(size), force=self.force,
            device=self.im.device, progress=stage_counter(self.progress, "render"), **kwargs)
        self.lap("render")
        if glb:
            self.paths["glb"] = export(seq, self.out / "animation.glb", force=self.force,
                                       progress=stage_counter(self.progress, "export"))
            self.lap("glb")
        self.facts.update(animation={"frames": int(seq.num_frames), "fps": float(seq.fps),
                                     "alpha": float(seq.meta["alpha"]), "warnings": warnings})

    def inspect(self) -> None:
        """5. inspect.png, inspect.txt (the table), inspect.json (its rows)."""
        from stylespeaker.adapt.inspect import format_table, inspect_styles, plot_styles

        report(self.progress, "inspect", 0, 1)
        style = self.paths["style"]
        rows = inspect_styles([style], self.im, device=self.im.device)
        self.paths["inspect_plot"] = plot_styles([style], self.im, self.out / "inspect.png",
                                                 force=self.force, device=self.im.device)
        self.write_text("inspect_table", "inspect.txt", format_table(rows) + "\n")
        self.write_text("inspect_json", "inspect.json", json.dumps(_finite(rows), indent=1)
                        + "\n")
        report(self.progress, "inspect", 1, 1)
        self.lap("inspect")

    def summary(self, reference_s: float, total_s: float) -> None:
        """6. demo.json: seeds, texts, checkpoint, frame counts, per-stage wall times."""
        self.times["total"] = round(total_s, 2)
        clip, rep = self.facts["clip"], self.facts["report"]
        rmse = rep.get("reprojection_rmse_px", {})
        ckpt = self.im.checkpoint
        summary = {
            "tool": "stylespeaker.adapt.demo",
            "checkpoint": {"name": self.im.name, "path": str(ckpt.path) if ckpt else None,
                           "sha256": ckpt.sha256 if ckpt else None},
            "device": str(self.im.device),
            "reference": {"video": str(clip.video), "seed": REFERENCE_SEED,
                          "duration_s": float(reference_s),
                          "frames": self.facts["reference_frames"], "text": clip.text,
                          "detection_rate": rep.get("detection_rate"),
                          "reprojection_rmse_px_median": rmse.get("median")
                          if isinstance(rmse, dict) else None},
            "speech": {"wav": str(self.paths["speech"]), "seed": SPEECH_SEED,
                       "voice": SPEECH_VOICE, "duration_s": round(self.facts["speech_s"], 3),
                       "text": self.facts["speech_text"]},
            "animation": self.facts["animation"],
            "wall_s": self.times,
            "outputs": {k: str(v) for k, v in self.paths.items()},
        }
        self.write_text("summary", "demo.json",
                        json.dumps(_finite(summary), indent=1, default=_json_default) + "\n")


def run_demo(out_dir: str | os.PathLike[str],
             checkpoint: CheckpointLike | InferenceModel | None = None,
             device: str | torch.device = "auto", force: bool = False,
             progress: Progress | None = None, *, reference_s: float = REFERENCE_S,
             speech_s: float = SPEECH_S, size: int = RENDER_SIZE,
             glb: bool = True) -> dict[str, Path]:
    """Run the offline demo into ``out_dir`` (see the module docstring for every step).

    Args:
        out_dir: the output folder; it must not exist unless ``force`` (then files in it are
            overwritten, nothing else is removed).
        checkpoint: a checkpoint folder, a training run folder, a loaded ``Checkpoint`` or an
            :class:`InferenceModel`; default: :func:`default_checkpoint`.
        device: ``auto`` | ``cpu`` | ``cuda`` (ignored when an InferenceModel is given).
        force: write into an existing ``out_dir``.
        progress: ``progress(stage, done, total)``; stages ``examples``, the reconstruction's
            (``landmarks``, ``fit``, ``resample``), ``references``, ``windows``, ``render``,
            ``export``, ``inspect``.
        reference_s: length of the reference video (s).
        speech_s: the longest the speech may be (s; whole sentences up to that).
        size: the animation render's size in pixels (square).
        glb: also write ``animation.glb``.

    Returns:
        ``{name: path}`` of every output, in the order written: ``reference_video``,
        ``speech``, ``speech_text``, ``reference``, ``reference_report``, ``style``,
        ``animation``, ``video``, ``glb`` (if asked), ``inspect_plot``, ``inspect_table``,
        ``inspect_json``, ``summary``.

    Raises:
        InputError: existing ``out_dir`` without ``force``, no default checkpoint, an unusable
            checkpoint or device, TTS unavailable, or a failing step (each names its file).
    """
    _check_options(reference_s, speech_s, size)
    out = Path(out_dir)
    _prepare_out(out, force)
    t_start = time.perf_counter()
    im = load_model(checkpoint if checkpoint is not None else default_checkpoint(), device)
    run = _Demo(im, out, force, progress)
    run.examples(reference_s, speech_s)
    style = run.reconstruct_and_extract()
    run.animate(style, size, glb)
    run.inspect()
    run.summary(reference_s, time.perf_counter() - t_start)
    return run.paths


def _json_default(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return str(x)


def _finite(x: Any) -> Any:
    """``x`` with non-finite floats replaced by None (strict JSON)."""
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x
