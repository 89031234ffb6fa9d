"""Automatic face correspondence for retargeting (issue 14, second slice): no clicking.

1. **Views**: the target is rendered (the project's own renderer, orthographic, shaded grey)
   looking at it from each of :data:`VIEWS` — the face may point along +z (the default), -z,
   +x, -x, +y or -y. MediaPipe finds an in-plane roll of 90° or 180° itself, so one "up" per
   view is enough.
2. **Landmarks**: the front end's MediaPipe face mesh (:class:`~..reconstruction.landmarks.
   FaceLandmarker`, 478 points, mirror-averaged) runs on each render, in IMAGE mode
   (``static=True``): no tracking state, so the same render always gives the same points.
3. **Lifting**: each 2D landmark is cast onto the target's surface along the view direction
   (:func:`cast_rays`: orthographic rays; open3d's ``RaycastingScene`` when the optional
   ``open3d`` extra is installed, else an exact numpy ray/triangle test over the candidate
   triangles of a 2D grid; see ``docs/retarget.md``).
4. **Choice**: MediaPipe point *i* is face-model vertex *i* (same topology), so a similarity
   fit of the face model onto the lifted points scores each view (RMS residual ÷ face
   height); the best un-mirrored view wins, and its axis goes into ``retarget.json``.

Coordinates: target units throughout; images are pixels (x right, y down).
"""

from __future__ import annotations

import functools
import importlib.util
import os
from dataclasses import dataclass, field

import numpy as np

from stylespeaker.common.errors import InputError

#: (name, direction the face points along, image "up") of each view tried, in this order.
VIEWS: tuple[tuple[str, tuple[int, int, int], tuple[int, int, int]], ...] = (
    ("+z", (0, 0, 1), (0, 1, 0)), ("-z", (0, 0, -1), (0, 1, 0)),
    ("+x", (1, 0, 0), (0, 1, 0)), ("-x", (-1, 0, 0), (0, 1, 0)),
    ("-y", (0, -1, 0), (0, 0, 1)), ("+y", (0, 1, 0), (0, 0, 1)),
)
RENDER_SIZE = 512      # pixels (square); the face should cover ≥ 1/10 of it for MediaPipe
SUPERSAMPLE = 2        # anti-aliased edges help the landmarker on thin lips
MAX_FIT_RMS = 0.08     # a view whose similarity residual ÷ face height exceeds this: no face
MIN_HIT = 0.5          # fraction of the 468 points that must land on the surface
GOOD_FIT_RMS = 0.03    # a view this good ends the search (the face is found; skip the rest)
TRIM = 2.5             # robust fit: points beyond this × the median residual are outliers
N_FACE = 468           # MediaPipe points that are face-model vertices (the rest are irises)
FRONTAL_SKIP_DEG = 5.0  # a coarse view this close to frontal and upright needs no second look
RAYS_ENV = "STYLESPEAKER_RAYS"
"""Environment variable choosing :func:`cast_rays`'s ``"auto"`` backend: ``numpy``, ``open3d``
or unset/``auto`` (open3d when installed)."""


@dataclass
class AutoLandmarks:
    """Face points found on a target automatically.

    Attributes:
        src: (P,) face-model vertex of each point (MediaPipe point index, < 468).
        points: (P, 3) the points on the target's surface, target units.
        axis: the view the face was found in (``"+z"``, ``"-x"`` ...).
        fit_rms_rel: similarity residual of the face model onto ``points`` ÷ face height.
        views: per view tried, what happened (``"+z: face, fit 1.2 %"``, ``"-z: no face"``),
            then the frontal second look.
        direction: (3,) unit vector the face points along, target frame (from the fit).
    """

    src: np.ndarray
    points: np.ndarray
    axis: str
    fit_rms_rel: float
    views: list[str] = field(default_factory=list)
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))


def view_rotation(forward: tuple[int, int, int], up: tuple[int, int, int]) -> np.ndarray:
    """(3, 3) rotation R with R @ forward = +z (toward the camera) and R @ up = +y."""
    z, y = np.asarray(forward, np.float64), np.asarray(up, np.float64)
    return np.stack([np.cross(y, z), y, z])


@dataclass(frozen=True)
class _View:
    """One orthographic render: view-frame coordinates of the target and the pixel mapping."""

    p: np.ndarray          # (N, 3) target vertices in the view frame (normalised units)
    center: np.ndarray     # (2,) view-frame x, y at the image centre
    px_per_unit: float     # pixels per normalised unit


def _render(vertices: np.ndarray, faces: np.ndarray, rot: np.ndarray
            ) -> tuple[np.ndarray, _View]:
    """Render the target seen along ``rot`` (shaded grey, the renderer's default light).

    Returns the RGB uint8 (S, S, 3) image and the view (vertices normalised to a unit
    bounding-box diagonal, so that any unit and any offset render alike in float32).
    """
    from ..reconstruction.render import OrthographicCamera, render_frames

    lo, hi = vertices.min(0), vertices.max(0)
    p = (vertices - (lo + hi) / 2) @ rot.T / max(float(np.linalg.norm(hi - lo)), 1e-300)
    plo, phi = p.min(0), p.max(0)
    half = float(max(phi[0] - plo[0], phi[1] - plo[1])) / 2 * 1.08
    center = (plo[:2] + phi[:2]) / 2
    cam = OrthographicCamera(center=(float(center[0]), float(center[1]), 0.0),
                             half_height=half)
    img = render_frames(p.astype(np.float32), faces, camera=cam, size=RENDER_SIZE,
                        supersample=SUPERSAMPLE)
    return np.ascontiguousarray(img.numpy()), _View(p, center, RENDER_SIZE / 2 / half)


def _pixels_to_view(xy: np.ndarray, view: _View) -> np.ndarray:
    """(P, 2) pixel coordinates → (P, 2) view-frame x, y (the camera's own mapping)."""
    s = view.px_per_unit
    return np.stack([view.center[0] + (xy[:, 0] - RENDER_SIZE / 2) / s,
                     view.center[1] - (xy[:, 1] - RENDER_SIZE / 2) / s], axis=1)


def cast_rays(p: np.ndarray, faces: np.ndarray, xy: np.ndarray, backend: str = "auto"
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hits of rays along -z (from +z) through the points ``xy``.

    ``backend``: ``"open3d"`` (:func:`cast_rays_open3d`, the optional extra), ``"numpy"``
    (:func:`cast_rays_numpy`) or ``"auto"``: ``$STYLESPEAKER_RAYS`` if set, else open3d
    when it is installed, else numpy. Both
    are exact and agree (``tests/test_retarget_auto.py``). Arguments and returns: those of
    :func:`cast_rays_numpy`.
    """
    if backend == "auto":
        backend = os.environ.get(RAYS_ENV, "auto") or "auto"
    if backend == "auto":
        backend = "open3d" if has_open3d() else "numpy"
    if backend == "open3d":
        return cast_rays_open3d(p, faces, xy)
    if backend != "numpy":
        raise ValueError(f"backend must be auto, numpy or open3d, got {backend!r}")
    return cast_rays_numpy(p, faces, xy)


@functools.lru_cache(maxsize=1)
def has_open3d() -> bool:
    """Whether open3d (the ``open3d`` extra) is installed (checked without importing it)."""
    return importlib.util.find_spec("open3d") is not None


def cast_rays_open3d(p: np.ndarray, faces: np.ndarray, xy: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cast_rays_numpy` by open3d's ``RaycastingScene`` (Embree BVH, float32: the
    view-frame vertices are normalised to a unit diagonal, so float32 is ~1e-7 of the mesh).
    The first call imports open3d (~1-2.5 s); a scene is built per call (per view)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(p, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    top = float(p[:, 2].max()) + 1.0
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, top, -1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    tri = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
    uv = ans["primitive_uvs"].numpy().astype(np.float64)  # weights of corners 1 and 2
    bary = np.where(hit[:, None], np.c_[1 - uv.sum(1), uv], 0.0)
    return hit, tri, bary


def cast_rays_numpy(p: np.ndarray, faces: np.ndarray, xy: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hits of rays along -z (from +z) through the points ``xy`` (numpy only).

    An exact ray/triangle test (2D barycentric inside test, then depth) over the triangles
    whose 2D bounding boxes overlap the ray's cell of a uniform grid (cells twice the median
    triangle size; all vectorised): ~0.1 s for 468 rays on a 100k-triangle mesh.

    Args:
        p: (N, 3) vertices in the view frame (the camera at +z); faces: (F, 3).
        xy: (P, 2) ray positions (view-frame x, y).

    Returns:
        hit: (P,) bool; tri: (P,) triangle hit (-1 if none); bary: (P, 3) barycentric
        coordinates of the hit in it.
    """
    P = len(xy)
    hit, tri, bary = np.zeros(P, bool), np.full(P, -1, np.int64), np.zeros((P, 3))
    t2 = p[faces][:, :, :2]
    lo, hi = t2.min(1), t2.max(1)
    cell = max(float(np.median(hi - lo)) * 2, 1e-12)
    clo = np.floor(lo / cell).astype(np.int64)
    span = np.floor(hi / cell).astype(np.int64) - clo
    big = (span > _SPAN).any(1)   # rare huge triangles: tested against every ray
    small = np.flatnonzero(~big)
    keys, tris = [], []
    for i in range(_SPAN + 1):   # each small triangle into every grid cell its box covers
        for j in range(_SPAN + 1):
            m = small[(span[small, 0] >= i) & (span[small, 1] >= j)]
            keys.append(_cell_key(clo[m] + [i, j]))
            tris.append(m)
    key, tri_of = np.concatenate(keys), np.concatenate(tris)
    order = np.argsort(key, kind="stable")
    key, tri_of = key[order], tri_of[order]
    rk = _cell_key(np.floor(xy / cell).astype(np.int64))
    start, stop = np.searchsorted(key, rk, "left"), np.searchsorted(key, rk, "right")
    n = stop - start
    r_small = np.repeat(np.arange(P), n)
    t_small = tri_of[np.repeat(start, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)]
    huge = np.flatnonzero(big)
    pairs_r = [r_small, np.repeat(np.arange(P), len(huge))]
    pairs_t = [t_small, np.tile(huge, P)]
    r, t = np.concatenate(pairs_r), np.concatenate(pairs_t)
    w, inside = _barycentric_2d(t2[t], xy[r])
    r, t, w = r[inside], t[inside], w[inside]
    depth = (p[faces[t]][:, :, 2] * w).sum(1)
    order = np.lexsort((-depth, r))  # per ray, the nearest (largest z) first
    r, t, w = r[order], t[order], w[order]
    first = np.r_[True, r[1:] != r[:-1]]
    hit[r[first]], tri[r[first]], bary[r[first]] = True, t[first], w[first]
    return hit, tri, bary


_SPAN = 4  # grid cells (minus one) a triangle's box may span per axis to be binned


def _cell_key(c: np.ndarray) -> np.ndarray:
    """(K,) int64 key of (K, 2) integer grid cells (collision-free for |c| < 2**30)."""
    return (c[:, 0] + (1 << 30)) * (1 << 31) + (c[:, 1] + (1 << 30))


def _barycentric_2d(t2: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric coordinates (K, 3) of points q (K, 2) in 2D triangles t2 (K, 3, 2), and
    whether each point lies inside (edges included; degenerate triangles never)."""
    a, b, c = t2[:, 0], t2[:, 1], t2[:, 2]
    v0, v1, v2 = b - a, c - a, q - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    ok = np.abs(den) > 1e-18
    den = np.where(ok, den, 1.0)
    wb = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    wc = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    w = np.stack([1 - wb - wc, wb, wc], 1)
    eps = -1e-9
    return w, ok & (w >= eps).all(1)


@dataclass(frozen=True)
class _Fit:
    """A robust fit of the face model onto lifted points."""

    inliers: np.ndarray   # (P,) bool: points kept (MediaPipe guesses at hidden points drop out)
    rotation: np.ndarray  # (3, 3) similarity rotation, face-model frame -> target frame
    rel: float            # affine residual RMS of the inliers ÷ face height (the view's score)
    mirrored: bool


def _fit(template: np.ndarray, src: np.ndarray, pts: np.ndarray) -> _Fit:
    """Trimmed similarity of the face model onto ``pts`` (3 rounds: points farther than
    :data:`TRIM` × the median residual are dropped), scored by an affine fit of the inliers
    (so that a face scaled non-uniformly still scores as a face), relative to the face
    height; ``mirrored``: the best fit is a reflection (the inside of a mask from behind)."""
    from ..reconstruction.face_geometry import kabsch
    from .retarget import LANDMARK_POINTS

    x = template[src].astype(np.float64)
    keep = np.ones(len(x), bool)
    for _ in range(3):
        R, s, t = kabsch(x[keep], pts[keep], scale=True)
        r = np.linalg.norm(s * x @ R.T + t - pts, axis=1)
        keep = r <= TRIM * max(float(np.median(r[keep])), 1e-12 * s)
    xa = np.c_[x[keep], np.ones(int(keep.sum()))]
    A, *_ = np.linalg.lstsq(xa, pts[keep], rcond=None)
    rms = float(np.sqrt(((xa @ A - pts[keep]) ** 2).sum(1).mean()))
    h = s * float(np.linalg.norm(template[LANDMARK_POINTS["forehead_top"]]
                                 - template[LANDMARK_POINTS["chin"]]))
    return _Fit(keep, R, rms / max(h, 1e-300), bool(np.linalg.det(A[:3]) < 0))


def _try_view(vertices: np.ndarray, faces: np.ndarray, template: np.ndarray, name: str,
              rot: np.ndarray, landmarker: object) -> tuple[str, AutoLandmarks | None, _Fit | None]:
    """Render one view, find the face, lift it: (a note for the report, the result, its fit)."""
    img, view = _render(vertices, faces, rot)
    found, _ = landmarker.process(img)  # type: ignore[attr-defined]
    if not found:
        return f"{name}: no face", None, None
    xy = _pixels_to_view(found[0][:N_FACE, :2].astype(np.float64), view)
    hit, tri, bary = cast_rays(view.p, faces, xy)
    if hit.mean() < MIN_HIT:
        return f"{name}: face, only {hit.mean():.0%} of its points on the mesh", None, None
    src = np.flatnonzero(hit)
    pts = (vertices[faces[tri[src]]] * bary[src, :, None]).sum(1)
    fit = _fit(template, src, pts)
    if fit.mirrored:
        return f"{name}: a mirrored face (the inside of a shell?)", None, None
    if fit.rel > MAX_FIT_RMS or fit.inliers.mean() < MIN_HIT:
        return f"{name}: face, fit {fit.rel:.1%} of the face height (not a face shape)", None, None
    res = AutoLandmarks(src[fit.inliers], pts[fit.inliers], name, fit.rel)
    return f"{name}: face, fit {fit.rel:.1%}", res, fit


def find_face(vertices: np.ndarray, faces: np.ndarray, template: np.ndarray,
              path: str = "<array>") -> AutoLandmarks:
    """Find the face on a target mesh automatically (see the module docstring).

    Views are tried in :data:`VIEWS` order; one whose fit is within :data:`GOOD_FIT_RMS`
    ends the search, else the best of all views with a face wins.

    Args:
        vertices: (N, 3) target vertices (any units); faces: (F, 3).
        template: (468, 3) the source face (face-model topology) the points are fitted to.
        path: the target's name for errors.

    Raises:
        InputError: no view shows a face (naming the views tried and suggesting
            ``--landmarks``).
    """
    from ..reconstruction.landmarks import FaceLandmarker

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    notes: list[str] = []
    best: tuple[AutoLandmarks, _Fit] | None = None
    with FaceLandmarker(static=True) as lmk:  # IMAGE mode: views never see each other
        for name, fwd, up in VIEWS:
            note, res, fit = _try_view(v, f, template, name, view_rotation(fwd, up), lmk)
            notes.append(note)
            if res is not None and (best is None or res.fit_rms_rel < best[0].fit_rms_rel):
                best = res, fit  # type: ignore[assignment]
            if best is not None and best[0].fit_rms_rel <= GOOD_FIT_RMS:
                break
        if best is None:
            tried = ", ".join(n for n, _, _ in VIEWS)
            raise InputError(path, f"no face found in renders of the mesh seen from {tried} "
                                   f"({'; '.join(notes)}): pass --landmarks FILE with the "
                                   "target vertices of the documented face points")
        coarse, fit = best
        note, res = _second_look(v, f, template, coarse, fit, lmk)
    notes.append(note)
    out = res if res is not None and res.fit_rms_rel <= coarse.fit_rms_rel * 1.5 else coarse
    out.axis, out.views, out.direction = coarse.axis, notes, fit.rotation[:, 2].copy()
    return out


def _second_look(v: np.ndarray, f: np.ndarray, template: np.ndarray, coarse: AutoLandmarks,
                 fit: _Fit, lmk: object) -> tuple[str, AutoLandmarks | None]:
    """A second look straight at the face (turned by the fit's rotation): MediaPipe is at
    its best on a frontal, upright face, and fewer of its points are hidden. Skipped when the
    coarse view already looks at the face within :data:`FRONTAL_SKIP_DEG` (forward and up):
    its render would be the same image (saves a render and a MediaPipe pass)."""
    _, fwd, up = next(x for x in VIEWS if x[0] == coarse.axis)
    cos = np.cos(np.radians(FRONTAL_SKIP_DEG))
    if fit.rotation[:, 2] @ fwd >= cos and fit.rotation[:, 1] @ up >= cos:
        return f"frontal: skipped ({coarse.axis} is within {FRONTAL_SKIP_DEG:g}° of it)", None
    note, res, _ = _try_view(v, f, template, "frontal", fit.rotation.T, lmk)
    return note, res


__all__ = ["VIEWS", "AutoLandmarks", "cast_rays", "cast_rays_numpy", "cast_rays_open3d",
           "find_face", "has_open3d", "view_rotation"]
