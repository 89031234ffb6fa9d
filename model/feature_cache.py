"""Per-utterance cache of an audio encoder's frozen stage, for training.

A pretrained encoder (``audio.kind = "whisper"``) is frozen, so its output for a training
utterance never changes during a run: computing it once per utterance instead of once per
batch makes an epoch as cheap as with the mel encoder. :class:`FrozenFeatureCache` keeps, per
utterance, the frozen features of the *whole* utterance at the motion frame rate,
(T, ``encoder.frozen_dim``) float32, in memory and as ``.npy`` files in a folder; training
crops them at the same motion frames as the motion (``model/train.py``). Because the adapter
runs at the motion rate (``WhisperAudioEncoder.adapt``), the crop of the cached features is
exactly what the network would compute from the whole utterance.

File name: sha256 of the utterance's samples (float32), the frame count, the fps and the
encoder's identity (:func:`encoder_key`), so a changed wav, frame rate or encoder model never
reuses a stale file. Files are written atomically and loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch

from stylespeaker.common.fileio import atomic_path

from .audio import AudioEncoder

CACHE_VERSION = 1
"""Bumped when the cached computation changes (part of every key)."""


def encoder_key(encoder: AudioEncoder) -> str:
    """What identifies the frozen stage's output: its class and, for Whisper, the model
    file's sha256."""
    parts = [type(encoder).__name__, str(CACHE_VERSION)]
    if type(encoder).__name__ == "WhisperAudioEncoder":
        from .whisper import MODEL_SHA256

        parts.append(MODEL_SHA256)
    return ":".join(parts)


class FrozenFeatureCache:
    """Frozen audio features of whole utterances at ``fps``, memoised and stored on disk.

    Args:
        encoder: an :class:`~.audio.AudioEncoder` with ``frozen_dim`` set.
        fps: motion frames per second.
        folder: where the ``.npy`` files go (created); None = memory only.
    """

    def __init__(self, encoder: AudioEncoder, fps: float,
                 folder: str | os.PathLike[str] | None) -> None:
        if encoder.frozen_dim is None:
            raise ValueError(f"{type(encoder).__name__} has no frozen stage to cache")
        self.encoder, self.fps = encoder, float(fps)
        self.folder = None if folder is None else Path(folder)
        self._key = encoder_key(encoder)
        self._memory: dict[str, np.ndarray] = {}
        self.computed = 0
        """Utterances encoded by this cache (the others came from memory or disk)."""

    def _name(self, audio: np.ndarray, frames: int) -> str:
        h = hashlib.sha256(np.ascontiguousarray(audio, dtype=np.float32).tobytes())
        h.update(f"|{frames}|{self.fps!r}|{self._key}".encode())
        return h.hexdigest()

    def get(self, audio: np.ndarray, frames: int) -> np.ndarray:
        """(N,) float32 waveform at 16 kHz of a whole utterance with ``frames`` motion frames
        → (frames, frozen_dim) float32 features at ``fps`` (read-only array)."""
        name = self._name(audio, frames)
        hit = self._memory.get(name)
        if hit is not None:
            return hit
        path = None if self.folder is None else self.folder / f"{name}.npy"
        feats = self._load(path, frames)
        if feats is None:
            feats = self._compute(audio, frames)
            if path is not None:
                self.folder.mkdir(parents=True, exist_ok=True)
                with atomic_path(path, True) as tmp, open(tmp, "wb") as fh:
                    np.save(fh, feats, allow_pickle=False)
        feats.setflags(write=False)
        self._memory[name] = feats
        return feats

    def _load(self, path: Path | None, frames: int) -> np.ndarray | None:
        """A stored file, or None when absent or not the expected shape (then recomputed)."""
        if path is None or not path.is_file():
            return None
        try:
            feats = np.load(path, allow_pickle=False)
        except (OSError, ValueError):
            return None
        ok = feats.dtype == np.float32 and feats.shape == (frames, self.encoder.frozen_dim)
        return feats if ok else None

    @torch.no_grad()
    def _compute(self, audio: np.ndarray, frames: int) -> np.ndarray:
        self.computed += 1
        x = torch.from_numpy(np.ascontiguousarray(audio, dtype=np.float32))[None]
        n = torch.tensor([max(int(x.shape[1]), 1)])
        if x.shape[1] == 0:
            x = torch.zeros(1, 1)
        out = self.encoder.frozen(x, n, self.fps, frames)
        return np.ascontiguousarray(out[0].cpu().numpy(), dtype=np.float32)


__all__ = ["CACHE_VERSION", "FrozenFeatureCache", "encoder_key"]
