"""Authoring of the default face model: template, expression rig, identity basis, regions.

Built by code from ``assets/face_base.npz`` (MediaPipe landmarks of a public-domain photograph,
see ``scripts/build_face_assets.py``) — no mesh is copied from anywhere. Every blendshape is a
smooth, region-weighted deformation of the template written below; geodesic (along-the-mesh)
falloffs keep upper and lower lips, and the two eyelids, from dragging each other across the
mouth and eye openings.

Conventions (canonical head frame, metres): x to the viewer's right, which is the *subject's
left*; y up; z toward the viewer. ARKit names: "Left" acts on the subject's left (x > 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from . import face_geometry as G

MM = 1e-3

# MediaPipe landmark indices used as anatomical anchors (facts of the MediaPipe topology).
UPPER_LIP_CENTRE_INNER = 13
LOWER_LIP_CENTRE_INNER = 14
CHIN = 152
FOREHEAD_TOP = 10
NOSE_TIP = 1
SUBNASALE = 2
NOSE_BRIDGE = [168, 6, 197]

# ARKit-style shape names in the rig, in coefficient order.
SHAPE_NAMES: tuple[str, ...] = (
    "jawOpen", "jawForward", "jawLeft", "jawRight",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight",
    "eyeBlinkLeft", "eyeBlinkRight", "eyeSquintLeft", "eyeSquintRight",
    "eyeWideLeft", "eyeWideRight",
)


@dataclass
class Anatomy:
    """Named vertex sets and contours found on a template (indices into its vertices)."""

    outer_lip_upper: np.ndarray
    outer_lip_lower: np.ndarray
    inner_lip_upper: np.ndarray
    inner_lip_lower: np.ndarray
    lips: np.ndarray
    upper_lip: np.ndarray
    lower_lip: np.ndarray
    corners: tuple[int, int]  # outer mouth corners (−x, +x)
    eye_upper: dict[str, np.ndarray] = field(default_factory=dict)  # "left"/"right" lid paths
    eye_lower: dict[str, np.ndarray] = field(default_factory=dict)
    eye_ring: dict[str, np.ndarray] = field(default_factory=dict)
    eye_corners: dict[str, tuple[int, int]] = field(default_factory=dict)
    brow: dict[str, np.ndarray] = field(default_factory=dict)
    nose: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    oval: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


def load_base() -> dict[str, np.ndarray]:
    """The raw assets (landmarks in photo pixels, triangles, MediaPipe contours)."""
    ref = resources.files(__package__) / "assets" / "face_base.npz"
    with resources.as_file(ref) as p, np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def canonical_landmarks(base: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Raw photo landmarks → symmetric canonical head frame in metres.

    Steps: image axes to (x right, y up, z toward viewer); mirror correspondence and
    symmetrisation (a template should have no accidental asymmetry of one photograph); rotation
    to the symmetry frame with y from chin to forehead; origin midway between the eye centres;
    scale so the eye centres are :data:`~face_geometry.INTERPUPILLARY_M` apart.

    Returns:
        vertices (468, 3) metres, mirror permutation (468,).
    """
    lm = base["landmarks"][:468].astype(np.float64) * np.array([1.0, -1.0, -1.0])
    perm, _ = G.mirror_correspondence(lm)
    sym = G.symmetrise(lm, perm)
    R = G.symmetry_frame(sym, perm, CHIN, FOREHEAD_TOP)
    c = sym @ R.T
    left = c[np.unique(base["edges_left_eye"])].mean(0)
    right = c[np.unique(base["edges_right_eye"])].mean(0)
    c = (c - (left + right) / 2) * (G.INTERPUPILLARY_M / np.linalg.norm(left - right))
    c[:, 0] = 0.5 * (c[:, 0] - c[perm, 0])  # exact symmetry (remove rounding)
    return c, perm


def find_anatomy(v: np.ndarray, base: dict[str, np.ndarray]) -> Anatomy:
    """Locate lips, eyelids, brows, nose and face oval on canonical vertices (V, 3).

    Call it on the photographed face, whose mouth is open: upper and lower lip are then told
    apart geometrically without ambiguity, and the indices stay valid for the closed template.
    """
    rings = G.rings_from_edges(base["edges_lips"])
    inner = next(r for r in rings if UPPER_LIP_CENTRE_INNER in r)
    outer = next(r for r in rings if UPPER_LIP_CENTRE_INNER not in r)
    ou, ol = G.split_ring(outer, v)
    iu, il = G.split_ring(inner, v)
    lips = np.flatnonzero(G.points_in_polygon(v[:, :2], v[outer, :2]))
    lips = np.union1d(lips, outer)
    # Upper vs lower lip: above or below the mid-line between the inner contours.
    mid = 0.5 * (G.interp_curve_y(iu, v, v[lips, 0]) + G.interp_curve_y(il, v, v[lips, 0]))
    is_upper = v[lips, 1] >= mid
    corners = (int(ou[0]), int(ou[-1]))
    hinges = [*corners, int(iu[0]), int(iu[-1])]  # outer and inner mouth corners
    upper = np.setdiff1d(lips[is_upper], hinges)
    lower = np.setdiff1d(lips[~is_upper], np.union1d(hinges, iu))
    upper = np.union1d(upper, iu[1:-1])
    an = Anatomy(ou, ol, iu, il, lips, upper, lower, corners)
    for side in ("left", "right"):
        ring = G.rings_from_edges(base[f"edges_{side}_eye"])[0]
        up, lo = G.split_ring(ring, v)
        an.eye_upper[side], an.eye_lower[side] = up, lo
        an.eye_ring[side] = np.array(ring)
        an.eye_corners[side] = (int(up[0]), int(up[-1]))
        an.brow[side] = np.unique(base[f"edges_{side}_eyebrow"])
    an.nose = np.unique(base["edges_nose"])
    an.oval = np.array(G.rings_from_edges(base["edges_face_oval"])[0])
    return an


@dataclass
class ShapeWeights:
    """Region weights shared by several blendshapes of one template, each (V,) in [0, 1].

    Attributes:
        left: 0 → 1 across the midline toward +x (the subject's left).
        jaw: how much a vertex follows the mandible (:meth:`RigAuthor.jaw_weight`).
        upper_lip, lower_lip: one lip each, falling off onto the skin around it.
        lips: the larger of the two.
        mouth: falloff around the whole mouth.
        corner: falloff around the subject's left mouth corner.
        cheek: the subject's left cheek above that corner (where a smile bulges).
    """

    left: np.ndarray
    jaw: np.ndarray
    upper_lip: np.ndarray
    lower_lip: np.ndarray
    lips: np.ndarray
    mouth: np.ndarray
    corner: np.ndarray
    cheek: np.ndarray


class RigAuthor:
    """Writes the expression blendshapes for one template.

    Each method returns a (V, 3) displacement field in metres for weight 1.0. Left/right pairs
    are authored once for the subject's left (x > 0) and mirrored, so pairs are exact mirrors.
    """

    def __init__(self, v: np.ndarray, faces: np.ndarray, mirror: np.ndarray, an: Anatomy) -> None:
        self.v, self.faces, self.mirror, self.an = v, faces, mirror, an
        self.graph = G.mesh_graph(faces, v)
        self.V = len(v)
        self.mouth_y = 0.5 * (v[an.inner_lip_upper, 1].mean() + v[an.inner_lip_lower, 1].mean())
        self.corner_l = an.corners[1] if v[an.corners[1], 0] > 0 else an.corners[0]
        self._geo: dict[tuple[int, ...], np.ndarray] = {}

    # ---- field helpers -------------------------------------------------------------------
    def geo(self, sources: np.ndarray | list[int]) -> np.ndarray:
        key = tuple(int(s) for s in np.atleast_1d(sources))
        if key not in self._geo:
            self._geo[key] = G.geodesic(self.graph, list(key))
        return self._geo[key]

    def mirror_field(self, d: np.ndarray) -> np.ndarray:
        """Mirror a displacement field across x = 0 (subject's left ↔ right)."""
        return d[self.mirror] * np.array([-1.0, 1.0, 1.0])

    def left_side(self, soft: float = 6 * MM) -> np.ndarray:
        """(V,) 0 → 1 across the midline toward +x."""
        return G.smoothstep(0.5 + self.v[:, 0] / (2 * soft))

    def jaw_weight(self) -> np.ndarray:
        """(V,) how much a vertex follows the mandible: 1 on the lower lip and chin, 0 on the
        upper lip and above a line from the mouth corners up toward the jaw joints."""
        v, an = self.v, self.an
        xc = abs(v[self.corner_l, 0])
        yc = v[self.corner_l, 1]
        side = np.abs(v[:, 0])
        x_edge = np.abs(v[an.oval, 0]).max()
        y_joint = v[SUBNASALE, 1]
        # the jaw line rises from the corner toward the joint (below the ear, ~ nose base)
        rise = np.clip((side - xc) / (x_edge - xc), 0, 1) ** 1.5 * (y_joint - yc)
        thresh = yc + rise
        w = G.smoothstep((thresh - v[:, 1]) / (10 * MM) + 0.5)
        fixed = np.zeros(self.V, bool)
        # Along the lips the weight ramps from 0.5 at the corners (which sit on the hinge of
        # the opening) to 1 (lower lip) or 0 (upper lip), so corner triangles only stretch.
        hinge, ramp = self.hinge_ramp()
        w[an.lower_lip] = 0.5 + 0.5 * ramp[an.lower_lip]
        w[an.upper_lip] = 0.5 - 0.5 * ramp[an.upper_lip]
        w[hinge] = 0.5
        fixed[an.lower_lip] = fixed[an.upper_lip] = True
        fixed[hinge] = True
        fixed |= v[:, 1] > y_joint  # the skull does not move
        w[v[:, 1] > y_joint] = 0.0
        return np.clip(G.smooth_field(self.graph, w, fixed, 25), 0, 1)

    def hinge_ramp(self, reach: float = 16 * MM) -> tuple[list[int], np.ndarray]:
        """The four mouth corners and a (V,) 0 → 1 ramp of geodesic distance from them."""
        an = self.an
        hinge = list(an.corners) + [int(an.inner_lip_upper[0]), int(an.inner_lip_upper[-1])]
        return hinge, G.smoothstep(self.geo(hinge) / reach)

    def lip_weight(self, which: str, sigma: float = 5 * MM) -> np.ndarray:
        """(V,) 1 on one lip, falling off geodesically onto the skin around it."""
        ids = self.an.upper_lip if which == "upper" else self.an.lower_lip
        # fade toward the corners, where upper and lower lip meet and must move together
        w = G.gaussian(self.geo(ids), sigma) * self.hinge_ramp(12 * MM)[1]
        w[self.an.lower_lip if which == "upper" else self.an.upper_lip] = 0.0
        return w

    def corner_weight(self, sigma: float = 11 * MM) -> np.ndarray:
        """(V,) falloff around the subject's left mouth corner."""
        return G.gaussian(self.geo([self.corner_l]), sigma)

    def mouth_weight(self, sigma: float = 9 * MM) -> np.ndarray:
        return G.gaussian(self.geo(self.an.lips), sigma)

    def rotate_about_x(self, w: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
        """Displacement of rotating each vertex by ``angle · w`` about an x-parallel axis."""
        a = angle * w
        p = self.v - pivot
        y = p[:, 1] * np.cos(a) - p[:, 2] * np.sin(a)
        z = p[:, 1] * np.sin(a) + p[:, 2] * np.cos(a)
        d = np.zeros_like(self.v)
        d[:, 1], d[:, 2] = y - p[:, 1], z - p[:, 2]
        return d

    def jaw_pivot(self) -> np.ndarray:
        # Temporomandibular joints: about at the nose base height, ~9 cm behind the nose tip.
        return np.array([0.0, self.v[SUBNASALE, 1], self.v[NOSE_TIP, 2] - 0.095])

    def toward_mouth_line(self, ids: np.ndarray, amount: float) -> np.ndarray:
        """Vertical displacement bringing the lip contours among ``ids`` a fraction toward the
        mouth line (thinning the lips), carried smoothly onto the rest of the face.

        Contour vertices (inner and outer lip lines) get ``amount`` of their distance to the
        mouth line; every other vertex follows by harmonic (neighbour-mean) interpolation
        toward zero at 15 mm from the lips, so nothing tears at the lip border."""
        an = self.an
        contours = np.concatenate([an.inner_lip_upper, an.inner_lip_lower,
                                   an.outer_lip_upper, an.outer_lip_lower])
        pinned = np.intersect1d(ids, contours)
        target = np.zeros(self.V)
        target[ids] = (self.mouth_y - self.v[ids, 1]) * amount
        fixed = self.geo(an.lips) > 15 * MM
        target[fixed] = 0.0
        fixed[pinned] = True
        field = G.smooth_field(self.graph, target, fixed, 60)
        d = np.zeros_like(self.v)
        d[:, 1] = field
        return d

    # ---- the shapes ----------------------------------------------------------------------
    def shapes(self) -> dict[str, np.ndarray]:
        """Every expression blendshape, (V, 3) metres at weight 1.0, in :data:`SHAPE_NAMES`
        order. Built region by region; regions share the weights of :meth:`shape_weights`."""
        w = self.shape_weights()
        out = self._jaw_shapes(w)
        out.update(self._mouth_shapes(w, out["jawOpen"]))
        out.update(self._corner_shapes(w))
        out.update(self._lip_shapes(w))
        out.update(self._brow_shapes(w))
        out.update(self._cheek_nose_shapes(w))
        out.update(self._eyelid_shapes(w))
        return {k: out[k] for k in SHAPE_NAMES}

    def shape_weights(self) -> ShapeWeights:
        """The region weights several shapes share (see :class:`ShapeWeights`)."""
        v = self.v
        L = self.left_side()
        up_w, lo_w = self.lip_weight("upper"), self.lip_weight("lower")
        cheek_c = v[self.corner_l] + np.array([12 * MM, 22 * MM, -6 * MM])
        return ShapeWeights(
            left=L, jaw=self.jaw_weight(), upper_lip=up_w, lower_lip=lo_w,
            lips=np.maximum(up_w, lo_w), mouth=self.mouth_weight(),
            corner=self.corner_weight(),
            cheek=G.gaussian(np.linalg.norm(v - cheek_c, axis=1), 14 * MM) * L)

    def pair(self, name: str, d_left: np.ndarray) -> dict[str, np.ndarray]:
        """``{name}Left`` = ``d_left`` (authored for x > 0) and ``{name}Right``, its mirror."""
        return {f"{name}Left": d_left, f"{name}Right": self.mirror_field(d_left)}

    def _left_eye(self) -> str:
        """Key ("left"/"right") of the eye contours on the subject's left (x > 0)."""
        return "left" if self.v[self.an.eye_ring["left"], 0].mean() > 0 else "right"

    def _jaw_shapes(self, w: ShapeWeights) -> dict[str, np.ndarray]:
        """jawOpen, jawForward, jawLeft/Right."""
        # a rotation about the joints, weighted by how much each vertex rides the jaw
        jaw_w = w.jaw
        return {"jawOpen": self.rotate_about_x(jaw_w, 0.26, self.jaw_pivot()),
                "jawForward": jaw_w[:, None] * np.array([0, 0, 6 * MM]),
                **self.pair("jaw", jaw_w[:, None] * np.array([7 * MM, 0, 0]))}

    def _mouth_shapes(self, w: ShapeWeights, jaw_open: np.ndarray) -> dict[str, np.ndarray]:
        """mouthClose (against ``jaw_open``), mouthFunnel, mouthPucker, mouthLeft/Right."""
        v, an = self.v, self.an
        jaw_w, up_w, mouth_w = w.jaw, w.upper_lip, w.mouth
        # mouthClose brings the lips together against an open jaw: it cancels about half of
        # jawOpen's lip opening (mouthClose ≈ 1 closes the lips at jawOpen ≈ 0.5).
        lower_ride = G.gaussian(self.geo(an.lower_lip), 9 * MM) * (1 - jaw_w * 0.5)
        hinge, ramp = self.hinge_ramp()
        lower_ride[an.lower_lip] = ramp[an.lower_lip]
        lower_ride[an.upper_lip] = 0.0
        lower_ride[hinge] = 0.0
        lip_close = -0.45 * jaw_open * lower_ride[:, None]
        lip_close += up_w[:, None] * np.array([0, -2.0 * MM, 0.5 * MM])

        funnel = mouth_w[:, None] * np.array([0, 0, 7 * MM])
        # the lips part into an "O": inner contours open vertically, least at the corners
        ramp = self.hinge_ramp(14 * MM)[1]
        open_up = G.gaussian(self.geo(an.inner_lip_upper[1:-1]), 4 * MM) * ramp
        open_lo = G.gaussian(self.geo(an.inner_lip_lower[1:-1]), 4 * MM) * ramp
        open_up[an.lower_lip] = 0.0
        open_lo[an.upper_lip] = 0.0
        funnel[:, 1] += open_up * 2.5 * MM - open_lo * 3.5 * MM
        funnel[:, 0] -= mouth_w * v[:, 0] * 0.22 * G.smoothstep(np.abs(v[:, 0]) / (25 * MM))
        pucker = mouth_w[:, None] * np.array([0, 0, 9 * MM])
        pucker[:, 0] -= mouth_w * v[:, 0] * 0.38
        pucker += self.toward_mouth_line(an.lips, 0.25) * mouth_w[:, None]
        return {"mouthClose": lip_close, "mouthFunnel": funnel, "mouthPucker": pucker,
                **self.pair("mouth", mouth_w[:, None] * np.array([6 * MM, 0, 0]))}

    def _corner_shapes(self, w: ShapeWeights) -> dict[str, np.ndarray]:
        """Mouth-corner pairs: mouthSmile, mouthFrown, mouthDimple, mouthStretch."""
        corner = w.corner[:, None]
        return {
            **self.pair("mouthSmile", corner * np.array([5 * MM, 6 * MM, -3 * MM])
                        + w.cheek[:, None] * np.array([0, 2.5 * MM, 1.5 * MM])),
            **self.pair("mouthFrown", corner * np.array([1.5 * MM, -5 * MM, -1 * MM])),
            **self.pair("mouthDimple", corner * np.array([2.5 * MM, 0.5 * MM, -4 * MM])),
            **self.pair("mouthStretch", corner * np.array([6 * MM, -2.5 * MM, -1.5 * MM])),
        }

    def _lip_shapes(self, w: ShapeWeights) -> dict[str, np.ndarray]:
        """mouthRoll/Shrug Lower/Upper, mouthPress, mouthLowerDown and mouthUpperUp pairs."""
        an = self.an
        up_w, lo_w, L = w.upper_lip, w.lower_lip, w.left
        roll_lo = self.toward_mouth_line(an.lower_lip, 0.45) * lo_w[:, None]
        roll_lo += lo_w[:, None] * np.array([0, 0, -3.5 * MM])
        roll_lo[an.upper_lip] = 0
        roll_up = self.toward_mouth_line(an.upper_lip, 0.3) * up_w[:, None]
        roll_up += up_w[:, None] * np.array([0, 0, -2.0 * MM])
        roll_up[an.lower_lip] = 0
        chin_w = G.gaussian(self.geo([CHIN]), 25 * MM) * w.jaw
        press = self.toward_mouth_line(an.lips, 0.35) * (w.lips * L)[:, None]
        press += (w.corner * w.lips)[:, None] * np.array([2 * MM, 0, 0])
        return {
            "mouthRollLower": roll_lo, "mouthRollUpper": roll_up,
            "mouthShrugLower": (lo_w * 0.8 + chin_w * 0.6)[:, None] * np.array(
                [0, 2.5 * MM, 2 * MM]),
            "mouthShrugUpper": up_w[:, None] * np.array([0, 2 * MM, 1.5 * MM]),
            **self.pair("mouthPress", press),
            **self.pair("mouthLowerDown", (lo_w * L)[:, None] * np.array([0, -5 * MM, 1 * MM])),
            **self.pair("mouthUpperUp", (up_w * L)[:, None] * np.array([0, 4.5 * MM, 1 * MM])),
        }

    def _brow_shapes(self, w: ShapeWeights) -> dict[str, np.ndarray]:
        """browDown pair, browInnerUp (both sides), browOuterUp pair."""
        v, an, L = self.v, self.an, w.left
        brow_l = an.brow["left"] if v[an.brow["left"], 0].mean() > 0 else an.brow["right"]
        brow_w = G.gaussian(self.geo(brow_l), 7 * MM) * (v[:, 1] > v[brow_l, 1].min() - 8 * MM)
        brow_w = G.smooth_field(self.graph, brow_w * L, np.zeros(self.V, bool), 3)
        x_in, x_out = v[brow_l, 0].min(), v[brow_l, 0].max()
        t = np.clip((v[:, 0] - x_in) / (x_out - x_in), 0, 1)
        inner_brow = brow_w * (1 - t) ** 1.5
        inner_up = inner_brow + inner_brow[self.mirror]
        return {
            **self.pair("browDown", brow_w[:, None] * np.array([-1.5 * MM, -4.5 * MM, 0.5 * MM])),
            "browInnerUp": inner_up[:, None] * np.array([0, 5 * MM, 0]),
            **self.pair("browOuterUp", (brow_w * t**1.5)[:, None] * np.array([0, 5.5 * MM, 0])),
        }

    def _cheek_nose_shapes(self, w: ShapeWeights) -> dict[str, np.ndarray]:
        """cheekPuff (both sides), cheekSquint and noseSneer pairs."""
        v, an, L = self.v, self.an, w.left
        puff_c = np.array([0.0, self.mouth_y + 5 * MM, v[:, 2].min()])
        lat = v - puff_c
        lat[:, 1] = 0
        lat /= np.maximum(np.linalg.norm(lat, axis=1, keepdims=True), 1e-9)
        puff_w = (G.gaussian(np.abs(np.abs(v[:, 0]) - 35 * MM), 14 * MM)
                  * G.gaussian(v[:, 1] - (self.mouth_y + 8 * MM), 18 * MM))
        below_eye = v[an.eye_lower[self._left_eye()]].mean(0) + np.array([0, -10 * MM, 0])
        sq_w = G.gaussian(np.linalg.norm(v - below_eye, axis=1), 10 * MM) * L
        wing = v[an.nose][np.argmax(v[an.nose, 0])]
        wing_w = G.gaussian(np.linalg.norm(v - (wing + [0, 2 * MM, 0]), axis=1), 7 * MM) * L
        return {"cheekPuff": (puff_w * 7 * MM)[:, None] * lat,
                **self.pair("cheekSquint", sq_w[:, None] * np.array([0, 3 * MM, 1 * MM])),
                **self.pair("noseSneer", wing_w[:, None] * np.array([0.5 * MM, 3 * MM, 0.5 * MM]))}

    def _eyelid_shapes(self, w: ShapeWeights) -> dict[str, np.ndarray]:
        """eyeBlink, eyeSquint and eyeWide pairs: the upper lid closes onto the lower lid,
        with falloff along the mesh."""
        v, an = self.v, self.an
        eye_l = self._left_eye()
        up, lo = an.eye_upper[eye_l], an.eye_lower[eye_l]
        gap = G.interp_curve_y(lo, v, v[up, 0]) - v[up, 1]  # negative: downward
        d_up = self.geo(up[1:-1])
        near = np.argmin(np.linalg.norm(v[:, None, :] - v[None, up, :], axis=-1), axis=1)
        upper_skin = (v[:, 1] >= G.interp_curve_y(lo, v, v[:, 0]) + 0.5 * MM) & (
            d_up < 14 * MM)
        fall = G.gaussian(d_up, 4.5 * MM) * upper_skin
        lid = gap[near] * fall
        corner_fade = G.smoothstep(np.abs(np.linspace(-1, 1, len(up)))[near] * -1 + 1) ** 0.5
        lid *= corner_fade
        lid_z = fall * corner_fade * 1.2 * MM
        blink = np.zeros_like(v)
        blink[:, 1] = 0.97 * lid
        blink[:, 2] = lid_z
        lower_lift = G.gaussian(self.geo(lo[1:-1]), 3 * MM) * ~upper_skin
        blink[:, 1] += lower_lift * 0.8 * MM
        squint = np.zeros_like(v)
        squint[:, 1] = 0.25 * lid + lower_lift * 2 * MM
        wide = np.zeros_like(v)
        wide[:, 1] = fall * corner_fade * 2.2 * MM
        return {**self.pair("eyeBlink", blink), **self.pair("eyeSquint", squint),
                **self.pair("eyeWide", wide)}


def identity_basis(v: np.ndarray, faces: np.ndarray, mirror: np.ndarray, an: Anatomy,
                   max_degree: int = 3) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Identity variation for synthetic speakers: named proportion modes plus smooth
    low-frequency modes of the mesh graph (which also give mild asymmetry).

    Returns:
        names (J,), basis (J, V, 3) unit-coefficient displacements (metres), std (J,): the
        coefficient standard deviation giving plausible adult variation (about ±5 % in face
        proportions at 1 σ).
    """
    author = RigAuthor(v, faces, mirror, an)
    jaw_w = author.jaw_weight()
    mouth_w = author.mouth_weight(12 * MM)
    nose_w = G.gaussian(author.geo(an.nose), 6 * MM)
    eyes = np.concatenate([an.eye_ring["left"], an.eye_ring["right"]])
    eye_w = G.gaussian(author.geo(eyes), 6 * MM)
    brows = np.concatenate([an.brow["left"], an.brow["right"]])
    brow_w = G.gaussian(author.geo(brows), 8 * MM)
    chin_w = G.gaussian(author.geo([CHIN]), 22 * MM)
    lip_mid = np.array([0.0, author.mouth_y, 0.0])
    c = v - v.mean(0)
    modes: dict[str, tuple[np.ndarray, float]] = {
        "face_width": (c * np.array([1.0, 0, 0]), 0.05),
        "face_height": (c * np.array([0, 1.0, 0]), 0.05),
        "face_depth": (c * np.array([0, 0, 1.0]), 0.06),
        # the chin lengthens below the lips; the lips themselves stay closed at rest
        "lower_face_length": ((jaw_w * G.smoothstep(author.geo(an.lips) / (25 * MM)))[:, None]
                              * np.array([0, -1.0, 0.2]) * 0.01, 0.3),
        "jaw_width": ((jaw_w * v[:, 0])[:, None] * np.array([1.0, 0, 0]), 0.07),
        "nose_length": (nose_w[:, None] * np.array([0, -0.3, 1.0]) * 0.01, 0.06),
        "nose_width": ((nose_w * v[:, 0])[:, None] * np.array([1.0, 0, 0]), 0.07),
        "lip_thickness": ((author.lip_weight("upper") + author.lip_weight("lower"))[:, None]
                          * author.hinge_ramp(20 * MM)[1][:, None]
                          * (v - lip_mid) * np.array([0, 1.0, 0.3]), 0.1),
        "mouth_width": ((mouth_w * v[:, 0])[:, None] * np.array([1.0, 0, 0]), 0.07),
        "eye_spacing": ((eye_w * np.tanh(v[:, 0] / (15 * MM)))[:, None]
                        * np.array([0.01, 0, 0]), 0.15),
        "brow_height": (brow_w[:, None] * np.array([0, 1.0, 0]) * 0.01, 0.3),
        "chin_prominence": (chin_w[:, None] * np.array([0, -0.2, 1.0]) * 0.01, 0.4),
    }
    names = list(modes)
    basis = [m for m, _ in modes.values()]
    std = [s for _, s in modes.values()]
    # Smooth fields of position (Legendre products up to degree 3 over the face's extent):
    # unlike graph-Laplacian modes they cannot crush the tiny triangles at the mouth corners,
    # because tightly packed vertices always move together.
    lo, hi = v.min(0), v.max(0)
    xn = 2 * (v - lo) / (hi - lo) - 1
    leg = [np.ones(len(v)), xn[:, 0], 0.5 * (3 * xn[:, 0] ** 2 - 1),
           0.5 * (5 * xn[:, 0] ** 3 - 3 * xn[:, 0])]
    legy = [np.ones(len(v)), xn[:, 1], 0.5 * (3 * xn[:, 1] ** 2 - 1),
            0.5 * (5 * xn[:, 1] ** 3 - 3 * xn[:, 1])]
    for i in range(4):
        for j in range(4 - i):
            if i + j < 2 or i + j > max_degree:
                continue  # constant and linear fields are pose/scale, handled above
            f = leg[i] * legy[j]
            for ax, axis in enumerate("xyz"):
                d = np.zeros_like(v)
                d[:, ax] = f * 0.01
                names.append(f"poly{i}{j}_{axis}")
                basis.append(d)
                std.append(0.12 if i + j == 2 else 0.08)
    return names, np.stack(basis), np.asarray(std)


def neutralise(v: np.ndarray, faces: np.ndarray, mirror: np.ndarray, an: Anatomy) -> np.ndarray:
    """Remove the photograph's expression: close the open, smiling mouth.

    The photographed face smiles with parted lips. The rig authored on it is used to undo
    that: the jaw rotation that closes the inner-lip gap at the centre, then the symmetric
    smile that brings the mouth corners level with the lip line, then a local pull that closes
    what remains of the gap along the whole inner contour (the lips meet).
    """
    for _ in range(2):
        author = RigAuthor(v, faces, mirror, an)
        shapes = author.shapes()
        gap0 = v[UPPER_LIP_CENTRE_INNER, 1] - v[LOWER_LIP_CENTRE_INNER, 1]
        jaw_gap = -(shapes["jawOpen"][LOWER_LIP_CENTRE_INNER, 1]
                    - shapes["jawOpen"][UPPER_LIP_CENTRE_INNER, 1])
        v = v - np.clip(gap0 / jaw_gap, 0, 1.5) * shapes["jawOpen"]
        smile = shapes["mouthSmileLeft"] + shapes["mouthSmileRight"]
        lift = v[author.corner_l, 1] - author.mouth_y
        v = v - np.clip(lift / smile[author.corner_l, 1], 0, 1) * smile
    author = RigAuthor(v, faces, mirror, an)
    # Close the rest: each inner-lip vertex to the mid-line (0.3 mm apart), smoothly carried
    # onto the rest of its lip.
    iu, il = an.inner_lip_upper, an.inner_lip_lower
    mid_u = 0.5 * (v[iu, 1] + G.interp_curve_y(il, v, v[iu, 0]))
    mid_l = 0.5 * (v[il, 1] + G.interp_curve_y(iu, v, v[il, 0]))
    dy = np.zeros(len(v))
    fixed = np.zeros(len(v), bool)
    dy[iu] = mid_u + 0.15 * MM - v[iu, 1]
    dy[il] = mid_l - 0.15 * MM - v[il, 1]
    ends = [iu[0], iu[-1]]
    dy[ends] = 0.0
    fixed[iu] = fixed[il] = True
    outer = np.concatenate([an.outer_lip_upper, an.outer_lip_lower])
    far = author.geo(np.concatenate([iu, il])) > 14 * MM
    fixed[far] = True
    dy[far] = 0.0
    fixed[np.setdiff1d(outer, np.concatenate([iu, il]))] = False
    dy = G.smooth_field(author.graph, dy, fixed, 60)
    v = v.copy()
    v[:, 1] += dy
    v[:, 0] = 0.5 * (v[:, 0] - v[mirror, 0])
    v[:, 1:] = 0.5 * (v[:, 1:] + v[mirror, 1:])
    return v
