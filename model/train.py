"""Training loop of StyleSpeaker (paper §3.4; ``docs/training.md``).

    best = train("corpus/", "runs/default", TrainConfig(epochs=50))        # → runs/default/best
    best = train("corpus/", "runs/default", "train.json", resume=True)     # continue a run

DDP (gloo on CPU, NCCL on CUDA): run the command line's ``train`` under ``torchrun``
(``docs/training.md``); every process calls :func:`train`, rank 0 writes the outputs.

Output folder ``out_dir``:

- ``best/``, ``last/``: checkpoint directories (``model.checkpoint``); ``best`` has the best
  validation ``best_metric`` so far, ``last`` the end of the latest epoch.
- ``train_state.safetensors`` (+ ``train_state.json``): everything needed to resume — current
  weights, W_l and μ, Adam's moments, RNG state, epoch / step / lr / best — saved at every
  epoch end and every ``save_every_steps`` optimiser steps.
- ``train_log.jsonl``: one JSON object per line (``start``, ``step``, ``epoch``, ``resume``,
  ``end`` events). ``train_config.json``: the TrainConfig used.

Each training item is a target sentence of a training speaker (cropped to ``max_frames``
frames at a random offset), its audio, and the motion of **another** train sentence of the same
speaker as the style reference (cropped to ``max_reference_frames``). Every random choice
(order, crops, references, dropout) is drawn from generators seeded by (seed, epoch, step or
item), so a run is a pure function of its config and data: the same seed gives the same weights
on the same machine, and a run resumed from a saved state continues exactly as if it had never
stopped (tested bitwise on CPU).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from stylespeaker.common.device import resolve_device
from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path

from .checkpoint import (
    load_optimizer_tensors,
    load_train_state,
    optimizer_tensors,
    save_checkpoint,
    save_train_state,
)
from .config import ConfigError, ModelConfig, _build
from .datasets import DatasetIndex, SequenceInfo, concat_datasets, open_dataset
from .feature_cache import FrozenFeatureCache
from .losses import StyleSpeakerCriterion, StyleSpeakerLoss, reconstruction_loss, trend_loss
from .network import StyleSpeaker

LOG = "train_log.jsonl"
CONFIG_COPY = "train_config.json"
BEST_METRICS = ("val_rec", "val_lve_mm", "val_lve_tf_mm")
RESUME_FREE = ("epochs", "save_every_steps", "log_every_steps", "num_threads", "feature_cache")
"""TrainConfig fields that may change when a run is resumed."""


# ─────────────────────────────────── configuration ───────────────────────────────────


@dataclass
class TrainConfig:
    """Everything a training run depends on (besides the data).

    Attributes:
        epochs: passes over the training split (paper: 50).
        lr: Adam learning rate (paper: 1e-4). lr_decay_epoch, lr_decay_factor: from epoch
            ``lr_decay_epoch`` + 1 on, lr × factor (paper: × 0.25 after epoch 40).
        batch_size: sequences per optimiser step (per process under DDP), padded.
        seed: seeds the model initialisation and every random choice of the loop.
        max_frames: crop of each target sequence (frames at the corpus fps, random offset);
            None = whole sequences. max_reference_frames: crop of the reference motion
            (None = same as ``max_frames``).
        grad_clip: max gradient L2 norm (None = no clipping; the paper does not clip).
        loss: the loss weights and hyper-parameters (:class:`StyleSpeakerLoss`).
        model: the :class:`ModelConfig`; ``mesh.num_vertices`` and ``mesh.fps`` are taken
            from the data, ``mesh.motion_scale`` from the data unless ``motion_scale`` is set.
        motion_scale: data units per normalised motion unit; None = RMS of the training motion.
        val_every: validate every n epochs (1 = each epoch; the last epoch always).
        best_metric: ``val_rec`` (normalised L_rec of the training-mode pass; teacher-forced
            only with ``decoder.feedback = "motion"``), ``val_lve_tf_mm`` (its lip vertex
            error) or ``val_lve_mm`` (``generate``; slower, and the same function as the
            training-mode pass for the default ``feedback = "none"``).
        val_closed_loop: also report the closed-loop ``val_lve_mm`` each validation.
        save_every_steps: also save the resume state every n optimiser steps (0 = only at
            epoch ends).
        log_every_steps: a ``step`` record in the log every n steps.
        num_threads: ``torch.set_num_threads`` for the run (None = leave as is).
        reference_views: a folder of front-end views of training sequences
            (:mod:`~stylespeaker.model.corpus.views`; relative paths are inside the data
            folder, e.g. ``"reference_views"``); None = clean references only.
        reference_view_prob: with views, the probability that a training item's style
            reference is a view (another sentence of the same speaker seen through the front
            end) instead of clean motion. Validation always uses clean references.
        data_weights: with several data folders, one weight per folder: each epoch draws
            round(w · n) training items of a folder with n (every item ⌊w⌋ times, plus a
            random subset of the rest, new each epoch); None = every item once.
        data_groups: with several data folders, one group number per folder (e.g. ``[0, 1,
            1]``: synthetic, then two corpora made from video): the groups whose mean styles
            ``loss.style_align`` pulls together; each speaker takes its folder's group.
        feature_cache: folder for the per-utterance frozen audio features of encoders with a
            frozen stage (Whisper; :mod:`~stylespeaker.model.feature_cache`); None =
            ``<out_dir>/features``. Unused by the mel encoder.
    """

    epochs: int = 50
    lr: float = 1e-4
    lr_decay_epoch: int = 40
    lr_decay_factor: float = 0.25
    batch_size: int = 8
    seed: int = 0
    max_frames: int | None = 90
    max_reference_frames: int | None = None
    grad_clip: float | None = None
    loss: StyleSpeakerLoss = field(default_factory=StyleSpeakerLoss)
    model: ModelConfig = field(default_factory=ModelConfig)
    motion_scale: float | None = None
    val_every: int = 1
    best_metric: str = "val_rec"
    val_closed_loop: bool = False
    save_every_steps: int = 100
    log_every_steps: int = 10
    num_threads: int | None = None
    reference_views: str | None = None
    reference_view_prob: float = 0.5
    data_weights: list[float] | None = None
    data_groups: list[int] | None = None
    feature_cache: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (round-trips through :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<train config>") -> TrainConfig:
        """Strict: unknown keys (also inside ``loss`` and ``model``) and wrong types raise
        :class:`~stylespeaker.model.config.ConfigError` (an InputError)."""
        cfg = _build(cls, data, "", source)
        cfg.validate(source)
        return cfg

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> TrainConfig:
        """Read a JSON config file (only the keys it changes)."""
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(p, "config file not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(p, f"not valid JSON ({' '.join(str(e).split())})") from None
        return cls.from_dict(data, source=str(p))

    def validate(self, source: str = "<train config>") -> None:
        """Raise ConfigError on values types cannot rule out."""
        checks = [
            (self.epochs >= 1, "epochs must be >= 1"),
            (self.lr > 0 and self.lr_decay_factor > 0, "lr and lr_decay_factor must be > 0"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.max_frames is None or self.max_frames >= 2, "max_frames must be >= 2"),
            (self.max_reference_frames is None or self.max_reference_frames >= 1,
             "max_reference_frames must be >= 1"),
            (self.grad_clip is None or self.grad_clip > 0, "grad_clip must be > 0"),
            (self.motion_scale is None or self.motion_scale > 0, "motion_scale must be > 0"),
            (self.val_every >= 1, "val_every must be >= 1"),
            (self.best_metric in BEST_METRICS,
             f"best_metric must be one of {', '.join(BEST_METRICS)}"),
            (self.save_every_steps >= 0 and self.log_every_steps >= 1,
             "save_every_steps >= 0 and log_every_steps >= 1"),
            (self.num_threads is None or self.num_threads >= 1, "num_threads must be >= 1"),
            (0.0 <= self.reference_view_prob <= 1.0, "reference_view_prob must be in [0, 1]"),
            (self.data_weights is None or (len(self.data_weights) >= 1 and all(
                math.isfinite(w) and w >= 0 for w in self.data_weights)
                and sum(self.data_weights) > 0),
             "data_weights must be finite, >= 0 and not all 0"),
            (self.data_groups is None or (len(self.data_groups) >= 1 and all(
                isinstance(g, int) and g >= 0 for g in self.data_groups)),
             "data_groups must be integers >= 0"),
            (self.loss.style_align == 0 or self.data_groups is not None,
             "loss.style_align needs data_groups (one group per data folder)"),
        ]
        for ok, problem in checks:
            if not ok:
                raise ConfigError(source, problem)
        try:
            self.loss.validate()
        except ValueError as e:
            raise ConfigError(source, str(e)) from None
        self.model.validate(source)


@dataclass
class TrainProgress:
    """What the ``progress`` callback receives after every optimiser step.

    Attributes:
        epoch: 1-based current epoch. epochs: total. step: 1-based step within the epoch.
        steps_per_epoch: optimiser steps per epoch. global_step: steps done since the start
            of the run (resumed runs included). total_steps: epochs × steps_per_epoch.
        loss: L_total of this step. lr: current learning rate.
        elapsed_s: wall time of this process so far. eta_s: estimated seconds to the end
            (from the speed of this process, validation included).
        sequences_per_s: training sequences per second (all processes) in this process's run.
    """

    epoch: int
    epochs: int
    step: int
    steps_per_epoch: int
    global_step: int
    total_steps: int
    loss: float
    lr: float
    elapsed_s: float
    eta_s: float
    sequences_per_s: float


# ─────────────────────────────────── distributed helpers ───────────────────────────────────


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owned: bool = False        # we initialised the process group (and destroy it)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def all_sum(self, *tensors: Tensor) -> None:
        if self.world > 1:
            for t in tensors:
                dist.all_reduce(t, op=dist.ReduceOp.SUM)

    def close(self) -> None:
        """Destroy the process group we created. The run's DDP wrapper must be gone by now:
        it holds the group, and a group that outlives this call keeps gloo's threads running
        into interpreter shutdown (see :func:`_setup_distributed`)."""
        if self.owned and dist.is_initialized():
            gc.collect()       # refcounting frees the wrapper today; this covers a future cycle
            dist.destroy_process_group()


def _setup_distributed(device: torch.device) -> _Dist:
    """DDP when torchrun's env vars say WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    owned = False
    if not dist.is_initialized():
        # torch.distributed.nn stores group.WORLD in default arguments when first imported,
        # and DDP imports it (through torch._dynamo). Imported after init_process_group it
        # would hold the default group for good: destroy_process_group would not free it,
        # and gloo's worker threads, still alive at interpreter shutdown, abort the process
        # now and then ("terminate called without an active exception"). Imported before,
        # it stores None.
        with contextlib.suppress(ImportError):
            import torch.distributed.nn  # noqa: F401
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        owned = True
    return _Dist(rank=rank, world=world, local_rank=local, owned=owned)


def is_main_process() -> bool:
    """False in the processes of rank > 0 of a torchrun launch (they should print nothing)."""
    return int(os.environ.get("RANK", "0")) == 0


# ─────────────────────────────────── data ───────────────────────────────────


def _rng(*key: int) -> np.random.Generator:
    """A generator that depends only on ``key`` (seed, epoch, item or step …)."""
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])


def _torch_seed(*key: int) -> int:
    return int(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in key]).generate_state(1)[0])


@dataclass
class _Item:
    motion: np.ndarray       # (T, V, 3) float32
    audio: np.ndarray        # (N,) float32
    template: np.ndarray     # (V, 3)
    reference: np.ndarray    # (T_r, V, 3)
    speaker: int
    frozen: np.ndarray | None = None   # (T, F) frozen audio features at the motion rate


class _Loader:
    """Loads and crops training items (from disk each time: only the frozen audio features of
    a pretrained encoder are cached, ``features``; a sequence is two small file reads)."""

    def __init__(self, index: DatasetIndex, fps: float, sample_rate: int,
                 features: FrozenFeatureCache | None = None) -> None:
        self.index, self.fps, self.sr = index, fps, sample_rate
        self.features = features
        self.onehot = {s: i for i, s in enumerate(index.train_subjects)}
        train = index.split("train")
        self.by_speaker: dict[str, list[SequenceInfo]] = {}
        for s in train:
            self.by_speaker.setdefault(s.subject, []).append(s)
        self.views: dict[str, Path] = {}
        self.view_prob = 0.0
        self.views_by_speaker: dict[str, list[SequenceInfo]] = {}

    def set_views(self, views: dict[str, Path], prob: float) -> None:
        """Use front-end views (sequence id → .npy) of training sequences as references."""
        train = {s.id: s for seqs in self.by_speaker.values() for s in seqs}
        self.views = {k: v for k, v in views.items() if k in train}
        self.view_prob = float(prob)
        self.views_by_speaker = {}
        for k in sorted(self.views):
            self.views_by_speaker.setdefault(train[k].subject, []).append(train[k])

    def view_for(self, info: SequenceInfo, rng: np.random.Generator) -> SequenceInfo | None:
        """A viewed sentence of the same speaker to use as the reference, drawn with
        probability ``view_prob``; None (and no random draw) without views."""
        if not self.views or self.view_prob <= 0.0:
            return None
        if rng.random() >= self.view_prob:
            return None
        pool = [s for s in self.views_by_speaker.get(info.subject, []) if s.id != info.id]
        return pool[int(rng.integers(len(pool)))] if pool else None

    def motion(self, info: SequenceInfo) -> tuple[np.ndarray, np.ndarray]:
        smp = self.index.load(info, self.sr)
        return smp.motion.astype(np.float32), smp.audio

    def reference_for(self, info: SequenceInfo, rng: np.random.Generator | None
                      ) -> SequenceInfo:
        """Another train sentence of the same speaker (random, or the first when rng is None);
        the sentence itself only when the speaker has no other."""
        pool = [s for s in self.by_speaker.get(info.subject, []) if s.id != info.id]
        if not pool:
            return info
        return pool[int(rng.integers(len(pool)))] if rng is not None else pool[0]

    def item(self, info: SequenceInfo, ref: SequenceInfo, max_frames: int | None,
             max_ref: int | None, rng: np.random.Generator | None,
             view: bool = False) -> _Item:
        motion, audio = self.motion(info)
        frozen = None if self.features is None else self.features.get(audio, motion.shape[0])
        if view:
            from .corpus.views import load_view

            rmotion = load_view(self.views[ref.id], motion.shape[1])
        else:
            rmotion = motion if ref.id == info.id else self.motion(ref)[0]
        t0 = 0
        if max_frames is not None and motion.shape[0] > max_frames:
            t0 = int(rng.integers(motion.shape[0] - max_frames + 1)) if rng is not None else 0
            motion = motion[t0: t0 + max_frames]
        if frozen is not None:
            frozen = frozen[t0: t0 + motion.shape[0]]
        s0 = int(round(t0 * self.sr / self.fps))
        n = int(round(motion.shape[0] * self.sr / self.fps))
        audio = audio[s0: s0 + n]
        if audio.shape[0] < 1:
            audio = np.zeros(1, np.float32)
        if max_ref is not None and rmotion.shape[0] > max_ref:
            r0 = int(rng.integers(rmotion.shape[0] - max_ref + 1)) if rng is not None else 0
            rmotion = rmotion[r0: r0 + max_ref]
        return _Item(motion=motion, audio=audio, template=self.index.templates[info.subject],
                     reference=rmotion, speaker=self.onehot.get(info.subject, 0),
                     frozen=frozen)


def _collate(items: Sequence[_Item], device: torch.device) -> dict[str, Tensor]:
    """Pad at the end: audio (B, N), target (B, T, V, 3), reference (B, T_r, V, 3), lengths."""
    B = len(items)
    V = items[0].motion.shape[1]
    T = max(i.motion.shape[0] for i in items)
    Tr = max(i.reference.shape[0] for i in items)
    N = max(i.audio.shape[0] for i in items)
    audio = np.zeros((B, N), np.float32)
    target = np.zeros((B, T, V, 3), np.float32)
    ref = np.zeros((B, Tr, V, 3), np.float32)
    for b, it in enumerate(items):
        audio[b, : it.audio.shape[0]] = it.audio
        target[b, : it.motion.shape[0]] = it.motion
        ref[b, : it.reference.shape[0]] = it.reference

    def lens(xs: list[int]) -> Tensor:
        return torch.tensor(xs, dtype=torch.long, device=device)
    extra: dict[str, Tensor] = {}
    if items[0].frozen is not None:
        frozen = np.zeros((B, T, items[0].frozen.shape[1]), np.float32)
        for b, it in enumerate(items):
            frozen[b, : it.frozen.shape[0]] = it.frozen
        extra["frozen_audio"] = torch.from_numpy(frozen).to(device)
    return {**extra,
        "audio": torch.from_numpy(audio).to(device),
        "target": torch.from_numpy(target).to(device),
        "reference": torch.from_numpy(ref).to(device),
        "template": torch.from_numpy(np.stack([i.template for i in items])).to(device),
        "audio_lengths": lens([i.audio.shape[0] for i in items]),
        "frame_lengths": lens([i.motion.shape[0] for i in items]),
        "reference_lengths": lens([i.reference.shape[0] for i in items]),
        "speaker": lens([i.speaker for i in items]),
    }


def motion_rms(index: DatasetIndex, seqs: Sequence[SequenceInfo]) -> float:
    """RMS over all coordinates of vertices − template over the given sequences (data units):
    the default ``mesh.motion_scale``."""
    total, count = 0.0, 0
    for s in seqs:
        m = index.load(s).motion.astype(np.float64)
        total += float(np.square(m).sum())
        count += m.size
    if count == 0 or total <= 0:
        raise InputError(index.root, "the training motion is all zero (cannot normalise)")
    return math.sqrt(total / count)


def _lip_indices(index: DatasetIndex) -> tuple[np.ndarray | None, str]:
    """Lip vertices of the data's face model (ours), else None = all vertices."""
    fm_id = _face_model_id(index)
    from ..reconstruction.face_model import MODEL_ID, build_face_model_arrays
    if fm_id == MODEL_ID:
        regions = build_face_model_arrays().regions
        if int(regions["face"].shape[0]) == index.num_vertices:
            return regions["lips"], "lips"
    return None, "all vertices"


def _lip_pairs(index: DatasetIndex) -> Tensor:
    """(P, 2) long (upper, lower) inner-lip vertex pairs of the default face model, each
    upper inner-lip vertex with the lower one nearest in template x (``loss.lip_gap``).

    Raises:
        InputError: the data are not of the default face model (no lip contours known).
    """
    from ..reconstruction.face_model import MODEL_ID, build_face_model_arrays
    if _face_model_id(index) != MODEL_ID:
        raise InputError(index.root, "loss.lip_gap needs data of the default face model "
                                     f"({MODEL_ID}), whose inner-lip contours are known")
    fm = build_face_model_arrays()
    inner, x = fm.regions["inner_lips"], fm.template[:, 0]
    upper = np.intersect1d(inner, fm.regions["upper_lip"])
    lower = np.intersect1d(inner, fm.regions["lower_lip"])
    pairs = [(u, lower[np.argmin(np.abs(x[lower] - x[u]))]) for u in upper]
    return torch.tensor(pairs, dtype=torch.long)


def _offset_basis(index: DatasetIndex, rank: int) -> Tensor:
    """``style.invariant_offsets``' basis for data of the default face model (model/offsets.py).

    Raises:
        InputError: other data (no identity basis known) or a rank other than the face
            model's (identity size + 6).
    """
    from ..reconstruction.face_model import MODEL_ID, load_face_model
    from .offsets import split_basis, split_rank
    if _face_model_id(index) != MODEL_ID:
        raise InputError(index.root, "style.invariant_offsets needs data of the default face "
                                     f"model ({MODEL_ID}), whose identity basis is known")
    fm = load_face_model()
    if rank != split_rank(fm):
        raise InputError(index.root, f"style.invariant_offsets must be {split_rank(fm)} for "
                                     f"{MODEL_ID} (identity basis + 6 rigid modes), got {rank}")
    return split_basis(fm).to(torch.float32)


def _face_model_id(index: DatasetIndex) -> str:
    fm = (index.metadata or {}).get("face_model")
    if isinstance(fm, dict) and isinstance(fm.get("id"), str):
        return str(fm["id"])
    return f"{index.kind}-v{index.num_vertices}"


def _draw_counts(weights: list[float] | None, data: _RunData,
                 data_dirs: Sequence[Path]) -> list[int]:
    """Training items drawn per epoch from each data folder (``TrainConfig.data_weights``);
    without weights one entry, the whole training split."""
    if weights is None:
        return [len(data.train)]
    if len(weights) != len(data_dirs):
        raise InputError(data_dirs[0], f"data_weights has {len(weights)} weights for "
                                       f"{len(data_dirs)} data folders")
    sizes = [data.sources.count(k) for k in range(len(data_dirs))]
    counts = [int(round(w * n)) for w, n in zip(weights, sizes, strict=True)]
    if sum(counts) == 0:
        raise InputError(data_dirs[0], "data_weights draw no training item")
    return counts


def _speaker_groups(groups: list[int], data: _RunData, data_dirs: Sequence[Path]) -> Tensor:
    """(K,) long: each training speaker's group, that of the data folder of its sentences
    (``TrainConfig.data_groups``)."""
    if len(groups) != len(data_dirs):
        raise InputError(data_dirs[0], f"data_groups has {len(groups)} groups for "
                                       f"{len(data_dirs)} data folders")
    of: dict[str, set[int]] = {}
    for s, k in zip(data.train, data.sources, strict=True):
        of.setdefault(s.subject, set()).add(groups[k])
    out = []
    for spk in data.speakers:
        g = of.get(spk, set())
        if len(g) != 1:
            raise InputError(data_dirs[0], f"speaker {spk!r} is in {len(g)} data groups")
        out.append(g.pop())
    return torch.tensor(out, dtype=torch.long)


def _weighted_pool(sources: Sequence[int], counts: Sequence[int],
                   rng: np.random.Generator) -> list[int]:
    """One epoch's items: per folder k with n_k items, every item ⌊c_k / n_k⌋ times plus a
    random subset of c_k mod n_k items (so the epoch's size is fixed: Σ c_k)."""
    pool: list[int] = []
    for k, c in enumerate(counts):
        idx = np.array([j for j, src in enumerate(sources) if src == k], dtype=np.int64)
        if idx.size == 0 or c == 0:
            continue
        reps, rest = divmod(c, idx.size)
        pool.extend(np.tile(idx, reps).tolist())
        pool.extend(np.sort(rng.choice(idx, size=rest, replace=False)).tolist())
    return pool


# ─────────────────────────────────── model + criterion ───────────────────────────────────


class _TrainModule(nn.Module):
    """The network and the criterion in one module, so DDP reduces W_l's gradient too."""

    def __init__(self, model: StyleSpeaker, criterion: StyleSpeakerCriterion) -> None:
        super().__init__()
        self.model, self.criterion = model, criterion

    def forward(self, b: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        out = self.model(b["audio"], b["template"], b["reference"], target_motion=b["target"],
                         audio_lengths=b["audio_lengths"], frame_lengths=b["frame_lengths"],
                         reference_lengths=b["reference_lengths"], speaker_ids=b["speaker"],
                         frozen_audio=b.get("frozen_audio"))
        total, terms = self.criterion(out, b["target"], b["speaker"],
                                      self.model.config.mesh.motion_scale)
        return total, terms, out.speaker_style.detach()


def _lr_at(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of 0-based ``epoch`` (× factor once ``epoch >= lr_decay_epoch``)."""
    return cfg.lr * (cfg.lr_decay_factor if epoch >= cfg.lr_decay_epoch else 1.0)


def _data_fingerprint(seqs: Sequence[SequenceInfo]) -> str:
    h = hashlib.sha256()
    for s in seqs:
        h.update(f"{s.id}:{s.subject}:{s.frames};".encode())
    return h.hexdigest()[:16]


@torch.no_grad()
def _validate(model: StyleSpeaker, loader: _Loader, seqs: Sequence[SequenceInfo],
              cfg: TrainConfig, device: torch.device, lips: np.ndarray | None,
              unit_factor: float) -> dict[str, float]:
    """Training-mode val_rec / val_trend / val_lve_tf_mm (+ ``generate`` val_lve_mm).

    Reference of each val sequence: the speaker's first train sentence (the Test-A protocol),
    cropped to ``max_reference_frames`` from its start; targets are whole sequences.
    """
    if not seqs:
        return {}
    model.eval()
    scale = model.config.mesh.motion_scale
    max_ref = cfg.max_reference_frames or cfg.max_frames
    lip = None if lips is None else torch.as_tensor(lips, device=device)
    rec_sum = tre_sum = lve_tf = lve_cl = 0.0
    frames = 0
    need_cl = cfg.val_closed_loop or cfg.best_metric == "val_lve_mm"
    for i in range(0, len(seqs), cfg.batch_size):
        chunk = seqs[i: i + cfg.batch_size]
        items = [loader.item(s, loader.reference_for(s, None), None, max_ref, None)
                 for s in chunk]
        b = _collate(items, device)
        out = model(b["audio"], b["template"], b["reference"], target_motion=b["target"],
                    audio_lengths=b["audio_lengths"], frame_lengths=b["frame_lengths"],
                    reference_lengths=b["reference_lengths"], speaker_ids=b["speaker"],
                    frozen_audio=b.get("frozen_audio"))
        mask = out.frame_mask
        n = int(mask.sum())
        rec_sum += float(reconstruction_loss(out.displacement, b["target"], mask, scale)) * n
        tre_sum += float(trend_loss(out.displacement, b["target"], mask, scale,
                                    cfg.loss.trend_orders)) * n
        lve_tf += _lve_sum(out.displacement, b["target"], mask, lip) * unit_factor
        if need_cl:
            gen = model.generate(b["audio"], b["template"], b["reference"],
                                 audio_lengths=b["audio_lengths"],
                                 frame_lengths=b["frame_lengths"],
                                 num_frames=b["target"].shape[1],
                                 reference_lengths=b["reference_lengths"],
                                 speaker_ids=b["speaker"],
                                 frozen_audio=b.get("frozen_audio"))
            lve_cl += _lve_sum(gen.displacement, b["target"], mask, lip) * unit_factor
        frames += n
    res = {"val_rec": rec_sum / frames, "val_trend": tre_sum / frames,
           "val_lve_tf_mm": lve_tf / frames}
    if need_cl:
        res["val_lve_mm"] = lve_cl / frames
    return res


def _lve_sum(pred: Tensor, target: Tensor, mask: Tensor, lip: Tensor | None) -> float:
    """Σ over valid frames of max over lip vertices of ‖pred − target‖₂ (data units)."""
    d = (pred - target).norm(dim=-1)                                   # (B, T, V)
    if lip is not None:
        d = d[:, :, lip]
    return float((d.amax(-1) * mask.to(d.dtype)).sum())


# ─────────────────────────────────── run state ───────────────────────────────────


_LOSS_KEYS = ("total", "rec", "trend", "style", "style_pred", "style_centre", "lcon",
              "lcon_contrast", "lcon_l1", "lip_gap", "style_contrast", "style_align")
"""The loss terms summed over an epoch (``train_<key>`` means in the epoch record)."""


def _resolve_config(config: TrainConfig | str | os.PathLike[str] | None, out: Path,
                    resume: bool, force: bool, dd: _Dist
                    ) -> tuple[TrainConfig, dict[str, Tensor] | None, dict[str, Any]]:
    """The run's config, and with ``resume`` the saved state (tensors, info).

    A resumed run keeps its saved config; a given one may only change :data:`RESUME_FREE`.
    A fresh run into a non-empty ``out`` needs ``force`` (then rank 0 empties it).
    """
    if config is None:
        cfg = TrainConfig()
    elif isinstance(config, TrainConfig):
        cfg = config
        cfg.validate()
    else:
        cfg = TrainConfig.from_file(config)
    if resume:
        tensors, info = load_train_state(out)
        saved = TrainConfig.from_dict(info["config"], source=str(out / "train_state.json"))
        if config is not None:
            a, b = saved.to_dict(), cfg.to_dict()
            for k in a:
                if k not in RESUME_FREE and a[k] != b[k]:
                    raise InputError(out, f"config key {k!r} differs from the run being "
                                          "resumed (only epochs and logging may change)")
            for k in RESUME_FREE:
                setattr(saved, k, getattr(cfg, k))
        return saved, tensors, info
    exists = out.exists() and any(out.iterdir())
    if exists and not force:
        raise InputError(out, "output exists (use --resume to continue it or --force to "
                              "start over)")
    # Every rank looks before rank 0 empties the folder, or a late rank would find it gone,
    # skip the barrier and meet rank 0 in another collective (a hang).
    dd.barrier()
    if exists and dd.main:
        shutil.rmtree(out)
    dd.barrier()
    return cfg, None, {}


@dataclass
class _RunData:
    """What the corpus fixes for a run: splits, speaker order, face model, units, lips."""

    root: Path                       # the (first) data folder as given (logged)
    index: DatasetIndex
    train: list[SequenceInfo]
    val: list[SequenceInfo]
    speakers: list[str]              # one-hot order of the training speakers
    fingerprint: str                 # of the training split (a resume must match it)
    face_model_id: str
    units: str
    unit_factor: float               # data units → mm (the val_lve_* metrics)
    lips: np.ndarray | None          # vertex indices of the LVE region (None = all)
    lip_region: str
    roots: list[Path] = field(default_factory=list)   # every data folder
    sources: list[int] = field(default_factory=list)  # data folder of each train sequence

    @classmethod
    def open(cls, data_dirs: Sequence[Path], dataset: str,
             resumed: dict[str, Any] | None) -> _RunData:
        """Open and check the corpora (``resumed``: the info of the state being resumed);
        several folders are concatenated (:func:`~.datasets.concat_datasets`)."""
        indexes = [open_dataset(d, dataset) for d in data_dirs]
        index = indexes[0] if len(indexes) == 1 else concat_datasets(indexes)
        data_dir = data_dirs[0]
        source_of = {s.id: k for k, ix in enumerate(indexes) for s in ix.split("train")}
        train_seqs = index.split("train")
        val_seqs = index.split("val")
        if not train_seqs:
            raise InputError(data_dir, "no training sequences (split 'train' is empty)")
        speakers = list(index.train_subjects)
        missing = sorted({s.subject for s in train_seqs} - set(speakers))
        if missing:
            raise InputError(data_dir, f"training subject {missing[0]!r} is not in the one-hot "
                                       "speaker order")
        fingerprint = _data_fingerprint(train_seqs)
        if resumed is not None and resumed.get("data") != fingerprint:
            raise InputError(data_dir, "these are not the training data of the run being "
                                       "resumed")
        lips, lip_region = _lip_indices(index)
        return cls(root=data_dir, index=index, train=train_seqs, val=val_seqs,
                   speakers=speakers, fingerprint=fingerprint,
                   face_model_id=_face_model_id(index), units=index.units,
                   unit_factor=1000.0 if index.units == "m" else 1.0, lips=lips,
                   lip_region=lip_region, roots=list(data_dirs),
                   sources=[source_of[s.id] for s in train_seqs])

    def model_config(self, cfg: TrainConfig, resumed: dict[str, Any] | None) -> ModelConfig:
        """``cfg.model`` completed from the data: vertex count, fps, speaker count (one-hot
        baseline) and motion scale (the saved one on resume, else ``cfg.motion_scale`` or
        the RMS of the training motion)."""
        mcfg = ModelConfig.from_dict(cfg.model.to_dict())
        mcfg.mesh.num_vertices = self.index.num_vertices
        mcfg.mesh.fps = float(self.index.fps)
        if mcfg.style.source == "onehot":          # the baseline's embedding table: K speakers
            mcfg.style.num_speakers = len(self.speakers)
        if resumed is not None:
            mcfg.mesh.motion_scale = float(resumed["motion_scale"])
        elif cfg.motion_scale is not None:
            mcfg.mesh.motion_scale = float(cfg.motion_scale)
        else:
            mcfg.mesh.motion_scale = motion_rms(self.index, self.train)
        mcfg.validate(str(self.root))
        return mcfg


@dataclass
class _LoopState:
    """The loop's position and the best epoch: what the resume state stores besides tensors.

    ``epoch`` (0-based) and ``batch`` are where the run starts: (0, 0), or the position of a
    resumed state (``batch`` > 0: resumed mid-epoch).
    """

    epoch: int = 0
    batch: int = 0
    global_step: int = 0             # optimiser steps since the start of the run
    best_value: float = math.inf
    best_epoch: int = 0              # 1-based; 0 = none yet
    sums: dict[str, float] = field(default_factory=dict)   # loss × items of this epoch, "n"
    elapsed_before: float = 0.0      # wall seconds of the processes before a resume

    @classmethod
    def from_info(cls, info: dict[str, Any]) -> _LoopState:
        best = info.get("best_value")
        return cls(epoch=int(info["epoch"]), batch=int(info["batch_in_epoch"]),
                   global_step=int(info["global_step"]),
                   best_value=float(best) if best is not None else math.inf,
                   best_epoch=int(info.get("best_epoch", 0)),
                   sums={k: float(v) for k, v in info.get("epoch_sums", {}).items()},
                   elapsed_before=float(info.get("elapsed_s", 0.0)))


@dataclass
class _Throughput:
    """Timing of this process (progress, ETA and the logged speed; never the weights)."""

    t_start: float                   # perf_counter() at the start of train()
    steps: int = 0                   # optimiser steps run by this process
    seqs: int = 0                    # training sequences of those steps, all processes
    train_s: float = 0.0             # seconds inside training steps

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start

    def sequences_per_s(self) -> float:
        return self.seqs / max(self.train_s, 1e-9)


# ─────────────────────────────────── the loop ───────────────────────────────────


class Trainer:
    """One process's part of a training run (:func:`train` builds and runs it).

    Built from a checked config: opens the data, builds the model, the criterion (W_l, μ)
    and Adam from the seed; :meth:`resume` loads a saved state; :meth:`fit` runs the epochs.
    Under DDP every rank has one; only rank 0 validates and writes.
    """

    def __init__(self, data_dirs: Sequence[Path], out: Path, cfg: TrainConfig,
                 dev: torch.device, dd: _Dist, *, dataset: str,
                 resumed: dict[str, Any] | None,
                 progress: Callable[[TrainProgress], None] | None,
                 log: Callable[[dict[str, Any]], None] | None, timing: _Throughput) -> None:
        self.out, self.cfg, self.dev, self.dd = out, cfg, dev, dd
        self.progress, self.log, self.timing = progress, log, timing
        self.resumed = resumed is not None
        self.data = _RunData.open(data_dirs, dataset, resumed)
        data_dir = data_dirs[0]
        self.mcfg = self.data.model_config(cfg, resumed)

        torch.manual_seed(cfg.seed)
        self.model = StyleSpeaker(self.mcfg)
        if self.mcfg.style.invariant_offsets > 0:
            self.model.set_offset_basis(_offset_basis(self.data.index,
                                                      self.mcfg.style.invariant_offsets))
        self.criterion = StyleSpeakerCriterion(
            cfg.loss, self.model.audio_encoder.output_dim, self.mcfg.decoder.d_model,
            len(self.data.speakers), self.mcfg.style.d_s, seed=cfg.seed,
            lip_pairs=_lip_pairs(self.data.index) if cfg.loss.lip_gap > 0 else None)
        if cfg.data_groups is not None:
            self.criterion.speaker_groups = _speaker_groups(cfg.data_groups, self.data,
                                                            data_dirs)
        self.module = _TrainModule(self.model, self.criterion).to(dev)
        self.opt = torch.optim.Adam(self.module.parameters(), lr=cfg.lr)
        self.net: nn.Module = self.module          # the DDP wrapper once fit() starts
        self.loop = _LoopState()

        features = None
        if self.model.audio_encoder.frozen_dim is not None:
            features = FrozenFeatureCache(self.model.audio_encoder, self.mcfg.mesh.fps,
                                          Path(cfg.feature_cache) if cfg.feature_cache
                                          else out / "features")
        self.loader = _Loader(self.data.index, float(self.data.index.fps),
                              self.data.index.sample_rate, features)
        if cfg.reference_views:
            self._use_views(data_dir, Path(cfg.reference_views))
        self.counts = _draw_counts(cfg.data_weights, self.data, data_dirs)
        self._pool_epoch: int | None = None       # the epoch _pool_items was drawn for
        self._pool_items: list[int] = []
        self.sampler = torch.utils.data.DistributedSampler(
            range(sum(self.counts)), num_replicas=dd.world, rank=dd.rank, shuffle=True,
            seed=cfg.seed, drop_last=False)
        self.steps_per_epoch = math.ceil(len(self.sampler) / cfg.batch_size)
        self.total_steps = cfg.epochs * self.steps_per_epoch
        self.max_ref = cfg.max_reference_frames or cfg.max_frames

    def _use_views(self, data_dir: Path, vdir: Path) -> None:
        from .corpus.views import load_view_index

        self.loader.set_views(load_view_index(vdir if vdir.is_absolute() else data_dir / vdir),
                              self.cfg.reference_view_prob)
        if not self.loader.views:
            raise InputError(vdir, "no view of a training sequence")

    def resume(self, state: dict[str, Tensor], info: dict[str, Any]) -> None:
        """Continue a saved run: weights, W_l and μ, Adam's moments, the torch RNG and the
        loop position (``load_train_state``'s tensors and info)."""
        self.module.load_state_dict({k[len("module."):]: v for k, v in state.items()
                                     if k.startswith("module.")}, strict=True)
        self.module.to(self.dev)
        load_optimizer_tensors(self.opt, state)
        if "rng.torch" in state:
            torch.set_rng_state(state["rng.torch"].to(torch.uint8))
        self.loop = _LoopState.from_info(info)
        if self.loop.batch and int(info.get("world_size", 1)) != self.dd.world:
            raise InputError(self.out, f"the run was saved mid-epoch with "
                                       f"{info.get('world_size')} processes; resume it with "
                                       "the same number")

    # ── logging and saving ──

    def record(self, rec: dict[str, Any]) -> None:
        """Append a record to ``train_log.jsonl`` (and pass it to ``log``); rank 0 only."""
        if not self.dd.main:
            return
        rec = {"time": round(time.time(), 3), **rec}
        with open(self.out / LOG, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec, allow_nan=True) + "\n")
        if self.log is not None:
            self.log(rec)

    def save_state(self, epoch: int, batch_in_epoch: int) -> None:
        """Write the resume state at (0-based ``epoch``, batches done in it); rank 0 only."""
        if not self.dd.main:
            return
        cfg, loop = self.cfg, self.loop
        tensors = {f"module.{k}": v for k, v in self.module.state_dict().items()}
        tensors.update(optimizer_tensors(self.opt))
        tensors["rng.torch"] = torch.get_rng_state()
        save_train_state(self.out, tensors, {
            "epoch": epoch, "batch_in_epoch": batch_in_epoch,
            "global_step": loop.global_step, "lr": self.opt.param_groups[0]["lr"],
            "lr_schedule": {"base": cfg.lr, "decay_epoch": cfg.lr_decay_epoch,
                            "factor": cfg.lr_decay_factor, "epoch": epoch},
            "best_metric": cfg.best_metric,
            "best_value": None if math.isinf(loop.best_value) else loop.best_value,
            "best_epoch": loop.best_epoch, "epoch_sums": loop.sums,
            "motion_scale": self.mcfg.mesh.motion_scale, "config": cfg.to_dict(),
            "data": self.data.fingerprint, "world_size": self.dd.world,
            "elapsed_s": loop.elapsed_before + self.timing.elapsed()})

    def _save_checkpoints(self, epoch: int, metrics: dict[str, Any], is_best: bool) -> None:
        """``last/`` (and ``best/`` when ``is_best``) at the end of 0-based ``epoch``."""
        cfg, data = self.cfg, self.data
        summary = {"epoch": epoch + 1, "epochs": cfg.epochs,
                   "global_step": self.loop.global_step, "data": data.index.root.name,
                   "seed": cfg.seed, "world_size": self.dd.world, "config": cfg.to_dict()}
        kwargs = {"face_model_id": data.face_model_id, "units": data.units,
                  "speakers": data.speakers, "centres": self.criterion.centres,
                  "metrics": metrics, "training": summary}
        save_checkpoint(self.out / "last", self.model, **kwargs)
        if is_best:
            save_checkpoint(self.out / "best", self.model, **kwargs)

    def _log_start(self) -> None:
        """The run's ``start`` record, or ``resume`` for a resumed one."""
        common = {"epochs": self.cfg.epochs, "steps_per_epoch": self.steps_per_epoch,
                  "world_size": self.dd.world, "batch_size": self.cfg.batch_size}
        loop, data = self.loop, self.data
        if self.resumed:
            self.record({"event": "resume", "epoch": loop.epoch + 1,
                         "batch_in_epoch": loop.batch, "global_step": loop.global_step,
                         **common})
            return
        self.record({"event": "start", "data": str(data.root),
                     **({"data_folders": [str(r) for r in data.roots],
                         "draws_per_epoch": self.counts} if len(data.roots) > 1 else {}),
                     "train_sequences": len(data.train),
                     "reference_views": len(self.loader.views),
                     "val_sequences": len(data.val), "speakers": data.speakers,
                     "motion_scale": self.mcfg.mesh.motion_scale, "units": data.units,
                     "lve_region": data.lip_region,
                     "parameters": sum(p.numel() for p in self.model.parameters()),
                     "device": str(self.dev), "threads": torch.get_num_threads(), **common})

    def _warm_features(self) -> None:
        """Fill the frozen-feature cache for every train and val sequence before the first
        step (a ``features`` record says how many were computed and how long it took)."""
        t0 = time.perf_counter()
        cache, seqs = self.loader.features, self.data.train + self.data.val
        for info in seqs:
            motion, audio = self.loader.motion(info)
            cache.get(audio, motion.shape[0])
        self.record({"event": "features", "sequences": len(seqs), "computed": cache.computed,
                     "folder": str(cache.folder), "seconds": round(time.perf_counter() - t0, 2)})

    # ── training ──

    def fit(self) -> Path:
        """Run the remaining epochs; returns ``out/best``."""
        cfg, dd = self.cfg, self.dd
        if dd.world > 1:
            self.net = nn.parallel.DistributedDataParallel(
                self.module, device_ids=[self.dev.index] if self.dev.type == "cuda" else None,
                broadcast_buffers=False, find_unused_parameters=cfg.loss.detach_target_style)
        if dd.main:
            self.out.mkdir(parents=True, exist_ok=True)
            with atomic_path(self.out / CONFIG_COPY, force=True) as tmp:
                tmp.write_text(json.dumps(cfg.to_dict(), indent=1) + "\n", encoding="utf-8")
        dd.barrier()
        self._log_start()
        if self.loader.features is not None:
            self._warm_features()
        start_epoch, skip = self.loop.epoch, self.loop.batch
        for epoch in range(start_epoch, cfg.epochs):
            lr = _lr_at(cfg, epoch)
            for g in self.opt.param_groups:
                g["lr"] = lr
            resuming = epoch == start_epoch and skip > 0
            if not resuming:
                self.loop.sums = {}
            self.train_epoch(epoch, lr, first=skip if epoch == start_epoch else 0)
            metrics, is_best = self.evaluate_epoch(epoch, lr)
            if dd.main:
                self._save_checkpoints(epoch, metrics, is_best)
                self.loop.sums = {}
                self.save_state(epoch + 1, 0)
                self.record({"event": "epoch", **{k: (round(v, 6) if isinstance(v, float)
                                                      else v) for k, v in metrics.items()}})
            dd.barrier()
            # a run without validation data keeps `best` = the lowest training L_rec
        if dd.main:
            t = self.timing
            self.record({"event": "end", "global_step": self.loop.global_step,
                         "best_epoch": self.loop.best_epoch, "best_value": self.loop.best_value,
                         "wall_s": round(t.elapsed(), 3), "train_s": round(t.train_s, 3),
                         "train_sequences_per_s": t.sequences_per_s()})
        dd.barrier()
        return self.out / "best"

    def train_epoch(self, epoch: int, lr: float, first: int = 0) -> None:
        """The optimiser steps of 0-based ``epoch`` from batch ``first`` on (this rank's
        shard of the sampler's order, in batches of ``batch_size``)."""
        self.sampler.set_epoch(epoch)
        order = list(self.sampler)
        bs = self.cfg.batch_size
        batches = [order[i: i + bs] for i in range(0, len(order), bs)]
        for bi in range(first, len(batches)):
            self.train_step(epoch, bi, batches[bi], lr)
            if self.cfg.save_every_steps and \
                    self.loop.global_step % self.cfg.save_every_steps == 0 \
                    and bi + 1 < len(batches):
                self.save_state(epoch, bi + 1)

    def _batch(self, epoch: int, batch: Sequence[int]) -> dict[str, Tensor]:
        """The collated items of ``batch`` (indices into the train split): crops, references
        and views drawn from a generator keyed on (seed, epoch, item)."""
        items = []
        pool = self._pool(epoch)
        for p in batch:
            s = self.data.train[pool[p] if pool is not None else p]
            rng = _rng(self.cfg.seed, epoch, p)
            view = self.loader.view_for(s, rng)
            ref = view if view is not None else self.loader.reference_for(s, rng)
            items.append(self.loader.item(s, ref, self.cfg.max_frames, self.max_ref, rng,
                                          view=view is not None))
        return _collate(items, self.dev)

    def _pool(self, epoch: int) -> list[int] | None:
        """Train-split index of each sampler position in ``epoch`` (``data_weights``), or
        None when every item is drawn once (the sampler's positions are the indices)."""
        if self.cfg.data_weights is None:
            return None
        if self._pool_epoch != epoch:
            self._pool_epoch, self._pool_items = epoch, _weighted_pool(
                self.data.sources, self.counts, _rng(self.cfg.seed, epoch, 2 ** 31 - 1))
        return self._pool_items

    def train_step(self, epoch: int, bi: int, batch: Sequence[int], lr: float) -> None:
        """One optimiser step on batch ``bi`` of ``epoch``; then the centre update, the
        epoch sums, the log record and the progress callback."""
        cfg, dd, loop, timing = self.cfg, self.dd, self.loop, self.timing
        t0 = time.perf_counter()
        self.module.train()
        b = self._batch(epoch, batch)
        torch.manual_seed(_torch_seed(cfg.seed, epoch, bi, dd.rank, 7))   # dropout
        total, terms, s_r = self.net(b)
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.module.parameters(), cfg.grad_clip)
        self.opt.step()
        self.criterion.update_centres(s_r, b["speaker"],
                                      reduce=dd.all_sum if dd.world > 1 else None)
        loop.global_step += 1
        timing.steps += 1
        nb = len(batch)
        timing.seqs += nb * dd.world
        vals = {"total": float(total.detach()), **{k: float(v) for k, v in terms.items()}}
        if not all(math.isfinite(v) for v in vals.values()):
            raise InputError(self.out, f"training diverged at epoch {epoch + 1} step {bi + 1} "
                                       f"(non-finite loss {vals})")
        for k in _LOSS_KEYS:
            loop.sums[k] = loop.sums.get(k, 0.0) + vals[k] * nb
        loop.sums["n"] = loop.sums.get("n", 0.0) + nb
        timing.train_s += time.perf_counter() - t0
        if loop.global_step % cfg.log_every_steps == 0:
            self.record({"event": "step", "epoch": epoch + 1, "step": bi + 1,
                         "global_step": loop.global_step, "lr": lr,
                         **{k: round(v, 6) for k, v in vals.items()}})
        if self.progress is not None and dd.main:
            elapsed = timing.elapsed()
            eta = elapsed / max(timing.steps, 1) * (self.total_steps - loop.global_step)
            self.progress(TrainProgress(
                epoch=epoch + 1, epochs=cfg.epochs, step=bi + 1,
                steps_per_epoch=self.steps_per_epoch, global_step=loop.global_step,
                total_steps=self.total_steps, loss=vals["total"], lr=lr, elapsed_s=elapsed,
                eta_s=eta, sequences_per_s=timing.sequences_per_s()))

    def evaluate_epoch(self, epoch: int, lr: float) -> tuple[dict[str, Any], bool]:
        """End of 0-based ``epoch``: the training means over all processes, the validation
        metrics (rank 0, every ``val_every`` epochs and the last), and the best so far.

        Returns:
            (the epoch's metrics — complete on rank 0 —, whether this epoch is the new best).
        """
        cfg, dd, loop, data = self.cfg, self.dd, self.loop, self.data
        sums = torch.tensor([loop.sums.get(k, 0.0) for k in (*_LOSS_KEYS, "n")],
                            dtype=torch.float64)
        dd.all_sum(sums)
        n = max(float(sums[-1]), 1.0)
        train_means = {f"train_{k}": float(v) / n
                       for k, v in zip(_LOSS_KEYS, sums[:-1], strict=True)}
        metrics: dict[str, Any] = {"epoch": epoch + 1, "global_step": loop.global_step,
                                   "lr": lr, **train_means}
        last_epoch = epoch + 1 == cfg.epochs
        if dd.main and data.val and ((epoch + 1) % cfg.val_every == 0 or last_epoch):
            metrics.update(_validate(self.model, self.loader, data.val, cfg, self.dev,
                                     data.lips, data.unit_factor))
        metric = metrics.get(cfg.best_metric, metrics["train_rec"] if not data.val else None)
        is_best = False
        if dd.main and metric is not None and metric < loop.best_value:
            loop.best_value, loop.best_epoch, is_best = float(metric), epoch + 1, True
        if dd.main:
            metrics.update({"best_metric": cfg.best_metric, "best_value": loop.best_value,
                            "best_epoch": loop.best_epoch,
                            "train_sequences_per_s": self.timing.sequences_per_s()})
        return metrics, is_best


def train(data_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
          out_dir: str | os.PathLike[str],
          config: TrainConfig | str | os.PathLike[str] | None = None, resume: bool = False,
          device: str | torch.device = "auto",
          progress: Callable[[TrainProgress], None] | None = None,
          log: Callable[[dict[str, Any]], None] | None = None, *, dataset: str = "auto",
          force: bool = False) -> Path:
    """Train StyleSpeaker on a corpus; returns ``out_dir/best`` (a checkpoint directory).

    Args:
        data_dir: a corpus folder (``open_dataset``; ``dataset`` gives the kind), or a list
            of them trained on together (one face model, fps and units; distinct subjects;
            ``TrainConfig.data_weights`` sets how often each is drawn).
        out_dir: the run folder (see the module docstring). It must not exist unless
            ``resume`` (continue the run saved there) or ``force`` (start over: removed).
        config: a :class:`TrainConfig`, a JSON file, or None (defaults). With ``resume`` the
            saved run's config is used; a given config may differ only in ``epochs``,
            ``save_every_steps``, ``log_every_steps`` and ``num_threads``.
        device: ``auto`` (CUDA if available), ``cpu``, ``cuda``, ``cuda:N`` or a
            :class:`torch.device` (:func:`~stylespeaker.common.device.resolve_device`). Under
            DDP on CUDA each process uses ``cuda:LOCAL_RANK``.
        progress: called after every optimiser step with a :class:`TrainProgress` (rank 0).
        log: called with every record written to ``train_log.jsonl`` (rank 0).
    Under torchrun (WORLD_SIZE > 1) every process runs this function: the training split is
    sharded with a DistributedSampler, gradients and style-centre updates are averaged, and
    only rank 0 writes.
    Raises:
        InputError: bad data, config, output folder or resume state (one line).
    """
    dev = resolve_device(device)
    dd = _setup_distributed(dev)
    if dev.type == "cuda" and dd.world > 1:
        dev = torch.device("cuda", dd.local_rank)
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_threads = torch.get_num_threads()
    try:
        torch.use_deterministic_algorithms(True, warn_only=True)
        dirs = [Path(data_dir)] if isinstance(data_dir, str | os.PathLike) \
            else [Path(d) for d in data_dir]
        if not dirs:
            raise InputError(out_dir, "no data folder given")
        return _run(dirs, Path(out_dir), config, resume, dev, dd, progress, log, dataset,
                    force)
    finally:
        torch.use_deterministic_algorithms(prev_det)
        torch.set_num_threads(prev_threads)
        dd.close()          # after _run: its Trainer (and DDP wrapper) is gone


def _run(data_dirs: list[Path], out: Path, config: TrainConfig | str | os.PathLike[str] | None,
         resume: bool, dev: torch.device, dd: _Dist,
         progress: Callable[[TrainProgress], None] | None,
         log: Callable[[dict[str, Any]], None] | None, dataset: str, force: bool) -> Path:
    timing = _Throughput(t_start=time.perf_counter())
    cfg, state, info = _resolve_config(config, out, resume, force, dd)
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    trainer = Trainer(data_dirs, out, cfg, dev, dd, dataset=dataset,
                      resumed=info if resume else None, progress=progress, log=log,
                      timing=timing)
    if state is not None:
        trainer.resume(state, info)
    return trainer.fit()


__all__ = ["TrainConfig", "TrainProgress", "is_main_process", "motion_rms", "train"]
