"""stylespeaker.common: the one device resolver, the shared validators, suffixes, progress."""

from __future__ import annotations

import math

import pytest
import torch

from stylespeaker.common.device import resolve_device
from stylespeaker.common.errors import InputError
from stylespeaker.common.media import (
    AUDIO_SUFFIXES,
    SNDFILE_SUFFIXES,
    VIDEO_SUFFIXES,
    has_suffix,
)
from stylespeaker.common.progress import report
from stylespeaker.common.validate import check_alpha, check_fps, check_window


def test_resolve_device_names() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    dev = torch.device("cpu")
    assert resolve_device(dev) is dev                          # a torch.device passes through
    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto") == torch.device(want)
    assert resolve_device() == torch.device(want)


@pytest.mark.parametrize("bad", ["tpu9", "gpu", "cuda:x", "cuda:", ""])
def test_resolve_device_unknown(bad: str) -> None:
    with pytest.raises(InputError, match="unknown device") as e:
        resolve_device(bad)
    assert e.value.path == "--device"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message without CUDA")
@pytest.mark.parametrize("name", ["cuda", "cuda:0", "CUDA:1"])
def test_resolve_device_cuda_absent(name: str) -> None:
    with pytest.raises(InputError, match="CUDA is not available"):
        resolve_device(name)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_resolve_device_cuda_index() -> None:
    assert resolve_device("cuda:0") == torch.device("cuda:0")
    with pytest.raises(InputError, match="CUDA device"):
        resolve_device(f"cuda:{torch.cuda.device_count()}")


@pytest.mark.parametrize("good", [1e-3, 25, 30.0, "29.97", 1000])
def test_check_fps_accepts(good) -> None:
    assert check_fps(good) == pytest.approx(float(good))
    assert isinstance(check_fps(good), float)


@pytest.mark.parametrize("bad", [0, -1, 1000.001, math.nan, math.inf, True, "fast", None])
def test_check_fps_refuses(bad) -> None:
    with pytest.raises(InputError) as e:
        check_fps(bad)
    assert e.value.path == "--fps"
    with pytest.raises(InputError, match="^fps: "):
        check_fps(bad, what="fps")


def test_check_alpha() -> None:
    assert check_alpha(0) == 0.0 and check_alpha(-10) == -10.0 and check_alpha("0.3") == 0.3
    for bad in (10.5, -11, math.nan, math.inf, False, "x"):
        with pytest.raises(InputError, match="^--alpha: "):
            check_alpha(bad)


def test_check_window() -> None:
    assert check_window(20, 2) == (20.0, 2.0)
    assert check_window(1.0, 0) == (1.0, 0.0)
    for w, o in ((0, 0), (-1, 0), (2, 2), (2, -0.1), (math.nan, 0), (5, math.inf)):
        with pytest.raises(InputError, match="window"):
            check_window(w, o)


def test_media_suffixes() -> None:
    for table in (VIDEO_SUFFIXES, AUDIO_SUFFIXES, SNDFILE_SUFFIXES):
        assert all(s.startswith(".") and s == s.lower() for s in table)
    assert set(VIDEO_SUFFIXES) <= AUDIO_SUFFIXES      # a video's audio track is audio
    assert SNDFILE_SUFFIXES <= AUDIO_SUFFIXES
    assert ".wav" in SNDFILE_SUFFIXES and ".mp3" not in SNDFILE_SUFFIXES
    assert has_suffix("a/B.MP4", VIDEO_SUFFIXES) and not has_suffix("a/b.npz", VIDEO_SUFFIXES)
    assert not has_suffix("mp4", VIDEO_SUFFIXES)    # a bare name has no suffix


def test_report() -> None:
    got: list[tuple[str, int, int]] = []
    report(lambda *a: got.append(a), "frames", 3, 10)
    report(None, "frames", 4, 10)                    # no callback: nothing happens
    assert got == [("frames", 3, 10)]
