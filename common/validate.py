"""Checks of numeric options shared by the API and the CLI (one rule each, one message)."""

from __future__ import annotations

import math
from typing import Any

from stylespeaker.common.errors import InputError

#: the highest frame rate any command accepts (frames/s)
MAX_FPS = 1000.0
#: |α| above this is refused: eq. 2's audio bias is a small correction (paper: α = 0.1)
MAX_ABS_ALPHA = 10.0


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool):
        raise InputError(what, f"must be a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(what, f"must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise InputError(what, f"must be a finite number, got {value!r}")
    return x


def check_fps(fps: Any, what: str = "--fps") -> float:
    """A frame rate in (0, :data:`MAX_FPS`] frames/s, as float.

    Raises:
        InputError: (``what``) not a finite number, or outside (0, 1000].
    """
    x = _number(fps, what)
    if not 0 < x <= MAX_FPS:
        raise InputError(what, f"must be in (0, {MAX_FPS:g}], got {fps!r}")
    return x


def check_alpha(alpha: Any, what: str = "--alpha") -> float:
    """α of eq. 2 (Ŝ_g = S_r + α·S_bias) in [−10, 10], as float.

    Raises:
        InputError: (``what``) not a finite number, or |α| > 10.
    """
    x = _number(alpha, what)
    if abs(x) > MAX_ABS_ALPHA:
        raise InputError(what, f"must be in [-{MAX_ABS_ALPHA:g}, {MAX_ABS_ALPHA:g}], "
                               f"got {alpha!r}")
    return x


def check_window(window_s: Any, overlap_s: Any, what: str = "window") -> tuple[float, float]:
    """Long-audio windowing (seconds): window_s > 0 and 0 ≤ overlap_s < window_s.

    Raises:
        InputError: (``what``) otherwise.
    """
    w, o = _number(window_s, what), _number(overlap_s, what)
    if not (w > 0 and 0 <= o < w):
        raise InputError(what, f"need window_s > 0 and 0 <= overlap_s < window_s, got "
                               f"{window_s}, {overlap_s}")
    return w, o


__all__ = ["MAX_ABS_ALPHA", "MAX_FPS", "check_alpha", "check_fps", "check_window"]
