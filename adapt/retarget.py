"""Retarget an animation of the default face model onto any head mesh (issue 14).

Pipeline (all linear algebra on CPU, numpy/scipy/trimesh; see ``docs/retarget.md``):

1. **Correspondence**: the identity when the target *is* the face model's topology, else a list
   of named face points picked on the target (:data:`LANDMARK_POINTS`, ``--landmarks FILE``),
   else automatic (:mod:`.retarget_auto`: renders from six axes, MediaPipe, ray casting).
2. **Registration** of the source face (the sequence's template, 468 vertices) to the target:
   a similarity (Umeyama) from the landmarks, then a few non-rigid iterations (landmark +
   closest-point terms with a decreasing membrane stiffness on the face mesh's edges, one
   sparse least-squares solve each).
3. **Embedding**: every target vertex gets its closest point on the registered face surface
   (triangle + barycentric coordinates) and a weight: 1 on the face, a smoothstep fade over a
   band of :data:`FADE_BAND` × face height, 0 beyond (neck, scalp, back of the head).
4. **Transfer**: source displacements are rotated per face-model vertex (similarity rotation
   then the local rotation of the non-rigid step), scaled by the similarity scale and
   interpolated with one sparse (N_target, V_source) matrix: a batched product, no frame loop.

Units: the source is in metres (the face model); the output is in the target's own units
(whatever its file uses), every frame with the target's vertices (same order) and faces.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import factorized
from scipy.spatial import cKDTree

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path, read_json

from ..reconstruction.face_geometry import kabsch, smoothstep
from ..reconstruction.mesh_sequence import MeshSequence

TARGET_SUFFIXES: tuple[str, ...] = (".obj", ".ply", ".glb")
# 1800 frames of a 200k-vertex mesh are 4.3 GB of float32 output: beyond that, decimate first.
MAX_TARGET_VERTICES = 200_000

# Named face points for ``--landmarks``: name -> default face-model (MediaPipe) vertex index.
# "left"/"right" are the *subject's* sides (ARKit convention: the character's left eye is on
# the viewer's right, +x in the face model's frame).
LANDMARK_POINTS: dict[str, int] = {
    "forehead_top": 10,
    "brow_right_outer": 70, "brow_right_inner": 107,
    "brow_left_inner": 336, "brow_left_outer": 300,
    "eye_right_outer": 33, "eye_right_inner": 133,
    "eye_left_inner": 362, "eye_left_outer": 263,
    "nose_bridge": 168, "nose_tip": 1, "subnasale": 2,
    "nose_right_alar": 129, "nose_left_alar": 358,
    "cheek_right": 205, "cheek_left": 425,
    "mouth_right_corner": 61, "mouth_left_corner": 291,
    "upper_lip_outer": 0, "upper_lip_inner": 13,
    "lower_lip_inner": 14, "lower_lip_outer": 17,
    "chin": 152, "jaw_right": 172, "jaw_left": 397,
}
MIN_LANDMARKS = 4

# Registration and embedding constants, as fractions of the registered face height
# (forehead_top to chin, ~151 mm on the default face model).
ON_SURFACE = 0.02   # a point this close to a surface lies "on" it (matching, coverage)
FADE_BAND = 0.08    # motion fades from 1 to 0 over this distance off the face surface
MAX_PAIR = 0.10     # closest-point pairs farther apart than this are ignored in registration
STIFFNESS = (10.0, 3.0, 1.0, 0.3, 0.1)  # membrane weight per non-rigid iteration
LANDMARK_WEIGHT = 10.0  # per landmark, relative to 1 per closest-point pair
AUTO_WEIGHT = 1.0  # per automatic point (~400 of them, each a few mm off: guides, not pins)
WARN_LANDMARK_RMS = 0.03  # relative landmark residual above which the report warns
WARN_FACE_COVERAGE = 0.8
APPLY_CHUNK = 16  # frames per batched product in RetargetPlan.apply (cache-sized blocks)


# ------------------------------------------------------------------------------- target mesh

@dataclass(frozen=True)
class TargetMesh:
    """A user's mesh to animate.

    Attributes:
        vertices: float64 (N, 3) in the file's own units, in the file's vertex order.
        faces: int64 (F, 3) triangles indexing ``vertices``.
        path: the file it was read from (``"<array>"`` when built in memory).
        units: ``"m"`` for glb (glTF is metres by specification), else ``"target"`` (the
            file's own, unstated units); becomes the retargeted sequence's ``units``.
        warnings: problems :func:`load_target` found but could work around (non-manifold
            edges, degenerate triangles); copied into the report.
    """

    vertices: np.ndarray
    faces: np.ndarray
    path: str = "<array>"
    units: str = "target"
    warnings: tuple[str, ...] = ()

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])


def _read_trimesh(p: Path) -> Any:
    """The trimesh object of ``p`` (vertex order kept exactly), or InputError."""
    import trimesh

    kwargs: dict[str, Any] = {"process": False}
    if p.suffix.lower() == ".obj":
        # maintain_order: no vertex split at UV seams, so vertex i is the file's i-th ``v``
        # (a point cache written for this mesh must match the DCC tool's import order)
        kwargs.update(maintain_order=True, skip_materials=True)
    try:
        loaded = trimesh.load(p, file_type=p.suffix.lower().lstrip("."), **kwargs)
    except Exception as e:  # trimesh raises anything from ValueError to IndexError
        raise InputError(p, f"not a readable mesh ({type(e).__name__}: {e})") from None
    if isinstance(loaded, trimesh.Scene):  # glb: every mesh of the scene in world space
        geoms = list(loaded.dump()) if loaded.geometry else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            kinds = sorted({type(g).__name__ for g in geoms}) or ["nothing"]
            if any(isinstance(g, trimesh.PointCloud) for g in geoms):
                raise InputError(p, "is a point cloud (no faces): retargeting needs a "
                                    "triangle mesh")
            raise InputError(p, f"holds no triangle mesh (found {', '.join(kinds)})")
        loaded = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    return loaded


def load_target(path: str | os.PathLike[str],
                max_vertices: int = MAX_TARGET_VERTICES) -> TargetMesh:
    """Read a head mesh (.obj, .ply or .glb; a glb's meshes are joined in world space).

    Raises:
        InputError: missing file, unsupported suffix, unreadable content, a point cloud, an
            empty mesh, more than ``max_vertices`` vertices, non-finite coordinates.
    """
    import trimesh

    p = Path(path)
    if p.is_dir():
        raise InputError(p, "is a folder, expected a mesh file (.obj, .ply, .glb)")
    if not p.exists():
        raise InputError(p, "no such file")
    if p.suffix.lower() not in TARGET_SUFFIXES:
        raise InputError(p, f"unsupported mesh format {p.suffix or '(no suffix)'!r} "
                            f"(expected {', '.join(TARGET_SUFFIXES)})")
    if p.stat().st_size == 0:
        raise InputError(p, "file is empty")
    m = _read_trimesh(p)
    if isinstance(m, trimesh.PointCloud):
        raise InputError(p, f"is a point cloud ({len(m.vertices)} points, no faces): "
                            "retargeting needs a triangle mesh")
    if not isinstance(m, trimesh.Trimesh):
        raise InputError(p, f"not a triangle mesh (read as {type(m).__name__})")
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0:
        raise InputError(p, "the mesh has no vertices")
    if len(f) == 0:
        raise InputError(p, f"is a point cloud ({len(v)} points, no faces): retargeting "
                            "needs a triangle mesh")
    if len(v) > max_vertices:
        raise InputError(p, f"{len(v)} vertices is more than the limit of {max_vertices} "
                            "(decimate the mesh first)")
    bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
    if bad:
        raise InputError(p, f"{bad} vertices have non-finite coordinates (NaN or inf)")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(p, "faces index vertices that do not exist")
    return TargetMesh(v, f, os.fspath(p), "m" if p.suffix.lower() == ".glb" else "target",
                      mesh_warnings(v, f, p))


def mesh_warnings(v: np.ndarray, f: np.ndarray, path: str | os.PathLike[str] = "<array>"
                  ) -> tuple[str, ...]:
    """Problems of a triangle mesh that retargeting survives, one line each; InputError for
    the ones it does not (every triangle of zero area: nothing to render or register).

    - zero-area triangles (< 1e-12 of the squared bounding-box diagonal): skipped by the ray
      casting and the closest points, harmless unless they are most of the mesh;
    - non-manifold edges (shared by more than two triangles): the renderer and the
      registration work, but the separate-part detection may join parts that touch there.
    """
    diag2 = float(np.sum(np.ptp(v, axis=0) ** 2))
    area2 = np.sum(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]) ** 2, axis=1)
    flat = int(np.count_nonzero(area2 <= (1e-12 * diag2) ** 2))
    if flat == len(f):
        raise InputError(path, f"all {len(f)} triangles have zero area (a degenerate mesh)")
    out = []
    if flat:
        out.append(f"{flat} of {len(f)} triangles have zero area (ignored)")
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    nm = int(np.count_nonzero(count > 2))
    if nm:
        out.append(f"{nm} non-manifold edges (shared by more than 2 triangles): touching parts "
                   "may be taken for one")
    return tuple(out)


# ------------------------------------------------------------------------------- landmarks

def _landmark_index(p: Path, name: str, value: Any, n: int) -> int:
    """One target vertex index of a landmarks file, checked."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(p, f"{name}: vertex index must be an integer, got {value!r}")
    if not 0 <= int(value) < n:
        raise InputError(p, f"{name}: vertex index {value} outside 0..{n - 1} of the target")
    return int(value)


def _parse_text_landmarks(p: Path) -> dict[str, Any]:
    """Indices in :data:`LANDMARK_POINTS` order (whitespace/commas, ``#`` comments, -1 skips)."""
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(p, f"cannot read landmarks: {e}") from None
    tokens = [t for line in text.splitlines() for t in line.split("#")[0].replace(",", " ").split()]
    if len(tokens) != len(LANDMARK_POINTS):
        raise InputError(p, f"has {len(tokens)} indices, expected {len(LANDMARK_POINTS)} in "
                            "the documented order (use -1 to skip a point)")
    out: dict[str, Any] = {}
    for name, tok in zip(LANDMARK_POINTS, tokens, strict=True):
        try:
            out[name] = int(tok)
        except ValueError:
            raise InputError(p, f"{name}: {tok!r} is not an integer vertex index") from None
    return {k: v for k, v in out.items() if v != -1}


def read_landmarks(path: str | os.PathLike[str], target: TargetMesh) -> dict[str, int]:
    """Read a ``--landmarks`` file: which target vertex is each named face point.

    Formats: ``.json`` = an object ``{name: target vertex index}`` with names from
    :data:`LANDMARK_POINTS` (any subset of at least :data:`MIN_LANDMARKS`); any other suffix =
    a text file of exactly ``len(LANDMARK_POINTS)`` integers in that order (whitespace or
    commas, ``#`` starts a comment, ``-1`` skips a point).

    Returns:
        name -> target vertex index, in :data:`LANDMARK_POINTS` order.

    Raises:
        InputError: naming the file and the bad entry (unknown name, non-integer or
            out-of-range index, a vertex used twice, fewer than :data:`MIN_LANDMARKS` points).
    """
    p = Path(path)
    if p.suffix.lower() == ".json":
        raw = read_json(p, "landmarks file")
        if not isinstance(raw, dict):
            raise InputError(p, "landmarks JSON must be an object {name: vertex index}")
    else:
        if not p.is_file():
            raise InputError(p, "landmarks file not found")
        raw = _parse_text_landmarks(p)
    unknown = [k for k in raw if k not in LANDMARK_POINTS]
    if unknown:
        raise InputError(p, f"unknown landmark name {unknown[0]!r} (known: "
                            f"{', '.join(LANDMARK_POINTS)})")
    out = {k: _landmark_index(p, k, raw[k], target.num_vertices)
           for k in LANDMARK_POINTS if k in raw}
    seen: dict[int, str] = {}
    for k, i in out.items():
        if i in seen:
            raise InputError(p, f"{k}: vertex {i} is already {seen[i]}")
        seen[i] = k
    if len(out) < MIN_LANDMARKS:
        raise InputError(p, f"only {len(out)} landmarks, at least {MIN_LANDMARKS} needed")
    return out


# -------------------------------------------------------------------------- geometry helpers

def _edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges of a triangle list."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _similarity(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, bool]:
    """Similarity y ≈ s·R·x + t (:func:`~..reconstruction.face_geometry.kabsch` with scale),
    and whether the best fit would have been a reflection (left/right swapped landmarks)."""
    R, s, t = kabsch(x, y, scale=True)
    cov = (y - y.mean(0)).T @ (x - x.mean(0))
    return s, R, t, bool(np.linalg.det(cov) < 0)


def _vertex_rotations(x0: np.ndarray, x1: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(V, 3, 3) best rotation of each vertex's one-ring from ``x0`` to ``x1`` (Kabsch).

    The local frame change of the non-rigid step: displacements are turned with it so that
    they follow the target's surface orientation. Vertices without edges get the identity.
    """
    p = x0[edges[:, 1]] - x0[edges[:, 0]]
    q = x1[edges[:, 1]] - x1[edges[:, 0]]
    outer = p[:, :, None] * q[:, None, :]  # an edge counts for both its ends
    H = np.zeros((len(x0), 3, 3))
    np.add.at(H, edges[:, 0], outer)
    np.add.at(H, edges[:, 1], outer)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    d[d == 0] = 1.0
    Vm = np.transpose(Vt, (0, 2, 1)).copy()
    Vm[:, :, 2] *= d[:, None]
    return Vm @ np.transpose(U, (0, 2, 1))


class SurfaceIndex:
    """Closest-point queries on one triangle mesh (the cKDTree is built once).

    Candidates are the triangles with the nearest centroids, refined exactly with trimesh; the
    search widens (8 → ``k_max`` candidates) until no unseen triangle can be nearer (centroid
    distance minus the largest triangle radius), so the answer is exact except on meshes with
    a few huge triangles beyond ``k_max`` candidates.

    Args:
        vertices: (N, 3); faces: (F, 3) int.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.tris = np.asarray(vertices, dtype=np.float64)[faces]
        cent = self.tris.mean(axis=1)
        self.radius = float(np.linalg.norm(self.tris - cent[:, None], axis=2).max())
        self.tree = cKDTree(cent)

    def closest(self, points: np.ndarray, k_max: int = 64,
                far: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points (P, 3): closest surface point (P, 3), triangle (P,) int64, distance (P,).

        Points certainly farther than ``far`` stop early: their distance is only known to
        exceed ``far`` (what the fade needs: their weight is 0 anyway).
        """
        from trimesh.triangles import closest_point

        P, F = len(points), len(self.tris)
        best, tri, dist = np.zeros((P, 3)), np.zeros(P, dtype=np.int64), np.full(P, np.inf)
        todo, k = np.arange(P), min(8, F)
        while todo.size:
            n = len(todo)
            cd, ci = self.tree.query(points[todo], k=k)
            cd, ci = cd.reshape(n, k), ci.reshape(n, k)
            cand = closest_point(self.tris[ci.ravel()], np.repeat(points[todo], k, axis=0))
            cand = cand.reshape(n, k, 3)
            d = np.linalg.norm(cand - points[todo, None], axis=2)
            j, r = np.argmin(d, axis=1), np.arange(n)
            best[todo], tri[todo], dist[todo] = cand[r, j], ci[r, j], d[r, j]
            bound = cd[:, -1] - self.radius  # no unseen triangle is nearer than this
            done = (bound >= d[r, j]) | (np.minimum(bound, d[r, j]) > far) | (k >= min(k_max, F))
            todo, k = todo[~done], min(4 * k, k_max, F)
        return best, tri, dist


# ---------------------------------------------------------------------------- registration

@dataclass
class _Registration:
    """The source face registered onto the target (target units)."""

    scale: float
    rotation: np.ndarray      # (3, 3) similarity rotation, source frame -> target frame
    translation: np.ndarray   # (3,)
    aligned: np.ndarray       # (V, 3) similarity-aligned source template
    registered: np.ndarray    # (V, 3) after the non-rigid step
    face_height: float        # forehead_top-chin distance of ``aligned`` (s × the source's)
    mirrored: bool


def _nonrigid(x0: np.ndarray, edges: np.ndarray, lm_src: np.ndarray, lm_dst: np.ndarray,
              surface: SurfaceIndex, height: float, weight: float = LANDMARK_WEIGHT
              ) -> np.ndarray:
    """Deform the aligned face ``x0`` (V, 3) toward the target surface.

    Each iteration minimises, over the registered vertices X,
    ``weight·Σ|X_l − y_l|² + Σ c_v|X_v − p_v|² + λ·Σ_edges |(X_a − X_b) − (x0_a − x0_b)|²``
    with p_v the current closest target points (pairs farther than MAX_PAIR·height ignored)
    and λ decreasing over :data:`STIFFNESS` — one sparse least-squares solve per iteration.
    """
    V = len(x0)
    E = len(edges)
    diff = sp.csr_matrix((np.r_[np.ones(E), -np.ones(E)],
                          (np.r_[np.arange(E), np.arange(E)], np.r_[edges[:, 0], edges[:, 1]])),
                         shape=(E, V))
    sel = sp.csr_matrix((np.ones(len(lm_src)), (np.arange(len(lm_src)), lm_src)),
                        shape=(len(lm_src), V))
    DtD, StS = (diff.T @ diff).tocsc(), (sel.T @ sel).tocsc()
    rest = diff @ x0
    x = x0.copy()
    for lam in STIFFNESS:
        p, _, d = surface.closest(x)
        c = (d < MAX_PAIR * height).astype(np.float64)
        A = lam * DtD + weight * StS + sp.diags(c)
        b = lam * (diff.T @ rest) + weight * (sel.T @ lm_dst) + c[:, None] * p
        # landmarks pin the membrane's null space (translation); the tiny ridge only guards
        # against a target so far away that no pair is in reach and fewer landmarks than 3
        solve = factorized((A + sp.identity(V) * 1e-12 * height ** 2).tocsc())
        x = np.stack([solve(b[:, j]) for j in range(3)], axis=1)
    return x


@dataclass
class Correspondence:
    """Face-model vertices and the target points they match (the registration's input).

    Attributes:
        src: (P,) face-model vertex indices; dst: (P, 3) target points, target units.
        method: ``"landmarks"`` (a ``--landmarks`` file) or ``"auto"`` (render + MediaPipe).
        weight: each pair's weight in the non-rigid step (closest-point pairs weigh 1).
        axis: the view the face was found in (``"auto"`` only), e.g. ``"+z"``.
        views: what each automatic view found (``"auto"`` only).
    """

    src: np.ndarray
    dst: np.ndarray
    method: str = "landmarks"
    weight: float = LANDMARK_WEIGHT
    axis: str | None = None
    views: list[str] = field(default_factory=list)


def landmark_correspondence(target: TargetMesh,
                            landmarks: Mapping[str, int]) -> Correspondence:
    """The :class:`Correspondence` of a ``--landmarks`` mapping (name -> target vertex)."""
    names = list(landmarks)
    return Correspondence(np.array([LANDMARK_POINTS[n] for n in names], np.int64),
                          target.vertices[[landmarks[n] for n in names]])


def _register(template: np.ndarray, faces: np.ndarray, target: TargetMesh,
              surface: SurfaceIndex, corr: Correspondence) -> _Registration:
    """Similarity from the correspondences, then :func:`_nonrigid`."""
    src, dst = corr.src, corr.dst
    x = template.astype(np.float64)
    sv = np.linalg.svd(x[src] - x[src].mean(0), compute_uv=False)
    if len(src) < 3 or sv[1] < 1e-3 * sv[0]:  # a similarity needs points off one line
        raise InputError(target.path, f"{len(src)} landmarks on one line of the face "
                                      "model cannot fix the pose: add points off it")
    s, R, t, mirrored = _similarity(x[src], dst)
    if not (math.isfinite(s) and s > 1e-9 * float(np.ptp(target.vertices, axis=0).max())):
        raise InputError(target.path, "the landmarks span no area on the target (all at one "
                                      "point?): check the --landmarks file")
    x0 = s * x @ R.T + t
    height = s * float(np.linalg.norm(x[LANDMARK_POINTS["forehead_top"]]
                                      - x[LANDMARK_POINTS["chin"]]))
    reg = _nonrigid(x0, _edges(faces), src, dst, surface, height, corr.weight)
    return _Registration(s, R, t, x0, reg, height, mirrored)


# ------------------------------------------------------------------------------ the report

@dataclass
class RetargetReport:
    """How well the face model was matched to the target (written as ``retarget.json``).

    Attributes:
        source, target: file names (or ``"<sequence>"``/``"<array>"``).
        method: ``"identity"`` (same topology), ``"landmarks"`` (a ``--landmarks`` file) or
            ``"auto"`` (render + MediaPipe + ray casting, :mod:`.retarget_auto`).
        landmarks: number of correspondences used.
        scale: similarity scale (target units per metre of the face model).
        face_height: registered forehead-to-chin distance in target units.
        landmark_rms: RMS landmark residual after registration, target units;
            ``landmark_rms_rel`` = the same / face_height.
        closest_rms: RMS distance of the registered face vertices to the target surface
            (pairs within reach), target units; ``closest_rms_rel`` likewise.
        target_coverage: fraction of target vertices that move (weight > 0).
        face_coverage: fraction of face-model vertices that found the target surface within
            ON_SURFACE·face_height.
        rigid_components: separate parts kept still (eyes, teeth...).
        seconds: time to prepare the transfer (face search, registration, embedding).
        axis: ``"auto"``: the view the face was found in (``"+z"``, ``"-x"``...), else None.
        views: ``"auto"``: what each view tried found, in order.
        warnings: one line each (the target's own, e.g. non-manifold edges, come first).
    """

    source: str
    target: str
    method: str
    landmarks: int
    scale: float
    face_height: float
    landmark_rms: float
    landmark_rms_rel: float
    closest_rms: float
    closest_rms_rel: float
    target_coverage: float
    face_coverage: float
    rigid_components: int
    seconds: float = 0.0
    axis: str | None = None
    views: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (floats rounded to 6 significant digits; NaN, e.g. a closest-point
        RMS without any pair in reach, becomes null so that the file stays strict JSON)."""
        return {k: (float(f"{v:.6g}") if math.isfinite(v) else None) if isinstance(v, float)
                else v for k, v in asdict(self).items()}


def write_report(report: RetargetReport | Mapping[str, Any], path: str | os.PathLike[str],
                 force: bool = False) -> Path:
    """Write ``retarget.json`` atomically (an existing file needs ``force``)."""
    d = report.to_dict() if isinstance(report, RetargetReport) else dict(report)
    with atomic_path(path, force) as tmp:
        tmp.write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")
    return Path(path)


# ------------------------------------------------------------------------------- embedding

def _weld(vertices: np.ndarray, tol: float) -> np.ndarray:
    """(N,) id of each vertex after merging vertices closer than ~``tol`` (UV-seam copies)."""
    q = np.round(vertices / max(tol, 1e-300)).astype(np.int64)
    _, inv = np.unique(q, axis=0, return_inverse=True)
    return inv.ravel()


def _component_weights(target: TargetMesh, on_face: np.ndarray, w: np.ndarray,
                       tol: float) -> tuple[np.ndarray, int]:
    """Zero the weight of separate parts that are not on the face surface.

    Rule: components are found on the position-welded mesh (UV-seam duplicates do not split a
    part). The component with the most vertices on the face surface is the skin and keeps its
    distance weights; any other component keeps them only if at least half of its vertices
    lie on the face surface (eyebrow cards, a separate face mask); otherwise (eyes, teeth,
    tongue, hair, a separate neck) its weight is 0 and it stays rigid.

    Returns:
        the weights (N,) and the number of components made rigid.
    """
    ids = _weld(target.vertices, tol * 1e-3)
    n = int(ids.max()) + 1
    f = ids[target.faces]
    graph = sp.coo_matrix((np.ones(3 * len(f)), (f.ravel(), np.roll(f, 1, axis=1).ravel())),
                          shape=(n, n))
    ncomp, label = connected_components(graph, directed=False)
    if ncomp == 1:
        return w, 0
    comp = label[ids]
    on = np.bincount(comp, weights=on_face.astype(np.float64), minlength=ncomp)
    size = np.bincount(comp, minlength=ncomp)
    keep = on >= 0.5 * size
    keep[int(np.argmax(on))] = True
    rigid = ~keep[comp]
    w = np.where(rigid, 0.0, w)
    return w, int(np.count_nonzero(~keep & (size > 0)))


@dataclass
class _Embedding:
    """Target vertices in the registered face surface."""

    tri: np.ndarray     # (N,) face-model triangle of each target vertex
    bary: np.ndarray    # (N, 3) barycentric coordinates in it
    weight: np.ndarray  # (N,) motion weight in [0, 1]
    rigid_components: int


def _embed(reg: _Registration, faces: np.ndarray, target: TargetMesh) -> _Embedding:
    """Closest registered-face point and fade weight of every target vertex."""
    from trimesh.triangles import points_to_barycentric

    tol, band = ON_SURFACE * reg.face_height, FADE_BAND * reg.face_height
    p, tri, d = SurfaceIndex(reg.registered, faces).closest(target.vertices, far=tol + band)
    bary = points_to_barycentric(reg.registered[faces[tri]], p)
    bary = np.clip(np.nan_to_num(bary), 0.0, 1.0)  # degenerate triangles give NaN
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    w = 1.0 - smoothstep((d - tol) / band)
    w, rigid = _component_weights(target, d <= tol, w, tol)
    return _Embedding(tri, bary, w, rigid)


# --------------------------------------------------------------------------------- transfer

@dataclass(frozen=True)
class TargetRig:
    """The face model's rig on a target mesh (:meth:`RetargetPlan.rig_on_target`): what the
    glb/csv exports take as ``face_model`` for a retargeted sequence.

    Attributes:
        shape_names: the rig's K shape names. shapes: float32 (K, N, 3) target displacements.
        shape_bounds: (K, 2) the rig's weight bounds (None = [0, 1]).
    """

    shape_names: tuple[str, ...]
    shapes: np.ndarray
    shape_bounds: np.ndarray | None


@dataclass
class RetargetPlan:
    """Everything needed to move the target with any sequence on the face model's topology.

    Attributes:
        target: the mesh animated.
        interp: sparse (N_active, V_source) weight × barycentric interpolation matrix.
        active: (N_active,) target vertices that move (weight > 0).
        frames: (V_source, 3, 3) per-source-vertex linear map: scale × local rotation ×
            similarity rotation (face-model frame, metres -> target frame and units).
        report: registration quality and coverage.
    """

    target: TargetMesh
    interp: sp.csr_matrix
    active: np.ndarray
    frames: np.ndarray
    report: RetargetReport

    def displacements(self, motion: np.ndarray) -> np.ndarray:
        """Target displacements of the active vertices.

        Args:
            motion: (T, V, 3) source displacements (vertices − template), metres.

        Returns:
            float32 (N_active, T, 3) in target units (vertex-major: the product's own layout).
        """
        T, V, _ = motion.shape
        turned = np.einsum("vab,tvb->vta", self.frames.astype(np.float32),
                           motion.astype(np.float32, copy=False), optimize=True)
        out = self.interp @ turned.reshape(V, T * 3)  # (N_active, 3T): one sparse product
        return np.asarray(out, dtype=np.float32).reshape(-1, T, 3)

    def rig_on_target(self, face_model: Any = None) -> TargetRig:
        """The face model's rig moved onto the target: each shape's displacements (K, V, 3)
        through the same transfer as the motion → (K, N, 3) on the target's vertices (zero
        where the target does not move). The transfer is linear, so animating these shapes
        with a sequence's rig weights gives the retargeted motion of the rig's motion: what a
        ``.glb`` of the retargeted head carries as morph targets."""
        if face_model is None:
            from ..reconstruction.face_model import build_face_model_arrays

            face_model = build_face_model_arrays()
        shapes = np.asarray(face_model.shapes, dtype=np.float32)
        full = np.zeros((shapes.shape[0], self.target.num_vertices, 3), np.float32)
        full[:, self.active] = self.displacements(shapes).transpose(1, 0, 2)
        bounds = getattr(face_model, "shape_bounds", None)
        return TargetRig(tuple(face_model.shape_names), full,
                         None if bounds is None else np.asarray(bounds, np.float32))

    def apply(self, seq: MeshSequence, chunk: int = APPLY_CHUNK) -> MeshSequence:
        """The sequence on the target: template = the target's vertices (float32), same fps;
        vertices that do not move are exactly the template.

        Frames are done ``chunk`` at a time so that the intermediates stay in cache: the output
        (T, N, 3) is written once, which is what bounds the time on large meshes.
        """
        _check_source(seq)
        rest = self.target.vertices.astype(np.float32)
        out = np.empty((seq.num_frames,) + rest.shape, dtype=np.float32)
        motion = seq.motion
        for t0 in range(0, seq.num_frames, chunk):
            block = out[t0:t0 + chunk]
            block[:] = rest
            block[:, self.active] += self.displacements(motion[t0:t0 + chunk]).transpose(1, 0, 2)
        meta = {"source": seq.meta.get("source", "<sequence>"), "target": self.target.path,
                "retarget": self.report.to_dict(), "source_meta": seq.meta}
        return MeshSequence(vertices=out, faces=self.target.faces, fps=seq.fps, template=rest,
                            units=self.target.units, valid=seq.valid,
                            coefficients=seq.coefficients,
                            coefficient_names=seq.coefficient_names, meta=meta)


def _check_inputs(template: np.ndarray, V: int, target: TargetMesh, source: str) -> None:
    """InputError for a source template off the face model's topology (the landmark list
    and the registration are defined on it) or a target that spans no volume."""
    if template.shape != (V, 3):
        raise InputError(source, f"retarget needs the default face model's {V} vertices, the "
                                 f"source has {template.shape[0]} (another face model?)")
    extent = np.ptp(target.vertices, axis=0)
    if not (np.isfinite(extent).all() and np.sort(extent)[-2] > 0):
        raise InputError(target.path, "the target mesh spans no area (all its vertices on "
                                      "one point or line)")


def _check_source(seq: MeshSequence) -> None:
    """InputError unless ``seq`` is on the default face model's topology (the landmark list
    and the registration are defined on it)."""
    from ..reconstruction.face_model import build_face_model_arrays

    fm = build_face_model_arrays()
    where = seq.meta.get("source", "<sequence>")
    if seq.num_vertices != len(fm.template) or not np.array_equal(seq.faces, fm.faces):
        raise InputError(where, f"retarget needs a sequence on the face model's topology "
                                f"({len(fm.template)} vertices), got {seq.num_vertices}")
    if seq.units != "m":   # the transfer maps metres to the target's units
        raise InputError(where, f"retarget needs a sequence in metres, got units "
                                f"{seq.units!r} (an already retargeted sequence?)")


def _same_topology(target: TargetMesh, faces: np.ndarray, V: int) -> bool:
    """Same vertex count and the same set of triangles (any order, any corner rotation)."""
    if target.num_vertices != V or len(target.faces) != len(faces):
        return False

    def tri_set(f: np.ndarray) -> np.ndarray:
        return np.unique(np.sort(f.astype(np.int64), axis=1), axis=0)

    return bool(np.array_equal(tri_set(target.faces), tri_set(faces)))


def _identity_plan(template: np.ndarray, faces: np.ndarray, target: TargetMesh,
                   source: str) -> RetargetPlan:
    """Same topology: vertex i is vertex i; only the frame (similarity + local) is fitted."""
    x = template.astype(np.float64)
    s, R, t, mirrored = _similarity(x, target.vertices)
    x0 = s * x @ R.T + t
    frames = s * _vertex_rotations(x0, target.vertices, _edges(faces)) @ R
    height = s * float(np.linalg.norm(x[LANDMARK_POINTS["forehead_top"]]
                                      - x[LANDMARK_POINTS["chin"]]))
    rms = float(np.sqrt(((x0 - target.vertices) ** 2).sum(1).mean()))
    V = len(x)
    report = RetargetReport(
        source=source, target=target.path, method="identity", landmarks=V, scale=s,
        face_height=height, landmark_rms=rms, landmark_rms_rel=rms / height, closest_rms=0.0,
        closest_rms_rel=0.0, target_coverage=1.0, face_coverage=1.0, rigid_components=0,
        warnings=["the target fits best mirrored (left and right swapped)"] if mirrored else [])
    return RetargetPlan(target, sp.identity(V, format="csr"), np.arange(V), frames, report)


def _quality(reg: _Registration, emb: _Embedding, target: TargetMesh, surface: SurfaceIndex,
             corr: Correspondence, source: str) -> RetargetReport:
    """The report of a registration: residuals, coverage and warnings."""
    res = reg.registered[corr.src] - corr.dst
    lm_rms = float(np.sqrt((res ** 2).sum(1).mean()))
    _, _, d = surface.closest(reg.registered)
    h = reg.face_height
    near = d < MAX_PAIR * h
    cp_rms = float(np.sqrt((d[near] ** 2).mean())) if near.any() else float("nan")
    face_cov = float(np.mean(d <= ON_SURFACE * h))
    warn = list(target.warnings)
    if reg.mirrored:
        warn.append("the landmarks fit best mirrored: left and right may be swapped")
    if lm_rms > WARN_LANDMARK_RMS * h:
        warn.append(f"landmark residual {lm_rms / h:.1%} of the face height: " + (
            "check the result, or pass --landmarks FILE" if corr.method == "auto"
            else "check the landmark file (order, names)"))
    if face_cov < WARN_FACE_COVERAGE:
        warn.append(f"only {face_cov:.0%} of the face model found the target surface")
    return RetargetReport(
        source=source, target=target.path, method=corr.method, landmarks=len(corr.src),
        scale=reg.scale, face_height=h, landmark_rms=lm_rms, landmark_rms_rel=lm_rms / h,
        closest_rms=cp_rms, closest_rms_rel=cp_rms / h,
        target_coverage=float(np.mean(emb.weight > 0)), face_coverage=face_cov,
        rigid_components=emb.rigid_components, axis=corr.axis, views=list(corr.views),
        warnings=warn)


def auto_correspondence(template: np.ndarray, target: TargetMesh) -> Correspondence:
    """Automatic correspondence (:func:`.retarget_auto.find_face`): the MediaPipe points
    lifted onto the target, each matching its face-model vertex, at
    :data:`AUTO_WEIGHT` each (they are a few mm off, so the closest-point term leads)."""
    from .retarget_auto import find_face

    found = find_face(target.vertices, target.faces, template, target.path)
    return Correspondence(found.src, found.points, "auto", AUTO_WEIGHT, found.axis,
                          found.views)


def _interp_matrix(emb: _Embedding, faces: np.ndarray, V: int) -> tuple[sp.csr_matrix,
                                                                         np.ndarray]:
    """Sparse (N_active, V) rows w·(b0, b1, b2) at each active vertex's triangle corners."""
    active = np.flatnonzero(emb.weight > 0)
    vals = emb.weight[active, None] * emb.bary[active]
    cols = faces[emb.tri[active]].astype(np.int64)
    rows = np.repeat(np.arange(len(active)), 3)
    m = sp.csr_matrix((vals.ravel().astype(np.float32), (rows, cols.ravel())),
                      shape=(len(active), V))
    return m, active


def plan_retarget(template: np.ndarray, target: TargetMesh,
                  landmarks: Mapping[str, int] | None = None,
                  source: str = "<sequence>") -> RetargetPlan:
    """Register the source face onto ``target`` and precompute the transfer.

    Args:
        template: (V, 3) the source's neutral face on the face model's topology, metres.
        target: the mesh to animate.
        landmarks: name -> target vertex (:func:`read_landmarks`); None = the identity for
            a target of the face model's topology, else automatic (:func:`auto_correspondence`).
        source: the source's name for the report.

    Raises:
        InputError: no face found automatically (use ``--landmarks``), or degenerate
            landmarks.
    """
    from ..reconstruction.face_model import build_face_model_arrays

    t0 = time.perf_counter()
    faces = build_face_model_arrays().faces.astype(np.int64)
    _check_inputs(template, len(build_face_model_arrays().template), target, source)
    if landmarks is None and _same_topology(target, faces, len(template)):
        plan = _identity_plan(template, faces, target, source)
    else:
        surface = SurfaceIndex(target.vertices, target.faces)
        corr = (auto_correspondence(template, target) if landmarks is None
                else landmark_correspondence(target, landmarks))
        reg = _register(template, faces, target, surface, corr)
        emb = _embed(reg, faces, target)
        interp, active = _interp_matrix(emb, faces, len(template))
        frames = reg.scale * _vertex_rotations(reg.aligned, reg.registered,
                                               _edges(faces)) @ reg.rotation
        plan = RetargetPlan(target, interp, active, frames,
                            _quality(reg, emb, target, surface, corr, source))
    plan.report.seconds = time.perf_counter() - t0
    return plan


def retarget(seq: MeshSequence, target: TargetMesh,
             landmarks: Mapping[str, int] | None = None) -> MeshSequence:
    """The animation ``seq`` (face model topology, metres) on ``target``'s own mesh.

    Every frame has the target's vertices (same order, its units) and faces; vertices outside
    the face region stay exactly at rest; ``meta["retarget"]`` holds the
    :class:`RetargetReport` as a dict (write it with :func:`write_report`).
    """
    _check_source(seq)
    plan = plan_retarget(seq.template, target, landmarks,
                         source=str(seq.meta.get("source", "<sequence>")))
    return plan.apply(seq)


def with_rig_weights(seq: MeshSequence, face_model: Any = None) -> MeshSequence:
    """``seq`` (face model topology) with its rig weights: its own, else fitted (bounded least
    squares, ``exports.rig_coefficients``) — so that the retargeted sequence can be written as
    a glb with morph targets or an ARKit csv, which need the weights."""
    if seq.coefficients is not None and seq.coefficient_names is not None:
        return seq
    from .exports import rig_coefficients

    fit = rig_coefficients(seq, face_model, require_rig_topology=True)
    return seq.replace(coefficients=fit.coefficients, coefficient_names=fit.names)


def plan_from_files(target: str | os.PathLike[str], template: np.ndarray,
                    landmarks: str | os.PathLike[str] | None = None,
                    source: str = "<sequence>") -> RetargetPlan:
    """:func:`plan_retarget` for the CLI: the target mesh file and an optional ``--landmarks``
    file (else the identity correspondence for the face model's own topology)."""
    mesh = load_target(target)
    lm = read_landmarks(landmarks, mesh) if landmarks is not None else None
    return plan_retarget(template, mesh, lm, source=source)


__all__ = [
    "TargetRig",
    "plan_from_files", "with_rig_weights",
    "FADE_BAND", "LANDMARK_POINTS", "MAX_TARGET_VERTICES", "MIN_LANDMARKS", "ON_SURFACE",
    "RetargetPlan", "RetargetReport", "SurfaceIndex", "TargetMesh", "load_target",
    "plan_retarget", "read_landmarks", "retarget", "write_report",
]
