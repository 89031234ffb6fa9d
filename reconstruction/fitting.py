"""Fitting the face model to a landmark track: head pose, one scale, identity, expressions.

Everything is batched over the whole video in torch (no Python loop over frames in any solve).

Camera model (see ``docs/frontend.md``): MediaPipe's landmarks are *scaled orthographic*
(weak perspective). Image frame: x right and y down in pixels, z in the same pixel scale,
growing away from the camera (MediaPipe z * width). A canonical point p (metres; x right,
y up, z toward the viewer) of frame t is seen at

    q_t = s * R_t @ p + t_t        (pixels; the image position is q_t[:2], its depth q_t[2])

with R_t a proper rotation (det +1; a frontal head has R = diag(1, -1, -1), the flip of y and z
between the two frames), s_t the scale (pixels per metre: the video's scale, the median over
detected frames, times a per-frame weak-perspective factor; ``FitOptions(frame_scale=False)``
= one scale for every frame) and t_t a translation in pixels. This is exactly MeshSequence
``pose``: ``pose[:3, :3] = s_t * R_t``, ``pose[:3, 3] = t_t``.

All residuals are measured in the image with the axis weights (1, 1, ``z_weight``): x, y
count, MediaPipe's z (a guess from one view) barely does.

Fitting steps (:func:`fit_track`):
1. per-frame similarity (closed-form Umeyama, ``rig_fit.similarity_align``, x, y and z) of
   the model template's pose points (the stable points: forehead, nose bridge, eye corners,
   plus the nose; never lips or jaw) onto the landmarks: the initial pose;
2. the pose refined in the image (:func:`refine_pose`: scaled orthographic, Gauss-Newton on a
   kornia axis-angle increment, all frames at once);
3. the speaker's template and per-frame rig coefficients through the fitted pose
   (:func:`projected_rig_fit`: the image residual of template + rig, lips weighted higher
   and without MediaPipe's z,
   bounds, ridge (stronger on shapes rarely used in speech), temporal smoothness, a weak
   prior toward the model template);
4. pose re-solved against the speaker's own face *with its current expression*, alternated
   with the pose points' own 3-D shape (structure from motion), pose points reweighted by
   their consistency; steps 3-4 repeated ``pose_rounds`` times;
5. the final template and coefficients (step 3 with ``smooth_iters``), then the rest-face
   rule on the smoothed curves; an optional small per-frame residual.

Vertex i of the face model is landmark i (i < V <= 478): the default model has V = 468.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stylespeaker.common.device import resolve_device

from .face_model import FaceModel, load_face_model
from .rig_fit import similarity_align

__all__ = [
    "CANONICAL_TO_IMAGE", "RARE_SHAPES", "FitOptions", "FitResult", "fit_track",
    "interpolate_poses", "projected_rig_fit", "refine_pose", "resample_plan",
    "rotation_angle_deg", "second_difference", "smooth_bounded_fit", "smoothness_weight",
]

#: Rotation taking canonical axes (x right, y up, z to the viewer) to image axes (x right,
#: y down, z away from the camera): the pose of a frontal head. det = +1.
CANONICAL_TO_IMAGE = np.diag([1.0, -1.0, -1.0])


#: Rig shapes rarely used in speech: a stronger ridge (``FitOptions.rare_ridge``) so that they do
#: not absorb landmark distortion.
RARE_SHAPES: tuple[str, ...] = ("jawForward", "jawLeft", "jawRight", "mouthLeft", "mouthRight",
                                "cheekPuff", "noseSneerLeft", "noseSneerRight")


@dataclass(frozen=True)
class FitOptions:
    """Weights and iteration counts of :func:`fit_track` (all dimensionless unless stated).

    Attributes:
        lip_weight: data weight of the lip vertices relative to the rest of the face (1).
        ridge: Tikhonov weight on the coefficients (a prior toward the rest face), relative
            to the mean diagonal of AᵀA. 0.05: on the closed-loop clips (MediaPipe on rendered
            faces) the weak 1e-3 let every shape absorb landmark noise and bias (lip motion
            error 62 % → 45 %, gap r 0.932 → 0.941, 6 clips × 5 s).
        smooth_hz: cut-off (Hz, -6 dB) of the temporal smoothness term: a second-difference
            penalty on the rig motion; None or 0 = off. 10 Hz keeps speech articulation
            (syllables ~4-5 Hz) and removes landmark jitter.
        invalid_weight: data weight of frames without a detected face (their landmarks are
            interpolated), so that smoothness shapes them more than their fake data.
        pose_rounds: template fit / pose re-solve alternations (step 3-4).
        template_rounds: unused since the fit moved to the image (kept so that stored option
            dicts still load).
        iters: FISTA iterations of each pose round's template + coefficient solve.
        smooth_iters: FISTA iterations of the final smoothed solve (warm-started).
        residual: add a per-frame per-vertex residual to the output vertices (off by default:
            the rig alone is what the style model learns from).
        residual_shrink: the fraction of the landmark-minus-rig difference kept as residual.
        z_weight: weight of the squared image-z residual relative to x, y in the pose and the
            rig fit (MediaPipe's z is a guess from one view: on rendered faces its error was
            1.2-6.5x the true z motion); 0.01 = the fit is in the image's x, y.
        frame_scale: a weak-perspective scale factor per frame (the head moving toward or
            away from the camera), estimated from the pose points; the video's scale is
            the median. False = one scale for every frame.
        pose_iters: Gauss-Newton steps per pose solve.
        template_prior: weight (per frame of data, relative to one point's x, y) pulling the
            speaker's template toward the model template (fixes the depth of points no view
            constrains).
        rare_ridge: ridge multiplier of the shapes in ``rare_shapes``.
        rare_shapes: rig shapes rarely used in speech (stronger prior, so that they do not
            absorb landmark distortion).
        pose_regions: face-model regions added to the stable points for the pose (nose:
            rigid, never lips or jaw).
        pose_reweight: weight each pose point by 1 / (its mean squared residual +
            ``pose_noise_px``²) after the first round (points MediaPipe places
            inconsistently count less).
        pose_noise_px: the floor of that weighting (pixels).
        shape_rounds: per pose round, alternations of the pose and the pose points' own 3-D
            shape (structure from motion of the pose points, expression held).
        lip_axis_weights: image-axis (x, y, z) multipliers of ``(1, 1, z_weight)`` for the lip
            vertices in the rig fit; (1, 1, 0): MediaPipe's lip z is not used at all, the lip
            depth comes from the rig's coupled shapes and the head turns (closed loop: lip
            error 46 % → 45 %; lip x down-weighted to 0.5 or lip z × 10 were worse).
    """

    lip_weight: float = 3.0
    ridge: float = 0.05
    smooth_hz: float | None = 10.0
    invalid_weight: float = 0.1
    pose_rounds: int = 2
    template_rounds: int = 2
    iters: int = 40
    smooth_iters: int = 150
    residual: bool = False
    residual_shrink: float = 0.5
    z_weight: float = 0.01
    frame_scale: bool = True
    pose_iters: int = 3
    template_prior: float = 0.01
    rare_ridge: float = 30.0
    rare_shapes: tuple[str, ...] = RARE_SHAPES
    pose_regions: tuple[str, ...] = ("nose",)
    pose_reweight: bool = True
    pose_noise_px: float = 0.5
    shape_rounds: int = 4
    lip_axis_weights: tuple[float, float, float] = (1.0, 1.0, 0.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class FitResult:
    """The fit at the source frames (irregular times allowed), numpy.

    Attributes:
        vertices: float32 (T, V, 3) canonical metres, head pose removed: template + rig
            (+ residual when requested).
        template: float32 (V, 3) the speaker's neutral (rest) face, metres.
        coefficients: float32 (T, K) rig weights within the rig's bounds.
        pose: float32 (T, 4, 4) canonical metres → image pixels (``s_t R_t``, ``t_t``).
        rotation: float64 (T, 3, 3) R_t (canonical → image axes, det +1).
        translation: float64 (T, 3) t_t in pixels.
        scale: pixels per metre, the video's scale (median of ``frame_scales`` over the
            detected frames).
        frame_scales: float64 (T,) s_t, the per-frame scales of the pose (all equal with
            ``FitOptions(frame_scale=False)``).
        residual: float32 (T, V, 3) metres or None.
        rmse_px: float64 (T,) per-frame reprojection RMSE in pixels of template + rig (no
            residual) against the landmarks' x, y: sqrt(mean over the V points of |Δxy|²).
        head_rotation_deg: float64 (T,) angle of the head's rotation away from frontal.
    """

    vertices: np.ndarray
    template: np.ndarray
    coefficients: np.ndarray
    pose: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    frame_scales: np.ndarray
    residual: np.ndarray | None
    rmse_px: np.ndarray
    head_rotation_deg: np.ndarray


# ------------------------------------------------------------------------ temporal smoothness

def second_difference(times: Tensor, dt_ref: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Second-difference operator D for samples at irregular ``times``, scaled to ``dt_ref``.

    Row i (i = 1 … T-2) of D·c approximates ``dt_ref² · c''(t_i)`` from the three samples
    around t_i (divided differences), so a penalty ``Σ_i ω_i (D c)_i²`` with integration
    weights ``ω_i = (h1 + h2) / (2 dt_ref)`` approximates ``∫ (dt_ref² c'')² dt / dt_ref``:
    the same smoothing whatever the (irregular) frame times, equal to the plain
    ``c[i-1] - 2c[i] + c[i+1]`` on a uniform grid of step ``dt_ref``.

    Args:
        times: (T,) seconds, strictly increasing, T >= 3.
        dt_ref: reference frame interval (s).

    Returns:
        a, b, c (T-2,) coefficients of c[i-1], c[i], c[i+1] and ω (T-2,).
    """
    h1 = times[1:-1] - times[:-2]
    h2 = times[2:] - times[1:-1]
    a = 2.0 * dt_ref**2 / (h1 * (h1 + h2))
    c = 2.0 * dt_ref**2 / (h2 * (h1 + h2))
    return a, -(a + c), c, (h1 + h2) / (2.0 * dt_ref)


def _apply_d(X: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """D @ X for X (T, K) → (T-2, K)."""
    return a[:, None] * X[:-2] + b[:, None] * X[1:-1] + c[:, None] * X[2:]


def _apply_dt(E: Tensor, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Dᵀ @ E for E (T-2, K) → (T, K)."""
    T = E.shape[0] + 2
    out = E.new_zeros((T, E.shape[1]))
    out[:-2] += a[:, None] * E
    out[1:-1] += b[:, None] * E
    out[2:] += c[:, None] * E
    return out


@dataclass(frozen=True)
class _Smoothness:
    """The second-difference operator D at the frame times and a bound on its spectrum.

    Attributes:
        a, b, c: (T-2,) coefficients of D (see :func:`second_difference`).
        om: (T-2,) integration weights ω'.
        q_max: upper bound of λmax(Dᵀ Ω D) (Gershgorin), for the FISTA step size.
    """

    a: Tensor
    b: Tensor
    c: Tensor
    om: Tensor
    q_max: float

    @classmethod
    def at(cls, times: Tensor, dt_ref: float) -> _Smoothness:
        a, b, c, om = second_difference(times, dt_ref)
        # Gershgorin bound of λmax(Dᵀ Ω D): row sums of |D|ᵀ Ω |D|
        absd = (a.abs(), b.abs(), c.abs())
        rows = _apply_dt((om * (absd[0] + absd[1] + absd[2]))[:, None], *absd)
        return cls(a, b, c, om, float(rows.max()))

    def dtd(self, Y: Tensor) -> Tensor:
        """Dᵀ Ω D Y for Y (T, K) → (T, K): the penalty's gradient before the metric."""
        a, b, c = self.a, self.b, self.c
        return _apply_dt(self.om[:, None] * _apply_d(Y, a, b, c), a, b, c)


def _fista(gradient: Callable[[Tensor], Tensor], x: Tensor, lo: Tensor, hi: Tensor,
           L: Tensor | float, iters: int) -> Tensor:
    """``iters`` FISTA steps (accelerated projected gradient, step 1 / L) from ``x``, which
    lies within the box lo ≤ x ≤ hi; returns the last iterate."""
    y, tk = x, 1.0
    for _ in range(iters):
        x_new = (y - gradient(y) / L).clamp(lo, hi)
        t_new = (1 + (1 + 4 * tk * tk) ** 0.5) / 2
        y = x_new + ((tk - 1) / t_new) * (x_new - x)
        x, tk = x_new, t_new
    return x


def smoothness_weight(smooth_hz: float | None, dt_ref: float) -> float:
    """λ of the penalty ``λ Σ ω |D c|²_H`` whose response at ``smooth_hz`` is -6 dB (½).

    On a uniform grid the smoothed solution is the data filtered by
    ``1 / (1 + λ (2 - 2 cos 2πf dt)²)`` (for an interior, unbounded solution), so
    λ = 1 / (2 - 2 cos 2π f_c dt)². 0 when off or when f_c is at/above the Nyquist rate.
    """
    if not smooth_hz or smooth_hz <= 0:
        return 0.0
    w = 2.0 * math.pi * smooth_hz * dt_ref
    if w >= math.pi:
        return 0.0
    return 1.0 / (2.0 - 2.0 * math.cos(w)) ** 2


def smooth_bounded_fit(H: Tensor, G: Tensor, lo: Tensor, hi: Tensor, frame_weights: Tensor,
                       times: Tensor, lam: float, dt_ref: float, iters: int = 150,
                       x0: Tensor | None = None, ridge: float = 0.0,
                       free_template: bool = False) -> Tensor:
    """Bounded coefficients of all frames at once with a temporal smoothness term.

    Minimises over C (T, K), lo ≤ C ≤ hi (and a template τ when ``free_template``):

        Σ_t ω_t (|x_t − τ − S c_t|²_W + ridge |c_t|²)  +  λ Σ_i ω'_i |S (D C)_i|²_W

    written with H = SᵀWS (K, K) and g_t = SᵀW(x_t − τ0) (T, K): the per-frame (weighted)
    least squares of the rig fit plus the second difference of the rig's *mesh motion*
    (measured in the data metric H, so every direction of the rig gets the same temporal
    cut-off). With ``free_template`` the template is eliminated (τ* = the ω-weighted mean of
    x_t − S c_t), which centres the data term: ω_t (H (c_t − c̄) − (g_t − ḡ)); the split of a
    constant between template and coefficients is then left to the caller's rest rule.
    Solved by FISTA over the whole block; the smoothness gradient is two banded (T, K)
    products, no (T, T) matrix is formed.

    Args:
        H: (K, K) data Hessian SᵀWS (without the ridge).
        G: (T, K) data right-hand sides.
        lo, hi: (K,) bounds.
        frame_weights: (T,) ω_t data weight per frame.
        times: (T,) frame times (s).
        lam: λ (see :func:`smoothness_weight`); 0 = independent frames.
        dt_ref: the reference interval of the second difference (s).
        iters: FISTA iterations.
        x0: (T, K) warm start.
        ridge: Tikhonov weight (absolute, same units as H).
        free_template: eliminate a free template (see above).

    Returns:
        (T, K) coefficients.
    """
    T = G.shape[0]
    sm = _Smoothness.at(times.to(G), dt_ref) if lam > 0 and T >= 3 else None
    h_max = torch.linalg.eigvalsh(H).max().clamp_min(1e-30)
    q_max = sm.q_max if sm is not None else 0.0
    w = frame_weights.to(G)[:, None]
    L = (h_max + ridge) * float(w.max()) + lam * h_max * q_max
    wn = w / w.sum()
    Gc = G - (wn * G).sum(0) if free_template else G

    def gradient(y: Tensor) -> Tensor:
        yc = y - (wn * y).sum(0) if free_template else y
        grad = w * (yc @ H - Gc + ridge * y)
        if sm is not None:
            grad = grad + lam * sm.dtd(y) @ H
        return grad

    x = (x0 if x0 is not None else torch.zeros_like(G)).clamp(lo, hi)
    return _fista(gradient, x, lo, hi, L, iters)


# --------------------------------------------------------------------------------- rotations

def rotation_angle_deg(R: Tensor, R_ref: Tensor | None = None) -> Tensor:
    """Angle (degrees) of rotations R (T, 3, 3), or of R_refᵀ R when a reference is given."""
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    M = R if R_ref is None else R_ref.transpose(-1, -2) @ R
    return torch.rad2deg(rotation_matrix_to_axis_angle(M.contiguous()).norm(dim=-1))


def interpolate_poses(pose: np.ndarray, i0: np.ndarray, i1: np.ndarray,
                      w: np.ndarray) -> np.ndarray:
    """Blend similarity poses (T, 4, 4) of one scale: slerp of the rotations (kornia
    quaternions), linear translation; ``w == 0`` copies frame ``i0`` exactly.

    Returns:
        float32 (n, 4, 4).
    """
    from kornia.geometry.conversions import (
        quaternion_to_rotation_matrix,
        rotation_matrix_to_quaternion,
    )

    P = torch.from_numpy(pose.astype(np.float64))
    A = P[:, :3, :3]
    s = torch.linalg.det(A).abs().clamp_min(1e-300) ** (1.0 / 3.0)  # similarity: det = s³
    q = rotation_matrix_to_quaternion((A / s[:, None, None]).contiguous())  # (w, x, y, z)
    j0, j1 = torch.from_numpy(i0), torch.from_numpy(i1)
    wt = torch.from_numpy(w.astype(np.float64))[:, None]
    q0, q1 = q[j0], q[j1]
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)  # shortest arc
    theta = torch.acos(dot.abs().clamp(max=1.0))
    sin = torch.sin(theta)
    small = sin < 1e-9
    k0 = torch.where(small, 1.0 - wt, torch.sin((1.0 - wt) * theta) / sin.clamp_min(1e-300))
    k1 = torch.where(small, wt, torch.sin(wt * theta) / sin.clamp_min(1e-300))
    qb = k0 * q0 + k1 * q1
    qb = qb / qb.norm(dim=-1, keepdim=True)
    sb = (1.0 - wt[:, 0]) * s[j0] + wt[:, 0] * s[j1]
    out = (1.0 - wt[:, :, None]) * P[j0] + wt[:, :, None] * P[j1]  # translation, last row
    out[:, :3, :3] = sb[:, None, None] * quaternion_to_rotation_matrix(qb)
    exact = torch.from_numpy(w == 0)
    out[exact] = P[j0[exact]]
    return out.numpy().astype(np.float32)


def resample_plan(times: np.ndarray, fps: float,
                  snap_s: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blend plan from frames at irregular ``times`` to a uniform ``fps`` grid.

    Output frame j sits at j / fps for j = 0 … floor(times[-1] · fps): the span of the source
    samples, nothing extrapolated. Output = (1 − w)·src[i0] + w·src[i1]; ``w == 0`` exactly
    where an output time is within ``snap_s`` of a source frame (that frame alone is used).

    Args:
        times: (T,) seconds, strictly increasing, ``times[0] == 0`` (VideoReader convention).
        fps: output frame rate (> 0).

    Returns:
        int64 i0 (n,), int64 i1 (n,), float64 w (n,).
    """
    t = np.asarray(times, dtype=np.float64)
    n = int(math.floor((t[-1] - t[0]) * fps + 1e-9)) + 1
    u = t[0] + np.arange(n, dtype=np.float64) / fps
    i1 = np.searchsorted(t, u, side="right").clip(1, len(t) - 1) if len(t) > 1 \
        else np.zeros(n, np.int64)
    i0 = (i1 - 1).clip(0)
    span = t[i1] - t[i0]
    w = np.where(span > 0, (u - t[i0]) / np.where(span > 0, span, 1.0), 0.0).clip(0.0, 1.0)
    near0 = np.abs(u - t[i0]) < snap_s
    near1 = np.abs(u - t[i1]) < snap_s
    i0 = np.where(near1 & ~near0, i1, i0)
    w = np.where(near0 | near1, 0.0, w)
    i1 = np.where(w == 0, i0, i1)
    return i0.astype(np.int64), i1.astype(np.int64), w


# ------------------------------------------------------------------------------ pose (2-D)

def _skew(v: Tensor) -> Tensor:
    """(…, 3) → (…, 3, 3) cross-product matrices [v]× (so [v]× u = v × u)."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1),
                        torch.stack([-y, x, z], -1)], -2)


def refine_pose(model: Tensor, target: Tensor, R: Tensor, scale: Tensor,
                axis_weights: Tensor, ok: Tensor, iters: int = 8,
                frame_scale: bool = True, point_weights: Tensor | None = None,
                ) -> tuple[Tensor, Tensor, Tensor]:
    """Scaled-orthographic pose of model points seen as ``target``, all frames at once.

    Minimises ``Σ_i |diag(√w) (s_t R_t m_ti + t_t − p_ti)|²`` per frame, w = ``axis_weights``
    (x, y, z of the image; a small z weight = a pose from the 2-D image positions, MediaPipe's
    z barely counting). Gauss-Newton on a rotation increment (R ← exp([δ]×) R, kornia), the
    translation in closed form (the weighted centroid); the scale per frame (log-scale in
    the same Gauss-Newton step) with ``frame_scale``, else one scale for the video (closed
    form over the ``ok`` frames after each step).

    Args:
        model: (N, 3) or (T, N, 3) canonical points (metres).
        target: (T, N, 3) image points (pixels).
        R: (T, 3, 3) initial rotations.
        scale: (T,) initial scales (px/m).
        axis_weights: (3,) weights of the x, y, z residuals.
        ok: (T,) frames that set the video's scale (``frame_scale=False``).
        iters: Gauss-Newton steps.
        frame_scale: a scale per frame (else one per video).

    Returns:
        R (T, 3, 3), s (T,), t (T, 3).
    """
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    T, N = target.shape[:2]
    M = model.expand(T, *model.shape[-2:]) if model.dim() == 2 else model
    pw = torch.ones(N, dtype=target.dtype, device=target.device) if point_weights is None \
        else point_weights.to(target) / point_weights.to(target).mean()
    m0 = torch.einsum("n,tnc->tc", pw, M) / pw.sum()
    p0 = torch.einsum("n,tnc->tc", pw, target) / pw.sum()
    mc = M - m0[:, None]
    pc = target - p0[:, None]
    sw = axis_weights.to(target).sqrt()[None, :] * pw.sqrt()[:, None]  # (N, 3)
    s = scale.to(target).clone()
    eye = torch.eye(4 if frame_scale else 3, dtype=target.dtype, device=target.device)
    for _ in range(iters):
        y = torch.einsum("tij,tnj->tni", R, mc)
        r = sw * (s[:, None, None] * y - pc)
        J = -(s[:, None, None, None] * sw[:, :, None]) * _skew(y)  # (T, N, 3, 3)
        if frame_scale:
            J = torch.cat([J, (sw * s[:, None, None] * y)[..., None]], -1)
        Hn = torch.einsum("tnap,tnaq->tpq", J, J)
        g = torch.einsum("tnap,tna->tp", J, r)
        damp = 1e-9 * torch.diagonal(Hn, dim1=-2, dim2=-1).sum(-1)[:, None, None] + 1e-300
        d = -torch.linalg.solve(Hn + damp * eye, g[..., None])[..., 0]
        R = axis_angle_to_rotation_matrix(d[:, :3].contiguous()) @ R
        if frame_scale:
            s = s * torch.exp(d[:, 3])
        else:
            y = sw * torch.einsum("tij,tnj->tni", R, mc)
            num = (y * sw * pc)[ok].sum()
            s = torch.full_like(s, float(num / (y * y)[ok].sum().clamp_min(1e-300)))
    t = p0 - s[:, None] * torch.einsum("tij,tj->ti", R, m0)
    return R, s, t


def _template_given(X: Tensor, G: Tensor, frame_weights: Tensor, expression: Tensor,
                    vertex_weights: Tensor, prior: float, template_ref: Tensor) -> Tensor:
    """The template minimising the data term of :func:`projected_rig_fit` for fixed
    expression offsets ``expression`` (T, N, 3): per point a 3 × 3 solve,
    ``(w Ḡ + μ) τ = w Σ_t ω_t G_t (x_t − e_t) + μ τ_ref``."""
    w = frame_weights.to(X)
    Gbar = torch.einsum("t,tab->ab", w, G)
    A = vertex_weights[:, None, None] * Gbar + prior * torch.eye(3, dtype=X.dtype,
                                                                 device=X.device)
    T, N, _ = X.shape
    wG = (w[:, None, None] * G).permute(1, 0, 2).reshape(3, 3 * T)  # [a, (t, b)]
    D = (X - expression).permute(0, 2, 1).reshape(3 * T, N)  # [(t, b), n]
    rhs = vertex_weights[:, None] * (wG @ D).T + prior * template_ref
    return torch.linalg.solve(A, rhs[..., None])[..., 0]


# ------------------------------------------------------------------ rig fit in the image

class _RigSystem:
    """The data term of :func:`projected_rig_fit` assembled for fixed X, G (see there).

    Holds the per-frame Hessians and right-hand sides of the coefficients and, per vertex
    group, what the exact elimination of the template needs (each group's eigenbasis of
    Ḡ = Σ ω_t G_t), so that a FISTA step never forms a (T, V) product.

    Attributes:
        Ht: (T, K, K) per-frame data Hessians Σ_v w_v S_vᵀ G_t S_v.
        b: (T, K) right-hand sides Σ_v w_v S_vᵀ G_t x_tv.
    """

    def __init__(self, X: Tensor, G: Tensor, w: Tensor, shapes: Tensor, vertex_weights: Tensor,
                 template_ref: Tensor, template_prior: float, group: Tensor) -> None:
        T, V, _ = X.shape
        K = shapes.shape[0]
        self.V, self.K, self.vertex_weights = V, K, vertex_weights
        self._like = X
        groups = [torch.nonzero(group == g).flatten() for g in range(G.shape[1])]
        Sw = shapes * vertex_weights[None, :, None]
        Ht = X.new_zeros(T, K, K)
        b = X.new_zeros(T, K)
        rhs0 = template_prior * template_ref
        dinv = X.new_zeros(V, 3)  # in each group's eigenbasis of Ḡ
        parts = []
        for g, idx in enumerate(groups):
            Gg = G[:, g]
            Mab = torch.einsum("kva,lvb->abkl", Sw[:, idx], shapes[:, idx])  # (3, 3, K, K)
            Ht = Ht + torch.einsum("tab,abkl->tkl", Gg, Mab)
            GX = torch.einsum("tab,tvb->tva", Gg, X[:, idx])
            b = b + torch.einsum("kva,tva->tk", Sw[:, idx], GX)
            ev, U = torch.linalg.eigh(torch.einsum("t,tab->ab", w, Gg))
            vw = vertex_weights[idx]
            dinv[idx] = 1.0 / (vw[:, None] * ev[None] + template_prior)
            rhs0 = rhs0.index_add(0, idx, vw[:, None] * torch.einsum("t,tva->va", w, GX))
            parts.append((idx, U, (w[:, None, None] * Gg).reshape(T, 9), Gg.reshape(T, 9),
                          shapes[:, idx].permute(1, 0, 2).reshape(len(idx), 3 * K),  # [v, (k, b)]
                          Sw[:, idx].permute(0, 2, 1).reshape(3 * K, len(idx))))  # [(k, a), v]
        self.Ht, self.b, self._rhs0, self._dinv, self._parts = Ht, b, rhs0, dinv, parts

    def template_of(self, Y: Tensor) -> Tensor:
        """The optimal template (V, 3) for the coefficients Y (T, K)."""
        K = self.K
        tau = self._like.new_zeros(self.V, 3)
        for idx, U, wG9, _, S_vkb, _ in self._parts:
            Q = (Y.T @ wG9).reshape(K, 3, 3).transpose(1, 2).reshape(3 * K, 3)  # [(k, b), a]
            rhs = self._rhs0[idx] - self.vertex_weights[idx, None] * (S_vkb @ Q)
            tau[idx] = ((rhs @ U) * self._dinv[idx]) @ U.T
        return tau

    def cross(self, Y: Tensor) -> Tensor:
        """Σ_v w_v S_vᵀ G_t τ_v(Y) per frame: the template's part of the gradient (T, K)."""
        tau = self.template_of(Y)
        out = Y.new_zeros(Y.shape)
        for idx, _, _, G9, _, Sw_kav in self._parts:
            out = out + G9 @ (Sw_kav @ tau[idx]).reshape(self.K, 9).T  # N [k, (a, b)]
        return out


def projected_rig_fit(X: Tensor, G: Tensor, frame_weights: Tensor, shapes: Tensor,
                      vertex_weights: Tensor, lo: Tensor, hi: Tensor, ridge: Tensor,
                      template_ref: Tensor, template_prior: float, times: Tensor,
                      lam: float, dt_ref: float, iters: int,
                      x0: Tensor | None = None, group: Tensor | None = None
                      ) -> tuple[Tensor, Tensor]:
    """Template τ and bounded coefficients C of all frames with a per-frame data metric.

    Minimises over τ (V, 3) free and lo ≤ C ≤ hi:

        ½ Σ_t ω_t Σ_v w_v (τ_v + S_v c_t − x_tv)ᵀ G_t (τ_v + S_v c_t − x_tv)
        + ½ Σ_t ω_t c_tᵀ diag(ρ) c_t + ½ μ Σ_v |τ_v − τ_ref,v|²
        + ½ λ Σ_i ω'_i |S (D C)_i|²_H̄

    x_t: the landmarks in the canonical frame (the pose removed), G_t = R_tᵀ diag(w) R_t the
    image's axis weights seen in the canonical frame (z small: the fit is in the image's x, y,
    through the pose), so s² (y − x_t)ᵀ G_t (y − x_t) is the weighted image residual.
    τ is eliminated exactly in every FISTA step (per vertex a 3 × 3 solve that shares one
    eigenbasis, Ḡ = Σ ω_t G_t), so each step costs O(T K² + V K): no (T, V) products.
    Vertex groups (``group``) may have their own metric G_tg (e.g. the lips without the
    image z); each group has its own eigenbasis.

    Args:
        X: (T, V, 3) canonical landmarks (metres).
        G: (T, 3, 3) data metric per frame, or (T, n_groups, 3, 3) one per vertex group.
        frame_weights: (T,) ω_t.
        shapes: (K, V, 3) S.
        vertex_weights: (V,) w_v.
        lo, hi: (K,) bounds.
        ridge: (K,) ρ (absolute).
        template_ref: (V, 3) τ_ref of the template prior.
        template_prior: μ (absolute).
        times, lam, dt_ref: the smoothness term (see :func:`smooth_bounded_fit`).
        iters: FISTA iterations.
        x0: (T, K) warm start.
        group: (V,) int64 group of each vertex (indexes G's second axis); default all 0.

    Returns:
        template (V, 3) and coefficients (T, K).
    """
    T, V, _ = X.shape
    w = frame_weights.to(X)
    if G.dim() == 3:
        G = G[:, None]
    if group is None:
        group = torch.zeros(V, dtype=torch.long, device=X.device)
    rig = _RigSystem(X, G, w, shapes, vertex_weights, template_ref, template_prior, group)
    Ht, b = rig.Ht, rig.b
    Hbar = torch.einsum("t,tkl->kl", w, Ht) / w.sum()
    sm = _Smoothness.at(times.to(X), dt_ref) if lam > 0 and T >= 3 else None
    q_max = sm.q_max if sm is not None else 0.0
    h_t = torch.linalg.eigvalsh(Ht).amax(-1)
    L = float((w * (h_t + ridge.max())).max()) \
        + lam * q_max * float(torch.linalg.eigvalsh(Hbar).max())

    def gradient(y: Tensor) -> Tensor:
        grad = w[:, None] * ((Ht * y[:, None, :]).sum(-1) + rig.cross(y) - b + ridge * y)
        if sm is not None:
            grad = grad + lam * sm.dtd(y) @ Hbar
        return grad

    x = (x0 if x0 is not None else torch.zeros_like(b)).clamp(lo, hi)
    x = _fista(gradient, x, lo, hi, L, iters)
    return rig.template_of(x), x


# ---------------------------------------------------------------------------------- the fit

def _to_canonical(P: Tensor, R: Tensor, s: Tensor, t: Tensor) -> Tensor:
    """Invert q = s_t R_t p + t_t per frame: (T, N, 3) pixels → canonical metres."""
    return torch.einsum("tji,tnj->tni", R, P - t[:, None]) / s[:, None, None]


def _rigid_with_scale(model: Tensor, target: Tensor, s: float) -> tuple[Tensor, Tensor]:
    """R (T, 3, 3), t (T, 3) minimising |s R model + t − target|² with the scale fixed."""
    T = target.shape[0]
    src = (s * model).expand(T, *model.shape[-2:]) if model.dim() == 2 else s * model
    R, _, t = similarity_align(src, target, with_scale=False)
    return R, t


@contextlib.contextmanager
def _cpu_threads(n: int | None) -> Iterator[None]:
    """Temporarily set torch's intra-op threads (restored on exit).

    The solves are thousands of tiny (T, K) x (K, K) products: on shared cores OpenMP's
    worker hand-off costs 10-100x the arithmetic (measured: 150 FISTA steps, T = 90, K = 43:
    5 ms with 1 thread, 60-500 ms with 2 on a loaded 2-core machine).
    """
    old = torch.get_num_threads()
    if n is None or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def fit_track(landmarks: np.ndarray | Tensor, valid: np.ndarray | Tensor | None = None,
              times: np.ndarray | Tensor | None = None, face_model: FaceModel | None = None,
              options: FitOptions | None = None,
              device: torch.device | str = "cpu", cpu_threads: int | None = 1) -> FitResult:
    """Fit pose, scale, the speaker's neutral face and smoothed expressions to landmarks.

    Args:
        landmarks: (T, L, 3) image pixels (x right, y down, z = MediaPipe z · width); the
            first V (V ≤ L) points are the face model's vertices.
        valid: (T,) bool, frames where the face was detected (default all). At least one.
        times: (T,) seconds, strictly increasing (default: 30 fps); may be irregular.
        face_model: default :func:`load_face_model`.
        options: :class:`FitOptions`.
        device: where the solve runs (float64 on CPU, float32 on accelerators).
        cpu_threads: torch intra-op threads during a CPU fit (restored afterwards); None
            leaves torch's setting alone.

    Returns:
        :class:`FitResult` at the source frames.

    Raises:
        ValueError: T < 2 (a neutral face cannot be told from an expression with one frame),
            wrong shapes, or no valid frame.
    """
    dev = resolve_device(device)
    with _cpu_threads(cpu_threads if dev.type == "cpu" else None):
        return _fit_track(landmarks, valid, times, face_model, options or FitOptions(), dev)


@dataclass
class _Problem:
    """What stays fixed through the fit of one track (torch, on the fit's device and dtype).

    Attributes:
        P: (T, V, 3) the landmarks of the model's vertices (image pixels).
        ok: (T,) bool, detected frames.
        tt: (T,) frame times (s).
        template0: (V, 3) the model template (metres); shapes: (K, V, 3); lo, hi: (K,) bounds.
        stable: (N,) the pose points (vertex indices); Ps: (T, N, 3) their landmarks.
        w_v: (V,) data weight per vertex (lips ``lip_weight``).
        axis_w: (3,) image-axis weights (1, 1, ``z_weight``).
        ridge: (K,) ρ (absolute); fw: (T,) ω_t; mu: μ (absolute).
        dt_ref, lam: the median frame interval (s) and the smoothness weight λ.
        group_axes, group: the image-axis weights of each vertex group (the rest, the lips)
            and each vertex's group (None: one group).
    """

    P: Tensor
    ok: Tensor
    tt: Tensor
    template0: Tensor
    shapes: Tensor
    lo: Tensor
    hi: Tensor
    stable: Tensor
    Ps: Tensor
    w_v: Tensor
    axis_w: Tensor
    ridge: Tensor
    fw: Tensor
    mu: float
    dt_ref: float
    lam: float
    group_axes: list[Tensor]
    group: Tensor | None


#: A pose of every frame: R (T, 3, 3), s_t (T,), t (T, 3); see the module docstring.
_Pose = tuple[Tensor, Tensor, Tensor]


def _inputs(landmarks: np.ndarray | Tensor, valid: np.ndarray | Tensor | None,
            times: np.ndarray | Tensor | None, V: int, dev: torch.device,
            dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Checked inputs of :func:`fit_track` as tensors: P (T, V, 3), ok (T,), times (T,)."""
    lm = torch.as_tensor(np.asarray(landmarks) if not isinstance(landmarks, Tensor)
                         else landmarks).to(dev, dtype)
    if lm.dim() != 3 or lm.shape[2] != 3:
        raise ValueError(f"landmarks must be (T, L, 3), got {tuple(lm.shape)}")
    T, L, _ = lm.shape
    if V > L:
        raise ValueError(f"the face model has {V} vertices but only {L} landmarks are given")
    if T < 2:
        raise ValueError("a single frame: cannot estimate a neutral face (need >= 2 frames)")
    ok = torch.ones(T, dtype=torch.bool, device=dev) if valid is None else \
        torch.as_tensor(np.asarray(valid, dtype=bool)).to(dev)
    if not bool(ok.any()):
        raise ValueError("no valid frame")
    tt = (torch.arange(T, dtype=torch.float64) / 30.0 if times is None
          else torch.as_tensor(np.asarray(times, dtype=np.float64))).to(dev, dtype)
    return lm[:, :V], ok, tt


def _problem(fm: FaceModel, opt: FitOptions, P: Tensor, ok: Tensor, tt: Tensor) -> _Problem:
    """The weights, pose points, ridge and smoothness of the fit (see :class:`FitOptions`)."""
    dev, dtype = P.device, P.dtype
    V = P.shape[1]
    template0 = fm.template.to(dev, dtype)
    shapes = fm.shapes.to(dev, dtype)
    bounds = torch.as_tensor(fm.arrays.shape_bounds).to(dev, dtype)
    pose_idx = fm.regions["stable"]
    for name in opt.pose_regions:
        pose_idx = np.union1d(pose_idx, fm.regions[name])
    stable = torch.as_tensor(pose_idx, device=dev)
    lips = torch.as_tensor(fm.regions["lips"], device=dev)
    w_v = torch.ones(V, dtype=dtype, device=dev)
    w_v[lips] = opt.lip_weight
    axis_w = torch.tensor([1.0, 1.0, opt.z_weight], dtype=dtype, device=dev)
    H3 = torch.einsum("kva,lva->kl", shapes * w_v[None, :, None], shapes)
    rare = torch.tensor([n in opt.rare_shapes for n in fm.shape_names], device=dev)
    hmean = float(torch.diagonal(H3).mean())
    ridge = opt.ridge * hmean * torch.where(rare, opt.rare_ridge, 1.0).to(dtype)
    dt_ref = float((tt[1:] - tt[:-1]).median())
    fw = torch.where(ok, 1.0, opt.invalid_weight).to(dtype)
    lip_axes = torch.tensor(opt.lip_axis_weights, dtype=dtype, device=dev)
    group: Tensor | None = None
    if bool((lip_axes == 1).all()):
        group_axes = [axis_w]
    else:
        group_axes = [axis_w, axis_w * lip_axes]
        group = torch.zeros(V, dtype=torch.long, device=dev)
        group[lips] = 1
    return _Problem(P=P, ok=ok, tt=tt, template0=template0, shapes=shapes, lo=bounds[:, 0],
                    hi=bounds[:, 1], stable=stable, Ps=P[:, stable], w_v=w_v, axis_w=axis_w,
                    ridge=ridge, fw=fw, mu=opt.template_prior * float(fw.sum()), dt_ref=dt_ref,
                    lam=smoothness_weight(opt.smooth_hz, dt_ref), group_axes=group_axes,
                    group=group)


def _initial_pose(pb: _Problem, opt: FitOptions) -> _Pose:
    """Steps 1-2: per-frame similarity (3-D Umeyama) of the template's pose points, one scale
    per video, then the pose from the image (x, y; z down-weighted)."""
    T = pb.P.shape[0]
    model = pb.template0[pb.stable]
    _, s_um, _ = similarity_align(model.expand(T, -1, -1), pb.Ps)
    scale = float(s_um[pb.ok].median())
    R, t = _rigid_with_scale(model, pb.Ps, scale)
    s_t = torch.full((T,), scale, dtype=pb.P.dtype, device=pb.P.device)
    return refine_pose(model, pb.Ps, R, s_t, pb.axis_w, pb.ok, opt.pose_iters, opt.frame_scale)


def _solve(pb: _Problem, pose: _Pose, iters: int,
           C0: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Template and coefficients through the pose (:func:`projected_rig_fit`).

    Returns:
        X (T, V, 3) the canonical landmarks, template (V, 3), coefficients (T, K).
    """
    R, s_t, t = pose
    X = _to_canonical(pb.P, R, s_t, t)
    G = torch.stack([torch.einsum("tai,a,taj->tij", R, aw, R) for aw in pb.group_axes], 1)
    tau, C = projected_rig_fit(X, G, pb.fw, pb.shapes, pb.w_v, pb.lo, pb.hi, pb.ridge,
                               pb.template0, pb.mu, pb.tt, pb.lam, pb.dt_ref, iters, C0,
                               group=pb.group)
    return X, tau, C


def _repose(pb: _Problem, opt: FitOptions, pose: _Pose, template: Tensor, C: Tensor) -> _Pose:
    """Step 4: the pose re-solved against the speaker's face with each frame's expression,
    alternated with the pose points' own 3-D shape; pose points reweighted by consistency."""
    R, s_t, t = pose
    stable, Ps, ok = pb.stable, pb.Ps, pb.ok
    model = template[stable] + torch.einsum("tk,kvc->tvc", C, pb.shapes[:, stable])
    expr = model - template[stable]
    pw = None
    if opt.pose_reweight:
        q = s_t[:, None, None] * torch.einsum("tij,tnj->tni", R, model) + t[:, None]
        r2 = ((q - Ps)[..., :2] ** 2).sum(-1)[ok].mean(0)
        pw = 1.0 / (r2 + opt.pose_noise_px ** 2)
    for _ in range(max(1, opt.shape_rounds)):
        R, s_t, t = refine_pose(model, Ps, R, s_t, pb.axis_w, ok, opt.pose_iters,
                                opt.frame_scale, pw)
        # the pose points' own 3-D shape given the poses (structure from motion)
        Xs = _to_canonical(Ps, R, s_t, t)
        Gs = torch.einsum("tai,a,taj->tij", R, pb.axis_w, R)
        model = _template_given(Xs, Gs, pb.fw, expr, pb.w_v[stable], pb.mu,
                                pb.template0[stable]) + expr
    return R, s_t, t


def _result(pb: _Problem, opt: FitOptions, pose: _Pose, X: Tensor, template: Tensor,
            C: Tensor) -> FitResult:
    """Step 5's rest rule, the optional residual and the outputs (numpy)."""
    R, s_t, t = pose
    T, dtype, dev = X.shape[0], X.dtype, X.device
    scale = float(s_t[pb.ok].median())
    # The rest face: every shape at its lower bound in at least one detected frame (moves a
    # constant between template and rig; the vertices are unchanged). Taken on the smoothed
    # curves, whose minimum is far less biased by landmark noise than per-frame fits.
    rest = C[pb.ok].min(0).values - pb.lo
    template = template + torch.einsum("k,kvc->vc", rest, pb.shapes)
    C = C - rest

    rig = template + torch.einsum("tk,kvc->tvc", C, pb.shapes)
    proj = s_t[:, None, None] * torch.einsum("tij,tnj->tni", R, rig) + t[:, None]
    rmse = ((proj[..., :2] - pb.P[..., :2]) ** 2).sum(-1).mean(-1).sqrt()
    residual = None
    verts = rig
    if opt.residual:
        residual = opt.residual_shrink * (X - rig)
        verts = rig + residual
    pose4 = torch.zeros(T, 4, 4, dtype=dtype, device=dev)
    pose4[:, :3, :3] = s_t[:, None, None] * R
    pose4[:, :3, 3] = t
    pose4[:, 3, 3] = 1.0
    flip = torch.as_tensor(CANONICAL_TO_IMAGE, dtype=dtype, device=dev)
    head = rotation_angle_deg(flip @ R)  # flip⁻¹ = flip: the head's own rotation

    def f32(x: Tensor) -> np.ndarray:
        return x.detach().to("cpu", torch.float32).numpy()

    return FitResult(
        vertices=f32(verts), template=f32(template), coefficients=f32(C), pose=f32(pose4),
        rotation=R.cpu().double().numpy(), translation=t.cpu().double().numpy(),
        scale=scale, frame_scales=s_t.cpu().double().numpy(),
        residual=None if residual is None else f32(residual),
        rmse_px=rmse.cpu().double().numpy(), head_rotation_deg=head.cpu().double().numpy())


def _fit_track(landmarks: np.ndarray | Tensor, valid: np.ndarray | Tensor | None,
               times: np.ndarray | Tensor | None, face_model: FaceModel | None,
               opt: FitOptions, dev: torch.device) -> FitResult:
    """:func:`fit_track` with the options resolved, inside its thread setting."""
    dtype = torch.float64 if dev.type == "cpu" else torch.float32
    fm = face_model if face_model is not None else load_face_model()
    P, ok, tt = _inputs(landmarks, valid, times, fm.num_vertices, dev, dtype)
    pb = _problem(fm, opt, P, ok, tt)
    pose = _initial_pose(pb, opt)
    # 3-4. speaker template + expressions, pose re-solved against the speaker's face
    C = None
    for _ in range(max(0, opt.pose_rounds)):
        _, template, C = _solve(pb, pose, opt.iters, C)
        pose = _repose(pb, opt, pose, template, C)
    # 5. final: template and coefficients of all frames jointly, with the smoothness term
    X, template, C = _solve(pb, pose, opt.smooth_iters, C)
    return _result(pb, opt, pose, X, template, C)
