"""A corpus from one GRID speaker: ``stylespeaker corpus grid GRID_DIR OUTDIR``.

    GRID_DIR/align/<id>.align      GRID word alignments (1/25000 s), one per clip
    GRID_DIR/video/<id>.mpg        the clips (25 fps, audio inside; any reconstruction.video
                                   suffix with the same stem)

Per clip: the front end's reconstruction (:func:`~stylespeaker.reconstruction.reconstruct.
reconstruct_video`, or a precomputed MeshSequence ``.npz`` of the same fps and vertex count),
the audio aligned to the first video frame (:func:`.from_videos.aligned_audio`) and the clip's
ARPAbet phones (:func:`.grid.word_phones`, moved onto the motion timeline by the audio offset).
The speaker template is the element-wise median of the clips' templates and every clip is
re-based onto it, as in ``corpus from-videos``.

Split: ``test-a`` = exactly :func:`.grid.validation_ids` (the 50 clips the lip-sync benchmark
scores; never trained on); ``val`` = every 10th of the remaining ids in sorted order;
``train`` = the rest.

Closure compensation. The front end (MediaPipe landmarks + rig fit) does not close the lips at
GRID bilabials: the inner-lip opening o(t) = [(y13 − y14)(t) − (y13 − y14)(template)] · 1000 mm
stays ~2.7 mm open (median of the min over /p b m/ ± 1 frame) where a real mouth is shut. A
model trained on that would learn not to close. :func:`compensate_closures` adds, at every
aligned bilabial, the rig's ``mouthClose`` field scaled to bring that min down to
``target_mm``, held over the phone ± ``pad_frames`` and eased in/out by a raised cosine over
``ramp_s``; frames farther than ``ramp_s`` from every bilabial are left bit-for-bit untouched.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir, check_output
from stylespeaker.common.progress import Progress, report

from ...reconstruction.face_model import load_face_model
from . import grid
from . import layout as L
from .from_videos import (
    _SAFE_SENTENCE,
    _SAFE_SUBJECT,
    _Clip,
    _safe,
    aligned_audio,
    metadata_header,
)

GENERATOR = "stylespeaker.model.corpus.grid_corpus"
GENERATOR_VERSION = 1
#: ARPAbet bilabials (benchmarks/real_speech_check.py ``BILABIALS``)
BILABIALS = ("P", "B", "M")
#: a bilabial is closed when min o over its phone ± 1 frame is at most this (mm; the benchmark's)
CLOSED_MM = 0.5
#: upper / lower inner-lip centre vertices (the benchmark's o)
UPPER_INNER, LOWER_INNER = 13, 14


@dataclass(frozen=True)
class ClosureCompensation:
    """Parameters of :func:`compensate_closures`.

    Attributes:
        target_mm: inner-lip opening (mm, 0 = rest pose) to reach at each bilabial. −0.7:
            the lip press the face model's own articulation makes at /p b m/ (synthetic
            corpus: median min o −0.70 mm, p5 −0.87 mm), so that both corpora teach one
            closure; with 0 a model averaging over timing never got below ~1 mm.
        ramp_s: raised-cosine ease-in/out (s) on each side of the held span.
        pad_frames: frames held on each side of the phone (the benchmark's ± 1 frame).
        enabled: False → the corpus is the front end's output as is.
    """

    target_mm: float = -0.7
    ramp_s: float = 0.06
    pad_frames: int = 1
    enabled: bool = True


#: the compensation ``corpus grid`` applies unless told otherwise
DEFAULT_COMPENSATION = ClosureCompensation()


def opening_mm(vertices: np.ndarray, template: np.ndarray) -> np.ndarray:
    """(T,) float64 inner-lip opening o in mm of (T, V, 3) metre ``vertices`` against their
    (V, 3) ``template`` (0 = the template's gap; benchmarks/lipsync_check.py ``opening_mm``)."""
    rest = template[UPPER_INNER, 1] - template[LOWER_INNER, 1]
    gap = vertices[:, UPPER_INNER, 1] - vertices[:, LOWER_INNER, 1]
    return (gap - rest).astype(np.float64) * 1000.0


def closure_field(face_model: Any) -> np.ndarray:
    """(V, 3) float32 displacement (metres per mm of closure): the rig's ``mouthClose`` shape
    scaled so that adding it once lowers o (the vertex 13 − 14 y gap) by exactly 1 mm.

    Raises:
        ValueError: the shape does not close the inner lips (a face model without it).
    """
    shape = face_model.arrays.shapes[face_model.shape_index("mouthClose")].astype(np.float64)
    # mouthClose moves the upper lip down and the lower lip up: the gap change is negative
    d_gap_mm = (shape[UPPER_INNER, 1] - shape[LOWER_INNER, 1]) * 1000.0
    if not d_gap_mm < -1e-3:
        raise ValueError(f"mouthClose changes the inner-lip gap by {d_gap_mm:+.4f} mm, not "
                         "a closure")
    return (shape / -d_gap_mm).astype(np.float32)


def padded_frames(start: float, end: float, fps: float, n: int, pad: int = 1) -> np.ndarray:
    """Frames i (0…n−1) with i / fps in [start − pad / fps, end + pad / fps]; the frame
    nearest the centre when none is (benchmarks/real_speech_check.py ``phone_frames`` with
    ``pad=True`` for ``pad`` = 1)."""
    eps = 1e-9
    idx = np.arange(max(int(np.ceil(start * fps - pad - eps)), 0),
                    min(int(np.floor(end * fps + pad + eps)) + 1, n))
    if idx.size == 0:
        idx = np.array([int(np.clip(np.rint(0.5 * (start + end) * fps), 0, n - 1))])
    return idx


def _is_bilabial(symbol: str) -> bool:
    return symbol.upper().rstrip("012") in BILABIALS


def _weight(idx: np.ndarray, n: int, fps: float, ramp_s: float) -> np.ndarray:
    """(n,) weight: 1 on the held frames ``idx``, a raised cosine from 1 to 0 over ``ramp_s``
    seconds outside them, exactly 0 beyond."""
    t = np.arange(n) / fps
    lo, hi = idx[0] / fps, idx[-1] / fps
    d = np.maximum(np.maximum(lo - t, t - hi), 0.0)
    w = np.zeros(n)
    if ramp_s > 0:
        inside = d < ramp_s
        w[inside] = 0.5 * (1.0 + np.cos(np.pi * d[inside] / ramp_s))
    w[d == 0] = 1.0
    return w


def compensate_closures(vertices: np.ndarray, template: np.ndarray, phones: Sequence[Any],
                        fps: float, cfg: ClosureCompensation | None = None,
                        field: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Close the lips at each aligned bilabial (module docstring).

    Args:
        vertices: (T, V, 3) metres, head pose removed.
        template: (V, 3) metres, the neutral face o is measured against.
        phones: objects with ``symbol`` (ARPAbet, stress digits allowed), ``start_s``,
            ``end_s`` (seconds on the vertices' timeline).
        fps: frames/s of ``vertices``.
        cfg: parameters (default :class:`ClosureCompensation`).
        field: (V, 3) :func:`closure_field` (default: of the default face model).

    Returns:
        ``(vertices, info)``: a new float32 (T, V, 3) array (frames without closure are the
        input's bytes) and ``{"bilabials", "min_before_mm", "min_after_mm" (per bilabial),
        "max_closure_mm", "frames_touched"}``.
    """
    cfg = cfg or ClosureCompensation()
    field = closure_field(load_face_model()) if field is None else field
    v = np.array(vertices, dtype=np.float32, copy=True)
    n = len(v)
    o = opening_mm(v, template)
    windows = [padded_frames(p.start_s, p.end_s, fps, n, cfg.pad_frames)
               for p in phones if _is_bilabial(p.symbol)]
    closure = np.zeros(n)
    if cfg.enabled:
        for idx in windows:
            c = max(0.0, float(o[idx].min()) - cfg.target_mm)
            if c > 0:
                # overlapping bilabials: the larger closure wins, never the sum
                closure = np.maximum(closure, c * _weight(idx, n, fps, cfg.ramp_s))
    touched = np.flatnonzero(closure > 0)
    v[touched] += (closure[touched, None, None] * field[None]).astype(np.float32)
    o_after = opening_mm(v, template)
    return v, {
        "bilabials": len(windows),
        "min_before_mm": [round(float(o[i].min()), 4) for i in windows],
        "min_after_mm": [round(float(o_after[i].min()), 4) for i in windows],
        "max_closure_mm": round(float(closure.max(initial=0.0)), 4),
        "frames_touched": int(touched.size),
    }


@dataclass
class _Input:
    """One GRID clip before reconstruction."""

    gid: str
    align: Path
    video: Path
    phones: list[Any]  # grid.word_phones, seconds on the audio's timeline


def _scan_grid(grid_dir: Path) -> list[_Input]:
    """Every clip of ``GRID_DIR`` (sorted ids), alignments parsed; nothing reconstructed."""
    from stylespeaker.common.media import VIDEO_SUFFIXES

    if not grid_dir.is_dir():
        raise InputError(grid_dir, "GRID folder not found" if not grid_dir.exists()
                         else "not a folder")
    for sub in ("align", "video"):
        if not (grid_dir / sub).is_dir():
            raise InputError(grid_dir / sub, f"missing: a GRID folder has {sub}/")
    aligns = sorted(p for p in (grid_dir / "align").glob("*.align") if p.is_file())
    if not aligns:
        raise InputError(grid_dir / "align", "no .align files")
    videos = {p.stem: p for p in sorted((grid_dir / "video").iterdir())
              if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file()}
    out = []
    for a in aligns:
        if a.stem not in videos:
            raise InputError(a, f"no video/{a.stem}.* for this alignment")
        try:
            phones = grid.word_phones(grid.read_align(a))
        except KeyError as e:
            raise InputError(a, f"{e.args[0]!r} is not a GRID word") from None
        out.append(_Input(a.stem, a, videos[a.stem], phones))
    return out


def grid_splits(ids: Sequence[str]) -> dict[str, str]:
    """id → split: ``test-a`` = :func:`.grid.validation_ids`, ``val`` = every 10th of the
    rest in sorted order (index 0, 10, …), ``train`` = the others."""
    held = set(grid.validation_ids(ids))
    rest = [i for i in sorted(ids) if i not in held]
    out = {i: "test-a" for i in held}
    out.update({i: "val" if k % 10 == 0 else "train" for k, i in enumerate(rest)})
    return out


def _load_cached(path: Path, fps: float, num_vertices: int) -> Any:
    """A precomputed MeshSequence, checked against the corpus' fps and vertex count."""
    from ...reconstruction.mesh_sequence import MeshSequence

    try:
        seq = MeshSequence.load(path)
    except (OSError, ValueError, KeyError) as e:
        raise InputError(path, f"not a readable MeshSequence ({e})") from None
    if abs(seq.fps - fps) > 1e-6:
        raise InputError(path, f"reconstruction at {seq.fps:g} fps, the corpus is {fps:g}")
    if seq.vertices.shape[1] != num_vertices:
        raise InputError(path, f"reconstruction has {seq.vertices.shape[1]} vertices, the "
                               f"face model {num_vertices}")
    return seq


class _Reconstructor:
    """Cached ``.npz`` when present, otherwise the front end (landmarker opened on demand)."""

    def __init__(self, cache: Path | None, fps: float, device: str, fm: Any,
                 stack: contextlib.ExitStack) -> None:
        self.cache, self.fps, self.device, self.fm, self.stack = cache, fps, device, fm, stack
        self.landmarker: Any = None

    def __call__(self, clip: _Input) -> tuple[Any, dict[str, Any]]:
        """(MeshSequence, metadata fields about where it came from)."""
        npz = self.cache / f"{clip.gid}.npz" if self.cache is not None else None
        if npz is not None and npz.is_file():
            seq = _load_cached(npz, self.fps, self.fm.num_vertices)
            return seq, {"reconstruction": os.fspath(npz)}
        from ...reconstruction.landmarks import FaceLandmarker
        from ...reconstruction.reconstruct import reconstruct_video

        if self.landmarker is None:
            self.landmarker = self.stack.enter_context(FaceLandmarker())
        seq, rep = reconstruct_video(clip.video, fps=self.fps, device=self.device,
                                     landmarker=self.landmarker, face_model=self.fm)
        return seq, {"reconstruction": "front end", "detection_rate": rep["detection_rate"],
                     "reprojection_rmse_px_median": rep["reprojection_rmse_px"]["median"],
                     "warnings": rep["warnings"]}


def _shifted(phones: Sequence[Any], offset: float) -> list[Any]:
    """Phones moved from the audio's timeline onto the motion's (audio starts at frame 0)."""
    from dataclasses import replace

    return [replace(p, start_s=p.start_s - offset, end_s=p.end_s - offset) for p in phones]


def _read_clips(tmp: Path, inputs: list[_Input], subject: str, splits: dict[str, str],
                recon: _Reconstructor, fps: float,
                progress: Progress | None) -> list[tuple[_Clip, list[Any]]]:
    """Reconstruct (or load) every clip and write its aligned wav; (clip, phones) each."""
    out = []
    for j, c in enumerate(inputs):
        seq, source = recon(c)
        audio, offset = aligned_audio(c.video, seq.num_frames, fps)
        sentence = _safe(c.gid, _SAFE_SENTENCE)
        sid = L.sequence_id(subject, sentence)
        L.write_wav(tmp / L.WAV_DIR / f"{sid}.wav", audio)
        valid = seq.valid_mask
        info = {
            "subject": subject, "sentence": sentence, "split": splits[c.gid],
            "source": os.fspath(c.video), "align": os.fspath(c.align),
            "frames": seq.num_frames, "duration_s": round(seq.num_frames / fps, 6),
            "valid_frames": int(valid.sum()),
            "invalid_frames": [int(i) for i in np.flatnonzero(~valid)],
            "audio_offset_s": round(offset, 6), **source,
        }
        out.append((_Clip(sid, seq.vertices, seq.template, info), _shifted(c.phones, offset)))
        report(progress, "clips", j + 1, len(inputs))
    return out


def phones_json(phones: Sequence[Any]) -> dict[str, Any]:
    """``phonemes/<id>.json`` of a GRID clip: its ARPAbet phones on the motion timeline (the
    synthetic corpus's layout with ``"alphabet": "arpabet"``; GRID aligns words, so a word's
    phones share its span equally)."""
    return {"alphabet": "arpabet",
            "phonemes": [{"symbol": p.symbol, "start_s": round(p.start_s, 6),
                          "end_s": round(p.end_s, 6)} for p in phones]}


def _rebase_compensate(tmp: Path, clips: list[tuple[_Clip, list[Any]]], fps: float,
                       cfg: ClosureCompensation | None, field: np.ndarray) -> np.ndarray:
    """Speaker template = median of the clip templates; each clip re-based onto it, then
    compensated against it, and written. Returns the (V, 3) float32 template."""
    speaker_t = np.median(np.stack([c.template for c, _ in clips]), axis=0).astype(np.float32)
    off = ClosureCompensation(enabled=False)
    for c, phones in clips:
        rebased = c.vertices - c.template[None] + speaker_t[None]
        v, comp = compensate_closures(rebased, speaker_t, phones, fps, cfg or off, field)
        L.write_vertices(tmp / L.VERTICES_DIR / f"{c.sid}.npy", v)
        L.write_json(tmp / L.PHONEMES_DIR / f"{c.sid}.json", phones_json(phones))
        c.info["template_offset_mm_rms"] = round(float(
            1000 * np.sqrt(np.mean(np.sum((c.template - speaker_t) ** 2, axis=1)))), 4)
        c.info["compensation"] = comp
        c.vertices = np.empty((0,), np.float32)  # written: free the memory
    return speaker_t


def compensation_summary(infos: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Median min o (mm) and fraction closed (≤ :data:`CLOSED_MM`) before / after over the
    bilabials of ``infos`` (per-clip :func:`compensate_closures` info), and frames touched."""
    before = np.array([m for i in infos for m in i["min_before_mm"]], float)
    after = np.array([m for i in infos for m in i["min_after_mm"]], float)
    nan = float("nan")

    def stat(a: np.ndarray, f: Any) -> float:
        return round(float(f(a)), 4) if a.size else nan

    return {
        "clips": len(infos), "bilabials": int(before.size),
        "median_min_before_mm": stat(before, np.median),
        "median_min_after_mm": stat(after, np.median),
        "closed_before": stat(before, lambda a: np.mean(a <= CLOSED_MM)),
        "closed_after": stat(after, lambda a: np.mean(a <= CLOSED_MM)),
        "frames_touched": int(sum(i["frames_touched"] for i in infos)),
        "frames": int(sum(i.get("frames", 0) for i in infos)),
    }


def corpus_from_grid(grid_dir: str | os.PathLike[str], outdir: str | os.PathLike[str],
                     fps: float = 30.0, *, reconstructions: str | os.PathLike[str] | None = None,
                     compensation: ClosureCompensation | None = DEFAULT_COMPENSATION,
                     force: bool = False, progress: Progress | None = None,
                     device: str = "auto") -> Path:
    """Build a one-speaker corpus from a GRID speaker folder (``corpus grid``).

    Args:
        grid_dir: ``align/<id>.align`` and ``video/<id>.mpg``; the folder name is the subject.
        outdir: output corpus folder (built in a temporary sibling, renamed at the end).
        fps: motion frame rate (frames/s).
        reconstructions: folder of precomputed ``<id>.npz`` MeshSequences at ``fps`` (e.g.
            ``stylespeaker reconstruct`` output); clips without one are reconstructed.
        compensation: bilabial closure compensation; None or ``enabled=False`` → none.
        force: replace an existing ``outdir``.
        progress: ``progress("clips", done, total)`` after each clip.
        device: front-end fit device (``auto``, ``cpu``, ``cuda``).

    Returns:
        ``outdir`` in the corpus layout (``docs/corpus.md``), ``metadata.json`` with
        ``kind: "from-videos"`` and a ``compensation`` block (parameters and summary).

    Raises:
        InputError: a missing folder, ``align/`` or ``video/``; an alignment that does not
            parse or has no video; a cached reconstruction of another fps or vertex count; an
            existing output without ``force``; any clip the front end refuses. Nothing is
            written then.
    """
    gdir = Path(grid_dir)
    inputs = _scan_grid(gdir)
    out = check_output(outdir, force)
    cache = Path(reconstructions) if reconstructions is not None else None
    if cache is not None and not cache.is_dir():
        raise InputError(cache, "reconstructions folder not found")
    subject = _safe(gdir.resolve().name, _SAFE_SUBJECT)
    splits = grid_splits([c.gid for c in inputs])
    fm = load_face_model()
    field = closure_field(fm)
    with atomic_dir(out, force) as tmp, contextlib.ExitStack() as stack:
        for d in (L.WAV_DIR, L.VERTICES_DIR, L.PHONEMES_DIR):
            (tmp / d).mkdir()
        recon = _Reconstructor(cache, fps, device, fm, stack)
        clips = _read_clips(tmp, inputs, subject, splits, recon, fps, progress)
        template = _rebase_compensate(tmp, clips, fps, compensation, field)
        L.write_templates(tmp / L.TEMPLATES, {subject: template})
        L.write_faces(tmp, fm.faces, fm.arrays.template)
        L.write_json(tmp / L.METADATA, _metadata(gdir, fps, fm, subject,
                                                 [c for c, _ in clips], compensation))
    return out


def _metadata(gdir: Path, fps: float, fm: Any, subject: str, clips: list[_Clip],
              cfg: ClosureCompensation | None) -> dict[str, Any]:
    """``metadata.json`` of a GRID corpus (``docs/corpus.md``)."""
    head = metadata_header(GENERATOR, GENERATOR_VERSION, gdir, fps, fm)
    head["files"]["phonemes"] = L.PHONEMES_DIR
    splits: dict[str, list[str]] = {s: [] for s in L.SPLITS}
    for c in clips:
        splits[c.info["split"]].append(c.sid)
    train = [dict(c.info["compensation"], frames=c.info["frames"]) for c in clips
             if c.info["split"] == "train"]
    return {
        **head, "dataset": "GRID",
        "subjects": {"train": [subject], "unseen": []},
        "split_rule": {"test-a": "grid.validation_ids: every 9th id in sorted order "
                       "(the lip-sync benchmark's held-out clips)",
                       "val": "every 10th of the remaining ids in sorted order",
                       "train": "the rest"},
        "template_rule": "element-wise median of the clips' reconstructed templates; clip "
                         "vertices re-based onto it",
        "audio_alignment": "audio starts at the first video frame (ffmpeg first-frame pts of "
                           "video minus audio), length frames / fps; phones shifted alike",
        "compensation": {
            "method": "rig mouthClose field at aligned ARPAbet P B M, held over the phone "
                      "± pad_frames, raised-cosine ramps; against the speaker template",
            "parameters": asdict(cfg) if cfg is not None else {"enabled": False},
            "closed_mm": CLOSED_MM,
            "train_summary": compensation_summary(train),
        },
        "splits": splits,
        "speakers": {subject: {"seen": True, "folder": gdir.name, "clips": len(clips)}},
        "utterances": {c.sid: c.info for c in clips},
    }


__all__ = ["BILABIALS", "CLOSED_MM", "DEFAULT_COMPENSATION", "ClosureCompensation", "closure_field",
           "compensate_closures", "compensation_summary", "corpus_from_grid", "grid_splits",
           "opening_mm", "padded_frames"]
