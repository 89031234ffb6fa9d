"""Evaluation metrics of speech-driven facial animation (``docs/metrics.md``).

Every metric compares a ground-truth and a predicted *motion* sequence, motion = vertices −
template (T, V, 3), in the units the caller passes. :func:`sequence_metrics` converts the
sequence's units first (``"m"`` × 1000 → mm; ``"biwi"`` and other units are kept and reported
as they are, see :func:`unit_scale`), then computes everything for one sequence; :func:`pool`
combines sequences exactly (frame-pooled sums for LVE/FVE, means over sequences otherwise).

    seq = sequence_metrics(gt_motion, pred_motion, lip=lips, upper_face=upper, units="m")
    pooled = pool([seq, ...])      # {"lve_mm", "lve_sq", "fve_mm", "fdd", "fdd_abs", ...}

Definitions (all vectorised numpy, float64 accumulation):

- ``lve_mm``: per frame, max over lip vertices of ‖gt − pred‖₂; mean over all frames of all
  sequences pooled (the paper's wording). ``lve_sq``: the same with squared distances (the
  public code's convention, CodeTalker), mm².
- ``fve_mm``: per frame, mean over face vertices of ‖gt − pred‖₂; mean over all frames pooled.
- ``fdd``: per sequence, for each upper-face vertex the temporal (population) std of the squared
  displacement norm ‖m_v(t)‖², averaged over vertices, GT minus prediction (mm²); mean over
  sequences. ``fdd_abs``: mean over sequences of the per-sequence |fdd|.
- ``fdtw_mm``: dynamic time warping of GT against prediction, frame cost = mean over face
  vertices of ‖gt_i − pred_j‖₂, steps (1,0), (0,1), (1,1), no band; total cost of the optimal
  path / its number of cells; mean over sequences.
- ``ffe``: paper eq. 13. For each of the N·3 coordinate channels x (length T), X = rfft(x)/T;
  bins 0…19 (DC included; when T < 38 the spectrum has only T // 2 + 1 bins and is zero-padded
  to 20); the squared magnitude of the complex difference summed over the 20 bins, mean over
  channels (mm²); mean over sequences.

Length mismatch: every metric except ``fdtw`` crops both sequences to the shorter length
(frames 0 … min(T_gt, T_pred) − 1); FDTW aligns the full sequences.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FFE_BINS = 20
"""Fourier components of eq. 13 (bins 0 … 19, DC included)."""

METRIC_KEYS = ("lve_mm", "lve_sq", "fve_mm", "fdd", "fdd_abs", "fdtw_mm", "ffe")
"""Pooled metrics, in the order of the JSON contract (ARCHITECTURE.md, "Metrics")."""

_COST_CHUNK_BYTES = 64 * 2**20
"""Peak size of the (rows, T_pred, N, 3) difference block built by :func:`frame_cost_matrix`."""

Array = NDArray[np.float64]


# ───────────────────────────────────── helpers ─────────────────────────────────────


def unit_scale(units: str) -> tuple[float, str]:
    """Factor and label of the reported unit for a sequence unit.

    ``"m"`` → (1000, ``"mm"``); ``"mm"`` → (1, ``"mm"``); anything else, e.g. BIWI's
    normalised ``"biwi"`` units, → (1, units): metrics are then in the data's own units.
    """
    if units == "m":
        return 1000.0, "mm"
    if units == "mm":
        return 1.0, "mm"
    return 1.0, units


def _motion(x: ArrayLike, name: str) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name} must be (T, V, 3) motion, got shape {a.shape}")
    if a.shape[0] < 1:
        raise ValueError(f"{name} has no frames")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values")
    return a


def _pair(gt: ArrayLike, pred: ArrayLike) -> tuple[Array, Array]:
    g, p = _motion(gt, "ground truth"), _motion(pred, "prediction")
    if g.shape[1] != p.shape[1]:
        raise ValueError(f"ground truth has {g.shape[1]} vertices, prediction {p.shape[1]}")
    return g, p


def _region(idx: ArrayLike | None, num_vertices: int, name: str) -> NDArray[np.int64] | slice:
    """Validated vertex indices (None = every vertex, as a slice)."""
    if idx is None:
        return slice(None)
    a = np.asarray(idx)
    if a.ndim != 1 or a.size == 0 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} region must be a non-empty 1-D array of vertex indices")
    if a.min() < 0 or a.max() >= num_vertices:
        raise ValueError(f"{name} region has indices outside 0 … {num_vertices - 1}")
    return a.astype(np.int64)


def crop_to_common(gt: ArrayLike, pred: ArrayLike) -> tuple[Array, Array]:
    """Both sequences cut to the shorter length (frames 0 … min(T_gt, T_pred) − 1)."""
    g, p = _pair(gt, pred)
    n = min(g.shape[0], p.shape[0])
    return g[:n], p[:n]


# ─────────────────────────────────── frame errors ───────────────────────────────────


def lip_max_error(gt: ArrayLike, pred: ArrayLike, lip: ArrayLike) -> Array:
    """Per frame, max over lip vertices of the L2 distance (cropped to the shorter). (T,)

    Squaring the result gives CodeTalker's per-frame value (max of squared = square of max).
    """
    g, p = crop_to_common(gt, pred)
    idx = _region(lip, g.shape[1], "lip")
    return np.linalg.norm(g[:, idx] - p[:, idx], axis=-1).max(axis=-1)


def face_mean_error(gt: ArrayLike, pred: ArrayLike, face: ArrayLike | None = None) -> Array:
    """Per frame, mean over face vertices (None = all) of the L2 distance (cropped). (T,)"""
    g, p = crop_to_common(gt, pred)
    idx = _region(face, g.shape[1], "face")
    return np.linalg.norm(g[:, idx] - p[:, idx], axis=-1).mean(axis=-1)


def lve(gt: ArrayLike, pred: ArrayLike, lip: ArrayLike, squared: bool = False) -> float:
    """LVE of one sequence: mean over frames of :func:`lip_max_error` (squared if asked)."""
    e = lip_max_error(gt, pred, lip)
    return float(np.mean(e * e if squared else e))


def fve(gt: ArrayLike, pred: ArrayLike, face: ArrayLike | None = None) -> float:
    """FVE of one sequence: mean over frames of :func:`face_mean_error`."""
    return float(np.mean(face_mean_error(gt, pred, face)))


# ─────────────────────────────────────── FDD ───────────────────────────────────────


def upper_face_dynamics(motion: ArrayLike, upper_face: ArrayLike) -> float:
    """Mean over upper-face vertices of the temporal std (ddof 0) of ‖m_v(t)‖² (units²)."""
    m = _motion(motion, "motion")
    idx = _region(upper_face, m.shape[1], "upper-face")
    sq = np.einsum("tvc,tvc->tv", m[:, idx], m[:, idx])
    return float(np.std(sq, axis=0).mean())


def fdd(gt: ArrayLike, pred: ArrayLike, upper_face: ArrayLike) -> float:
    """Signed FDD of one sequence: dynamics(GT) − dynamics(prediction), both cropped to the
    shorter length (positive = the prediction moves the upper face less than the truth)."""
    g, p = crop_to_common(gt, pred)
    return upper_face_dynamics(g, upper_face) - upper_face_dynamics(p, upper_face)


# ─────────────────────────────────────── DTW ───────────────────────────────────────


def frame_cost_matrix(gt: ArrayLike, pred: ArrayLike, face: ArrayLike | None = None) -> Array:
    """C[i, j] = mean over face vertices of ‖gt_i − pred_j‖₂ (full lengths). (T_gt, T_pred)

    Built in row blocks so the (rows, T_pred, N, 3) difference stays under ~64 MB.
    """
    g, p = _pair(gt, pred)
    idx = _region(face, g.shape[1], "face")
    g32 = np.ascontiguousarray(g[:, idx], dtype=np.float32)
    p32 = np.ascontiguousarray(p[:, idx], dtype=np.float32)
    Tg, Tp, N = g32.shape[0], p32.shape[0], g32.shape[1]
    rows = max(1, _COST_CHUNK_BYTES // max(1, Tp * N * 3 * 4))
    cost = np.empty((Tg, Tp), dtype=np.float64)
    for r0 in range(0, Tg, rows):
        d = g32[r0:r0 + rows, None] - p32[None]                   # (r, Tp, N, 3)
        dist = np.sqrt(np.einsum("rtnc,rtnc->rtn", d, d))
        cost[r0:r0 + rows] = dist.mean(axis=-1, dtype=np.float64)
    return cost


def dtw(cost: ArrayLike) -> tuple[float, int]:
    """Dynamic time warping over a cost matrix, steps (1,0), (0,1), (1,1), no band.

    The path runs from (0, 0) to (n − 1, m − 1) and minimises its total cost; among paths of
    equal cost the predecessor is chosen diagonal first, then (i − 1, j), then (i, j − 1).
    Vectorised over anti-diagonals (cells with i + j = k depend only on diagonals k − 1 and
    k − 2), so the Python loop runs n + m − 1 times.

    Returns:
        (total cost of the optimal path, number of cells on it).
    """
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1:
        raise ValueError(f"cost must be a non-empty 2-D matrix, got shape {c.shape}")
    n, m = c.shape
    inf = np.inf
    # accumulated cost and path length, indexed [i, j] with a border row/column at index 0
    acc = np.full((n + 1, m + 1), inf)
    length = np.zeros((n + 1, m + 1), dtype=np.int64)
    acc[0, 0] = 0.0
    for k in range(n + m - 1):                   # cells (i, j), i + j = k, 0-based
        i = np.arange(max(0, k - m + 1), min(n, k + 1))
        j = k - i
        ip, jp = i + 1, j + 1                     # padded indices
        cands = np.stack([acc[ip - 1, jp - 1], acc[ip - 1, jp], acc[ip, jp - 1]])
        lens = np.stack([length[ip - 1, jp - 1], length[ip - 1, jp], length[ip, jp - 1]])
        best = np.argmin(cands, axis=0)          # first minimum: diagonal preferred on ties
        cols = np.arange(len(i))
        acc[ip, jp] = c[i, j] + cands[best, cols]
        length[ip, jp] = lens[best, cols] + 1
    return float(acc[n, m]), int(length[n, m])


def fdtw(gt: ArrayLike, pred: ArrayLike, face: ArrayLike | None = None) -> float:
    """FDTW of one sequence: optimal DTW path cost / path length over
    :func:`frame_cost_matrix` (input units; lengths may differ)."""
    total, steps = dtw(frame_cost_matrix(gt, pred, face))
    return total / steps


# ─────────────────────────────────────── FFE ───────────────────────────────────────


def fourier_components(x: ArrayLike, bins: int = FFE_BINS) -> NDArray[np.complex128]:
    """rfft(x)/T along axis 0, bins 0 … bins − 1. A length-T signal has T // 2 + 1 bins;
    when that is fewer than ``bins`` the spectrum is zero-padded (the missing frequencies are
    0), so a constant offset gives DC only at any T. x: (T, ...) → (bins, ...) complex."""
    a = np.asarray(x, dtype=np.float64)
    T = a.shape[0]
    X = np.fft.rfft(a, axis=0)[:bins] / T
    if X.shape[0] < bins:
        pad = np.zeros((bins - X.shape[0],) + X.shape[1:], dtype=X.dtype)
        X = np.concatenate([X, pad], axis=0)
    return X


def ffe(gt: ArrayLike, pred: ArrayLike, face: ArrayLike | None = None,
        bins: int = FFE_BINS) -> float:
    """FFE of one sequence (eq. 13): mean over the N·3 coordinate channels of
    Σ_{k<bins} |X_k − X̂_k|², X = rfft(x)/T (cropped to the shorter length; units²)."""
    g, p = crop_to_common(gt, pred)
    idx = _region(face, g.shape[1], "face")
    diff = fourier_components(g[:, idx].reshape(g.shape[0], -1), bins) \
        - fourier_components(p[:, idx].reshape(p.shape[0], -1), bins)
    return float((diff.real ** 2 + diff.imag ** 2).sum(axis=0).mean())


# ───────────────────────────────── per sequence, pooled ─────────────────────────────────


@dataclass(frozen=True)
class SequenceMetrics:
    """Every metric of one sequence, in the reported unit (mm for metres).

    Attributes:
        frames: frames scored by the frame metrics (min of both lengths).
        frames_gt, frames_pred: the two lengths (FDTW uses them in full).
        lve_sum_mm, lve_sq_sum, fve_sum_mm: sums over frames (exact pooling).
        fdd: signed FDD (units²). fdtw_mm: FDTW. ffe: FFE (units²).
        units: the reported unit (``"mm"`` or the data's own, e.g. ``"biwi"``).
    """

    frames: int
    frames_gt: int
    frames_pred: int
    lve_sum_mm: float
    lve_sq_sum: float
    fve_sum_mm: float
    fdd: float
    fdtw_mm: float
    ffe: float
    units: str

    @property
    def lve_mm(self) -> float:
        """This sequence's mean of per-frame lip max errors (Imitator's per-sequence value)."""
        return self.lve_sum_mm / self.frames

    @property
    def lve_sq(self) -> float:
        return self.lve_sq_sum / self.frames

    @property
    def fve_mm(self) -> float:
        return self.fve_sum_mm / self.frames

    def to_dict(self) -> dict[str, float | int | str]:
        """JSON-ready: the fields plus the per-sequence means."""
        d: dict[str, float | int | str] = dict(asdict(self))
        d.update(lve_mm=self.lve_mm, lve_sq=self.lve_sq, fve_mm=self.fve_mm)
        return d


def sequence_metrics(gt_motion: ArrayLike, pred_motion: ArrayLike, *, lip: ArrayLike,
                     upper_face: ArrayLike, face: ArrayLike | None = None,
                     units: str = "m") -> SequenceMetrics:
    """All metrics of one sequence.

    Args:
        gt_motion, pred_motion: (T, V, 3) motion (vertices − template) in ``units``; lengths
            may differ (see the module docstring).
        lip: lip vertex indices (LVE). upper_face: upper-face indices (FDD).
        face: face vertex indices for FVE, FDTW and FFE (None = every vertex).
        units: the data's units; converted by :func:`unit_scale`.

    Raises:
        ValueError: bad shapes, vertex counts that differ, non-finite values, bad regions.
    """
    scale, label = unit_scale(units)
    g, p = _pair(gt_motion, pred_motion)
    g, p = g * scale, p * scale
    gc, pc = crop_to_common(g, p)
    lip_err = lip_max_error(gc, pc, lip)
    return SequenceMetrics(
        frames=int(gc.shape[0]), frames_gt=int(g.shape[0]), frames_pred=int(p.shape[0]),
        lve_sum_mm=float(lip_err.sum()), lve_sq_sum=float((lip_err ** 2).sum()),
        fve_sum_mm=float(face_mean_error(gc, pc, face).sum()),
        fdd=fdd(gc, pc, upper_face), fdtw_mm=fdtw(g, p, face), ffe=ffe(gc, pc, face),
        units=label)


def pool(sequences: Iterable[SequenceMetrics]) -> dict[str, float]:
    """Dataset-level metrics (keys :data:`METRIC_KEYS`).

    ``lve_mm``, ``lve_sq``, ``fve_mm``: sums over all frames of all sequences / total frames
    (exact frame pooling, so long sequences weigh more). ``fdd``, ``fdd_abs``, ``fdtw_mm``,
    ``ffe``: mean over sequences (``fdd_abs`` of the per-sequence |fdd|).

    Raises:
        ValueError: no sequences, or sequences in different units.
    """
    seqs: Sequence[SequenceMetrics] = list(sequences)
    if not seqs:
        raise ValueError("no sequences to pool")
    units = {s.units for s in seqs}
    if len(units) > 1:
        raise ValueError(f"sequences in different units: {sorted(units)}")
    frames = sum(s.frames for s in seqs)
    fdds = np.array([s.fdd for s in seqs])
    return {
        "lve_mm": sum(s.lve_sum_mm for s in seqs) / frames,
        "lve_sq": sum(s.lve_sq_sum for s in seqs) / frames,
        "fve_mm": sum(s.fve_sum_mm for s in seqs) / frames,
        "fdd": float(fdds.mean()),
        "fdd_abs": float(np.abs(fdds).mean()),
        "fdtw_mm": float(np.mean([s.fdtw_mm for s in seqs])),
        "ffe": float(np.mean([s.ffe for s in seqs])),
    }


__all__ = [
    "FFE_BINS", "METRIC_KEYS", "SequenceMetrics", "crop_to_common", "dtw", "face_mean_error",
    "fdd", "fdtw", "ffe", "fourier_components", "frame_cost_matrix", "fve", "lip_max_error",
    "lve", "pool", "sequence_metrics", "unit_scale", "upper_face_dynamics",
]
