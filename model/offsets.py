"""The constant offsets a monocular fit cannot tell apart from the face's shape or pose
(``style.invariant_offsets``; docs/model.md).

A fit explains a video as neutral face (identity) + pose + expression. A held expression whose
displacement the identity basis spans can be moved into the neutral face without changing a
single frame, and a constant rotation or shift into the pose: the landmarks of one video carry
no information about that split (docs/benchmarks/closed_loop.md). The speaker style extractor
therefore ignores the reference's temporal mean in that span.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


def rigid_modes(template: Tensor) -> Tensor:
    """The 6 infinitesimal rigid motions of a (V, 3) face: 3 shifts and 3 rotations about its
    centroid, (6, V, 3) in the template's units (rotations scaled to its RMS radius)."""
    t = template.to(torch.float64)
    c = t - t.mean(0)
    r = c.square().sum(-1).mean().sqrt().clamp(min=1e-12)
    V = t.shape[0]
    modes = [torch.zeros(V, 3, dtype=torch.float64) for _ in range(3)]
    for a in range(3):
        modes[a][:, a] = r
    for axis in torch.eye(3, dtype=torch.float64):
        modes.append(torch.cross(axis.expand(V, 3), c, dim=-1))
    return torch.stack(modes)


def split_basis(face_model: Any) -> Tensor:
    """(3V, K + 6) orthonormal basis of the face model's identity directions and its rigid
    modes (K = ``face_model.num_identity``; 39 for the default face model)."""
    ident = face_model.identity_basis.detach().to(torch.float64).cpu()      # (K, V, 3)
    modes = torch.cat([ident, rigid_modes(face_model.template.detach().cpu())])
    q, _ = torch.linalg.qr(modes.reshape(modes.shape[0], -1).T)
    return q


def split_rank(face_model: Any) -> int:
    """The size of :func:`split_basis` (``style.invariant_offsets`` for this face model)."""
    return int(face_model.num_identity) + 6


__all__ = ["rigid_modes", "split_basis", "split_rank"]
