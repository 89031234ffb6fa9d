"""The default face model: MediaPipe topology, a neutral template in metres, an ARKit-style
expression rig, an identity basis for synthetic speakers, and named regions.

Vertex *i* is MediaPipe face-mesh landmark *i* (468 vertices, 852 triangles from the ordered
tessellation), so our meshes relate one-to-one to MediaPipe output (13/14 = upper/lower inner
lip centre). Canonical head frame: x to the viewer's right (the subject's left), y up, z toward
the viewer, origin midway between the eye centres, metres; the eye centres are 63.4 mm apart.

Usage::

    fm = load_face_model()                       # cached; FaceModel (a torch Module)
    verts = fm(expression=torch.zeros(10, fm.num_shapes))   # (10, V, 3)

Nothing else in the toolkit assumes V = 468: code reads ``fm.num_vertices`` and
``fm.regions``. Other linear models (FLAME, ...) can be wrapped in the same class.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from . import face_rig as R

MODEL_ID = "stylespeaker-mp468-v1"


@dataclass(frozen=True)
class FaceModelArrays:
    """Everything a face model is made of, as numpy arrays (float32 metres unless stated).

    Attributes:
        template: (V, 3) neutral face.
        faces: (F, 3) int32 triangles, counter-clockwise seen from +z.
        shape_names: K expression shape names (ARKit style).
        shapes: (K, V, 3) displacement of each shape at weight 1.
        shape_bounds: (K, 2) valid coefficient range of each shape.
        identity_names: J identity mode names.
        identity: (J, V, 3) displacement per unit identity coefficient.
        identity_std: (J,) standard deviation of each identity coefficient.
        regions: name → sorted int64 vertex indices.
        mirror: (V,) int64 index of each vertex's left/right partner.
        uv: (V, 2) texture coordinates (u right, v up, in [0, 1]) into
            :func:`astronaut_texture`.
        model_id: identifier stored in files and checkpoints.
    """

    template: np.ndarray
    faces: np.ndarray
    shape_names: tuple[str, ...]
    shapes: np.ndarray
    shape_bounds: np.ndarray
    identity_names: tuple[str, ...]
    identity: np.ndarray
    identity_std: np.ndarray
    regions: dict[str, np.ndarray]
    mirror: np.ndarray
    uv: np.ndarray
    model_id: str = MODEL_ID

    def fingerprint(self) -> str:
        """sha256 over the template, triangles and shapes (rounded to 1 µm): changes whenever
        the geometry a checkpoint was trained on changes."""
        h = hashlib.sha256()
        for a in (self.template, self.shapes, self.identity):
            h.update(np.round(a.astype(np.float64) * 1e6).astype(np.int64).tobytes())
        h.update(self.faces.astype(np.int64).tobytes())
        h.update(",".join(self.shape_names).encode())
        return h.hexdigest()


def _regions(v: np.ndarray, an: R.Anatomy, author: R.RigAuthor) -> dict[str, np.ndarray]:
    lips_geo = author.geo(an.lips)
    left_eye = "left" if v[an.eye_ring["left"], 0].mean() > 0 else "right"
    right_eye = "right" if left_eye == "left" else "left"
    eyes = np.union1d(an.eye_ring["left"], an.eye_ring["right"])
    brows = np.union1d(an.brow["left"], an.brow["right"])
    brow_top = v[brows, 1].max()
    forehead = np.flatnonzero(v[:, 1] > brow_top + 6 * R.MM)
    corners = [c for s in ("left", "right") for c in an.eye_corners[s]]
    stable = np.union1d(np.union1d(forehead, R.NOSE_BRIDGE), corners)
    regions = {
        "face": np.arange(len(v)),
        "lips": an.lips,
        "inner_lips": np.union1d(an.inner_lip_upper, an.inner_lip_lower),
        "upper_lip": an.upper_lip,
        "lower_lip": an.lower_lip,
        "mouth": np.flatnonzero(lips_geo < 12 * R.MM),
        "jaw": np.flatnonzero(author.jaw_weight() > 0.5),
        "eyes": eyes,
        "eye_left": an.eye_ring[left_eye],
        "eye_right": an.eye_ring[right_eye],
        "eyelids": np.flatnonzero(author.geo(eyes) < 4 * R.MM),
        "eyebrows": brows,
        "nose": an.nose,
        "upper_face": np.flatnonzero(v[:, 1] > v[R.SUBNASALE, 1]),
        "forehead": forehead,
        "stable": stable,
    }
    return {k: np.unique(np.asarray(x, dtype=np.int64)) for k, x in regions.items()}


@functools.lru_cache(maxsize=1)
def build_face_model_arrays() -> FaceModelArrays:
    """Author the default face model from the shipped MediaPipe landmarks (≈0.2 s, cached)."""
    base = R.load_base()
    faces = base["faces"].astype(np.int32)
    raw, mirror = R.canonical_landmarks(base)
    an = R.find_anatomy(raw, base)
    template = R.neutralise(raw, faces, mirror, an)
    author = R.RigAuthor(template, faces, mirror, an)
    shapes = author.shapes()
    id_names, id_basis, id_std = R.identity_basis(template, faces, mirror, an)
    size = base["image_size"].astype(np.float64)
    uv = base["landmarks"][:468, :2].astype(np.float64) / size
    uv[:, 1] = 1.0 - uv[:, 1]  # v up (the OBJ convention the renderer uses)
    names = tuple(shapes)
    return FaceModelArrays(
        template=template.astype(np.float32),
        faces=faces,
        shape_names=names,
        shapes=np.stack([shapes[k] for k in names]).astype(np.float32),
        shape_bounds=np.tile(np.array([0.0, 1.0], np.float32), (len(names), 1)),
        identity_names=tuple(id_names),
        identity=id_basis.astype(np.float32),
        identity_std=id_std.astype(np.float32),
        regions=_regions(template, an, author),
        mirror=mirror.astype(np.int64),
        uv=uv.astype(np.float32),
    )


@functools.lru_cache(maxsize=1)
def astronaut_texture() -> np.ndarray:
    """(512, 512, 3) uint8 face texture for :attr:`FaceModelArrays.uv`, re-created at run time
    from ``skimage.data.astronaut()`` (public domain, shipped in scikit-image) — the photograph
    is never stored in this repository."""
    import cv2
    from skimage import data

    base = R.load_base()
    x0, y0, side = (int(a) for a in base["crop_box"])
    size = tuple(int(s) for s in base["image_size"])
    crop = data.astronaut()[y0:y0 + side, x0:x0 + side]
    return cv2.resize(crop, size, interpolation=cv2.INTER_CUBIC)


class FaceModel(torch.nn.Module):
    """Batched, differentiable linear face model (device- and dtype-agnostic).

    ``vertices = template + Σ_j identity_j · B^id_j + Σ_k expression_k · B^expr_k``

    Buffers move with ``.to(device, dtype)``; triangles, names and regions stay numpy.
    """

    template: Tensor
    shapes: Tensor
    identity_basis: Tensor
    identity_std: Tensor

    def __init__(self, arrays: FaceModelArrays) -> None:
        super().__init__()
        self.arrays = arrays
        self.register_buffer("template", torch.from_numpy(arrays.template.copy()))
        self.register_buffer("shapes", torch.from_numpy(arrays.shapes.copy()))
        self.register_buffer("identity_basis", torch.from_numpy(arrays.identity.copy()))
        self.register_buffer("identity_std", torch.from_numpy(arrays.identity_std.copy()))
        self.faces = arrays.faces
        self.shape_names = arrays.shape_names
        self.identity_names = arrays.identity_names
        self.regions = arrays.regions
        self.model_id = arrays.model_id

    @property
    def num_vertices(self) -> int:
        return int(self.template.shape[0])

    @property
    def num_shapes(self) -> int:
        return int(self.shapes.shape[0])

    @property
    def num_identity(self) -> int:
        return int(self.identity_basis.shape[0])

    def shape_index(self, name: str) -> int:
        """Index of an expression shape by name (KeyError lists the known names)."""
        try:
            return self.shape_names.index(name)
        except ValueError:
            known = ", ".join(self.shape_names)
            raise KeyError(f"unknown shape {name!r}; known: {known}") from None

    def neutral(self, identity: Tensor | None = None) -> Tensor:
        """Neutral face of an identity.

        Args:
            identity: (..., J) identity coefficients (in units of the basis, not of std).

        Returns:
            (..., V, 3) vertices, metres; the template when ``identity`` is None.
        """
        if identity is None:
            return self.template
        return self.template + torch.einsum("...j,jvc->...vc", identity, self.identity_basis)

    def forward(self, expression: Tensor | None = None, identity: Tensor | None = None,
                template: Tensor | None = None) -> Tensor:
        """Vertices from coefficients.

        Args:
            expression: (..., K) rig weights (nominally in ``shape_bounds``, usually [0, 1]).
            identity: (..., J) identity coefficients; ignored if ``template`` is given.
            template: (..., V, 3) a speaker's own neutral face to animate instead.

        Returns:
            (..., V, 3) vertices in metres. Leading dimensions broadcast.
        """
        base = template if template is not None else self.neutral(identity)
        if expression is None:
            return base
        return base + torch.einsum("...k,kvc->...vc", expression, self.shapes)

    def sample_identity(self, n: int, generator: torch.Generator | None = None,
                        clip: float = 2.5) -> Tensor:
        """(n, J) random identity coefficients ~ N(0, std²), clipped at ``clip`` σ."""
        z = torch.randn(n, self.num_identity, generator=generator, dtype=self.template.dtype)
        return z.clamp(-clip, clip).to(self.template.device) * self.identity_std

    def triangle_check(self, vertices: Tensor) -> tuple[Tensor, Tensor]:
        """Compare triangles with the template: cosine between normals and area ratio.

        Args:
            vertices: (..., V, 3).

        Returns:
            cos (..., F) and area ratio (..., F); a flipped triangle has cos < 0.
        """
        f = torch.as_tensor(self.faces, dtype=torch.long, device=vertices.device)

        def normals(v: Tensor) -> Tensor:
            a, b, c = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
            return torch.linalg.cross(b - a, c - a)

        n0, n1 = normals(self.template.to(vertices)), normals(vertices)
        a0, a1 = n0.norm(dim=-1), n1.norm(dim=-1)
        cos = (n0 * n1).sum(-1) / (a0 * a1).clamp_min(1e-30)
        return cos, a1 / a0.clamp_min(1e-30)


def load_face_model(device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32) -> FaceModel:
    """A new default face model module (the arrays are authored once per process and cached;
    each call returns its own module, so moving one to a device never affects another)."""
    return FaceModel(build_face_model_arrays()).to(device=device, dtype=dtype)


__all__ = [
    "MODEL_ID", "FaceModel", "FaceModelArrays", "astronaut_texture", "build_face_model_arrays",
    "load_face_model",
]
