"""Batch commands (``extract-style --batch``, ``animate --batch``): one output per input file
of a folder, per-file failures collected instead of stopping the batch.

    inputs, others = list_inputs("speech/", AUDIO_SUFFIXES, "audio")
    result = run_batch(inputs, Path("out"), "npz", work, BatchResult(skipped=others), force,
                       progress, "files")
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import check_output
from stylespeaker.common.progress import Progress, report


@dataclass
class BatchResult:
    """What a batch command did: every input is in exactly one of the lists.

    Attributes:
        written: outputs written.
        errors: (input, one-line problem) for inputs that failed.
        skipped: files in the folder that are not inputs of this command (by suffix).
        warnings: warnings that apply to the whole batch (e.g. a style's checkpoint sha256).
    """

    written: list[Path] = field(default_factory=list)
    errors: list[tuple[Path, str]] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors


def list_inputs(folder: str | os.PathLike[str], suffixes: Sequence[str],
                what: str) -> tuple[list[Path], list[Path]]:
    """(inputs, other files) of a folder, sorted by name; InputError if none is an input."""
    d = Path(folder)
    if not d.exists():
        raise InputError(d, "folder not found")
    if not d.is_dir():
        raise InputError(d, "not a folder")
    files = sorted(p for p in d.iterdir() if p.is_file() and not p.name.startswith("."))
    ok = {s.lower() for s in suffixes}
    inputs = [p for p in files if p.suffix.lower() in ok]
    if not inputs:
        raise InputError(d, f"no {what} files ({', '.join(sorted(ok))}) in the folder")
    return inputs, [p for p in files if p.suffix.lower() not in ok]


def run_batch(inputs: Sequence[Path], out: Path, suffix: str,
              work: Callable[[Path, Path], Path], result: BatchResult, force: bool,
              progress: Progress | None, stage: str) -> BatchResult:
    """Run ``work(input, out/<stem>.<suffix>)`` for every input of a batch command.

    Per-file failures (InputError) are recorded in ``result.errors`` and the batch goes on;
    two inputs with the same stem, or an existing output without ``force``, are such failures.
    """
    seen: dict[str, Path] = {}
    for i, path in enumerate(inputs):
        target = out / f"{path.stem}.{suffix}"
        try:
            if path.stem in seen:
                raise InputError(path, f"same name as {seen[path.stem].name}: both would write "
                                       f"{target}")
            seen[path.stem] = path
            check_output(target, force)
            result.written.append(work(path, target))
        except InputError as e:
            result.errors.append((path, e.problem if e.path == os.fspath(path) else str(e)))
        report(progress, stage, i + 1, len(inputs))
    return result


__all__ = ["BatchResult", "list_inputs", "run_batch"]
