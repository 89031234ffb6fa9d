"""Bilabial closure: a detector on the frozen audio features, and lips closed where it fires.

A network trained with a mean-squared error predicts, at a /p b m/, the *average* of the
openings it has seen for audio like this; when the exact timing or the identity of a bilabial
is uncertain (real voices), that average is a half-open mouth: the trained models leave the
lips 1–2 mm apart at most real bilabials (docs/benchmarks/lipsync.md). Whether a frame is a
bilabial, though, is a classification, and a classifier's decision stays sharp under the
same uncertainty. So:

1. :class:`ClosureDetector`: per motion frame, P(the frame lies in a /p b m/), from the audio
   encoder's frozen features (Whisper; ``audio.kind = "whisper"``) — LayerNorm → 3 convs
   over time (``closure.kernel`` frames, dilations 1, 2, 1) → one logit. Trained by
   :func:`train_closure` with a weighted binary cross-entropy on the phone timings of the
   corpora (``phonemes/<id>.json``: espeak ``p b m`` of the synthetic corpus, ARPAbet
   ``P B M`` of ``corpus grid``), the rest of the network frozen.
2. :func:`close_lips`: on each run of frames above ``closure.threshold``, the inner-lip
   opening is brought to ``closure.target_mm`` with the face model's lip-closing field, held
   over the run ± 1 frame and eased by a raised cosine over ``closure.ramp_s`` — exactly the
   operation ``corpus grid`` applies to its pseudo ground truth at aligned bilabials
   (:func:`~.corpus.grid_corpus.compensate_closures`). Frames away from a detection keep the
   network's motion bit for bit.

``InferenceModel.generate_motion`` applies it when the checkpoint has a detector
(``closure.enabled``), so ``animate``, ``evaluate`` and the benchmarks all see it.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from stylespeaker.common.errors import InputError

from .config import ClosureConfig, ModelConfig
from .corpus import layout as L
from .network import StyleSpeaker

BILABIALS = frozenset({"p", "b", "m", "P", "B", "M"})
"""Bilabial symbols: espeak (the synthetic corpus) and ARPAbet (GRID)."""


class ClosureDetector(nn.Module):
    """(B, T, F) frozen audio features at the motion rate → (B, T) bilabial logits."""

    def __init__(self, in_dim: int, cfg: ClosureConfig) -> None:
        super().__init__()
        h, k = cfg.hidden, cfg.kernel
        self.norm = nn.LayerNorm(in_dim)
        self.convs = nn.ModuleList([
            nn.Conv1d(in_dim, h, k, padding=k // 2),
            nn.Conv1d(h, h, k, padding=k - 1, dilation=2),
            nn.Conv1d(h, h, k, padding=k // 2)])
        self.out = nn.Conv1d(h, 1, 1)

    def forward(self, frozen: Tensor) -> Tensor:
        x = self.norm(frozen.to(self.out.weight.dtype)).transpose(1, 2)   # (B, F, T)
        for conv in self.convs:
            x = nn.functional.gelu(conv(x))
        return self.out(x)[:, 0]


def frame_labels(phonemes: Sequence[dict[str, Any]], frames: int, fps: float) -> np.ndarray:
    """(frames,) float32: 1 where frame t (at t / fps s) lies in a bilabial's [start, end);
    a bilabial too short to hold a frame marks its nearest frame."""
    y = np.zeros(frames, np.float32)
    for p in phonemes:
        if str(p.get("symbol", "")).rstrip("012") not in BILABIALS:
            continue
        a, b = float(p["start_s"]), float(p["end_s"])
        lo, hi = max(math.ceil(a * fps - 1e-9), 0), min(math.ceil(b * fps - 1e-9), frames)
        if hi > lo:
            y[lo:hi] = 1.0
        elif frames:
            y[int(np.clip(round(0.5 * (a + b) * fps), 0, frames - 1))] = 1.0
    return y


@dataclass
class _Span:
    """A detected bilabial as :func:`~.corpus.grid_corpus.compensate_closures` takes it."""

    symbol: str
    start_s: float
    end_s: float


def detected_spans(prob: np.ndarray, threshold: float, fps: float) -> list[_Span]:
    """Runs of frames with ``prob > threshold`` as spans [first / fps, (last + 1) / fps)."""
    on = np.concatenate([[False], prob > threshold, [False]])
    edges = np.flatnonzero(on[1:] != on[:-1])
    return [_Span("P", a / fps, b / fps) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def close_lips(motion: np.ndarray, prob: np.ndarray, fps: float, cfg: ClosureConfig,
               field: np.ndarray) -> np.ndarray:
    """Motion (T, V, 3) with the lips closed to ``cfg.target_mm`` on each detected run.

    Args:
        motion: (T, V, 3) float32, vertices − template, metres (the default face model).
        prob: (T,) bilabial probability per frame. fps: motion frames per second.
        field: (V, 3) displacement that lowers the inner-lip opening by 1 mm
            (:func:`~.corpus.grid_corpus.closure_field`).
    """
    from .corpus.grid_corpus import ClosureCompensation, compensate_closures

    spans = detected_spans(prob, cfg.threshold, fps)
    if not spans:
        return motion
    comp = ClosureCompensation(target_mm=cfg.target_mm, ramp_s=cfg.ramp_s)
    zero = np.zeros(motion.shape[1:], np.float32)
    out, _ = compensate_closures(motion, zero, spans, fps, comp, field)
    return out


# ─────────────────────────────────────── training ───────────────────────────────────────


@dataclass
class ClosureTrainConfig:
    """:func:`train_closure`: epochs over the sequences, Adam lr, sequences per step, seed."""

    epochs: int = 8
    lr: float = 1e-3
    batch_size: int = 16
    seed: int = 0


def _phonemes(path: Path) -> list[dict[str, Any]]:
    try:
        return list(json.loads(path.read_text(encoding="utf-8"))["phonemes"])
    except FileNotFoundError:
        raise InputError(path, "no phone timings for this sequence (the closure detector "
                               "trains on corpora with phonemes/: corpus synth, corpus grid)"
                         ) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(path, f"unreadable phone timings ({e})") from None


def _examples(index: Any, seqs: Sequence[Any], cache: Any, fps: float
              ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(frozen features (T, F), labels (T,)) of each sequence."""
    out = []
    for s in seqs:
        smp = index.load(s)
        T = smp.vertices.shape[0]
        # the sequence's own corpus (several may be concatenated): <root>/vertices_npy/<id>.npy
        root = Path(s.vertices).parent.parent
        ph = _phonemes(root / L.PHONEMES_DIR / f"{s.id}.json")
        out.append((cache.get(smp.audio, T), frame_labels(ph, T, fps)))
    return out


def _batches(data: list[tuple[np.ndarray, np.ndarray]], order: np.ndarray, size: int,
             device: torch.device) -> list[tuple[Tensor, Tensor, Tensor]]:
    """Padded (features (B, T, F), labels (B, T), mask (B, T)) batches in ``order``."""
    out = []
    for i in range(0, len(order), size):
        chunk = [data[j] for j in order[i:i + size]]
        T = max(len(y) for _, y in chunk)
        x = np.zeros((len(chunk), T, chunk[0][0].shape[1]), np.float32)
        y = np.zeros((len(chunk), T), np.float32)
        m = np.zeros((len(chunk), T), np.float32)
        for b, (f, lab) in enumerate(chunk):
            x[b, :len(lab)], y[b, :len(lab)], m[b, :len(lab)] = f, lab, 1.0
        out.append(tuple(torch.from_numpy(a).to(device) for a in (x, y, m)))
    return out


def detection_scores(prob: Sequence[np.ndarray], labels: Sequence[np.ndarray],
                     threshold: float) -> dict[str, float]:
    """Frame precision / recall / F1 and the share of bilabials (label runs) with at least
    one detected frame."""
    p = np.concatenate([x > threshold for x in prob])
    y = np.concatenate(labels) > 0.5
    tp, fp, fn = float((p & y).sum()), float((p & ~y).sum()), float((~p & y).sum())
    hit = total = 0
    for pr, lab in zip(prob, labels, strict=True):
        for s in detected_spans(lab, 0.5, 1.0):
            total += 1
            hit += bool((pr[int(s.start_s):int(s.end_s)] > threshold).any())
    prec, rec = tp / max(tp + fp, 1.0), tp / max(tp + fn, 1.0)
    return {"precision": prec, "recall": rec, "f1": 2 * prec * rec / max(prec + rec, 1e-9),
            "bilabials_found": hit / max(total, 1), "bilabials": float(total)}


def train_closure(checkpoint: str | os.PathLike[str],
                  data_dirs: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
                  cfg: ClosureTrainConfig | None = None, closure: ClosureConfig | None = None,
                  *, feature_cache: str | os.PathLike[str] | None = None,
                  log: Callable[[str], None] | None = None, force: bool = False) -> Path:
    """Add a trained :class:`ClosureDetector` to a checkpoint (the rest is unchanged).

    Trains on the ``train`` splits of ``data_dirs`` (corpora with ``phonemes/``), reports
    :func:`detection_scores` on their ``val`` splits, and writes the checkpoint with
    ``closure.enabled`` to ``out``.

    Raises:
        InputError: a checkpoint whose audio encoder has no frozen stage, data without phone
            timings, or an existing ``out`` without ``force``.
    """
    from .checkpoint import load_checkpoint, save_checkpoint
    from .datasets import concat_datasets, open_dataset
    from .feature_cache import FrozenFeatureCache

    cfg = cfg or ClosureTrainConfig()
    from ..reconstruction.face_model import MODEL_ID

    ck = load_checkpoint(checkpoint)
    if ck.face_model_id != MODEL_ID:
        raise InputError(checkpoint, f"the closure detector closes the lips of the default "
                                     f"face model ({MODEL_ID}), not {ck.face_model_id!r}")
    mcfg = ModelConfig.from_dict(ck.config.to_dict())
    mcfg.closure = closure or ClosureConfig(enabled=True)
    mcfg.closure.enabled = True
    mcfg.validate(str(checkpoint))
    say = log or (lambda m: None)
    model = StyleSpeaker(mcfg)
    missing, _ = model.load_state_dict(ck.state_dict, strict=False)
    if any(not k.startswith("closure_detector.") for k in missing):
        raise InputError(checkpoint, "its weights do not fit the network")
    model.eval()
    indexes = [open_dataset(d) for d in data_dirs]
    index = indexes[0] if len(indexes) == 1 else concat_datasets(indexes)
    fps = mcfg.mesh.fps
    cache = FrozenFeatureCache(model.audio_encoder, fps,
                               feature_cache if feature_cache is not None
                               else Path(out).with_name(Path(out).name + "-features"))
    t0 = time.perf_counter()
    train = _examples(index, index.split("train"), cache, fps)
    val = _examples(index, index.split("val"), cache, fps)
    say(f"closure: {len(train)} train / {len(val)} val sequences "
        f"({time.perf_counter() - t0:.0f} s for the features)")
    torch.manual_seed(cfg.seed)
    det = model.closure_detector
    det.load_state_dict(ClosureDetector(model.audio_encoder.frozen_dim,
                                        mcfg.closure).state_dict())   # seeded init
    _fit(det, train, cfg, say)
    det.eval()
    with torch.no_grad():
        prob = [torch.sigmoid(det(torch.from_numpy(np.array(f))[None]))[0].numpy()
                for f, _ in val]
    scores = detection_scores(prob, [y for _, y in val], mcfg.closure.threshold)
    say("closure val: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()))
    meta = dict(ck.metrics or {})
    meta["closure_val"] = scores
    if Path(out).exists() and not force:
        raise InputError(out, "exists; give force=True (--force) to replace it")
    return save_checkpoint(out, model, face_model_id=ck.face_model_id, units=ck.units,
                           speakers=ck.speakers, centres=ck.centres, metrics=meta,
                           training={**dict(ck.meta.get("training") or {}),
                                     "closure": {"data": [Path(d).name for d in data_dirs],
                                                 **vars(cfg)}})


def _fit(det: ClosureDetector, data: list[tuple[np.ndarray, np.ndarray]],
         cfg: ClosureTrainConfig, say: Callable[[str], None]) -> None:
    """Adam on BCE, positives weighted by the negative / positive frame ratio (bilabial
    frames are ~5 % of all)."""
    pos = sum(float(y.sum()) for _, y in data)
    neg = sum(float(len(y)) for _, y in data) - pos
    weight = torch.tensor(neg / max(pos, 1.0))
    opt = torch.optim.Adam(det.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    for epoch in range(cfg.epochs):
        det.train()
        total = n = 0.0
        for x, y, m in _batches(data, rng.permutation(len(data)), cfg.batch_size,
                                torch.device("cpu")):
            loss = nn.functional.binary_cross_entropy_with_logits(
                det(x), y, reduction="none", pos_weight=weight)
            loss = (loss * m).sum() / m.sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, n = total + float(loss.detach()), n + 1
        say(f"closure epoch {epoch + 1}/{cfg.epochs}: loss {total / max(n, 1):.4f}")


__all__ = ["BILABIALS", "ClosureDetector", "ClosureTrainConfig", "close_lips",
           "detected_spans", "detection_scores", "frame_labels", "train_closure"]
