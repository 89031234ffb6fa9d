"""Atomic output: nothing half-written ever appears under the final name.

Writers produce a temporary sibling (same directory, so :func:`os.replace` is atomic on POSIX)
and rename it into place only once it is complete. Existing outputs are refused unless
``force=True``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from stylespeaker.common.errors import InputError


def _umask_mode(directory: bool) -> int:
    """Permissions a plain open()/mkdir() would give (mkstemp/mkdtemp use 0600/0700)."""
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def check_output(path: str | os.PathLike[str], force: bool = False) -> Path:
    """Validate an output path before any work is done.

    Raises:
        InputError: the output exists and ``force`` is False, or its folder cannot be written.
    """
    p = Path(path)
    if p.exists() and not force:
        raise InputError(p, "output exists (use --force to overwrite)")
    parent = p.parent if str(p.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise InputError(p, f"parent {parent} is not a folder")
    if parent.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(p, "output folder is not writable")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], force: bool = False) -> Iterator[Path]:
    """Yield a temporary file path; on success it replaces ``path``, on error it is removed.

    The temporary name keeps the final suffix so that suffix-sniffing writers (numpy, ffmpeg,
    trimesh) behave as for the final file.
    """
    final = check_output(path, force)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".part{final.suffix}",
                                   dir=final.parent)
    except OSError as e:
        raise InputError(final, f"cannot write: {e.strerror or e}") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if final.is_dir():
            shutil.rmtree(final)
        os.chmod(tmp_path, _umask_mode(False))
        os.replace(tmp_path, final)
    except OSError as e:
        tmp_path.unlink(missing_ok=True)
        raise InputError(final, f"cannot write: {e.strerror or e}") from None
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], force: bool = False) -> Iterator[Path]:
    """Like :func:`atomic_path` for an output folder (e.g. OBJ frames, a corpus)."""
    final = check_output(path, force)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp_path = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".part",
                                         dir=final.parent))
    except OSError as e:
        raise InputError(final, f"cannot write: {e.strerror or e}") from None
    try:
        yield tmp_path
        os.chmod(tmp_path, _umask_mode(True))
        if final.exists():
            if final.is_dir():
                shutil.rmtree(final)
            else:
                final.unlink()
        os.replace(tmp_path, final)
    except OSError as e:
        shutil.rmtree(tmp_path, ignore_errors=True)
        raise InputError(final, f"cannot write: {e.strerror or e}") from None
    except BaseException:
        shutil.rmtree(tmp_path, ignore_errors=True)
        raise


def read_json(path: str | os.PathLike[str], what: str = "file") -> object:
    """Parse a JSON file; every failure is one InputError line naming the file.

    Args:
        what: how to call the file in "not found" messages (e.g. "metadata.json").
    """
    import json

    p = Path(path)
    if not p.exists():
        raise InputError(p, f"{what} not found")
    if not p.is_file():
        raise InputError(p, f"{what} is not a file")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(p, "not valid JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as e:
        raise InputError(p, f"not valid JSON (line {e.lineno}: {e.msg})") from None
    except OSError as e:
        raise InputError(p, f"cannot read: {e.strerror or e}") from None
