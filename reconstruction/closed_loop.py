"""Closed-loop evaluation of the front end: a reconstruction scored against a known truth.

The truth is a face-model motion with a known pose — what a rendered synthetic clip was made
of (``SyntheticClip.truth()`` in the corpus package's ``synthetic_video``) — given as
arrays (:class:`Truth`), so this module needs nothing above ``reconstruction/``. The
reconstruction is the ``MeshSequence`` fields of the front end (or a ``fit_track`` result)
at the truth's frame rate, frame j at j / fps. Used by ``benchmarks/bench_closed_loop.py``
(``docs/benchmarks/closed_loop.md``) and ``tests/test_closed_loop.py``.

Pose convention (the same as :mod:`.fitting` / ``MeshSequence.pose``): canonical metres →
image pixels, ``q = P[:3, :3] p + P[:3, 3]`` with ``P[:3, :3] = k · D · σ_t · R_t``,
``D = diag(1, −1, −1)``, ``k`` the camera's pixels per metre, ``σ_t`` the head's scale factor
and ``R_t`` the head rotation in the canonical frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .face_model import build_face_model_arrays

__all__ = ["Truth", "compare_reconstruction", "project"]


def project(vertices: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(T, V, 3) float64: canonical vertices (T, V, 3) metres through poses (T, 4, 4)
    (x, y image pixels, z camera depth in pixels)."""
    P = pose.astype(np.float64)
    v = vertices.astype(np.float64)
    return v @ np.swapaxes(P[:, :3, :3], -1, -2) + P[:, None, :3, 3]


@dataclass(frozen=True)
class Truth:
    """The ground truth of a clip (numpy; canonical metres).

    Attributes:
        vertices: (T, V, 3) true face (template + expression), head pose removed.
        template: (V, 3) the speaker's true neutral face.
        pose: (T, 4, 4) float64 canonical metres → image pixels (module docstring).
        scale: (T,) the head's scale factor σ_t (1 = the camera's nominal size).
        px_per_m: the camera's pixels per metre k (at head scale 1).
    """

    vertices: np.ndarray
    template: np.ndarray
    pose: np.ndarray
    scale: np.ndarray
    px_per_m: float

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    def projected(self, n: int | None = None) -> np.ndarray:
        """(n, V, 3) float64: the true mesh of the first ``n`` frames through the true pose."""
        return project(self.vertices[:n], self.pose[:n])


# --------------------------------------------------------------------------------------------
# small numerics
# --------------------------------------------------------------------------------------------
def _project_so3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to a 3×3 matrix."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles (degrees) of (..., 3, 3)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _rel_rms(err: np.ndarray, ref: np.ndarray) -> float:
    """RMS(err) / RMS(ref) (the reference's RMS floored at 1e-12)."""
    return float(np.sqrt(np.mean(err ** 2)) / max(np.sqrt(np.mean(ref ** 2)), 1e-12))


def _stats(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "max": float(x.max())}


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson r (NaN when either is constant)."""
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


# --------------------------------------------------------------------------------------------
# alignment of the conventions, and the truth's lip measures
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Alignment:
    """The reconstruction's poses against the truth's, over the first ``n`` frames."""

    n: int
    ok: np.ndarray  # (n,) bool: the frames compared
    offset: np.ndarray  # (3, 3) O: R_rec ≈ R_true · O
    scale: float  # a: reconstructed metres → true metres
    error_deg: np.ndarray  # (valid,) rotation error after the offset
    raw_deg: np.ndarray  # (valid,) without it


def _align(truth: Truth, pose: np.ndarray, n: int, ok: np.ndarray) -> _Alignment:
    """Rotation offset (chordal L2 mean of R_trueᵀ R_rec over the valid frames) and scale
    a = s_rec / (k · median σ), both from the poses alone."""
    sig = truth.scale[:n]
    R_true = truth.pose[:n, :3, :3] / (truth.px_per_m * sig)[:, None, None]
    A = np.asarray(pose[:n, :3, :3], np.float64)
    s_rec = np.cbrt(np.linalg.det(A))
    R_rec = A / s_rec[:, None, None]
    rel = np.swapaxes(R_true, -1, -2) @ R_rec
    off = _project_so3(rel[ok].mean(0))
    err = _angle_deg(np.swapaxes(R_true @ off, -1, -2) @ R_rec)[ok]
    raw = _angle_deg(rel)[ok]
    a = float(np.median(s_rec[ok]) / (truth.px_per_m * np.median(sig[ok])))
    return _Alignment(n, ok, off, a, err, raw)


@dataclass(frozen=True)
class _TrueLips:
    """The truth's lip measures on the valid frames (metres)."""

    motion: np.ndarray  # (valid, L, 3) lip vertices − template
    centred: np.ndarray  # the same, each vertex's mean removed
    gap: np.ndarray  # (valid,) vertical inner-lip gap


def _true_lips(truth: Truth, al: _Alignment, lips: np.ndarray,
               gap_vertices: tuple[int, int]) -> _TrueLips:
    n, ok = al.n, al.ok
    true_m = (truth.vertices[:n, lips] - truth.template[lips]).astype(np.float64)[ok]
    i, j = gap_vertices
    gap_t = (truth.vertices[:n, i, 1] - truth.vertices[:n, j, 1]).astype(np.float64)[ok]
    return _TrueLips(true_m, true_m - true_m.mean(0), gap_t)


# --------------------------------------------------------------------------------------------
# the scores
# --------------------------------------------------------------------------------------------
def _lip_scores(vertices: np.ndarray, template: np.ndarray, al: _Alignment, tl: _TrueLips,
                lips: np.ndarray, gap_vertices: tuple[int, int]) -> dict[str, Any]:
    """The reconstruction's lip motion (``a · (v_rec − τ_rec) · Oᵀ``) against the truth's."""
    n, ok, off, a = al.n, al.ok, al.offset, al.scale
    true_m, centred_t = tl.motion, tl.centred
    rec_m = ((vertices[:n, lips] - template[lips]).astype(np.float64) @ off.T)[ok]
    centred_r = a * (rec_m - rec_m.mean(0))
    i, j = gap_vertices
    rec_v = vertices[:n].astype(np.float64) @ off.T
    gap_r = a * (rec_v[:, i, 1] - rec_v[:, j, 1])[ok]

    def axes_mm(x: np.ndarray) -> list[float]:
        return [float(1000 * np.sqrt(np.mean(x[..., c] ** 2))) for c in range(3)]

    return {
        "lip_motion_error": _rel_rms(a * rec_m - true_m, true_m),
        "lip_motion_error_metric": _rel_rms(rec_m - true_m, true_m),
        "lip_motion_error_centred": _rel_rms(centred_r - centred_t, centred_t),
        "lip_motion_rms_mm": float(1000 * np.sqrt(np.mean(true_m ** 2))),
        "lip_motion_axes_mm": {"true": axes_mm(true_m), "error": axes_mm(a * rec_m - true_m),
                               "error_centred": axes_mm(centred_r - centred_t)},
        "lip_gap_r": _corr(tl.gap, gap_r),
        "lip_gap_range_mm": [float(1000 * np.ptp(tl.gap)), float(1000 * np.ptp(gap_r))],
    }


def _landmark_scores(truth: Truth, landmarks: np.ndarray, al: _Alignment, tl: _TrueLips,
                     lips: np.ndarray, gap_vertices: tuple[int, int]) -> dict[str, float]:
    """Diagnostics of the landmarks themselves (no fit): the ceiling of any fit to them."""
    n, ok = al.n, al.ok
    P_true = truth.pose[:n]
    L = np.asarray(landmarks[:n, :truth.vertices.shape[1]], np.float64)
    q = truth.projected(n)
    out = {"truth_reprojection_rmse_px": float(np.median(
        np.sqrt(((q[..., :2] - L[..., :2]) ** 2).sum(-1).mean(-1))[ok]))}
    i, j = gap_vertices
    # in the true canonical frame (the true pose inverted; MediaPipe z is relative, so it is
    # shifted per frame to the truth's on the stable points)
    tv = truth.vertices[:n].astype(np.float64)
    x = np.einsum("tij,tvj->tvi", np.linalg.inv(P_true[:, :3, :3]), L - P_true[:, None, :3, 3])
    st = build_face_model_arrays().regions["stable"]
    x[..., 2] += (tv[:, st, 2] - x[:, st, 2]).mean(1, keepdims=True)
    ml = x[ok][:, lips] - x[ok][:, lips].mean(0)
    out["landmark_lip_motion_error_centred"] = _rel_rms(ml - tl.centred, tl.centred)
    out["landmark_lip_motion_error_xy"] = _rel_rms((ml - tl.centred)[..., :2],
                                                   tl.centred[..., :2])
    out["landmark_lip_gap_r"] = float(np.corrcoef(tl.gap, (x[:, i, 1] - x[:, j, 1])[ok])[0, 1])
    # in the image itself (no MediaPipe z): landmark − true projection of the template,
    # against the true projection's motion, both centred per vertex
    q0 = (np.einsum("tij,vj->tvi", P_true[:, :3, :3], truth.template.astype(np.float64))
          + P_true[:, None, :3, 3])
    mt = (q[:, lips, :2] - q0[:, lips, :2])[ok]
    mlm = (L[:, lips, :2] - q0[:, lips, :2])[ok]
    mt, mlm = mt - mt.mean(0), mlm - mlm.mean(0)
    out["landmark_lip_motion_error_image"] = _rel_rms(mlm - mt, mt)
    out["lip_motion_rms_px"] = float(np.sqrt(np.mean(mt ** 2)))
    out["landmark_lip_gap_r_image"] = float(np.corrcoef(
        (q[:, i, 1] - q[:, j, 1])[ok], (L[:, i, 1] - L[:, j, 1])[ok])[0, 1])
    return out


def compare_reconstruction(truth: Truth, vertices: np.ndarray, template: np.ndarray,
                           pose: np.ndarray, valid: np.ndarray | None = None,
                           lips: np.ndarray | None = None,
                           gap_vertices: tuple[int, int] = (13, 14),
                           landmarks: np.ndarray | None = None) -> dict[str, Any]:
    """Compare a reconstruction (vertices (T, V, 3) metres, template (V, 3), pose (T, 4, 4),
    valid (T,) bool; frame j at j / fps) with the truth, after aligning the conventions.

    Alignment (both estimated from the poses, never from the lips):

    - rotation offset O: the reconstruction's canonical frame may differ from the model's
      by a constant rotation (its stable-point alignment of another speaker's face), so
      R_rec ≈ R_true · O; O = the rotation nearest to the mean of R_trueᵀ R_rec over the
      valid frames (chordal L2 mean). Rotation errors are reported raw and after removing O.
    - scale: the reconstruction's metres are normalised to the model template's size (one
      scale s_rec px/m per video); the truth's are k · σ_t px/m. The reconstructed motion is
      brought to true metres by a = s_rec / (k · median σ) (``*_metric`` fields: a = 1).

    Reconstructed motion in the truth's frame: ``a · (v_rec − τ_rec) · Oᵀ``. ``lips``: the
    lip vertices (default: the face model's ``lips`` region); ``gap_vertices``: (upper,
    lower) inner-lip vertices.

    Returns:
        a dict: ``frames``, ``valid_frames``, ``rotation_error_deg`` (median / p95 / max after
        the offset), ``rotation_error_raw_deg`` (no offset), ``rotation_offset_deg``,
        ``scale_ratio`` (a), ``lip_motion_error`` (relative RMS, the bar's number),
        ``lip_motion_error_metric`` (a = 1), ``lip_motion_error_centred`` (each vertex's mean
        motion removed from both: the part a constant rest-face difference cannot explain),
        ``lip_motion_rms_mm``, ``lip_gap_r`` (Pearson r of the vertical inner-lip gap) and
        ``lip_gap_range_mm`` (true, reconstructed).

        With ``landmarks`` (T, ≥V, 3) pixels (MediaPipe's, ``MeshSequence.landmarks``), the
        diagnostic ceiling of any fit to them: ``truth_reprojection_rmse_px`` (the true mesh
        through the true pose against the landmarks' x, y; median over frames), and the
        landmarks mapped into the true canonical frame with the *true* pose (z shifted per
        frame to the truth's on the stable points, MediaPipe z being relative):
        ``landmark_lip_motion_error_centred`` (all axes), ``landmark_lip_motion_error_xy``
        (x, y only; both centred like ``lip_motion_error_centred``) and ``landmark_lip_gap_r``;
        and in the image itself (no MediaPipe z, no canonical mapping): the landmarks' lip
        motion against the true projection's (both relative to the true template's projection
        and centred per vertex), ``landmark_lip_motion_error_image`` / ``lip_motion_rms_px``
        (the true image motion) / ``landmark_lip_gap_r_image``.

        ``lip_motion_axes_mm``: the true motion's and the error's RMS per canonical axis (x,
        y, z; ``error_centred`` after the per-vertex means), the parts of the bar's number.
    """
    lips = build_face_model_arrays().regions["lips"] if lips is None else np.asarray(lips)
    n = min(truth.num_frames, vertices.shape[0], pose.shape[0])
    ok = np.ones(n, bool) if valid is None else np.asarray(valid[:n], bool)
    al = _align(truth, pose, n, ok)
    tl = _true_lips(truth, al, lips, gap_vertices)
    extra = {} if landmarks is None else _landmark_scores(truth, landmarks, al, tl, lips,
                                                          gap_vertices)
    return {
        **extra,
        "frames": int(n), "valid_frames": int(ok.sum()),
        "rotation_error_deg": _stats(al.error_deg), "rotation_error_raw_deg": _stats(al.raw_deg),
        "rotation_offset_deg": float(_angle_deg(al.offset)),
        "scale_ratio": al.scale,
        **_lip_scores(vertices, template, al, tl, lips, gap_vertices),
    }
