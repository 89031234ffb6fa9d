"""The progress callbacks long-running API functions take.

- :data:`Progress`: ``progress(stage, done, total)``, called after each unit of work of a
  named stage (e.g. ``("frames", 120, 300)``, ``("windows", 2, 5)``); ``total`` is 0 when
  unknown. Functions with several stages (reconstruct, animate, the demo) take this one.
- :data:`Counter`: ``counter(done, total)`` for a function with a single stage (rendering,
  exports); :func:`stage_counter` turns a :data:`Progress` into one.

The CLI turns either into a rich progress bar; library users may pass any callable or None.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[str, int, int], None]
Counter = Callable[[int, int], None]


def report(progress: Progress | None, stage: str, done: int, total: int) -> None:
    """Call ``progress`` if there is one (saves an ``if`` at every call site)."""
    if progress is not None:
        progress(stage, done, total)


def stage_counter(progress: Progress | None, stage: str) -> Counter | None:
    """A :data:`Counter` that reports ``progress(stage, done, total)`` (None if no progress)."""
    if progress is None:
        return None
    return lambda done, total: progress(stage, done, total)


__all__ = ["Counter", "Progress", "report", "stage_counter"]
