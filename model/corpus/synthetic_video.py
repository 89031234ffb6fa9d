"""Synthetic talking-face videos of the face model with known ground truth.

A textured face-model speaker (an identity drawn from the model's identity basis) says a TTS
sentence: rig curves from :func:`~stylespeaker.model.corpus.articulation.articulate` on the
TTS phoneme timings (jaw, lips, bilabial closures, blinks, brow raises), a smooth head motion
(yaw turns to ±``max_yaw_deg``, pitch, roll, translation and a scale change), one random light
per clip (:func:`talking_light`: a key light never from below). Rendered with :mod:`.render`
(orthographic camera = the front end's weak-perspective model) into an H.264 mp4 with the TTS
audio. Used by the closed-loop benchmark
(``benchmarks/bench_closed_loop.py``; the scoring against the truth is
:mod:`stylespeaker.reconstruction.closed_loop`, fed by :meth:`SyntheticClip.truth`) and
reusable by demos and corpora.

The face model is an open mask with holes at the eyes and the mouth. So that a face detector
sees a face, the holes are capped (:func:`hole_caps`): each eye by a fan to a point 2 mm
behind the eye opening's centre, textured from the same photo (its uv = the mean of the
eyelid-loop uvs: the photo's own eye shows through); the mouth by a fan to a point 10 mm
behind, textured (default) with the mouth interior :func:`paint_lips` paints inside the inner
lip contour (upper teeth fading into dark red), or in one dark red colour from a stripe
appended to the texture. :func:`paint_lips` also tints the lips and darkens their junction,
so that the lip contour shows (the photo's own is weak). The
caps follow the eyelids and lips in every frame (they are built from the posed mesh's own
loop vertices), so blinks and mouth opening stay visible. Outside the face: a flat
background colour.

Ground truth convention (the same as :mod:`.fitting` / ``MeshSequence.pose``): canonical
metres → image pixels, ``q = P[:3, :3] p + P[:3, 3]`` with ``P[:3, :3] = k · D · σ_t · R_t``,
``D = diag(1, −1, −1)`` (canonical → image axes), ``k`` the camera's pixels per metre,
``σ_t`` the head's scale factor and ``R_t`` the head rotation in the canonical frame.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ...reconstruction.closed_loop import Truth, project
from ...reconstruction.face_geometry import boundary_loops
from ...reconstruction.face_model import FaceModel, astronaut_texture, load_face_model
from ...reconstruction.render import Light, OrthographicCamera, random_light, render_sequence

__all__ = [
    "HeadMotion", "HoleCaps", "SyntheticClip", "head_motion", "hole_caps", "paint_lips",
    "render_clip", "render_motion", "project_truth",
    "true_landmarks", "rotation_xyz", "speech_curves", "talking_light",
]

#: RGB (0..1) of the mouth interior cap.
MOUTH_INTERIOR: tuple[float, float, float] = (0.22, 0.07, 0.07)
_STRIPE = 16  # rows of the texture stripe holding the mouth-interior colour
#: RGB multiplier of :func:`paint_lips` (redder and darker than the skin).
LIP_TINT: tuple[float, float, float] = (0.80, 0.50, 0.52)
CANONICAL_TO_IMAGE = np.diag([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------------------------
# head motion
# --------------------------------------------------------------------------------------------
def rotation_xyz(pitch: np.ndarray, yaw: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(T, 3, 3) head rotations ``R = R_z(roll) · R_x(pitch) · R_y(yaw)`` (radians).

    Canonical frame (x right, y up, z toward the viewer): positive yaw turns the face toward
    +x (the viewer's right), positive pitch tips the chin toward the viewer, positive roll
    turns the face counter-clockwise as seen by the viewer (right-handed rotations).
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    T = len(yaw)
    o, z = np.ones(T), np.zeros(T)
    Ry = np.stack([np.stack([cy, z, sy], -1), np.stack([z, o, z], -1),
                   np.stack([-sy, z, cy], -1)], -2)
    Rx = np.stack([np.stack([o, z, z], -1), np.stack([z, cp, -sp], -1),
                   np.stack([z, sp, cp], -1)], -2)
    Rz = np.stack([np.stack([cr, -sr, z], -1), np.stack([sr, cr, z], -1),
                   np.stack([z, z, o], -1)], -2)
    return Rz @ Rx @ Ry


@dataclass(frozen=True)
class HeadMotion:
    """Per-frame rigid head motion plus a scale factor, in the canonical frame.

    Attributes:
        rotation: (T, 3, 3) float64 head rotation R_t (about the head-frame origin, between
            the eyes).
        translation: (T, 3) float64 metres.
        scale: (T,) float64 head scale factor σ_t (1 = the camera's nominal size; models the
            head moving toward / away from a weak-perspective camera).
        yaw_deg, pitch_deg, roll_deg: (T,) the Euler angles used.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    yaw_deg: np.ndarray
    pitch_deg: np.ndarray
    roll_deg: np.ndarray

    def render_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(σ_t R_t, t_t)`` for :func:`~.render.apply_poses` (the scale folded into R)."""
        return self.scale[:, None, None] * self.rotation, self.translation


def _slow(rng: np.random.Generator, t: np.ndarray, period_s: tuple[float, float]) -> np.ndarray:
    """A smooth curve in [-1, 1]: two sinusoids with random periods and phases."""
    out = np.zeros_like(t)
    for w in (0.7, 0.3):
        p = rng.uniform(*period_s)
        out += w * np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi))
    return out


def head_motion(num_frames: int, fps: float, rng: np.random.Generator | int | None = None, *,
                max_yaw_deg: float = 30.0, max_pitch_deg: float = 10.0,
                max_roll_deg: float = 6.0, translation_m: float = 0.01,
                scale_change: float = 0.05) -> HeadMotion:
    """A smooth head motion that turns to both ±``max_yaw_deg`` within the clip.

    Yaw follows ``max_yaw · sin(2π t / P + φ)`` with the period P ≤ the clip length, so the
    turn reaches both extremes (up to the phase); pitch and roll are slow random sinusoids
    bounded by their maxima; the translation moves up to ``translation_m`` per axis (x, y;
    z is invisible to an orthographic camera) and the scale drifts by up to ±``scale_change``.
    """
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    t = np.arange(num_frames) / fps
    dur = max(num_frames / fps, 1e-6)
    period = g.uniform(0.6, 1.0) * dur
    yaw = max_yaw_deg * np.sin(2 * np.pi * t / period + g.uniform(0, 2 * np.pi))
    pitch = max_pitch_deg * _slow(g, t, (1.5, 4.0))
    roll = max_roll_deg * _slow(g, t, (2.0, 5.0))
    trans = np.zeros((num_frames, 3))
    trans[:, 0] = translation_m * _slow(g, t, (2.0, 5.0))
    trans[:, 1] = translation_m * _slow(g, t, (2.0, 5.0))
    scale = 1.0 + scale_change * _slow(g, t, (3.0, 6.0))
    R = rotation_xyz(np.radians(pitch), np.radians(yaw), np.radians(roll))
    return HeadMotion(R, trans, scale, yaw, pitch, roll)


# --------------------------------------------------------------------------------------------
# expression curves
# --------------------------------------------------------------------------------------------
def speech_curves(rng: np.random.Generator, duration_s: float, fps: float,
                  fm: FaceModel, *, text: str | None = None, seed: int = 0,
                  ) -> tuple[np.ndarray, np.ndarray, Any, Any, str]:
    """Rig curves of a random speaker saying a TTS sentence.

    Returns:
        coefficients (T, K) float32, identity (J,) float64 (the style's identity, drawn like
        :meth:`FaceModel.sample_identity`: N(0, std²) clipped at 2.5 σ), the style, the
        utterance (audio + phonemes; ``None`` phonemes → silence) and the text spoken.
    """
    from .articulation import articulate, frame_count
    from .styles import sample_condition, sample_style
    from .text import sentences
    from .tts import VoiceParams, synthesize

    style = sample_style(rng, fm.arrays.identity_std)
    condition = sample_condition(rng)
    if text is None:
        text = " ".join(sentences(3, seed=seed, min_words=8, max_words=14))
    rate = int(rng.integers(150, 200))
    utt = synthesize(text, VoiceParams(rate_wpm=rate))
    phones = [p for p in utt.phonemes if p.start_s < duration_s]
    coeffs = articulate(phones, style, condition, fps=fps, duration_s=duration_s, rng=rng,
                        face_model_shape_names=fm.shape_names, face_model=fm)
    T = frame_count(duration_s, fps)
    return coeffs[:T], np.asarray(style.identity, np.float64), style, utt, text


# --------------------------------------------------------------------------------------------
# appearance: light and lips
# --------------------------------------------------------------------------------------------
def talking_light(rng: np.random.Generator | int | None = None, *,
                  azimuth_deg: float = 60.0, elevation_deg: tuple[float, float] = (-10.0, 45.0),
                  ) -> Light:
    """A random key light as in talking-head videos: never from below.

    Azimuth uniform in ±``azimuth_deg`` (0 = from the camera, + = from the viewer's right),
    elevation uniform in ``elevation_deg`` (+ = from above), colour temperature ±0.15, ambient
    0.18–0.42, diffuse 0.55–0.90, specular 0–0.27 and shininess ×e^±0.7 around the
    :class:`~.render.Light` defaults (the spread of :func:`~.render.random_light`).
    """
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    base = Light()
    az = np.radians(g.uniform(-azimuth_deg, azimuth_deg))
    el = np.radians(g.uniform(*elevation_deg))
    direction = (float(np.cos(el) * np.sin(az)), float(np.sin(el)),
                 float(np.cos(el) * np.cos(az)))
    warm = float(g.uniform(-0.15, 0.15))
    return Light(direction=direction, color=(min(1.0, 1.0 + warm), 1.0, min(1.0, 1.0 - warm)),
                 ambient=float(base.ambient + g.uniform(-0.12, 0.12)),
                 diffuse=float(base.diffuse + g.uniform(-0.2, 0.15)),
                 specular=float(max(0.0, base.specular + g.uniform(-0.12, 0.15))),
                 shininess=float(base.shininess * np.exp(g.uniform(-0.7, 0.7))))


def _uv_pixels(fm: FaceModel, shape: tuple[int, ...]) -> np.ndarray:
    """(V, 2) texel coordinates (x right, y down) of the model's uv in a texture of ``shape``."""
    H, W = shape[:2]
    uv = fm.arrays.uv.astype(np.float64)
    return np.c_[uv[:, 0] * W, (1.0 - uv[:, 1]) * H]


def _soft_mask(shape: tuple[int, ...], polys: list[np.ndarray], feather_px: float) -> np.ndarray:
    """(H, W) float mask in [0, 1]: the filled polygons (texel coordinates), blurred."""
    import cv2

    m = np.zeros(shape[:2], np.uint8)
    for poly in polys:
        cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    out = m.astype(np.float32) / 255.0
    if feather_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), feather_px)
    return out


def paint_lips(fm: FaceModel, texture: np.ndarray, *, tint: tuple[float, float, float] = LIP_TINT,
               feather_px: float = 2.5, junction: float = 0.45, junction_px: float = 2.5,
               mouth: str = "teeth", mouth_color: tuple[float, float, float] = MOUTH_INTERIOR,
               ) -> np.ndarray:
    """The texture with visible lips (a copy; uint8 (H, W, 3)).

    - the lip red: the texels of the model's lip triangles (all three vertices in
      ``regions["lips"]``, between the outer and the inner lip contour) multiplied by
      ``tint``, with a Gaussian edge of ``feather_px`` texels, so the lip contour shows;
    - the lip junction: texels within ~``junction_px`` of the inner lip contour darkened by
      ``junction`` (a closed mouth shows a dark line where the lips meet);
    - inside the inner contour (texels no face triangle uses; the mouth cap of
      :func:`hole_caps` with ``mouth="photo"`` shows them): ``mouth="teeth"`` keeps the
      photo's teeth in a band below the upper lip and fades to ``mouth_color`` toward the
      lower lip; ``"dark"`` fills ``mouth_color``; ``"photo"`` leaves the photo.
    """
    import cv2

    tex = np.asarray(texture)[..., :3].astype(np.float32) / 255.0
    px = _uv_pixels(fm, tex.shape)
    lips = set(int(i) for i in fm.regions["lips"])
    F = np.asarray(fm.arrays.faces, np.int64)
    lip_tris = [px[f] for f in F if all(int(v) in lips for v in f)]
    a = _soft_mask(tex.shape, lip_tris, feather_px)[..., None]
    tex = tex * (1.0 - a + a * np.asarray(tint, np.float32))
    loop = _mouth_loop(fm)
    inner = px[loop]
    hole = _soft_mask(tex.shape, [inner], 1.0)[..., None]
    photo = tex
    if junction > 0:  # on the lip side of the inner contour only
        line = np.zeros(tex.shape[:2], np.uint8)
        cv2.polylines(line, [np.round(inner * 16).astype(np.int32)], True, 255,
                      max(1, int(round(junction_px))), cv2.LINE_AA, shift=4)
        j = cv2.GaussianBlur(line.astype(np.float32) / 255.0, (0, 0), junction_px / 2.0)
        tex = tex * (1.0 - junction * (j.clip(0, 1)[..., None] * (1.0 - hole)))
    if mouth != "photo":
        tex = photo * hole + tex * (1.0 - hole)
        dark = np.asarray(mouth_color, np.float32)
        if mouth == "teeth":
            # vertical position inside the opening: 0 at the upper inner lip, 1 at the lower
            ys = np.arange(tex.shape[0], dtype=np.float32)[:, None]
            xs = np.arange(tex.shape[1], dtype=np.float32)[None, :]
            top = np.interp(xs, *_contour(inner, upper=True))
            bot = np.interp(xs, *_contour(inner, upper=False))
            f = ((ys - top) / np.maximum(bot - top, 1.0)).clip(0, 1)
            w = np.clip((f - 0.35) / 0.3, 0.0, 1.0)[..., None]  # teeth band in the top third
            fill = tex * 0.85 * (1.0 - w) + dark * w
        elif mouth == "dark":
            fill = np.broadcast_to(dark, tex.shape)
        else:
            raise ValueError(f"mouth must be 'teeth', 'dark' or 'photo', got {mouth!r}")
        tex = tex * (1.0 - hole) + fill * hole
    return np.round(tex.clip(0, 1) * 255.0).astype(np.uint8)


def _contour(loop_px: np.ndarray, *, upper: bool) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of the upper (smaller y) or lower half of a closed loop, sorted by x."""
    i0, i1 = int(np.argmin(loop_px[:, 0])), int(np.argmax(loop_px[:, 0]))
    n = len(loop_px)
    a = [(i0 + k) % n for k in range((i1 - i0) % n + 1)]
    b = [(i1 + k) % n for k in range((i0 - i1) % n + 1)]
    ya, yb = loop_px[a, 1].mean(), loop_px[b, 1].mean()
    half = a if (ya < yb) == upper else b
    pts = loop_px[half]
    pts = pts[np.argsort(pts[:, 0])]
    return pts[:, 0], pts[:, 1]


def _mouth_loop(fm: FaceModel) -> list[int]:
    """The boundary loop of the mouth opening (contains vertex 13)."""
    loops = [lp for lp in boundary_loops(fm.arrays.faces) if 13 in lp]
    if len(loops) != 1:
        raise ValueError("face model: no mouth opening containing vertex 13")
    return loops[0]


# --------------------------------------------------------------------------------------------
# hole caps
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HoleCaps:
    """Extra geometry that closes the eye and mouth openings (see the module docstring).

    Attributes:
        loops: vertex loops of the holes (mouth first, then the eyes).
        depth_m: how far behind each opening its cap's centre sits (metres).
        faces: (F, 3) int64 triangles of the mesh *with* caps: the model's triangles, then
            the caps' (cap vertices are appended after the V model vertices: per loop, a copy
            of the loop vertices followed by its centre).
        uv: (V + extra, 2) texture coordinates into :attr:`texture`.
        texture: (H + stripe, W, 3) uint8: the face texture with a mouth-interior stripe.
        outline: the face outline loop the skirt hangs from (empty: no skirt).
        skirt: (rings, len(outline), 3) offsets (head frame, metres) of the skirt rings'
            vertices from their outline vertex; their vertices follow the caps'.
    """

    loops: tuple[tuple[int, ...], ...]
    depth_m: tuple[float, ...]
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    outline: tuple[int, ...] = ()
    skirt: np.ndarray | None = None

    def extend(self, vertices: np.ndarray) -> np.ndarray:
        """(T, V, 3) canonical vertices → (T, V + extra, 3) with the cap vertices.

        Each cap's centre is the loop's mean pushed back by its depth along −z of the head
        frame (before the pose, so it stays behind the opening when the head turns).
        """
        parts = [vertices]
        for loop, d in zip(self.loops, self.depth_m, strict=True):
            ring = vertices[:, list(loop)]
            centre = ring.mean(1, keepdims=True).copy()
            centre[..., 2] -= d
            parts += [ring, centre]
        if self.skirt is not None and self.outline:
            edge = vertices[:, list(self.outline)]
            parts += [edge + off for off in self.skirt]
        return np.concatenate(parts, 1)


def hole_caps(fm: FaceModel, texture: np.ndarray | None = None, *, eye_depth_m: float = 0.002,
              mouth_depth_m: float = 0.010,
              mouth_color: tuple[float, float, float] = MOUTH_INTERIOR,
              skirt_m: tuple[float, ...] = (0.02, 0.045),
              skirt_back_m: tuple[float, ...] = (0.012, 0.035),
              mouth: str = "color") -> HoleCaps:
    """Caps for the eye and mouth holes of ``fm`` (found as boundary loops: the longest loop
    is the face outline; the one containing vertex 13 is the mouth), and a *skirt* around the
    outline.

    The skirt: rings of vertices ``skirt_m`` further out from the outline (radially in the
    x-y plane, from the outline's centre) and ``skirt_back_m`` further back in z, textured
    with the photo beyond the face (uv = the outline's uv plus the offset through the
    least-squares affine map template x, y → uv), so the face does not end at a hard edge on
    the background: the photo's hair, ears and neck surround it as on a real head. Empty
    ``skirt_m`` = no skirt.

    ``mouth="color"``: the mouth cap is one flat ``mouth_color``; ``"photo"``: like the eyes,
    it shows the texture inside the inner lip contour (see :func:`paint_lips` for a painted
    mouth interior there).
    """
    if mouth not in ("color", "photo"):
        raise ValueError(f"mouth must be 'color' or 'photo', got {mouth!r}")
    tex = astronaut_texture() if texture is None else np.asarray(texture)
    atlas, uv, dark = _atlas(fm, tex, mouth_color)
    loops = boundary_loops(fm.arrays.faces)
    outline = max(loops, key=len)
    holes = [lp for lp in loops if lp is not outline]
    mouth_loop = [lp for lp in holes if 13 in lp]
    if len(mouth_loop) != 1:
        raise ValueError("face model: no mouth opening containing vertex 13")
    ordered = mouth_loop + [lp for lp in holes if 13 not in lp]
    faces = [np.asarray(fm.arrays.faces, np.int64)]
    uvs = [uv]
    depths = _cap_fans(ordered, uv, dark, mouth == "color", (mouth_depth_m, eye_depth_m),
                       faces, uvs)
    skirt = None
    if skirt_m:
        skirt = _skirt(fm, outline, uv, skirt_m, skirt_back_m, faces, uvs)
    return HoleCaps(tuple(tuple(lp) for lp in ordered), tuple(depths), np.concatenate(faces),
                    np.concatenate(uvs).astype(np.float32), atlas,
                    tuple(outline) if skirt is not None else (), skirt)


def _atlas(fm: FaceModel, tex: np.ndarray, mouth_color: tuple[float, float, float]
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The texture with a ``mouth_color`` stripe appended below: (atlas (H + stripe, W, 3)
    uint8, the model's uv (V, 2) float64 remapped into it, the stripe's uv (2,))."""
    H = tex.shape[0]
    stripe = np.empty((_STRIPE, tex.shape[1], 3), np.uint8)
    stripe[:] = np.round(np.asarray(mouth_color) * 255).astype(np.uint8)
    atlas = np.concatenate([tex[..., :3], stripe], 0)
    Ht = atlas.shape[0]
    uv0 = fm.arrays.uv.astype(np.float64)
    uv = uv0.copy()
    uv[:, 1] = 1.0 - (1.0 - uv0[:, 1]) * H / Ht  # the photo keeps its rows at the top
    return atlas, uv, np.array([0.5, 1.0 - (H + _STRIPE / 2) / Ht])


def _cap_fans(ordered: list[list[int]], uv: np.ndarray, dark: np.ndarray, flat_mouth: bool,
              depth_m: tuple[float, float], faces: list[np.ndarray],
              uvs: list[np.ndarray]) -> list[float]:
    """Append one triangle fan per hole (mouth first) to ``faces`` / ``uvs``; returns each
    cap's depth. Cap vertices: a copy of the loop, then its centre, after those so far.

    ``depth_m``: (mouth, eyes). ``flat_mouth``: the mouth cap takes the stripe's colour
    (``dark`` uv), else the photo inside the lips.
    """
    depths: list[float] = []
    n = sum(len(u) for u in uvs)
    for i, loop in enumerate(ordered):
        L = len(loop)
        ring = np.arange(n, n + L)
        centre = n + L
        faces.append(np.stack([ring, np.roll(ring, -1), np.full(L, centre)], 1))
        if i == 0 and flat_mouth:
            uvs.append(np.tile(dark, (L + 1, 1)))
            depths.append(depth_m[0])
        elif i == 0:  # centre: midway between the inner lips' middle vertices 13 and 14
            ring_uv = uv[loop]
            mid = uv[[13, 14]].mean(0, keepdims=True) if 14 in loop else ring_uv.mean(0)[None]
            uvs.append(np.concatenate([ring_uv, mid], 0))
            depths.append(depth_m[0])
        else:
            ring_uv = uv[loop]
            uvs.append(np.concatenate([ring_uv, ring_uv.mean(0, keepdims=True)], 0))
            depths.append(depth_m[1])
        n += L + 1
    return depths


def _skirt(fm: FaceModel, outline: list[int], uv: np.ndarray, skirt_m: tuple[float, ...],
           skirt_back_m: tuple[float, ...], faces: list[np.ndarray],
           uvs: list[np.ndarray]) -> np.ndarray:
    """Append the skirt rings' quads (as triangle pairs) and uvs to ``faces`` / ``uvs``;
    returns their offsets (rings, len(outline), 3) metres (see :func:`hole_caps`)."""
    n = sum(len(u) for u in uvs)
    tm = fm.arrays.template.astype(np.float64)
    X = np.c_[tm[:, :2], np.ones(len(tm))]
    affine = np.linalg.lstsq(X, uv, rcond=None)[0][:2]  # (2, 2): metres → uv
    edge = tm[outline]
    radial = edge[:, :2] - edge[:, :2].mean(0)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True).clip(1e-9)
    offs = []
    prev = np.asarray(outline)
    for w, back in zip(skirt_m, skirt_back_m, strict=True):
        off = np.zeros((len(outline), 3))
        off[:, :2] = w * radial
        off[:, 2] = -back
        offs.append(off)
        ring = np.arange(n, n + len(outline))
        a, b = prev, np.roll(prev, -1)
        c, d = ring, np.roll(ring, -1)
        faces.append(np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]))
        uvs.append(np.clip(uv[outline] + off[:, :2] @ affine, 0.0, 1.0))
        prev = ring
        n += len(outline)
    return np.stack(offs)


# --------------------------------------------------------------------------------------------
# the clip
# --------------------------------------------------------------------------------------------
@dataclass
class SyntheticClip:
    """A rendered clip and its ground truth (numpy; canonical metres unless stated).

    Attributes:
        video: the mp4 written.
        fps, size: frame rate and (width, height) px.
        vertices: (T, V, 3) float32 true face (template + rig), head pose removed.
        template: (V, 3) float32 the speaker's neutral face (model template + identity).
        coefficients: (T, K) float32 true rig weights.
        identity: (J,) identity coefficients.
        motion: the :class:`HeadMotion`.
        pose: (T, 4, 4) float64 canonical metres → image pixels (see the module docstring),
            the convention of ``MeshSequence.pose`` from the front end.
        px_per_m: the camera's pixels per metre k (at head scale 1).
        light: the clip's light; background: its RGB.
        text: what was said; audio: (samples, sample_rate).
        meta: seed and settings.
    """

    video: Path
    fps: float
    size: tuple[int, int]
    vertices: np.ndarray
    template: np.ndarray
    coefficients: np.ndarray
    identity: np.ndarray
    motion: HeadMotion
    pose: np.ndarray
    px_per_m: float
    light: Light
    background: tuple[float, float, float]
    text: str
    audio: tuple[np.ndarray, int]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    def truth(self) -> Truth:
        """The arrays :func:`~stylespeaker.reconstruction.closed_loop.compare_reconstruction`
        scores a reconstruction of this clip against."""
        return Truth(vertices=self.vertices, template=self.template, pose=self.pose,
                     scale=self.motion.scale, px_per_m=self.px_per_m)


def _image_pose(motion: HeadMotion, camera: OrthographicCamera,
                size: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Canonical metres → pixels for the orthographic camera (x = W/2 + (p_x − c_x) k,
    y = H/2 − (p_y − c_y) k, depth −(p_z − c_z) k): returns (T, 4, 4) and k."""
    W, H = size
    k = (H / 2.0) / camera.half_height
    c = np.asarray(camera.center, np.float64)
    T = motion.rotation.shape[0]
    P = np.tile(np.eye(4), (T, 1, 1))
    P[:, :3, :3] = k * CANONICAL_TO_IMAGE @ (motion.scale[:, None, None] * motion.rotation)
    P[:, :3, 3] = k * (motion.translation - c) @ CANONICAL_TO_IMAGE.T + [W / 2.0, H / 2.0, 0.0]
    return P, k


def _render_scene(out_path: str | os.PathLike[str], verts: np.ndarray,
                  rng: np.random.Generator, *, fps: float, size: tuple[int, int],
                  max_yaw_deg: float, max_pitch_deg: float, max_roll_deg: float,
                  translation_m: float, scale_change: float, light: str | Light,
                  light_spread: float, face_height: float, fm: FaceModel, force: bool,
                  supersample: int, lips: dict[str, Any] | None, mouth: str,
                  audio: tuple[np.ndarray, int] | None
                  ) -> tuple[Path, HeadMotion, Light, tuple[float, float, float], np.ndarray,
                             float]:
    """Render face-model vertices (T, V, 3) canonical metres with a head motion, a light and a
    background drawn from ``rng`` (in that order); returns (video, motion, light, background,
    pose (T, 4, 4) canonical metres → pixels, k px/m)."""
    T = verts.shape[0]
    motion = head_motion(T, fps, rng, max_yaw_deg=max_yaw_deg, max_pitch_deg=max_pitch_deg,
                         max_roll_deg=max_roll_deg, translation_m=translation_m,
                         scale_change=scale_change)
    if isinstance(light, Light):
        light_used = light
    elif light == "talking":
        light_used = talking_light(rng)
    elif light == "random":
        light_used = random_light(rng, spread=light_spread)
    else:
        raise ValueError(f"light must be 'talking', 'random' or a Light, got {light!r}")
    grey = float(rng.uniform(0.25, 0.55))
    tint = rng.uniform(-0.05, 0.05, 3)
    background = (float(np.clip(grey + tint[0], 0, 1)), float(np.clip(grey + tint[1], 0, 1)),
                  float(np.clip(grey + tint[2], 0, 1)))
    lip_opts = dict(lips or {})
    texture = astronaut_texture()
    if not lip_opts.pop("off", False):
        texture = paint_lips(fm, texture, **lip_opts)
    caps = hole_caps(fm, texture, mouth=mouth)
    tm = fm.arrays.template
    y_lo, y_hi = float(tm[:, 1].min()), float(tm[:, 1].max())
    camera = OrthographicCamera(center=(0.0, (y_lo + y_hi) / 2.0, 0.0),
                                half_height=(y_hi - y_lo) / face_height / 2.0)
    video = render_sequence(caps.extend(verts), caps.faces, fps, out_path, audio=audio,
                            uv=caps.uv, texture=caps.texture, camera=camera, light=light_used,
                            poses=motion.render_poses(), size=size, force=force,
                            background=background, supersample=supersample)
    pose, k = _image_pose(motion, camera, size)
    return Path(video), motion, light_used, background, pose, k


def render_motion(out_path: str | os.PathLike[str], vertices: np.ndarray, seed: int, *,
                  fps: float = 30.0, size: tuple[int, int] = (360, 288),
                  max_yaw_deg: float = 30.0, fm: FaceModel | None = None,
                  force: bool = False, audio: tuple[np.ndarray, int] | None = None,
                  **scene: Any) -> tuple[Path, np.ndarray]:
    """Render a given face-model motion as a talking-face video (the scene of
    :func:`render_clip`: head motion, talking-head light, painted lips, capped holes).

    Args:
        vertices: (T, V, 3) canonical metres (a speaker's template + expression), at ``fps``.
        seed: draws the head motion, the light and the background.
        scene: other keyword arguments of :func:`render_clip`'s scene (``max_pitch_deg``,
            ``max_roll_deg``, ``translation_m``, ``scale_change``, ``light``,
            ``light_spread``, ``face_height``, ``supersample``, ``lips``, ``mouth``).

    Returns:
        the video path and the true pose (T, 4, 4) canonical metres → image pixels.
    """
    fm = fm if fm is not None else load_face_model()
    opts: dict[str, Any] = {"max_pitch_deg": 10.0, "max_roll_deg": 6.0, "translation_m": 0.01,
                            "scale_change": 0.05, "light": "talking", "light_spread": 1.0,
                            "face_height": 0.55, "supersample": 2, "lips": None,
                            "mouth": "photo"}
    unknown = set(scene) - set(opts)
    if unknown:
        raise TypeError(f"unknown scene options: {sorted(unknown)}")
    opts.update(scene)
    video, _, _, _, pose, _ = _render_scene(
        out_path, np.asarray(vertices, np.float32), np.random.default_rng(seed), fps=fps,
        size=size, max_yaw_deg=max_yaw_deg, fm=fm, force=force, audio=audio, **opts)
    return video, pose


def render_clip(out_path: str | os.PathLike[str], seed: int, *, duration_s: float = 5.0,
                fps: float = 30.0, size: tuple[int, int] = (360, 288),
                max_yaw_deg: float = 30.0, max_pitch_deg: float = 10.0,
                max_roll_deg: float = 6.0, translation_m: float = 0.01,
                scale_change: float = 0.05, light_spread: float = 1.0,
                face_height: float = 0.55, text: str | None = None,
                fm: FaceModel | None = None, force: bool = False,
                supersample: int = 2, light: str | Light = "talking",
                lips: dict[str, Any] | None = None, mouth: str = "photo") -> SyntheticClip:
    """Render one seeded synthetic talking-face clip and return its ground truth.

    Args:
        out_path: the .mp4 to write (with the TTS audio).
        seed: everything random (identity, style, sentence, head motion, light) follows it.
        duration_s, fps, size: clip length, frame rate, (width, height).
        max_yaw_deg, max_pitch_deg, max_roll_deg, translation_m, scale_change: head motion
            (see :func:`head_motion`).
        light: ``"talking"``: :func:`talking_light` (key light from ±60° azimuth and
            −10…+45° elevation); ``"random"``: :func:`~.render.random_light` with
            ``light_spread`` (any direction up to 60° off-axis, including from below); or a
            :class:`~.render.Light`.
        light_spread: :func:`~.render.random_light` spread (0 = the default light), with
            ``light="random"``.
        lips: keyword arguments of :func:`paint_lips` (``None``: its defaults), or
            ``{"off": True}`` for the photo's own lips.
        mouth: :func:`hole_caps` mouth cap (``"photo"``: the painted mouth interior).
        face_height: the neutral face's height as a fraction of the image height.
        text: the sentence (default: three random sentences from ``corpus.text``).
        fm: the face model (default: :func:`load_face_model`, float32).
        supersample: anti-aliasing factor of the renderer.
    """
    fm = fm if fm is not None else load_face_model()
    rng = np.random.default_rng(seed)
    coeffs, identity, style, utt, spoken = speech_curves(rng, duration_s, fps, fm, text=text,
                                                         seed=seed)
    with torch.no_grad():
        ident = torch.as_tensor(identity, dtype=fm.template.dtype)
        template = fm.neutral(ident).cpu().numpy()
        verts = fm(torch.from_numpy(coeffs).to(fm.template.dtype), identity=ident).cpu().numpy()
    audio = utt.audio[: int(round(duration_s * utt.sample_rate))]
    if len(audio) < int(round(duration_s * utt.sample_rate)):
        audio = np.pad(audio, (0, int(round(duration_s * utt.sample_rate)) - len(audio)))
    video, motion, light_used, background, pose, k = _render_scene(
        out_path, verts, rng, fps=fps, size=size, max_yaw_deg=max_yaw_deg,
        max_pitch_deg=max_pitch_deg, max_roll_deg=max_roll_deg, translation_m=translation_m,
        scale_change=scale_change, light=light, light_spread=light_spread,
        face_height=face_height, fm=fm, force=force, supersample=supersample, lips=lips,
        mouth=mouth, audio=(audio.astype(np.float32), utt.sample_rate))
    meta = {"seed": seed, "duration_s": duration_s, "max_yaw_deg": max_yaw_deg,
            "max_pitch_deg": max_pitch_deg, "max_roll_deg": max_roll_deg,
            "translation_m": translation_m, "scale_change": scale_change,
            "light": light if isinstance(light, str) else "given",
            "light_spread": light_spread, "face_height": face_height,
            "lips": lips, "mouth": mouth,
            "style": replace(style, identity=[]).to_dict()}
    return SyntheticClip(video=Path(video), fps=fps, size=tuple(size), vertices=verts,
                         template=template, coefficients=coeffs, identity=identity,
                         motion=motion, pose=pose, px_per_m=k, light=light_used,
                         background=background, text=spoken,
                         audio=(audio.astype(np.float32), utt.sample_rate), meta=meta)



def project_truth(clip: SyntheticClip, n: int | None = None) -> np.ndarray:
    """(T, V, 3) float64: the true mesh of the first ``n`` frames through the true pose
    (x, y image pixels, z camera depth in pixels)."""
    return project(clip.vertices[:n], clip.pose[:n])


def true_landmarks(clip: SyntheticClip, noise_px: float = 0.0,
                   rng: np.random.Generator | int | None = None) -> np.ndarray:
    """The landmarks a perfect landmarker would return on ``clip``: (T, 478, 3) float32.

    The true mesh (V vertices = face-mesh points 0…V−1) through the true pose: x, y image
    pixels, z = the camera depth in the same pixel scale (smaller = nearer, like MediaPipe's);
    the 10 iris points are each eye region's centre. ``noise_px``: Gaussian noise (σ, px)
    added to x, y. The front end fitted to these is the fit's own floor in the closed loop.
    """
    from ...reconstruction.face_model import build_face_model_arrays

    q = project_truth(clip)
    reg = build_face_model_arrays().regions
    eyes = [q[:, reg[k]].mean(1, keepdims=True) for k in ("eye_right", "eye_left")]
    out = np.concatenate([q] + [np.repeat(e, 5, 1) for e in eyes], 1)
    if noise_px > 0:
        g = np.random.default_rng(rng)
        out[..., :2] += g.normal(0.0, noise_px, out[..., :2].shape)
    return out.astype(np.float32)
