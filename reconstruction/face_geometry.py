"""Geometry helpers used to author the face model: canonical frame, symmetry, mesh graph fields.

All functions are plain numpy (float64) and run once when the face model is built; the model's
run-time API (``face_model.py``) is torch.
"""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

# A standard adult inter-pupillary distance: mean 63.4 mm (Dodgson 2004, "Variation and
# extrema of human interpupillary distance"). The template's eye centres are this far apart.
INTERPUPILLARY_M = 0.0634


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
           scale: bool = False) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares similarity ``dst ≈ s · R @ src + t``.

    Args:
        src, dst: (N, 3) corresponding points.
        weights: (N,) non-negative weights, default uniform.
        scale: estimate ``s`` (Umeyama) instead of fixing it to 1.

    Returns:
        R (3, 3) proper rotation, s, t (3,).
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    D = np.diag([1.0, 1.0, d])
    R = u @ D @ vt
    s = float((sig * np.diag(D)).sum() / (w @ (a**2).sum(1))) if scale else 1.0
    return R, s, mu_d - s * R @ mu_s


def mirror_correspondence(points: np.ndarray, iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Left/right vertex correspondence of a roughly symmetric point set.

    The point set is reflected (x → −x), rigidly aligned back onto itself, and matched by an
    optimal assignment; alignment and matching alternate a few times.

    Args:
        points: (N, 3), roughly frontal (x across the face).

    Returns:
        perm (N,) with ``points[perm[i]]`` the mirror partner of ``points[i]`` (an involution),
        and the (3, 3) rotation + (3,) translation (stacked as a (4, 3) array) that maps the
        reflected set onto the original.
    """
    p = points - points.mean(0)
    m = p * np.array([-1.0, 1.0, 1.0])
    R, t = np.eye(3), np.zeros(3)
    perm = np.arange(len(p))
    for _ in range(iterations):
        mt = m @ R.T + t
        cost = np.linalg.norm(p[:, None, :] - mt[None, :, :], axis=-1)
        cost = cost + cost.T  # symmetric cost favours an involution
        _, perm = linear_sum_assignment(cost)
        R, _, t = kabsch(m[perm], p)
    # Enforce the involution: keep pairs that agree, make the rest self-partners (midline).
    bad = perm[perm] != np.arange(len(p))
    perm = np.where(bad, np.arange(len(p)), perm)
    return perm, np.vstack([R, t[None]])


def symmetrise(points: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """Average a point set with its aligned mirror image; (N, 3) → (N, 3) exactly symmetric
    about the plane x = 0 after :func:`symmetry_frame`."""
    p = points - points.mean(0)
    m = p * np.array([-1.0, 1.0, 1.0])
    R, _, t = kabsch(m[perm], p)
    return (p + (m[perm] @ R.T + t)) / 2


def symmetry_frame(points: np.ndarray, perm: np.ndarray, up_from: int, up_to: int) -> np.ndarray:
    """Rotation whose rows are the canonical axes of a symmetric face.

    x: normal of the symmetry plane (from a vertex toward its mirror partner on the +x side),
    y: from vertex ``up_from`` toward ``up_to`` (e.g. chin → forehead), made orthogonal to x,
    z: x × y (toward the viewer for a face seen from the front).

    Returns:
        (3, 3) rotation; canonical = points @ R.T.
    """
    d = points[perm] - points
    lat = d[np.linalg.norm(d, axis=1) > 1e-9]
    # orient every pair difference the same way before averaging
    lat = lat * np.sign(lat[:, 0:1] + 1e-12)
    x = lat.mean(0)
    x /= np.linalg.norm(x)
    y = points[up_to] - points[up_from]
    y -= (y @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z])


def mesh_graph(faces: np.ndarray, vertices: np.ndarray) -> csr_matrix:
    """Sparse (V, V) edge-length graph of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    g = csr_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n))
    return g + g.T


def geodesic(graph: csr_matrix, sources: np.ndarray | list[int]) -> np.ndarray:
    """(V,) shortest path length along mesh edges to the nearest source vertex (metres).

    Edge paths go around holes (eyes, mouth), which Euclidean distance would jump across:
    the reason region weights use this."""
    d = dijkstra(graph, directed=False, indices=np.asarray(sources, dtype=np.int64),
                 min_only=True)
    return np.asarray(d)


def gaussian(dist: np.ndarray, sigma: float) -> np.ndarray:
    """Smooth falloff exp(−d² / 2σ²)."""
    return np.exp(-0.5 * (dist / sigma) ** 2)


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C¹ ramp from 0 (x ≤ 0) to 1 (x ≥ 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def smooth_field(graph: csr_matrix, values: np.ndarray, fixed: np.ndarray,
                 iterations: int = 30) -> np.ndarray:
    """Laplacian (neighbour-mean) smoothing of a per-vertex field, holding ``fixed`` vertices.

    Args:
        values: (V,) or (V, C) field.
        fixed: (V,) bool, vertices whose value is a constraint.
    """
    adj = (graph > 0).astype(np.float64)
    deg = np.asarray(adj.sum(1)).ravel()
    deg[deg == 0] = 1
    f = values.astype(np.float64).copy()
    keep = f[fixed].copy()
    for _ in range(iterations):
        nb = adj @ f
        f = nb / (deg[:, None] if f.ndim == 2 else deg)
        f[fixed] = keep
    return f


def rings_from_edges(edges: np.ndarray) -> list[list[int]]:
    """Split an undirected edge list into its connected chains/cycles, each as an ordered
    vertex list (cycles do not repeat their first vertex)."""
    adj: dict[int, list[int]] = {}
    for a, b in edges:
        adj.setdefault(int(a), []).append(int(b))
        adj.setdefault(int(b), []).append(int(a))
    seen: set[int] = set()
    out = []
    for start in sorted(adj, key=lambda v: (len(adj[v]) != 1, v)):  # chain ends first
        if start in seen:
            continue
        ring = [start]
        seen.add(start)
        cur = start
        while True:
            nxt = [n for n in adj[cur] if n not in seen]
            if not nxt:
                break
            cur = nxt[0]
            ring.append(cur)
            seen.add(cur)
        out.append(ring)
    return out


def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Ordered vertex loops of the mesh boundary (edges used by one triangle)."""
    count: Counter[tuple[int, int]] = Counter()
    for tri in faces.astype(np.int64):
        for i in range(3):
            u, v = int(tri[i]), int(tri[(i + 1) % 3])
            count[(min(u, v), max(u, v))] += 1
    adj: defaultdict[int, list[int]] = defaultdict(list)
    for (u, v), c in count.items():
        if c == 1:
            adj[u].append(v)
            adj[v].append(u)
    seen: set[int] = set()
    loops: list[list[int]] = []
    for s in sorted(adj):
        if s in seen:
            continue
        loop, prev, cur = [s], -1, s
        seen.add(s)
        while True:
            nxt = [x for x in adj[cur] if x != prev and x not in seen]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            loop.append(cur)
            seen.add(cur)
        loops.append(loop)
    return loops


def split_ring(ring: list[int], vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a closed contour at its extreme-x vertices into upper and lower paths.

    Both paths run from the −x corner to the +x corner and include the corners.
    """
    xs = vertices[ring, 0]
    i0, i1 = int(np.argmin(xs)), int(np.argmax(xs))
    n = len(ring)
    a = [ring[(i0 + k) % n] for k in range((i1 - i0) % n + 1)]
    b = [ring[(i0 - k) % n] for k in range((i0 - i1) % n + 1)]
    if vertices[a, 1].mean() >= vertices[b, 1].mean():
        return np.array(a), np.array(b)
    return np.array(b), np.array(a)


def interp_curve_y(path: np.ndarray, vertices: np.ndarray, x: np.ndarray) -> np.ndarray:
    """y of a contour path (sorted by x) at the query x positions (clamped at the ends)."""
    pts = vertices[path]
    order = np.argsort(pts[:, 0])
    return np.interp(x, pts[order, 0], pts[order, 1])


def points_in_polygon(points_xy: np.ndarray, poly_xy: np.ndarray) -> np.ndarray:
    """(N,) bool: even-odd rule point-in-polygon test in 2-D."""
    x, y = points_xy[:, 0:1], points_xy[:, 1:2]
    x0, y0 = poly_xy[:, 0][None], poly_xy[:, 1][None]
    x1, y1 = np.roll(poly_xy[:, 0], -1)[None], np.roll(poly_xy[:, 1], -1)[None]
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xin = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (cond & (x < xin)).sum(1) % 2 == 1
