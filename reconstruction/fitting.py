"""Fitting the face model to a landmark track: head pose, one scale, identity, expressions.

Everything is batched over the whole video in torch (no Python loop over frames in any solve).

Camera model (see ``docs/frontend.md``): MediaPipe's landmarks are *scaled orthographic*
(weak perspective). Image frame: x right and y down in pixels, z in the same pixel scale,
growing away from the camera (MediaPipe z * width). A canonical point p (metres; x right,
y up, z toward the viewer) of frame t is seen at

    q_t = s * R_t @ p + t_t        (pixels; the image position is q_t[:2], its depth q_t[2])

with R_t a proper rotation (det +1; a frontal head has R = diag(1, -1, -1), the flip of y and z
between the two frames), s ONE scale per video (pixels per metre) and t_t a translation in
pixels. This is exactly MeshSequence ``pose``: ``pose[:3, :3] = s * R_t``, ``pose[:3, 3] = t_t``.

Fitting steps (:func:`fit_track`):
1. per-frame similarity (closed-form Umeyama, ``rig_fit.similarity_align``) of the model
   template's stable points (forehead, nose bridge, eye corners) onto the landmarks;
2. the video's scale = median of the per-frame scales over detected frames, then rotation and
   translation re-solved with that scale fixed (Umeyama's rotation does not depend on the
   scale; the translation does);
3. landmarks brought into the canonical frame, the speaker's neutral face (a free per-vertex
   template, its rest face) and per-frame rig coefficients fitted on the detected frames
   (``rig_fit.fit_template_and_expressions``, lips weighted higher);
4. pose re-solved against the speaker's own face *with its current expression* (so raised brows
   or blinks do not tilt the head), steps 3-4 repeated ``pose_rounds`` times;
5. final template and coefficients of all frames solved jointly over the whole (T, K) block
   with a temporal smoothness term (:func:`smooth_bounded_fit`), then the rest-face rule on
   the smoothed curves; an optional small per-frame residual.

Vertex i of the face model is landmark i (i < V <= 478): the default model has V = 468.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .face_model import FaceModel, load_face_model
from .rig_fit import fit_expressions, fit_template_and_expressions, similarity_align

__all__ = [
    "CANONICAL_TO_IMAGE", "FitOptions", "FitResult", "fit_track", "interpolate_poses",
    "resample_plan", "rotation_angle_deg", "second_difference", "smooth_bounded_fit",
    "smoothness_weight",
]

#: Rotation taking canonical axes (x right, y up, z to the viewer) to image axes (x right,
#: y down, z away from the camera): the pose of a frontal head. det = +1.
CANONICAL_TO_IMAGE = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class FitOptions:
    """Weights and iteration counts of :func:`fit_track` (all dimensionless unless stated).

    Attributes:
        lip_weight: data weight of the lip vertices relative to the rest of the face (1).
        ridge: Tikhonov weight on the coefficients, relative to the mean diagonal of AᵀA.
        smooth_hz: cut-off (Hz, -6 dB) of the temporal smoothness term: a second-difference
            penalty on the rig motion; None or 0 = off. 10 Hz keeps speech articulation
            (syllables ~4-5 Hz) and removes landmark jitter.
        invalid_weight: data weight of frames without a detected face (their landmarks are
            interpolated), so that smoothness shapes them more than their fake data.
        pose_rounds: template fit / pose re-solve alternations (step 3-4).
        template_rounds: alternations inside ``fit_template_and_expressions``.
        iters: FISTA iterations per coefficient solve.
        smooth_iters: FISTA iterations of the final smoothed solve (warm-started).
        residual: add a per-frame per-vertex residual to the output vertices (off by default:
            the rig alone is what the style model learns from).
        residual_shrink: the fraction of the landmark-minus-rig difference kept as residual.
    """

    lip_weight: float = 3.0
    ridge: float = 1e-3
    smooth_hz: float | None = 10.0
    invalid_weight: float = 0.1
    pose_rounds: int = 2
    template_rounds: int = 2
    iters: int = 80
    smooth_iters: int = 250
    residual: bool = False
    residual_shrink: float = 0.5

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
        pose: float32 (T, 4, 4) canonical metres → image pixels (``s R_t``, ``t_t``).
        rotation: float64 (T, 3, 3) R_t (canonical → image axes, det +1).
        translation: float64 (T, 3) t_t in pixels.
        scale: pixels per metre, one for the video.
        frame_scales: float64 (T,) the per-frame Umeyama scales the median came from.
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
    smooth = lam > 0 and T >= 3
    h_max = torch.linalg.eigvalsh(H).max().clamp_min(1e-30)
    if smooth:
        a, b, c, om = second_difference(times.to(G), dt_ref)
        # Gershgorin bound of λmax(Dᵀ Ω D): row sums of |D|ᵀ Ω |D|
        absd = (a.abs(), b.abs(), c.abs())
        rows = _apply_dt((om * (absd[0] + absd[1] + absd[2]))[:, None], *absd)
        q_max = float(rows.max())
    else:
        q_max = 0.0
    w = frame_weights.to(G)[:, None]
    L = (h_max + ridge) * float(w.max()) + lam * h_max * q_max
    wn = w / w.sum()
    Gc = G - (wn * G).sum(0) if free_template else G
    x = (x0 if x0 is not None else torch.zeros_like(G)).clamp(lo, hi)
    y, tk = x, 1.0
    for _ in range(iters):
        yc = y - (wn * y).sum(0) if free_template else y
        grad = w * (yc @ H - Gc + ridge * y)
        if smooth:
            grad = grad + lam * _apply_dt(om[:, None] * _apply_d(y, a, b, c), a, b, c) @ H
        x_new = (y - grad / L).clamp(lo, hi)
        t_new = (1 + (1 + 4 * tk * tk) ** 0.5) / 2
        y = x_new + ((tk - 1) / t_new) * (x_new - x)
        x, tk = x_new, t_new
    return x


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


# ---------------------------------------------------------------------------------- the fit

def _to_canonical(P: Tensor, R: Tensor, s: float, t: Tensor) -> Tensor:
    """Invert q = s R p + t per frame: (T, N, 3) pixels → canonical metres."""
    return torch.einsum("tji,tnj->tni", R, P - t[:, None]) / s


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
    dev = torch.device(device)
    with _cpu_threads(cpu_threads if dev.type == "cpu" else None):
        return _fit_track(landmarks, valid, times, face_model, options or FitOptions(), dev)


def _fit_track(landmarks: np.ndarray | Tensor, valid: np.ndarray | Tensor | None,
               times: np.ndarray | Tensor | None, face_model: FaceModel | None,
               opt: FitOptions, dev: torch.device) -> FitResult:
    dtype = torch.float64 if dev.type == "cpu" else torch.float32
    fm = face_model if face_model is not None else load_face_model()
    lm = torch.as_tensor(np.asarray(landmarks) if not isinstance(landmarks, Tensor)
                         else landmarks).to(dev, dtype)
    if lm.dim() != 3 or lm.shape[2] != 3:
        raise ValueError(f"landmarks must be (T, L, 3), got {tuple(lm.shape)}")
    T, L, _ = lm.shape
    V = fm.num_vertices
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

    P = lm[:, :V]
    template0 = fm.template.to(dev, dtype)
    shapes = fm.shapes.to(dev, dtype)
    bounds = torch.as_tensor(fm.arrays.shape_bounds).to(dev, dtype)
    stable = torch.as_tensor(fm.regions["stable"], device=dev)
    w_v = torch.ones(V, dtype=dtype, device=dev)
    w_v[torch.as_tensor(fm.regions["lips"], device=dev)] = opt.lip_weight
    Ps = P[:, stable]

    # 1-2. per-frame similarity, one scale per video (median over detected frames)
    _, s_t, _ = similarity_align(template0[stable].expand(T, -1, -1), Ps)
    scale = float(s_t[ok].median())
    R, t = _rigid_with_scale(template0[stable], Ps, scale)

    # 3-4. speaker template + expressions, pose re-solved against the speaker's face
    template = template0
    C = torch.zeros(T, fm.num_shapes, dtype=dtype, device=dev)
    for _ in range(max(1, opt.pose_rounds)):
        X = _to_canonical(P, R, scale, t)
        template, _ = fit_template_and_expressions(X[ok], template, shapes, bounds, w_v,
                                                   opt.ridge, opt.template_rounds, opt.iters)
        C = fit_expressions(X, template, shapes, bounds, w_v, opt.ridge, opt.iters)
        model = template + torch.einsum("tk,kvc->tvc", C, shapes)
        R, t = _rigid_with_scale(model[:, stable], Ps, scale)

    # 5. final: template and coefficients of all frames jointly, with the smoothness term
    X = _to_canonical(P, R, scale, t)
    sw = w_v.sqrt()[:, None]
    A = (shapes * sw).reshape(shapes.shape[0], -1).T  # (3V, K)
    B = ((X - template0) * sw).reshape(T, -1)
    H = A.T @ A
    ridge = opt.ridge * float(torch.diagonal(H).mean())
    dt_ref = float((tt[1:] - tt[:-1]).median())
    lam = smoothness_weight(opt.smooth_hz, dt_ref)
    fw = torch.where(ok, 1.0, opt.invalid_weight).to(dtype)
    C = smooth_bounded_fit(H, B @ A, bounds[:, 0], bounds[:, 1], fw, tt, lam, dt_ref,
                           opt.smooth_iters, x0=C, ridge=ridge, free_template=True)
    template = (fw[:, None, None] * (X - torch.einsum("tk,kvc->tvc", C, shapes))).sum(0) \
        / fw.sum()
    # The rest face: every shape at its lower bound in at least one detected frame (moves a
    # constant between template and rig; the vertices are unchanged). Taken on the smoothed
    # curves, whose minimum is far less biased by landmark noise than per-frame fits.
    rest = C[ok].min(0).values - bounds[:, 0]
    template = template + torch.einsum("k,kvc->vc", rest, shapes)
    C = C - rest

    rig = template + torch.einsum("tk,kvc->tvc", C, shapes)
    proj = scale * torch.einsum("tij,tnj->tni", R, rig) + t[:, None]
    rmse = ((proj[..., :2] - P[..., :2]) ** 2).sum(-1).mean(-1).sqrt()
    residual = None
    verts = rig
    if opt.residual:
        residual = opt.residual_shrink * (X - rig)
        verts = rig + residual
    pose = torch.zeros(T, 4, 4, dtype=dtype, device=dev)
    pose[:, :3, :3] = scale * R
    pose[:, :3, 3] = t
    pose[:, 3, 3] = 1.0
    flip = torch.as_tensor(CANONICAL_TO_IMAGE, dtype=dtype, device=dev)
    head = rotation_angle_deg(flip @ R)  # flip⁻¹ = flip: the head's own rotation

    def f32(x: Tensor) -> np.ndarray:
        return x.detach().to("cpu", torch.float32).numpy()

    return FitResult(
        vertices=f32(verts), template=f32(template), coefficients=f32(C), pose=f32(pose),
        rotation=R.cpu().double().numpy(), translation=t.cpu().double().numpy(),
        scale=scale, frame_scales=s_t.cpu().double().numpy(),
        residual=None if residual is None else f32(residual),
        rmse_px=rmse.cpu().double().numpy(), head_rotation_deg=head.cpu().double().numpy())
