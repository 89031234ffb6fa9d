"""What every benchmark script shares: paths, the command line, machine facts and the outputs.

The scripts in ``benchmarks/`` each measure one thing; the plumbing around the measurement
lives here, so that a page in ``docs/benchmarks/`` is always written the same way:

- paths: the repository (:data:`ROOT`), the pages (:data:`DOCS`), the real media of
  ``../shared/data`` (:data:`REAL_VIDEO`, :data:`REAL_SPEECH`, :func:`real_clips`);
- the command line: :func:`parser` (``--out``, ``--checkpoint``, ``--threads`` where a script
  has them), :func:`checkpoint_or_default`, :func:`run_name`, :func:`command_line`;
- machine facts and threads: :func:`machine_info`, :func:`machine_torch`, :func:`cpu_name`,
  :func:`load_average`,
  :func:`set_threads`, :func:`thread_env`;
- the outputs: :func:`generated_by` (the first line of every page), :func:`write_text`,
  :func:`write_json`, :func:`write_report`, :func:`page_from_json`, :func:`with_notes`
  (hand-written notes that survive a re-run).

A script runs as ``.venv/bin/python benchmarks/NAME.py`` (``benchmarks/`` is then
``sys.path[0]``); tests load scripts by path, so each script puts its own folder on
``sys.path`` before ``import _bench``. Nothing here imports torch or the package at import
time: scripts that only read JSON stay quick.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import json
import os
import platform
import shlex
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
"""The repository (the checkout this script is in)."""
DOCS = ROOT / "docs" / "benchmarks"
"""Where the benchmark pages (``.md``) and their numbers (``.json``) are committed."""
IMAGES = ROOT / "docs" / "images"
"""Figures of the docs."""
SHARED_DATA = ROOT.parent / "shared" / "data"
"""Read-only media next to the checkout (never copied into the repository)."""
REAL = SHARED_DATA / "real"
REAL_VIDEO = REAL / "video"
"""Real talking-face clips (GRID ``*.mpg``, ``talk_*.mp4``, ...)."""
REAL_SPEECH = REAL / "speech"
"""Real LibriVox recordings (``*.wav``) with their phone alignments (``*.phone.json``)."""
GRID_S1 = SHARED_DATA / "grid_s1"
"""GRID speaker 1 (``video/*.mpg``, alignments): the held-out set of lipsync_check.py."""


# ───────────────────────────────────────── command line ─────────────────────────────────────────


def default_threads() -> int:
    """Torch threads when none are asked for: two at most (the machines are shared)."""
    return min(2, os.cpu_count() or 1)


def parser(doc: str | None, *, out: str | Path | None = None, checkpoint: bool = False,
           threads: bool = False, work: bool = False,
           from_json: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of a benchmark script, with the options most scripts share.

    Args:
        doc: the script's ``__doc__``; its first line is the description.
        out: the default of ``--out`` (the output folder, a Path); None = no ``--out``.
        checkpoint: add ``--checkpoint`` (default None: read it through
            :func:`checkpoint_or_default`).
        threads: add ``--threads`` (torch threads, default :func:`default_threads`).
        work: add ``--work`` (required: a folder the rendered clips are cached in).
        from_json: add ``--from-json FILE``, which only rewrites this page (a file name in
            ``--out``) from the JSON of an earlier run (see :func:`page_from_json`).
    """
    ap = argparse.ArgumentParser(description=(doc or "").strip().split("\n")[0])
    if work:
        ap.add_argument("--work", type=Path, required=True,
                        help="working folder (rendered clips are cached there)")
    if checkpoint:
        ap.add_argument("--checkpoint", default=None,
                        help="checkpoint directory (default: the one shipped in the package)")
    if threads:
        ap.add_argument("--threads", type=int, default=default_threads(),
                        help="torch threads (default: %(default)s)")
    if out is not None:
        ap.add_argument("--out", type=Path, default=Path(out),
                        help="output folder (default: %(default)s)")
    if from_json is not None:
        ap.add_argument("--from-json", default=None, metavar="FILE",
                        help=f"only rewrite {from_json} from the .json of a run")
    return ap


def checkpoint_or_default(path: str | os.PathLike[str] | None) -> str:
    """``path``, or the checkpoint shipped in the package when it is None.

    Raises:
        InputError: no path given and no default checkpoint is shipped.
    """
    if path:
        return os.fspath(path)
    from stylespeaker.model.checkpoint import default_checkpoint

    return str(default_checkpoint())


def run_name(name: str | None, checkpoint: str | os.PathLike[str]) -> str:
    """``name``, else the training run a checkpoint belongs to (``runs/NAME/best`` → NAME):
    the stem of a results page."""
    return name or Path(checkpoint).resolve().parent.name


def command_line(script: str, argv: Sequence[str]) -> str:
    """How the script was called, as a page records it: ``python benchmarks/NAME.py ARGS``."""
    return shlex.join(["python", f"benchmarks/{Path(script).name}", *argv])


def real_clips() -> list[Path]:
    """The real talking-face clips of :data:`REAL_VIDEO`, sorted by name.

    Raises:
        SystemExit: there are none (the folder is missing or holds no video).
    """
    from stylespeaker.common.media import VIDEO_SUFFIXES, has_suffix

    clips = sorted(p for p in REAL_VIDEO.iterdir() if has_suffix(p, VIDEO_SUFFIXES)) \
        if REAL_VIDEO.is_dir() else []
    if not clips:
        raise SystemExit(f"error: {REAL_VIDEO}: no clips found")
    return clips


# ────────────────────────────────────── machine and threads ──────────────────────────────────────


def today() -> str:
    """The date, ``YYYY-MM-DD``."""
    return dt.date.today().isoformat()


def timestamp() -> str:
    """The local date and time to the minute, ``YYYY-MM-DD HH:MM``."""
    return time.strftime("%Y-%m-%d %H:%M")


def cpu_name() -> str:
    """The CPU model (``/proc/cpuinfo``; else what ``platform`` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_cores() -> str:
    """``"x86_64, 2 cores"``: the architecture and the CPU count."""
    return f"{platform.machine()}, {os.cpu_count()} cores"


def machine_torch() -> str:
    """``"x86_64, torch 2.13.0+cpu"``: the architecture and the torch version."""
    return f"{platform.machine()}, torch {_torch().__version__}"


def load_average() -> tuple[float, float, float]:
    """The 1, 5 and 15 minute load averages (NaN where the system has none): on a shared
    machine they say how disturbed the timings were."""
    if not hasattr(os, "getloadavg"):
        return (float("nan"),) * 3
    return os.getloadavg()


def _torch() -> Any:
    import torch

    return torch


def _numpy_version() -> str:
    import numpy as np

    return np.__version__


_FACTS: dict[str, Callable[[], Any]] = {
    "date": today,
    "machine": machine_cores,
    "cpu": cpu_name,
    "cpu_count": os.cpu_count,
    "platform": platform.platform,
    "python": platform.python_version,
    "numpy": _numpy_version,
    "torch": lambda: _torch().__version__,
    "torch_threads": lambda: _torch().get_num_threads(),
}
"""The machine facts a page may record, by the key it records them under."""


def machine_info(*keys: str) -> dict[str, Any]:
    """The facts named by ``keys`` (in that order), e.g. ``machine_info("date", "machine",
    "torch")`` → ``{"date": "2026-12-12", "machine": "x86_64, 2 cores", "torch": "2.13.0"}``.

    Keys: date, machine, cpu, cpu_count, platform, python, numpy, torch, torch_threads.
    """
    return {k: _FACTS[k]() for k in keys}


def set_threads(n: int | None = None) -> int:
    """Set torch's intra-op threads: ``n``, else ``$OMP_NUM_THREADS``, else
    :func:`default_threads`. Returns the number set."""
    n = n or int(os.environ.get("OMP_NUM_THREADS") or 0) or default_threads()
    _torch().set_num_threads(n)
    return n


def thread_env(n: int) -> dict[str, str]:
    """This process's environment with OpenMP / MKL limited to ``n`` threads (for children,
    so that parallel jobs do not oversubscribe the cores)."""
    return {**os.environ, "OMP_NUM_THREADS": str(n), "MKL_NUM_THREADS": str(n)}


# ──────────────────────────────────────────── outputs ────────────────────────────────────────────


def generated_by(command: str, date: str | None = None, machine: str | None = None) -> str:
    """The opening of a page: ``Generated by `command` on DATE (MACHINE)`` (each part only
    when given); the caller goes on with ``;`` or ``.``."""
    line = f"Generated by `{command}`"
    if date is not None:
        line += f" on {date}"
    if machine is not None:
        line += f" ({machine})"
    return line


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path``, making its folder first."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text, encoding="utf-8")
    return p


def write_json(path: str | os.PathLike[str], data: Any, *, indent: int = 2,
               newline: bool = True) -> Path:
    """Write ``data`` as JSON (``indent``; a final newline unless ``newline`` is False: each
    script keeps the layout its committed files have)."""
    return write_text(path, json.dumps(data, indent=indent) + ("\n" if newline else ""))


def write_report(out: str | os.PathLike[str], stem: str, markdown: str, data: Any, *,
                 indent: int = 2, newline: bool = True) -> None:
    """``out/stem.json`` (see :func:`write_json`) and ``out/stem.md``."""
    write_json(Path(out) / f"{stem}.json", data, indent=indent, newline=newline)
    write_text(Path(out) / f"{stem}.md", markdown)


def page_from_json(path: str | os.PathLike[str], page: str | os.PathLike[str],
                   render: Callable[[Any], str]) -> None:
    """Rewrite ``page`` as ``render(data)`` of the JSON a run wrote (``--from-json``): the
    text of a page changes without measuring again."""
    write_text(page, render(json.loads(Path(path).read_text(encoding="utf-8"))))


def with_notes(text: str, path: str | os.PathLike[str], marker: str, *, new: str = "") -> str:
    """``text + marker`` followed by what stands below ``marker`` in the existing ``path``
    (``new`` when the file or the marker is missing): hand-written discussion below the
    marker survives a re-run."""
    p = Path(path)
    old = p.read_text(encoding="utf-8") if p.is_file() else ""
    return text + marker + (old.split(marker, 1)[1] if marker in old else new)


RECON_CACHE_ENV = "STYLESPEAKER_RECON_CACHE"
"""Environment variable: a folder where :func:`reconstruct` keeps front-end reconstructions
(unset = no cache). For re-running the real-media benchmarks on several checkpoints."""


@functools.lru_cache(maxsize=1)
def _frontend_digest() -> str:
    """sha256 of the front end's source files (a changed front end invalidates the cache),
    read once per process."""
    import hashlib

    h = hashlib.sha256()
    for src in sorted((ROOT / "reconstruction").glob("*.py")):
        h.update(src.read_bytes())
    return h.hexdigest()


def reconstruct(video: str | os.PathLike[str], fps: float) -> Any:
    """``reconstruct_video(video, fps, device="cpu")``'s MeshSequence, from the cache folder
    named by ``$STYLESPEAKER_RECON_CACHE`` when it holds this file's reconstruction (key: the
    video's sha256, fps and the front end's source files), else computed (and stored there)."""
    import hashlib

    from stylespeaker.reconstruction.mesh_sequence import MeshSequence
    from stylespeaker.reconstruction.reconstruct import reconstruct_video

    folder = os.environ.get(RECON_CACHE_ENV)
    if not folder:
        return reconstruct_video(video, fps=fps, device="cpu")[0]
    h = hashlib.sha256(Path(video).read_bytes())
    h.update(f"|{_frontend_digest()}|{float(fps)!r}".encode())
    path = Path(folder) / f"{Path(video).stem}-{h.hexdigest()[:16]}.npz"
    if path.is_file():
        return MeshSequence.load(path)
    seq = reconstruct_video(video, fps=fps, device="cpu")[0]
    path.parent.mkdir(parents=True, exist_ok=True)
    seq.save(path, force=True)
    return seq
