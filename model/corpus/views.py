"""Front-end views of a corpus: ``stylespeaker corpus views DATA_DIR``.

At inference the style reference of an unseen speaker is the front end's reconstruction of a
video (``reconstruct_video``), not clean motion. The reconstruction changes the motion (head
pose removed with a small error, MediaPipe's lip noise and bias, the neutral-face split), and
that moves the extracted style a long way (``benchmarks/style_domain_gap.py``). A *view* is
one corpus sequence seen through the front end: its vertices rendered as a talking-face video
(:func:`~.synthetic_video.render_motion`: head turns to ±30°, a talking-head light, painted
lips; seeded per sequence) and reconstructed at the corpus frame rate. Training with
``TrainConfig.reference_views`` then draws some style references from the views, so the style
extractor learns to read the speaker's style from front-end output too.

Layout (inside the corpus folder)::

    reference_views/<sequence id>.npy   float32 (T', V, 3): reconstructed vertices − the
                                        reconstruction's template, valid frames only, at the
                                        corpus fps (canonical head frame; the front end's
                                        metric scale)
    reference_views/views.json          format, version, tool version, settings, and the
                                        frame count of every view

Views are read with ``allow_pickle=False``; a view that does not match the corpus (vertex
count, units) is refused with a one-line error when training opens it.
"""

from __future__ import annotations

import json
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir
from stylespeaker.common.progress import Progress

VIEWS_DIR = "reference_views"
VIEWS_META = "views.json"
FORMAT = "stylespeaker-reference-views"
VERSION = 1

_WORKER: dict[str, Any] = {}


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _one_view(args: tuple[str, np.ndarray, float, int, tuple[int, int], int]) -> int:
    """Render + reconstruct one sequence; writes ``out`` and returns its frame count."""
    out, vertices, fps, seed, size, supersample = args
    from ...reconstruction.landmarks import FaceLandmarker
    from ...reconstruction.reconstruct import reconstruct_video
    from .synthetic_video import render_motion

    if "lmk" not in _WORKER:
        _WORKER["lmk"] = FaceLandmarker()
    with tempfile.TemporaryDirectory() as tmp:
        video, _ = render_motion(Path(tmp) / "view.mp4", vertices, seed, fps=fps, size=size,
                                 force=True, supersample=supersample)
        seq, _ = reconstruct_video(video, fps=fps, device="cpu", landmarker=_WORKER["lmk"])
    motion = seq.motion
    if seq.valid is not None:
        motion = motion[seq.valid]
    np.save(out, np.ascontiguousarray(motion, dtype=np.float32), allow_pickle=False)
    return int(motion.shape[0])


def build_reference_views(data_dir: str | os.PathLike[str], *, per_speaker: int = 10,
                          split: str = "train", seed: int = 0, workers: int = 1,
                          size: tuple[int, int] = (360, 288), supersample: int = 1,
                          force: bool = False, progress: Progress | None = None) -> Path:
    """Write ``DATA_DIR/reference_views/`` for the first ``per_speaker`` sequences (by id) of
    every speaker of ``split``; returns the folder.

    Args:
        data_dir: a corpus folder (any layout :func:`~stylespeaker.model.datasets.open_dataset`
            reads; the face model's topology and metres are required, since the views are
            rendered with the face model).
        per_speaker: sequences per speaker (0 = all).
        seed: base seed of the per-sequence scenes (head motion, light, background).
        workers: processes (each renders and runs MediaPipe; one torch thread each).
        size: video size (width, height) in pixels.
        supersample: the renderer's anti-aliasing factor. 1 (default) is ~4x faster than the
            closed-loop benchmark's 2 (about 2.5 s vs 9 s per 3-s sentence on one core);
            MediaPipe resamples the face to 192 x 192 anyway.
        force: replace an existing views folder.

    Raises:
        InputError: unreadable corpus, a corpus not in the face model's topology or metres,
            an existing views folder without ``force``.
    """
    from ...reconstruction.face_model import load_face_model
    from ...reconstruction.reconstruct import tool_version
    from ..datasets import open_dataset

    root = Path(data_dir)
    index = open_dataset(root)
    fm = load_face_model()
    if index.num_vertices != fm.num_vertices or index.units != "m":
        raise InputError(root, f"views need the face model's {fm.num_vertices} vertices in "
                               f"metres (this corpus: {index.num_vertices}, {index.units})")
    by_speaker: dict[str, list[Any]] = {}
    for s in sorted(index.split(split), key=lambda s: s.id):
        by_speaker.setdefault(s.subject, []).append(s)
    chosen = [s for seqs in by_speaker.values()
              for s in (seqs if per_speaker <= 0 else seqs[:per_speaker])]
    if not chosen:
        raise InputError(root, f"no {split!r} sequences to make views of")
    fps = float(index.fps)
    out = root / VIEWS_DIR
    with atomic_dir(out, force) as tmp:
        ids = [s.id for s in chosen]
        jobs = ((str(tmp / f"{s.id}.npy"), index.load(s).vertices.astype(np.float32), fps,
                 seed * 1_000_003 + k, tuple(size), int(supersample))
                for k, s in enumerate(chosen))
        frames: dict[str, int] = {}
        ex = ProcessPoolExecutor(max_workers=workers, initializer=_init_worker,
                                 initargs=(1,)) if workers > 1 else None
        try:
            counts = ex.map(_one_view, jobs) if ex is not None else map(_one_view, jobs)
            for i, (sid, n) in enumerate(zip(ids, counts, strict=True)):
                frames[sid] = n
                if progress is not None:
                    progress("views", i + 1, len(ids))
        finally:
            if ex is not None:
                ex.shutdown()
        meta = {"format": FORMAT, "version": VERSION, "tool_version": tool_version(),
                "split": split, "per_speaker": per_speaker, "seed": seed,
                "size": list(size), "supersample": int(supersample), "fps": fps,
                "face_model": fm.model_id,
                "scene": "render_motion defaults: ±30° yaw, talking-head light, painted lips",
                "frames": frames}
        (tmp / VIEWS_META).write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    return out


def load_view_index(path: str | os.PathLike[str]) -> dict[str, Path]:
    """Sequence id → view file of a views folder (checked against its ``views.json``)."""
    folder = Path(path)
    meta_path = folder / VIEWS_META
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(meta_path, "not found (build views with `stylespeaker corpus "
                                    "views`)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(meta_path, f"not valid JSON ({' '.join(str(e).split())})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT \
            or not isinstance(meta.get("frames"), dict):
        raise InputError(meta_path, f"not a {FORMAT} file")
    out = {}
    for sid in meta["frames"]:
        f = folder / f"{sid}.npy"
        if not f.is_file():
            raise InputError(meta_path, f"lists {sid!r} but {f.name} is missing")
        out[str(sid)] = f
    return out


def load_view(path: Path, num_vertices: int) -> np.ndarray:
    """One view (T, V, 3) float32; a wrong shape or dtype is a one-line InputError."""
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable .npy view ({' '.join(str(e).split())})") \
            from None
    if a.ndim != 3 or a.shape[1:] != (num_vertices, 3) or a.shape[0] < 1 \
            or not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all():
        raise InputError(path, f"expected a finite float (T, {num_vertices}, 3) array, got "
                               f"{a.dtype} {a.shape}")
    return a.astype(np.float32, copy=False)
