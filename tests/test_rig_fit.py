"""Batched fitting primitives."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.rig_fit import (
    apply_similarity,
    bounded_least_squares,
    fit_expressions,
    fit_template_and_expressions,
    similarity_align,
)


def test_similarity_align_recovers_transform():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(30, 3, generator=g, dtype=torch.float64)
    R = torch.from_numpy(Rotation.random(4, random_state=1).as_matrix())
    s = torch.tensor([0.5, 1.0, 2.0, 300.0], dtype=torch.float64)
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    src = apply_similarity(pts.expand(4, 30, 3), R, s, t)
    R2, s2, t2 = similarity_align(src, pts)
    back = apply_similarity(src, R2, s2, t2)
    assert torch.allclose(back, pts.expand(4, 30, 3), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R2), torch.ones(4, dtype=torch.float64))


def test_bounded_least_squares_matches_scipy():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(40, 6))
    B = rng.normal(size=(5, 40)) * 2
    lo, hi = np.zeros(6), np.ones(6)
    x = bounded_least_squares(torch.from_numpy(A), torch.from_numpy(B), torch.from_numpy(lo),
                              torch.from_numpy(hi), iters=3000).numpy()
    for b, xi in zip(B, x, strict=True):
        ref = lsq_linear(A, b, bounds=(lo, hi)).x
        assert np.allclose(xi, ref, atol=1e-4)


def test_fit_expressions_recovers_coefficients():
    fm = load_face_model(dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    true = torch.rand(8, fm.num_shapes, generator=g, dtype=torch.float64) * 0.6
    pts = fm(true)
    bounds = torch.tensor(fm.arrays.shape_bounds, dtype=torch.float64)
    est = fit_expressions(pts, fm.template, fm.shapes, bounds, ridge=0.0, iters=3000)
    recon = fm(est)
    # Shapes overlap, so coefficients need not be unique; the surface must be reproduced.
    assert (recon - pts).norm(dim=-1).max() < 2e-4


def test_template_and_expressions_separates_rest_face():
    fm = load_face_model(dtype=torch.float64)
    g = torch.Generator().manual_seed(4)
    tmpl = fm.neutral(fm.sample_identity(1, g).double())[0]
    c = torch.zeros(40, fm.num_shapes, dtype=torch.float64)
    c[:, fm.shape_index("jawOpen")] = torch.rand(40, generator=g, dtype=torch.float64) * 0.5
    c[::4, fm.shape_index("jawOpen")] = 0.0  # the speaker sometimes rests
    pts = fm(c, template=tmpl)
    bounds = torch.tensor(fm.arrays.shape_bounds, dtype=torch.float64)
    est_t, est_c = fit_template_and_expressions(pts, fm.template, fm.shapes, bounds,
                                                rounds=12)
    assert (est_t - tmpl).norm(dim=-1).max() < 1.5e-3
    assert ((fm(est_c, template=est_t) - pts).norm(dim=-1)).max() < 1e-3
