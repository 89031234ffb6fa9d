"""Evaluation of a model (or a baseline) on Test-A / Test-B (``docs/metrics.md``).

    index = open_dataset("corpus/")
    result = evaluate(model, index, "test-b")              # model: StyleSpeaker or Predictor
    write_metrics(result, "metrics.json", force=True)
    print(metrics_table_markdown([result, evaluate(ZeroMotionPredictor(), index, "test-b")]))

Reference protocol (ARCHITECTURE.md, "Evaluation protocol"):

- ``test-a`` (seen speakers; also ``val``): each scored sentence takes as its style reference
  the speaker's **first training sentence by sequence id** (``index.sequences`` is sorted by
  id). Every sentence of the split is scored.
- ``test-b`` (unseen speakers): the speaker's **first Test-B sentence by id** is the reference
  and is **not scored**; the other Test-B sentences of that speaker are scored with it.
  A speaker with a single Test-B sentence contributes nothing.

``references`` (subject → sequence id) overrides the choice per speaker; a reference is never
scored. A StyleSpeaker is run through the one inference path
(:class:`~.inference.InferenceModel`, the same as ``animate``): S_r from the reference's
motion, then the motion from the sentence's audio for exactly the ground truth's frame count,
with the checkpoint's α and windows. The shipped decoder is non-autoregressive
(``decoder.feedback = "none"``): all frames are decoded in one causal pass.

Result (a JSON-ready dict, keys exactly as the contract)::

    {"split": "test-b", "checkpoint": "...", "n_sequences": 10,
     "metrics": {"lve_mm", "lve_sq", "fve_mm", "fdd", "fdd_abs", "fdtw_mm", "ffe"},
     "per_sequence": [{"id", "subject", "reference", "frames", "frames_gt", "frames_pred",
                       "units", "lve_mm", "lve_sq", "fve_mm", "fdd", "fdtw_mm", "ffe",
                       "lve_sum_mm", "lve_sq_sum", "fve_sum_mm"}, ...]}
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path
from stylespeaker.common.progress import Progress, report

from .datasets import DatasetIndex, Sample, SequenceInfo
from .inference import InferenceModel
from .metrics import METRIC_KEYS, SequenceMetrics, pool, sequence_metrics
from .network import StyleSpeaker

SPLITS = ("test-a", "test-b", "val")
"""Splits :func:`evaluate` accepts (``val`` follows the Test-A protocol)."""



# ─────────────────────────────────────── predictors ───────────────────────────────────────


@dataclass(frozen=True)
class PredictionInput:
    """What a predictor may use for one sentence (never its ground-truth motion).

    Attributes:
        id, subject: the scored sequence.
        audio: float32 (N,) mono waveform at ``sample_rate`` Hz.
        template: float32 (V, 3) the speaker's neutral face, data units.
        num_frames: frames to produce (the ground truth's count) at ``fps``.
        fps: motion frame rate.
        reference_id: the style reference sentence.
        reference_motion: float32 (T_r, V, 3) its motion (vertices − template).
    """

    id: str
    subject: str
    audio: NDArray[np.float32]
    sample_rate: int
    template: NDArray[np.float32]
    num_frames: int
    fps: float
    reference_id: str
    reference_motion: NDArray[np.float32]


@runtime_checkable
class Predictor(Protocol):
    """Anything :func:`evaluate` can score.

    Attributes:
        name: shown as ``checkpoint`` in the result when no checkpoint name is given.
        sample_rate: audio rate it wants (None = the dataset's, 16 kHz).
    """

    name: str
    sample_rate: int | None

    def predict(self, inp: PredictionInput) -> NDArray[np.floating[Any]]:
        """(T, V, 3) absolute vertices in data units (T should be ``inp.num_frames``; other
        lengths are scored per :mod:`.metrics`: cropped, FDTW on the full sequences)."""
        ...


class ZeroMotionPredictor:
    """Baseline: the speaker's template in every frame (motion = 0)."""

    name = "baseline:zero-motion"
    sample_rate: int | None = None

    def predict(self, inp: PredictionInput) -> NDArray[np.float32]:
        return np.repeat(inp.template[None], inp.num_frames, axis=0)


class MeanMotionPredictor:
    """Baseline: template + a constant mean motion in every frame.

    Args:
        mean_motion: (V, 3) motion added to the speaker's template; None = the temporal mean
            of the style reference's motion (so Test-B uses only the allowed reference).
        name: label in results.

    :meth:`fit` builds the other variant: the mean motion over every frame of a split
    (default ``train``), pooled over speakers.
    """

    sample_rate: int | None = None

    def __init__(self, mean_motion: ArrayLike | None = None, name: str | None = None) -> None:
        self.mean_motion = None if mean_motion is None \
            else np.asarray(mean_motion, dtype=np.float32)
        if self.mean_motion is not None and (self.mean_motion.ndim != 2
                                             or self.mean_motion.shape[1] != 3):
            raise ValueError(f"mean_motion must be (V, 3), got {self.mean_motion.shape}")
        self.name = name or ("baseline:mean-motion(reference)" if mean_motion is None
                             else "baseline:mean-motion")

    @classmethod
    def fit(cls, index: DatasetIndex, split: str = "train") -> MeanMotionPredictor:
        """Mean motion over all frames of ``split`` (frame-pooled)."""
        seqs = index.split(split)
        if not seqs:
            raise InputError(index.root, f"split {split!r} has no sequences to fit a mean on")
        total = np.zeros((index.num_vertices, 3), dtype=np.float64)
        frames = 0
        for info in seqs:
            m = index.load(info).motion
            total += m.sum(axis=0, dtype=np.float64)
            frames += m.shape[0]
        return cls(total / frames, name=f"baseline:mean-motion({split})")

    def predict(self, inp: PredictionInput) -> NDArray[np.float32]:
        mean = inp.reference_motion.mean(axis=0) if self.mean_motion is None \
            else self.mean_motion
        if mean.shape != inp.template.shape:
            raise ValueError(f"mean motion {mean.shape} does not fit the template "
                             f"{inp.template.shape}")
        frame = (inp.template + mean).astype(np.float32)
        return np.repeat(frame[None], inp.num_frames, axis=0)


class ModelPredictor:
    """A StyleSpeaker as a predictor, through the one inference path
    (:class:`~.inference.InferenceModel`: S_r from the reference, then
    :meth:`~.inference.InferenceModel.generate_motion`), so evaluation scores exactly what
    ``animate`` produces for the same checkpoint, audio and style.

    Args:
        model: an :class:`~.inference.InferenceModel` (its device and settings are used), or
            a bare :class:`StyleSpeaker` (moved to ``device``, settings from its config; its
            training flag is restored afterwards by :func:`evaluate`).
        device: for a bare network: ``"auto"``, ``"cpu"``, ``"cuda"`` or a torch device.
        alpha: α of eq. 2 (default: the model's settings, i.e. the checkpoint's).
        name: label in results.
        speakers: the checkpoint's training speakers in one-hot order; the one-hot baseline
            (``style.source = "onehot"``) animates a seen speaker with its own embedding and
            an unseen one with the mean training speaker (ignoring the reference).
    """

    def __init__(self, model: StyleSpeaker | InferenceModel, device: str | torch.device = "cpu",
                 alpha: float | None = None, name: str = "stylespeaker",
                 speakers: list[str] | None = None) -> None:
        im = model if isinstance(model, InferenceModel) else InferenceModel(model, device)
        self.inference = im.with_settings(alpha=alpha)
        self.model = self.inference.network
        self.device = self.inference.device
        self.speakers = list(speakers or [])
        self.name = name
        self.sample_rate: int | None = self.inference.sample_rate

    @property
    def alpha(self) -> float:
        return self.inference.settings.alpha

    def check(self, index: DatasetIndex) -> None:
        """The model must match the dataset's vertex count and frame rate.

        Raises:
            InputError: a mismatch (one line, for the CLI).
        """
        mc = self.model.config.mesh
        if mc.num_vertices != index.num_vertices:
            raise InputError(index.root, f"the model animates {mc.num_vertices} vertices, the "
                                         f"dataset has {index.num_vertices}")
        if abs(mc.fps - index.fps) > 1e-6:
            raise InputError(index.root, f"the model runs at {mc.fps:g} fps, the dataset at "
                                         f"{index.fps:g} fps")

    def predict(self, inp: PredictionInput) -> NDArray[np.float32]:
        im = self.inference
        if self.model.speaker_extractor is None:     # one-hot baseline: S_r by speaker id
            sid = self.speakers.index(inp.subject) if inp.subject in self.speakers else -1
            motion = im.generate_motion(inp.audio, None, speaker_id=sid,
                                        num_frames=inp.num_frames)
        else:
            motion = im.generate_motion(inp.audio, im.speaker_style(inp.reference_motion),
                                        num_frames=inp.num_frames)
        return inp.template[None] + motion


# ─────────────────────────────────────── regions ───────────────────────────────────────


def default_regions(index: DatasetIndex) -> dict[str, NDArray[np.int64]]:
    """``lips``, ``upper_face`` and ``face`` of the default face model, when the dataset uses
    it (same vertex count, and ``metadata.json``'s face model id if it has one).

    Raises:
        InputError: another face model: its regions must be given explicitly.
    """
    from ..reconstruction.face_model import MODEL_ID, build_face_model_arrays

    arrays = build_face_model_arrays()
    fm_meta = (index.metadata or {}).get("face_model")
    fm_id = fm_meta.get("id") if isinstance(fm_meta, dict) else None
    V = index.num_vertices
    if V != arrays.template.shape[0] or (fm_id is not None and fm_id != MODEL_ID):
        raise InputError(index.root, f"the dataset's face model ({V} vertices"
                         f"{', ' + str(fm_id) if fm_id else ''}) is not the default one: give "
                         "the lip and upper-face vertex indices (e.g. lve.txt, fdd.txt)")
    return {k: arrays.regions[k] for k in ("lips", "upper_face", "face")}


def read_region(path: str | os.PathLike[str], num_vertices: int | None = None
                ) -> NDArray[np.int64]:
    """0-based vertex indices from a text file (any separators: BIWI's ``lve.txt``, one per
    line, commas...) or a ``.npy`` array; sorted and unique.

    Raises:
        InputError: unreadable, empty, not integers, or out of range for ``num_vertices``.
    """
    p = Path(path)
    try:
        if p.suffix == ".npy":
            raw = np.load(p, allow_pickle=False)
            if not np.issubdtype(raw.dtype, np.integer):
                raise InputError(p, f"region array must hold integers, not {raw.dtype}")
            idx = raw.reshape(-1).astype(np.int64)
        else:
            text = p.read_text(encoding="utf-8")
            tokens = [tok for tok in re.split(r"[\s,;\[\]]+", text) if tok]
            if not all(re.fullmatch(r"[+-]?\d+", tok) for tok in tokens):
                raise InputError(p, "region files hold integer vertex indices only")
            idx = np.array([int(tok) for tok in tokens], dtype=np.int64)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise InputError(p, f"cannot read region file ({' '.join(str(e).split())})") from None
    if idx.size == 0:
        raise InputError(p, "region file is empty")
    if idx.min() < 0 or (num_vertices is not None and idx.max() >= num_vertices):
        raise InputError(p, f"region indices must lie in 0 … {(num_vertices or 1) - 1}")
    return np.unique(idx)


# ─────────────────────────────────────── protocol ───────────────────────────────────────


def evaluation_plan(index: DatasetIndex, split: str,
                    references: Mapping[str, str] | None = None
                    ) -> list[tuple[SequenceInfo, SequenceInfo]]:
    """(scored sequence, its style reference) pairs of a split, by sequence id.

    Args:
        index: the dataset. split: ``test-a``, ``test-b`` or ``val``.
        references: subject → reference sequence id overriding the default choice (module
            docstring); it must be a sequence of that subject and is never scored.

    Raises:
        ValueError: an unknown split.
        InputError: an empty split, a seen speaker without training sentences, a bad override.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; one of {', '.join(SPLITS)}")
    seqs = index.split(split)
    if not seqs:
        raise InputError(index.root, f"split {split!r} has no sequences")
    references = dict(references or {})
    ref_pool = index.split("test-b" if split == "test-b" else "train")
    chosen: dict[str, SequenceInfo] = {}
    for subject in sorted({s.subject for s in seqs}):
        if subject in references:
            ref = index.get(references[subject])
            if ref.subject != subject:
                raise InputError(index.root, f"reference {ref.id!r} is not a sentence of "
                                             f"{subject!r}")
        else:
            own = [s for s in ref_pool if s.subject == subject]   # sorted by id
            if not own:
                raise InputError(index.root, f"speaker {subject!r} of split {split!r} has no "
                                             "training sentence to use as style reference")
            ref = own[0]
        chosen[subject] = ref
    plan = [(s, chosen[s.subject]) for s in seqs if s.id != chosen[s.subject].id]
    if not plan:
        raise InputError(index.root, f"split {split!r} has nothing to score once the "
                                     "reference sentences are set aside")
    return plan


def evaluate(model: StyleSpeaker | InferenceModel | Predictor, index: DatasetIndex,
             split: str = "test-a", *,
             lip_region: ArrayLike | None = None, upper_face_region: ArrayLike | None = None,
             face_region: ArrayLike | None = None, device: str | torch.device = "cpu",
             progress: Progress | None = None, checkpoint: str | None = None,
             references: Mapping[str, str] | None = None,
             alpha: float | None = None, speakers: list[str] | None = None
             ) -> dict[str, Any]:
    """Score a model or a baseline on one split with the reference protocol.

    Args:
        model: an :class:`~.inference.InferenceModel` or a :class:`StyleSpeaker` (wrapped in
            :class:`ModelPredictor`), or any :class:`Predictor`.
        index: the dataset (:func:`~.datasets.open_dataset`).
        split: ``test-a`` (seen speakers), ``test-b`` (unseen) or ``val`` (Test-A protocol).
        lip_region, upper_face_region: vertex indices for LVE and FDD; both None = the default
            face model's ``lips`` / ``upper_face`` (:func:`default_regions`).
        face_region: vertices of FVE, FDTW and FFE (None = every vertex).
        device: for a StyleSpeaker: ``auto``, ``cpu``, ``cuda`` or a torch device.
        progress: ``progress("sequences", done, total)`` after each scored sequence.
        checkpoint: recorded as ``"checkpoint"`` (default: the predictor's name).
        references: per-speaker reference overrides (:func:`evaluation_plan`).
        alpha: α of eq. 2 for a StyleSpeaker (default: its config's).
        speakers: a StyleSpeaker's training speakers (one-hot order; :class:`ModelPredictor`).

    Returns:
        The result dict (module docstring); metrics in mm (metres data) or the data's units.

    Raises:
        InputError: an empty split, a missing reference, a model that does not fit the data,
            regions missing for a non-default face model.
        ValueError: a prediction of the wrong shape or with non-finite values.
    """
    predictor = _as_predictor(model, device, alpha, speakers)
    if lip_region is None or upper_face_region is None:
        regions = default_regions(index)
        lip_region = regions["lips"] if lip_region is None else lip_region
        upper_face_region = regions["upper_face"] if upper_face_region is None \
            else upper_face_region
    plan = evaluation_plan(index, split, references)
    net = predictor.model if isinstance(predictor, ModelPredictor) else None
    if isinstance(predictor, ModelPredictor):
        predictor.check(index)
    was_training = net.training if net is not None else False
    if net is not None:
        net.eval()
    rate = predictor.sample_rate or index.sample_rate
    ref_motion: dict[str, NDArray[np.float32]] = {}
    rows: list[dict[str, Any]] = []
    scored: list[SequenceMetrics] = []
    try:
        for done, (info, ref) in enumerate(plan, start=1):
            if ref.id not in ref_motion:
                ref_motion[ref.id] = index.load(ref, rate).motion.astype(np.float32)
            m = _score(predictor, index.load(info, rate), ref.id, ref_motion[ref.id],
                       lip_region, upper_face_region, face_region)
            scored.append(m)
            rows.append({"id": info.id, "subject": info.subject, "reference": ref.id,
                         **m.to_dict()})
            report(progress, "sequences", done, len(plan))
    finally:
        if net is not None:
            net.train(was_training)
    pooled = pool(scored)
    return {
        "split": split,
        "checkpoint": checkpoint if checkpoint is not None else predictor.name,
        "n_sequences": len(rows),
        "metrics": {k: float(pooled[k]) for k in METRIC_KEYS},
        "per_sequence": rows,
    }


def _as_predictor(model: StyleSpeaker | InferenceModel | Predictor, device: str | torch.device,
                  alpha: float | None, speakers: list[str] | None) -> Predictor:
    if isinstance(model, (StyleSpeaker, InferenceModel)):
        return ModelPredictor(model, device, alpha=alpha, speakers=speakers)
    if isinstance(model, Predictor):
        return model
    raise TypeError(f"expected a StyleSpeaker or a Predictor, got {type(model).__name__}")


def _score(predictor: Predictor, sample: Sample, ref_id: str, ref_motion: NDArray[np.float32],
           lip: ArrayLike, upper_face: ArrayLike, face: ArrayLike | None) -> SequenceMetrics:
    """One sentence: the predictor's vertices, checked, scored against the ground truth."""
    info = sample.info
    pred = np.asarray(predictor.predict(_request(sample, ref_id, ref_motion)))
    if pred.ndim != 3 or pred.shape[1:] != sample.template.shape or pred.shape[0] < 1:
        raise ValueError(f"{info.id}: prediction has shape {pred.shape}, expected "
                         f"(T, {sample.template.shape[0]}, 3)")
    if not np.all(np.isfinite(pred)):
        raise ValueError(f"{info.id}: prediction has non-finite values")
    return sequence_metrics(sample.motion, pred - sample.template[None], lip=lip,
                            upper_face=upper_face, face=face, units=info.units)


def _request(sample: Sample, ref_id: str, ref_motion: NDArray[np.float32]) -> PredictionInput:
    info = sample.info
    return PredictionInput(
        id=info.id, subject=info.subject, audio=sample.audio.astype(np.float32, copy=False),
        sample_rate=sample.sample_rate, template=sample.template.astype(np.float32, copy=False),
        num_frames=int(sample.vertices.shape[0]), fps=info.fps, reference_id=ref_id,
        reference_motion=ref_motion)


# ─────────────────────────────────────── output ───────────────────────────────────────

_COLUMNS = (("lve_mm", "LVE ({u}) ↓"), ("lve_sq", "LVE² ({u}²) ↓"), ("fve_mm", "FVE ({u}) ↓"),
            ("fdd", "FDD ({u}²)"), ("fdd_abs", "\\|FDD\\| ({u}²) ↓"),
            ("fdtw_mm", "FDTW ({u}) ↓"), ("ffe", "FFE ({u}²) ↓"))


def result_units(result: Mapping[str, Any]) -> str:
    """The unit label of a result (``"mm"`` or the data's own, e.g. ``"biwi"``)."""
    units = {row.get("units", "mm") for row in result.get("per_sequence", [])}
    return units.pop() if len(units) == 1 else "mm"


def metrics_table_markdown(results: list[dict[str, Any]]) -> str:
    """A markdown table, one row per result (model, split, n, the seven metrics; 4 significant
    digits). Units come from the results; mixing units in one table is refused.

    Raises:
        ValueError: no results, or results in different units.
    """
    if not results:
        raise ValueError("no results to tabulate")
    units = {result_units(r) for r in results}
    if len(units) > 1:
        raise ValueError(f"results in different units: {sorted(units)}")
    u = units.pop()
    head = ["model", "split", "n"] + [label.format(u=u) for _, label in _COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * 7) + "|"]
    for r in results:
        name = str(r.get("checkpoint", "")).replace("|", "\\|")
        cells = [name, str(r["split"]), str(r["n_sequences"])]
        cells += [f"{float(r['metrics'][k]):.4g}" for k, _ in _COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_metrics(result: Mapping[str, Any], path: str | os.PathLike[str],
                  force: bool = False) -> Path:
    """Write a result as JSON (indent 2, strict: no NaN), atomically.

    Raises:
        InputError: the output exists and ``force`` is False, or cannot be written.
    """
    text = json.dumps(result, indent=2, allow_nan=False) + "\n"
    with atomic_path(path, force) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


__all__ = [
    "SPLITS", "MeanMotionPredictor", "ModelPredictor", "PredictionInput", "Predictor",
    "ZeroMotionPredictor", "default_regions", "evaluate", "evaluation_plan",
    "metrics_table_markdown", "read_region", "result_units", "write_metrics",
]
