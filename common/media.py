"""The one table of file suffixes (lower case, with the dot) the toolkit reads by kind."""

from __future__ import annotations

#: containers read as video (OpenCV/ffmpeg)
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mpg", ".mpeg", ".mkv", ".webm")
#: read directly by libsndfile; every other audio suffix is decoded by ffmpeg
SNDFILE_SUFFIXES = frozenset({".wav", ".flac", ".ogg", ".oga", ".aiff", ".aif"})
#: what ``load_audio`` reads (audio files, and the audio track of videos)
AUDIO_SUFFIXES = frozenset(SNDFILE_SUFFIXES | {".mp3", ".m4a", ".aac", ".opus", *VIDEO_SUFFIXES})
#: a MeshSequence file
MESH_SEQUENCE_SUFFIX = ".npz"


def has_suffix(path: object, suffixes: object) -> bool:
    """True if ``path``'s suffix (case-insensitive) is one of ``suffixes``."""
    import os

    return os.path.splitext(os.fspath(path))[1].lower() in suffixes  # type: ignore[arg-type]


__all__ = ["AUDIO_SUFFIXES", "MESH_SEQUENCE_SUFFIX", "SNDFILE_SUFFIXES", "VIDEO_SUFFIXES",
           "has_suffix"]
