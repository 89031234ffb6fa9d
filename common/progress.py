"""The progress callback every long-running API function takes.

``progress(stage, done, total)`` is called after each unit of work of a named stage (e.g.
``("frames", 120, 300)``, ``("windows", 2, 5)``); ``total`` is 0 when unknown. The CLI turns
it into a rich progress bar; library users may pass any callable or None.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[str, int, int], None]


def report(progress: Progress | None, stage: str, done: int, total: int) -> None:
    """Call ``progress`` if there is one (saves an ``if`` at every call site)."""
    if progress is not None:
        progress(stage, done, total)


__all__ = ["Progress", "report"]
