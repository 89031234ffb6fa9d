"""A corpus from real videos: ``stylespeaker corpus from-videos VIDEO_DIR OUTDIR``.

The way 3D-MEAD was made (pseudo ground truth reconstructed from video), with our front end::

    VIDEO_DIR/<speaker>/<clip>.<ext>     one folder per speaker (ext: reconstruction.video
                                         VIDEO_SUFFIXES, case-insensitive)
    VIDEO_DIR/unseen.txt                 optional: speaker names (one per line, # comments)
                                         whose clips all go to Test-B

Per clip: :func:`~stylespeaker.reconstruction.reconstruct.reconstruct_video` (MeshSequence at
``fps``, head pose removed, metres) and the audio track
(:func:`~stylespeaker.reconstruction.video.extract_audio`, 16 kHz mono) **aligned to the first
video frame**: MeshSequence time 0 is the first decoded video frame, while the audio decode
starts at the audio stream's first sample. Both start times are read from FFmpeg (``showinfo``
/ ``ashowinfo`` ``pts_time`` of the first frame, on the same timeline), and the audio is cut by
(or padded with silence for) the difference, then cut or zero-padded to the clip's motion
duration T / fps.

Per speaker: the template is the element-wise median of the speaker's per-clip reconstructed
templates, and each clip's vertices are re-based onto it (``vertices − clip template + speaker
template``), so the motion (vertices − template) is the fitted expression only and a speaker
has one neutral face, as in VOCASET/BIWI.

Split rule (per seen speaker, clips sorted by file name; n clips):
Test-A = the last round(0.1·n) clips, at least 1 when n ≥ 2; val = the round(0.1·n) clips
before those, at least 1 when at least 2 clips remain; train = the rest (n = 1: train only).
Speakers in ``unseen.txt``: every clip is Test-B.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir, check_output
from stylespeaker.common.progress import Progress, report

from ...reconstruction.face_model import load_face_model
from . import layout as L

GENERATOR = "stylespeaker.model.corpus.from_videos"
GENERATOR_VERSION = 1
UNSEEN_FILE = "unseen.txt"

_PTS = re.compile(r"pts_time:\s*(-?[0-9.]+(?:e-?\d+)?)")
_SAFE_SUBJECT = re.compile(r"[^A-Za-z0-9._\-]+")
_SAFE_SENTENCE = re.compile(r"[^A-Za-z0-9.\-]+")  # no "_": FaceFormer splits on the last one


def split_rule(n: int) -> tuple[int, int, int]:
    """(train, val, test-a) clip counts of a seen speaker with ``n`` clips (module docstring).

    1 → (1, 0, 0); 2 → (1, 0, 1); 3 → (1, 1, 1); 10 → (8, 1, 1); 25 → (19, 3, 3).
    """
    if n <= 1:
        return n, 0, 0
    k = math.floor(0.1 * n + 0.5)
    test = max(1, k)
    val = max(1, k) if n - test >= 2 else 0
    return n - test - val, val, test


def stream_start(path: str | os.PathLike[str], stream: str) -> float:
    """Presentation time (s) of the first frame of the first ``"v"`` (video) or ``"a"``
    (audio) stream, on FFmpeg's timeline (the container start is 0).

    Raises:
        InputError: ffmpeg fails or prints no timestamp (no such stream).
    """
    from ...reconstruction.video import ffmpeg_exe

    filt = ["-vf", "showinfo"] if stream == "v" else ["-af", "ashowinfo"]
    cmd = [ffmpeg_exe(), "-nostdin", "-hide_banner", "-v", "info", "-i", os.fspath(path),
           "-map", f"0:{stream}:0", f"-frames:{stream}", "1", *filt, "-f", "null", "-"]
    try:
        proc = subprocess.run(cmd, capture_output=True, check=False, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise InputError(path, f"cannot run ffmpeg: {e}") from None
    m = _PTS.search(proc.stderr.decode("utf-8", "replace"))
    if proc.returncode != 0 or m is None:
        what = "video" if stream == "v" else "audio"
        raise InputError(path, f"cannot read the first {what} timestamp")
    return float(m.group(1))


def aligned_audio(path: str | os.PathLike[str], frames: int, fps: float,
                  sr: int = L.SAMPLE_RATE) -> tuple[np.ndarray, float]:
    """The clip's audio starting at its first video frame, ``frames / fps`` s long.

    Returns:
        ``(audio float32 (round(frames / fps · sr),), offset_s)`` where offset_s = first video
        pts − first audio pts (> 0: audio samples before the first frame were dropped; < 0:
        silence was prepended).
    """
    from ...reconstruction.video import extract_audio

    audio, sr = extract_audio(path, sr)
    offset = stream_start(path, "v") - stream_start(path, "a")
    shift = int(round(offset * sr))
    if shift > 0:
        audio = audio[shift:]
    elif shift < 0:
        audio = np.concatenate([np.zeros(-shift, np.float32), audio])
    n = int(round(frames / fps * sr))
    if audio.size >= n:
        audio = audio[:n]
    else:
        audio = np.concatenate([audio, np.zeros(n - audio.size, np.float32)])
    return audio.astype(np.float32), float(offset)


def _read_unseen(video_dir: Path, speakers: list[str]) -> set[str]:
    p = video_dir / UNSEEN_FILE
    if not p.is_file():
        return set()
    names = set()
    for line in p.read_text(encoding="utf-8").splitlines():
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        if name not in speakers:
            raise InputError(p, f"lists speaker {name!r}, which has no folder with clips")
        names.add(name)
    return names


def _scan(video_dir: Path) -> tuple[dict[str, list[Path]], list[str]]:
    from stylespeaker.common.media import VIDEO_SUFFIXES

    if not video_dir.exists():
        raise InputError(video_dir, "video folder not found")
    if not video_dir.is_dir():
        raise InputError(video_dir, "not a folder")
    clips: dict[str, list[Path]] = {}
    warnings: list[str] = []
    for d in sorted(video_dir.iterdir()):
        if d.name.startswith("."):
            continue
        if not d.is_dir():
            if d.suffix.lower() in VIDEO_SUFFIXES:
                warnings.append(f"{d.name}: a video outside a speaker folder, ignored")
            continue
        files = sorted(p for p in d.iterdir() if not p.name.startswith(".")
                       and p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
        if files:
            clips[d.name] = files
        else:
            warnings.append(f"{d.name}/: no video clips, ignored")
    if not clips:
        raise InputError(video_dir, "no clips found (expected VIDEO_DIR/<speaker>/<clip>.<ext>)")
    return clips, warnings


def _safe(name: str, pattern: re.Pattern[str] = _SAFE_SUBJECT) -> str:
    """File-name-safe version of a folder or clip name (other characters → ``-``)."""
    s = pattern.sub("-", name).strip("-.")
    return s or "x"


@dataclass
class _Clip:
    """One reconstructed clip, kept until its speaker's template is known."""

    sid: str
    vertices: np.ndarray  # (T, V, 3) float32 metres, head pose removed
    template: np.ndarray  # (V, 3) float32: this clip's own reconstructed neutral face
    info: dict[str, Any]  # its metadata.json record


def corpus_from_videos(video_dir: str | os.PathLike[str], outdir: str | os.PathLike[str],
                       fps: float = 30.0, force: bool = False, progress: Progress | None = None,
                       device: str = "auto", av_sync: Any = None) -> Path:
    """Build a corpus from ``VIDEO_DIR/<speaker>/<clip>.<ext>`` (``corpus from-videos``).

    Args:
        video_dir: one folder per speaker; optional ``unseen.txt`` (Test-B speakers).
        outdir: output corpus folder (built in a temporary sibling, renamed at the end).
        fps: motion frame rate (frames/s).
        force: replace an existing ``outdir``.
        progress: ``progress("clips", done, total)`` after each clip.
        device: front-end fit device (``auto``, ``cpu``, ``cuda``).
        av_sync: None, or a checkpoint / InferenceModel: each clip's audio–video offset is then
            found with it (:func:`~stylespeaker.model.sync.estimate_av_offset`) and removed
            from the clip's wav (cut in front and padded at the end, or the reverse), so that
            a video whose sound is late does not teach late lips; recorded per clip as
            ``av_offset_s`` (null, with a warning, where the search cannot run: a clip under
            1.4 s, a still mouth, silence).

    Returns:
        ``outdir``: ``wav/`` (16 kHz mono PCM-16, aligned to frame 0), ``vertices_npy/``
        float32 (T, V*3) metres, ``templates.pkl`` (per-speaker median template),
        ``faces.npy``, ``template_mesh.obj``, ``metadata.json`` (``kind: "from-videos"``;
        per clip: source, frames, valid frames, audio offset, fit quality).

    Raises:
        InputError: missing/empty video folder, an existing output without ``force``, a bad
            ``unseen.txt``, and any clip the front end or the audio decoder refuses (no face,
            no audio stream, ...), naming that clip. Nothing is written then.
    """
    from ...reconstruction.landmarks import FaceLandmarker

    vdir = Path(video_dir)
    clips, warnings = _scan(vdir)
    unseen = _read_unseen(vdir, list(clips))
    out = check_output(outdir, force)
    subjects = {sp: _safe(sp) for sp in clips}
    if len(set(subjects.values())) != len(subjects):
        raise InputError(vdir, "two speaker folder names map to the same subject name")
    fm = load_face_model()
    if av_sync is not None:
        from ..inference import InferenceModel

        av_sync = InferenceModel.load(av_sync, device)
        if av_sync.num_vertices != fm.num_vertices:
            raise InputError(getattr(av_sync.checkpoint, "path", "--checkpoint"),
                             f"the --av-sync checkpoint has {av_sync.num_vertices} vertices, "
                             f"the front end's face model {fm.num_vertices}")
    total = sum(len(v) for v in clips.values())
    done = 0
    splits: dict[str, list[str]] = {s: [] for s in L.SPLITS}
    utterances: dict[str, Any] = {}
    speakers_meta: dict[str, Any] = {}
    templates: dict[str, np.ndarray] = {}
    with atomic_dir(out, force) as tmp, FaceLandmarker() as landmarker:
        (tmp / L.WAV_DIR).mkdir()
        (tmp / L.VERTICES_DIR).mkdir()
        for speaker, files in clips.items():
            subject = subjects[speaker]
            seen = speaker not in unseen
            recon = _reconstruct_speaker(tmp, files, subject, seen, fps, device, landmarker,
                                         fm, progress, (done, total), av_sync)
            done += len(files)
            for c in recon:
                splits[c.info["split"]].append(c.sid)
            templates[subject] = _rebase(tmp, recon)
            utterances.update({c.sid: c.info for c in recon})
            speakers_meta[subject] = {"seen": seen, "folder": speaker, "clips": len(files)}
        L.write_templates(tmp / L.TEMPLATES, templates)
        L.write_faces(tmp, fm.faces, fm.arrays.template)
        meta = _metadata(vdir, fps, fm, warnings, splits, speakers_meta, utterances,
                         [subjects[s] for s in clips if s not in unseen],
                         [subjects[s] for s in clips if s in unseen])
        meta["av_sync"] = None if av_sync is None else {
            "checkpoint": av_sync.name, "sha256": getattr(av_sync.checkpoint, "sha256", None)}
        L.write_json(tmp / L.METADATA, meta)
    return out


def _reconstruct_speaker(tmp: Path, files: list[Path], subject: str, seen: bool, fps: float,
                         device: str, landmarker: Any, fm: Any, progress: Progress | None,
                         count: tuple[int, int], av_sync: Any = None) -> list[_Clip]:
    """Reconstruct one speaker's clips (sorted by name) and write their aligned wavs.

    ``count``: (clips done before this speaker, all clips), for ``progress``; ``av_sync``: an
    InferenceModel that removes each clip's audio–video offset (:func:`_synced`), or None.
    """
    from ...reconstruction.reconstruct import reconstruct_video

    n_train, n_val, _ = split_rule(len(files)) if seen else (0, 0, 0)
    recon: list[_Clip] = []
    names: set[str] = set()
    for j, clip in enumerate(files):
        sentence = _safe(clip.stem, _SAFE_SENTENCE)
        if sentence in names:
            raise InputError(clip, "two clips of this speaker map to the same name")
        names.add(sentence)
        seq, rep = reconstruct_video(clip, fps=fps, device=device, landmarker=landmarker,
                                     face_model=fm)
        audio, offset = aligned_audio(clip, seq.num_frames, fps)
        sync_info: dict[str, Any] = {}
        if av_sync is not None:
            audio, sync_info = _synced(seq, audio, av_sync, rep)
        sid = L.sequence_id(subject, sentence)
        L.write_wav(tmp / L.WAV_DIR / f"{sid}.wav", audio)
        split = ("test-b" if not seen else "train" if j < n_train
                 else "val" if j < n_train + n_val else "test-a")
        valid = seq.valid_mask
        info = {
            "subject": subject, "sentence": sentence, "split": split,
            "source": os.fspath(clip), "frames": seq.num_frames,
            "duration_s": round(seq.num_frames / fps, 6),
            "valid_frames": int(valid.sum()),
            "invalid_frames": [int(i) for i in np.flatnonzero(~valid)],
            "audio_offset_s": round(offset, 6), **sync_info,
            "detection_rate": rep["detection_rate"],
            "reprojection_rmse_px_median": rep["reprojection_rmse_px"]["median"],
            "warnings": rep["warnings"],
        }
        recon.append(_Clip(sid, seq.vertices, seq.template, info))
        report(progress, "clips", count[0] + j + 1, count[1])
    return recon


def _synced(seq: Any, audio: np.ndarray, im: Any, rep: dict[str, Any]
            ) -> tuple[np.ndarray, dict[str, Any]]:
    """``audio`` (aligned to frame 0, 16 kHz) with the clip's audio–video offset removed, same
    length; and the ``av_offset_s`` / ``av_sync_r`` record (None + a warning in ``rep`` where
    the search cannot run)."""
    from ..sync import estimate_av_offset

    try:
        off = estimate_av_offset(seq, audio, L.SAMPLE_RATE, im)
    except InputError as e:
        rep["warnings"].append(f"audio-video offset not searched: {e.problem}")
        return audio, {"av_offset_s": None, "av_sync_r": None, "av_sync_r_at_zero": None}
    y = off.align(audio, L.SAMPLE_RATE, length=audio.size)
    return y.astype(np.float32), {"av_offset_s": round(off.offset_s, 6),
                                  "av_sync_r": round(off.r, 4),
                                  "av_sync_r_at_zero": round(off.r_zero, 4)}


def _rebase(tmp: Path, recon: list[_Clip]) -> np.ndarray:
    """The speaker's template (element-wise median of its clips' templates, (V, 3) float32);
    writes each clip's vertices re-based onto it and records the clip's template offset."""
    speaker_t = np.median(np.stack([c.template for c in recon]), axis=0).astype(np.float32)
    for c in recon:
        rebased = c.vertices - c.template[None] + speaker_t[None]
        L.write_vertices(tmp / L.VERTICES_DIR / f"{c.sid}.npy", rebased)
        c.info["template_offset_mm_rms"] = round(float(
            1000 * np.sqrt(np.mean(np.sum((c.template - speaker_t) ** 2, axis=1)))), 4)
    return speaker_t


def metadata_header(generator: str, version: int, source: Path, fps: float,
                    fm: Any) -> dict[str, Any]:
    """The first keys of a reconstructed corpus's ``metadata.json`` (format, kind, generator,
    source, fps, units, sample rate, face model, file names); ``corpus grid`` shares them."""
    from ...reconstruction.reconstruct import tool_version

    return {
        "format": L.FORMAT, "version": L.FORMAT_VERSION, "kind": "from-videos",
        "generator": {"name": generator, "version": version, "tool_version": tool_version()},
        "source": os.fspath(source), "fps": float(fps), "units": "m",
        "sample_rate": L.SAMPLE_RATE,
        "face_model": {"id": fm.model_id, "num_vertices": fm.num_vertices,
                       "num_faces": int(len(fm.faces)),
                       "fingerprint": fm.arrays.fingerprint()},
        "files": {"wav": L.WAV_DIR, "vertices": L.VERTICES_DIR, "templates": L.TEMPLATES,
                  "faces": L.FACES, "template_mesh": L.TEMPLATE_OBJ},
    }


def _metadata(vdir: Path, fps: float, fm: Any, warnings: list[str],
              splits: dict[str, list[str]], speakers_meta: dict[str, Any],
              utterances: dict[str, Any], seen_subjects: list[str],
              unseen_subjects: list[str]) -> dict[str, Any]:
    """``metadata.json`` of a corpus from videos (``docs/corpus.md``)."""
    return {
        **metadata_header(GENERATOR, GENERATOR_VERSION, vdir, fps, fm),
        "subjects": {"train": seen_subjects, "unseen": unseen_subjects},
        "split_rule": {"per_seen_speaker": "clips sorted by name; test-a = last "
                       "round(0.1 n) (>= 1 if n >= 2), val = the round(0.1 n) before "
                       "(>= 1 if >= 2 clips remain), train = the rest",
                       "unseen": f"speakers listed in {UNSEEN_FILE}: every clip test-b"},
        "template_rule": "per speaker: element-wise median of the clips' reconstructed "
                         "templates; clip vertices re-based onto it",
        "audio_alignment": "audio starts at the first video frame (ffmpeg first-frame "
                           "pts of video minus audio), length frames / fps",
        "warnings": warnings,
        "splits": splits,
        "speakers": speakers_meta,
        "utterances": utterances,
    }


__all__ = ["UNSEEN_FILE", "aligned_audio", "corpus_from_videos", "split_rule", "stream_start"]
