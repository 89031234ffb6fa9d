"""Batched rig fitting primitives (torch, device- and dtype-agnostic, no per-frame Python loop).

- :func:`similarity_align`: per-frame least-squares similarity (Umeyama) onto a template.
- :func:`bounded_least_squares`: box-constrained ridge least squares for many right-hand sides
  at once (accelerated projected gradient).
- :func:`fit_expressions` / :func:`fit_template_and_expressions`: rig coefficients (and a
  per-speaker template) explaining aligned point sets.
"""

from __future__ import annotations

import torch
from torch import Tensor


def similarity_align(points: Tensor, target: Tensor, weights: Tensor | None = None,
                     with_scale: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Per-frame similarity mapping ``points`` onto ``target`` in the least-squares sense.

    Args:
        points: (T, N, 3) source points (e.g. landmarks of the stable region).
        target: (N, 3) or (T, N, 3) destination points.
        weights: (N,) non-negative point weights (default uniform).
        with_scale: estimate a scale (else rigid).

    Returns:
        R (T, 3, 3) rotations (det +1), s (T,) scales, t (T, 3) such that
        ``s · points @ R^T + t ≈ target``.
    """
    T, N, _ = points.shape
    w = torch.ones(N, dtype=points.dtype, device=points.device) if weights is None else weights
    w = (w / w.sum()).to(points)
    tgt = target.expand(T, N, 3) if target.dim() == 2 else target
    mu_p = torch.einsum("n,tnc->tc", w, points)
    mu_q = torch.einsum("n,tnc->tc", w, tgt)
    p, q = points - mu_p[:, None], tgt - mu_q[:, None]
    cov = torch.einsum("n,tni,tnj->tij", w, q, p)
    u, sig, vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(u @ vh))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = u @ D @ vh
    if with_scale:
        var = torch.einsum("n,tnc->t", w, p * p)
        s = (sig * torch.diagonal(D, dim1=-2, dim2=-1)).sum(-1) / var.clamp_min(1e-30)
    else:
        s = torch.ones(T, dtype=points.dtype, device=points.device)
    t = mu_q - s[:, None] * torch.einsum("tij,tj->ti", R, mu_p)
    return R, s, t


def apply_similarity(points: Tensor, R: Tensor, s: Tensor, t: Tensor) -> Tensor:
    """(T, N, 3) → ``s · points @ R^T + t`` per frame."""
    return s[:, None, None] * torch.einsum("tij,tnj->tni", R, points) + t[:, None]


def bounded_least_squares(A: Tensor, B: Tensor, lo: Tensor, hi: Tensor, ridge: float = 0.0,
                          iters: int = 300, x0: Tensor | None = None) -> Tensor:
    """Solve ``min_x ||A x − b||² + ridge ||x||²`` subject to ``lo ≤ x ≤ hi`` for every row b.

    FISTA (accelerated projected gradient) on the normal equations: all frames at once, a
    fixed number of cheap (T, K) × (K, K) steps.

    Args:
        A: (M, K) design matrix.
        B: (T, M) right-hand sides.
        lo, hi: (K,) bounds.

    Returns:
        (T, K) solutions.
    """
    H = A.T @ A + ridge * torch.eye(A.shape[1], dtype=A.dtype, device=A.device)
    G = B @ A  # (T, K)
    L = torch.linalg.eigvalsh(H).max().clamp_min(1e-30)
    x = (x0 if x0 is not None else torch.zeros_like(G)).clamp(lo, hi)
    y, t = x, 1.0
    for _ in range(iters):
        x_new = (y - (y @ H - G) / L).clamp(lo, hi)
        t_new = (1 + (1 + 4 * t * t) ** 0.5) / 2
        y = x_new + ((t - 1) / t_new) * (x_new - x)
        x, t = x_new, t_new
    return x


def fit_expressions(points: Tensor, template: Tensor, shapes: Tensor, bounds: Tensor,
                    vertex_weights: Tensor | None = None, ridge: float = 1e-3,
                    iters: int = 300) -> Tensor:
    """Rig coefficients explaining already-aligned points.

    Args:
        points: (T, V, 3) observed points in the template's frame (metres).
        template: (V, 3) the speaker's neutral face.
        shapes: (K, V, 3) blendshape displacements.
        bounds: (K, 2) coefficient ranges.
        vertex_weights: (V,) per-point weights (e.g. lips higher).
        ridge: Tikhonov weight, relative to the mean diagonal of AᵀA.

    Returns:
        (T, K) coefficients.
    """
    T, V, _ = points.shape
    w = torch.ones(V, dtype=points.dtype, device=points.device) if vertex_weights is None \
        else vertex_weights.to(points)
    sw = w.sqrt()[:, None]
    A = (shapes * sw).reshape(shapes.shape[0], -1).T  # (3V, K)
    B = ((points - template) * sw).reshape(T, -1)
    scale = float((A * A).sum(0).mean())
    return bounded_least_squares(A, B, bounds[:, 0].to(A), bounds[:, 1].to(A),
                                 ridge * scale, iters)


def fit_template_and_expressions(points: Tensor, template0: Tensor, shapes: Tensor,
                                 bounds: Tensor, vertex_weights: Tensor | None = None,
                                 ridge: float = 1e-3, rounds: int = 6,
                                 iters: int = 300) -> tuple[Tensor, Tensor]:
    """Jointly fit a free per-speaker template and per-frame coefficients.

    Alternates ``template = mean_t(points_t − shapes·c_t)`` and a bounded coefficient fit.
    The split between template and coefficients is not unique (a shape held at a constant
    weight in every frame could live in either), so after each round every shape's smallest
    weight over the frames is moved into the template: each shape is at rest (its lower bound)
    in at least one frame. The template is then the speaker's *rest* face, not the average
    face over the clip.

    Returns:
        template (V, 3) and coefficients (T, K).
    """
    template = template0
    coeffs = torch.zeros(points.shape[0], shapes.shape[0], dtype=points.dtype,
                         device=points.device)
    lo = bounds[:, 0].to(points)
    for _ in range(rounds):
        template = (points - torch.einsum("tk,kvc->tvc", coeffs, shapes)).mean(0)
        coeffs = fit_expressions(points, template, shapes, bounds, vertex_weights, ridge, iters)
        rest = coeffs.min(0).values - lo
        template = template + torch.einsum("k,kvc->vc", rest, shapes)
        coeffs = coeffs - rest
    return template, coeffs
