"""Headless software renderer for mesh sequences (pure torch: no GL, no display).

Meshes are in metres in the canonical head frame (x right, y up, z toward the viewer). The
camera always looks down -z with y up, so the image shows the face from the front; head turns
are rendered with per-frame rigid ``poses`` applied to the mesh before projection.

Pipeline per batch of frames (all vectorised, device- and dtype-agnostic):

1. project vertices to pixels (:class:`OrthographicCamera` or :class:`PerspectiveCamera`);
2. for every (triangle, pixel row) solve the exact span of pixel centres inside the triangle
   from its barycentric half-planes, and enumerate those pixels (scanline spans: no per-pixel
   inside test); depth and attributes are affine in screen space (``attr / z`` under
   perspective), so each span carries value and slope and a pixel costs one multiply-add;
3. z-buffer in ONE ``scatter_reduce_("amin")`` over an int64 key
   ``(quantised depth << k) | triangle id``: the depth test and the winning triangle come out of
   the same pass;
4. shade only the covered pixels: interpolated area-weighted vertex normals (two-sided,
   i.e. Phong shading per pixel),
   Lambert + Blinn-Phong (:class:`Light`), a constant colour, per-vertex colours or a bilinearly
   sampled texture.

:func:`render_frames` returns images; :func:`render_sequence` streams them into an H.264 mp4
(with optional audio) through :class:`~.video_writer.Mp4Writer`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.common.device import resolve_device
from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import check_output
from stylespeaker.common.progress import Counter

from .video_writer import AudioInput, Mp4Writer

ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]
RGB = tuple[float, float, float]

#: default albedo of untextured meshes (a neutral skin-like grey, RGB in [0, 1])
DEFAULT_COLOR: RGB = (0.78, 0.66, 0.60)
#: default background colour (RGB in [0, 1])
DEFAULT_BACKGROUND: RGB = (0.12, 0.12, 0.14)
_KEY_MAX = torch.iinfo(torch.int64).max


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Light:
    """One directional light plus ambient term, in the camera/head frame.

    Attributes:
        direction: vector from the surface TOWARD the light (x right, y up, z toward the
            viewer); normalised internally. The default is above-right of the camera.
        color: light colour, RGB in [0, 1] (multiplies diffuse and specular).
        ambient: ambient intensity (fraction of the albedo shown where unlit).
        diffuse: Lambert intensity.
        specular: Blinn-Phong highlight intensity (white-ish highlight of the light colour).
        shininess: Blinn-Phong exponent (higher = smaller highlight).
    """

    direction: tuple[float, float, float] = (0.35, 0.45, 1.0)
    color: RGB = (1.0, 1.0, 1.0)
    ambient: float = 0.30
    diffuse: float = 0.75
    specular: float = 0.12
    shininess: float = 24.0


def random_light(rng: np.random.Generator | int | None = None, *, spread: float = 1.0) -> Light:
    """A random plausible light, for renders with varied lighting (e.g. closed-loop tests).

    Args:
        rng: a numpy Generator or a seed.
        spread: 0 gives the default :class:`Light`; 1 varies direction over the front
            hemisphere (up to ~60 deg off-axis), colour temperature, ambient and specular.
    """
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    base = Light()
    theta = math.radians(60.0) * spread * math.sqrt(g.uniform())  # off-axis angle
    phi = g.uniform(0.0, 2.0 * math.pi)
    direction = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                 math.cos(theta))
    warm = g.uniform(-0.15, 0.15) * spread  # >0 warm, <0 cool
    color = (min(1.0, 1.0 + warm), 1.0, min(1.0, 1.0 - warm))
    return Light(direction=direction, color=color,
                 ambient=base.ambient + g.uniform(-0.12, 0.12) * spread,
                 diffuse=base.diffuse + g.uniform(-0.2, 0.15) * spread,
                 specular=max(0.0, base.specular + g.uniform(-0.1, 0.15) * spread),
                 shininess=base.shininess * float(np.exp(g.uniform(-0.7, 0.7) * spread)))


@dataclass(frozen=True)
class OrthographicCamera:
    """Orthographic (= weak-perspective) camera looking down -z.

    Attributes:
        center: world point (metres) shown at the image centre.
        half_height: metres from the image centre to its top edge (the horizontal extent
            follows the aspect ratio). Resolution-independent.
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_height: float = 0.12

    perspective = False

    def project(self, points: torch.Tensor, width: int, height: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Project camera-frame-aligned world points.

        Args:
            points: (..., N, 3) metres.
        Returns:
            xy: (..., N, 2) pixel coordinates (x right, y down, pixel centres at +0.5);
            zkey: (..., N) depth, smaller = nearer, affine in screen space;
            inv_z: None (no perspective correction needed).
        """
        c = points.new_tensor(self.center)
        s = (height / 2.0) / self.half_height  # pixels per metre
        x = width / 2.0 + (points[..., 0] - c[0]) * s
        y = height / 2.0 - (points[..., 1] - c[1]) * s
        return torch.stack([x, y], -1), -(points[..., 2] - c[2]), None


@dataclass(frozen=True)
class PerspectiveCamera:
    """Pinhole camera at ``center + (0, 0, distance)`` looking at ``center`` (down -z, y up).

    Attributes:
        center: look-at point (metres), shown at the image centre.
        distance: camera distance from ``center`` along +z (metres).
        fov_deg: vertical field of view (degrees).
        near: points nearer than this to the camera (metres) are not drawn; triangles with a
            vertex behind it are dropped whole (no clipping).
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    distance: float = 0.6
    fov_deg: float = 25.0
    near: float = 0.01

    perspective = True

    def project(self, points: torch.Tensor, width: int, height: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Like :meth:`OrthographicCamera.project`; ``inv_z`` is 1 / distance along the axis
        (used for perspective-correct interpolation), ``zkey = -inv_z`` (affine in screen)."""
        c = points.new_tensor(self.center)
        f = (height / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)  # focal length, px
        z = (c[2] + self.distance) - points[..., 2]  # distance in front of the camera
        inv_z = 1.0 / z.clamp_min(self.near)
        x = width / 2.0 + f * (points[..., 0] - c[0]) * inv_z
        y = height / 2.0 - f * (points[..., 1] - c[1]) * inv_z
        inv_z = torch.where(z >= self.near, inv_z, torch.zeros_like(inv_z))  # 0 marks "behind"
        return torch.stack([x, y], -1), -inv_z, inv_z

    def eye(self) -> tuple[float, float, float]:
        """Camera position (metres)."""
        return (self.center[0], self.center[1], self.center[2] + self.distance)


Camera = OrthographicCamera | PerspectiveCamera


# --------------------------------------------------------------------------------------------
# input normalisation
# --------------------------------------------------------------------------------------------
def _as_float_tensor(x: ArrayLike, name: str, device: torch.device | None = None,
                     dtype: torch.dtype | None = None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if not t.is_floating_point():
        t = t.to(torch.float32)
    if dtype is not None or device is not None:
        t = t.to(device=device if device is not None else t.device,
                 dtype=dtype if dtype is not None else t.dtype)
    return t


def _size_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    """``size`` (int or (width, height)) -> (height, width)."""
    if isinstance(size, int):
        w = h = size
    else:
        w, h = (int(s) for s in size)
    if w < 1 or h < 1:
        raise ValueError(f"image size must be positive, got {size}")
    return h, w


def _pose_parts(poses: Any, T: int, device: torch.device, dtype: torch.dtype
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Parse ``poses`` (see :func:`apply_poses`) into R (T or 1, 3, 3) and t (T or 1, 3)."""
    kw = {"device": device, "dtype": dtype}
    if isinstance(poses, (tuple, list)) and len(poses) == 2:
        R = _as_float_tensor(poses[0], "R", **kw)
        t = _as_float_tensor(poses[1], "t", **kw)
    else:
        M = _as_float_tensor(poses, "poses", **kw)
        if M.shape[-2:] not in ((4, 4), (3, 4)):
            raise ValueError(f"poses must be (T, 4, 4) or (T, 3, 4), got {tuple(M.shape)}")
        R, t = M[..., :3, :3], M[..., :3, 3]
    R = R.reshape(-1, 3, 3)
    t = t.reshape(-1, 3)
    if R.shape[0] not in (1, T) or t.shape[0] not in (1, T):
        raise ValueError(f"poses hold {R.shape[0]} frames, vertices {T}")
    return R, t


def apply_poses(vertices: torch.Tensor, poses: Any) -> torch.Tensor:
    """Apply per-frame rigid transforms ``v' = R v + t``.

    Args:
        vertices: (T, V, 3) metres.
        poses: (T or 1, 4, 4) / (4, 4) or (T, 3, 4) matrices, or a pair ``(R, t)`` with R
            (T, 3, 3) / (3, 3) and t (T, 3) / (3,) metres. Rotations are about the origin of
            the head frame (the face is centred near it). ``None`` returns ``vertices``.
    Returns:
        (T, V, 3), same dtype/device as ``vertices``.
    """
    if poses is None:
        return vertices
    R, t = _pose_parts(poses, vertices.shape[0], vertices.device, vertices.dtype)
    return vertices @ R.transpose(1, 2) + t.unsqueeze(1)


def frame_camera(vertices: ArrayLike, *, kind: str = "orthographic", margin: float = 0.12,
                 size: int | tuple[int, int] = 512, poses: Any = None,
                 fov_deg: float = 25.0) -> Camera:
    """A camera that fits the bounding box of a whole sequence into the image.

    One camera for all frames, so the framing never jitters.

    Args:
        vertices: (V, 3) or (T, V, 3) metres.
        kind: ``"orthographic"`` or ``"perspective"``.
        margin: free border as a fraction of the half extent (0.12 = 12 %).
        size: image size (int or (width, height)), for the aspect ratio.
        poses: optional per-frame transforms (see :func:`apply_poses`), applied first.
        fov_deg: vertical field of view of the perspective camera.
    """
    v = _as_float_tensor(vertices, "vertices")
    v = v.reshape(-1, v.shape[-2], 3) if v.dim() >= 2 else v
    v = apply_poses(v, poses).reshape(-1, 3).to(torch.float64)
    v = v[torch.isfinite(v).all(-1)]
    if v.numel() == 0:
        raise ValueError("no finite vertex to frame")
    lo, hi = v.min(0).values, v.max(0).values
    center = ((lo + hi) / 2).tolist()
    hx, hy, hz = ((hi - lo) / 2).clamp_min(1e-6).tolist()
    h, w = _size_hw(size)
    half = max(hy, hx * h / w) * (1.0 + margin)
    if kind == "orthographic":
        return OrthographicCamera(center=tuple(center), half_height=half)
    if kind == "perspective":
        # the front of the box (nearest to the camera) must fit: there the view is narrowest
        dist = hz + half / math.tan(math.radians(fov_deg) / 2.0)
        return PerspectiveCamera(center=tuple(center), distance=dist, fov_deg=fov_deg,
                                 near=min(0.01, dist / 100))
    raise ValueError(f"unknown camera kind {kind!r} (orthographic or perspective)")


# --------------------------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------------------------
def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor,
                   valid: torch.Tensor | None = None) -> torch.Tensor:
    """Area-weighted unit vertex normals (the cross product's length is twice the area).

    Args:
        vertices: (T, V, 3); faces: (F, 3) int64 on the same device.
        valid: optional (T, V) bool; triangles touching an invalid vertex contribute nothing.
    Returns:
        (T, V, 3) unit normals (0 for vertices used by no triangle).
    """
    T, V, _ = vertices.shape
    flat = faces.reshape(-1)
    a, b, c = vertices.index_select(1, flat).reshape(T, -1, 3, 3).unbind(2)
    fn = torch.linalg.cross(b - a, c - a)  # (T, F, 3), |fn| = 2 * area
    if valid is not None:
        fn = fn * valid.index_select(1, flat).reshape(T, -1, 3).all(-1, keepdim=True)
    n = torch.zeros_like(vertices)
    n.index_add_(1, flat, fn.repeat_interleave(3, dim=1))
    return n / torch.linalg.vector_norm(n, dim=-1, keepdim=True).clamp_min(1e-20)


@dataclass
class Fragments:
    """Covered pixels of a batch of frames (compact: background pixels are not listed).

    Pixels come ordered by frame (all of frame 0 first).

    Attributes:
        pixel: (P,) int64 flat index into (T, H, W).
        frame: (P,) int64 frame index t.
        face: (P,) int64 index (0..F-1) of the visible triangle.
        attributes: (P, C) per-vertex attributes interpolated at the pixel centres
            (perspective-correct when ``inv_z`` was given), or None.
    """

    pixel: torch.Tensor
    frame: torch.Tensor
    face: torch.Tensor
    attributes: torch.Tensor | None


def _take(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``table[idx]`` along dim 0 via index_select (much faster than advanced indexing on CPU)."""
    return table.index_select(0, idx)


def _no_fragments(attributes: torch.Tensor | None, device: torch.device,
                  dtype: torch.dtype) -> Fragments:
    """Fragments of an image where nothing is drawn (attributes (0, C) when requested)."""
    empty = torch.zeros(0, dtype=torch.long, device=device)
    return Fragments(empty, empty, empty, None if attributes is None else
                     torch.zeros(0, attributes.shape[-1], dtype=dtype, device=device))


def _triangle_setup(xy: torch.Tensor, flat: torch.Tensor, F: int, cull_backfaces: bool,
                    valid: torch.Tensor | None
                    ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...]]:
    """Screen-space set-up of every triangle of every frame.

    Args:
        xy: (T, V, 2) pixel coordinates; flat: (3F,) the faces' vertex ids, row after row.
        F: number of triangles; cull_backfaces, valid: see :func:`rasterize`.
    Returns:
        tri (T, F, 3, 2) vertex pixels; ok (T, F) bool, the triangles to draw; and the
        barycentric planes (a1, c1, d1, a2, c2, d2), each (T, F): b1 = a1 x + c1 y + d1,
        b2 likewise, b0 = 1 - b1 - b2 (zero where not ``ok``).
    """
    T = xy.shape[0]
    tri = xy.index_select(1, flat).reshape(T, F, 3, 2)
    x0, y0 = tri[..., 0, 0], tri[..., 0, 1]
    x1, y1 = tri[..., 1, 0], tri[..., 1, 1]
    x2, y2 = tri[..., 2, 0], tri[..., 2, 1]
    # signed doubled area; on screen y points down, so world-CCW (front) triangles are < 0
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ok = torch.isfinite(area) & (area.abs() > 1e-12)
    if cull_backfaces:
        ok &= area < 0
    if valid is not None:
        ok &= valid.index_select(1, flat).reshape(T, F, 3).all(-1)
    inv_area = 1.0 / torch.where(ok, area, torch.ones_like(area))
    a1, c1 = (y2 - y0) * inv_area, -(x2 - x0) * inv_area
    a2, c2 = -(y1 - y0) * inv_area, (x1 - x0) * inv_area
    d1 = -(a1 * x0 + c1 * y0)
    d2 = -(a2 * x0 + c2 * y0)
    return tri, ok, (a1, c1, d1, a2, c2, d2)


def _key_bits(F: int, dtype: torch.dtype) -> tuple[int, int]:
    """Bits of the z-buffer key: ``fbits`` for the triangle id, ``qbits`` for the depth
    (as many as the dtype resolves, within the 63 bits of a non-negative int64)."""
    fbits = max(1, int(F - 1).bit_length())
    qbits = min(52 if dtype == torch.float64 else 24, 62 - fbits)
    return fbits, qbits


def _channel_planes(zkey: torch.Tensor, attributes: torch.Tensor | None,
                    inv_z: torch.Tensor | None, flat: torch.Tensor,
                    bary: tuple[torch.Tensor, ...], qbits: int
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Screen-space planes of the channels interpolated per pixel: depth first (normalised
    per frame to [0, 2^qbits] so it quantises straight into the key), then ``1 / z`` and
    ``attr / z`` under perspective (affine in screen space), or the attributes.

    Args:
        zkey: (T, V); attributes: (T, V, C) or (V, C) or None; inv_z: (T, V) or None;
        flat: (3F,) the faces' vertex ids; bary: the planes of :func:`_triangle_setup`.
    Returns:
        slope_x, slope_y, offset, each (T, F, C'): channel = slope_x x + slope_y y + offset.
    """
    T, V = zkey.shape
    a1, c1, d1, a2, c2, d2 = bary
    zmin = zkey.amin(1, keepdim=True)
    zscale = float(2 ** qbits) / (zkey.amax(1, keepdim=True) - zmin).clamp_min(1e-30)
    chans = [((zkey - zmin) * zscale).unsqueeze(-1)]
    if attributes is not None:
        att = attributes.to(a1.dtype).expand(T, V, attributes.shape[-1])
        if inv_z is not None:  # attr / z and 1 / z are affine in screen space
            chans += [inv_z.unsqueeze(-1), att * inv_z.unsqueeze(-1)]
        else:
            chans.append(att)
    vals = torch.cat(chans, -1).index_select(1, flat).reshape(T, a1.shape[1], 3, -1)
    D1, D2 = vals[:, :, 1] - vals[:, :, 0], vals[:, :, 2] - vals[:, :, 0]
    slope_x = a1.unsqueeze(-1) * D1 + a2.unsqueeze(-1) * D2
    slope_y = c1.unsqueeze(-1) * D1 + c2.unsqueeze(-1) * D2
    offset = vals[:, :, 0] + d1.unsqueeze(-1) * D1 + d2.unsqueeze(-1) * D2
    return slope_x, slope_y, offset


@dataclass
class _Spans:
    """Scanline spans, one per (triangle, pixel row) whose row centre the triangle reaches.

    Attributes:
        tri: (S,) int64 global triangle id ``t * F + f``.
        row: (S,) the pixel row (integral, in the float dtype).
        yc: (S,) its centre, ``row + 0.5``.
        table: (S, 7 + 3C') the triangle's set-up: barycentric planes (a1, c1, d1, a2, c2, d2),
            its first row, then the channel planes slope_x, slope_y, offset (C' each).
    """

    tri: torch.Tensor
    row: torch.Tensor
    yc: torch.Tensor
    table: torch.Tensor


def _row_spans(tri: torch.Tensor, ok: torch.Tensor, bary: tuple[torch.Tensor, ...],
               planes: tuple[torch.Tensor, ...], height: int) -> _Spans | None:
    """Enumerate the pixel rows each drawable triangle covers (None when there are none).

    Args:
        tri, ok, bary: from :func:`_triangle_setup`; planes: from :func:`_channel_planes`.
    """
    T, F = ok.shape
    ys = tri[..., 1]
    # rows whose pixel centre lies within the triangle's vertical extent
    r0 = torch.ceil(ys.amin(-1) - 0.5).clamp(0, height)
    r1 = torch.floor(ys.amax(-1) - 0.5).clamp(-1, height - 1)
    ok = ok & torch.isfinite(r0 + r1)
    nrows = torch.where(ok, r1 - r0 + 1, torch.zeros_like(r0)).clamp_min(0).reshape(-1).long()
    tid = torch.nonzero(nrows).squeeze(1)  # global triangle ids t * F + f with rows
    nrows = _take(nrows, tid)
    n_spans = int(nrows.sum()) if tid.numel() else 0
    if n_spans == 0:
        return None
    tri_tab = torch.cat([torch.stack([*bary, r0], -1), *planes], -1).reshape(T * F, -1)
    tri_tab = _take(tri_tab, tid)
    dev = tri_tab.device
    owner = torch.repeat_interleave(torch.arange(tid.numel(), device=dev), nrows)
    first = torch.cumsum(nrows, 0) - nrows
    row_local = torch.arange(n_spans, device=dev) - _take(first, owner)
    k = _take(tri_tab, owner)  # (S, 7 + 3C')
    row = k[:, 6] + row_local.to(bary[0].dtype)
    return _Spans(tri=_take(tid, owner), row=row, yc=row + 0.5, table=k)


def _span_columns(spans: _Spans, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The first column (S,) and the number of covered columns (S,) int64 of every span.

    Solves A x + E >= -eps on each of the three edges (barycentric b_i = A_i x + E_i on the
    span's row); eps: pixel centres on a shared edge go to both triangles rather than
    neither, and the z-test picks one.
    """
    k, yc = spans.table, spans.yc
    A1, E1 = k[:, 0], k[:, 1] * yc + k[:, 2]
    A2, E2 = k[:, 3], k[:, 4] * yc + k[:, 5]
    A0, E0 = -(A1 + A2), 1.0 - E1 - E2
    eps = 1e-6
    inf = torch.tensor(float("inf"), device=k.device, dtype=k.dtype)
    lo = torch.full_like(A1, -float("inf"))
    hi = torch.full_like(A1, float("inf"))
    feasible = torch.ones_like(A1, dtype=torch.bool)
    for A, E in ((A0, E0), (A1, E1), (A2, E2)):
        bound = (-eps - E) / torch.where(A == 0, torch.ones_like(A), A)
        lo = torch.maximum(lo, torch.where(A > 0, bound, -inf))
        hi = torch.minimum(hi, torch.where(A < 0, bound, inf))
        feasible &= (A != 0) | (E >= -eps)
    col_lo = torch.ceil(lo - 0.5).clamp(0, width)
    col_hi = torch.floor(hi - 0.5).clamp(-1, width - 1)
    ncols = torch.where(feasible, col_hi - col_lo + 1, torch.zeros_like(col_lo))
    return col_lo, ncols.clamp_min(0).long()


@dataclass
class _Candidates:
    """Every (span, column) pixel: N candidates competing in the z-buffer.

    Attributes:
        pixel: (N,) int64 flat index into (T, H, W); cx: (N,) column centre x.
        face: (N,) int64 triangle id 0..F-1; owner: (N,) index of the candidate's span.
        frame: (S',) int64 frame of each span with pixels.
        slope: (S', C') channel change per pixel along x; start: (S', C') value at x = 0.
    """

    pixel: torch.Tensor
    cx: torch.Tensor
    face: torch.Tensor
    owner: torch.Tensor
    frame: torch.Tensor
    slope: torch.Tensor
    start: torch.Tensor


def _span_pixels(spans: _Spans, col_lo: torch.Tensor, ncols: torch.Tensor, F: int,
                 height: int, width: int, dtype: torch.dtype) -> _Candidates | None:
    """Enumerate the covered pixels of the spans (None when no span covers a pixel centre);
    ``dtype`` is that of the pixel coordinates."""
    sid = torch.nonzero(ncols).squeeze(1)
    ncols = _take(ncols, sid)
    n_pix = int(ncols.sum()) if sid.numel() else 0
    if n_pix == 0:
        return None
    g = _take(spans.tri, sid)  # global triangle id per span
    t_span = g // F
    col0 = _take(col_lo, sid).long()
    first = torch.cumsum(ncols, 0) - ncols
    # pixel p of span s: column = p + (col0[s] - first[s]), flat index = p + base[s]
    span_i = torch.stack([(t_span * height + _take(spans.row, sid).long()) * width + col0
                          - first, col0 - first, g - t_span * F], -1)
    ks, ycs = _take(spans.table, sid), _take(spans.yc, sid).unsqueeze(-1)
    Cp = (ks.shape[1] - 7) // 3
    sx = ks[:, 7:7 + Cp]
    s0 = ks[:, 7 + Cp:7 + 2 * Cp] * ycs + ks[:, 7 + 2 * Cp:]  # value at x = 0 on this row
    dev = ks.device
    owner = torch.repeat_interleave(torch.arange(sid.numel(), device=dev), ncols)
    ar = torch.arange(n_pix, device=dev)
    si = _take(span_i, owner)
    return _Candidates(pixel=ar + si[:, 0], cx=(ar + si[:, 1]).to(dtype) + 0.5,
                       face=si[:, 2], owner=owner, frame=t_span, slope=sx, start=s0)


def _depth_test(c: _Candidates, n_pixels: int, fbits: int, qbits: int,
                with_attributes: bool, perspective: bool) -> Fragments:
    """Keep the nearest candidate of every pixel and interpolate its attributes.

    Z-buffer and triangle id in one pass: key = (quantised depth << fbits) | face, reduced
    with ``amin`` over the ``n_pixels`` = T * H * W image pixels.
    """
    zsp = _take(torch.stack([c.slope[:, 0], c.start[:, 0]], -1), c.owner)
    q = (zsp[:, 0] * c.cx + zsp[:, 1]).clamp_(0.0, float(2 ** qbits)).to(torch.int64)
    key = (q << fbits) | c.face
    zbuf = torch.full((n_pixels,), _KEY_MAX, dtype=torch.int64, device=key.device)
    zbuf.scatter_reduce_(0, c.pixel, key, reduce="amin", include_self=True)
    win = torch.nonzero(zbuf.index_select(0, c.pixel) == key).squeeze(1)  # one per pixel
    ow = _take(c.owner, win)
    out_attr = None
    if with_attributes:
        cxw = _take(c.cx, win).unsqueeze(-1)
        a = _take(c.slope[:, 1:], ow) * cxw + _take(c.start[:, 1:], ow)
        if perspective:
            a = a[:, 1:] / a[:, :1].clamp_min(1e-30)
        out_attr = a
    return Fragments(_take(c.pixel, win), _take(c.frame, ow), _take(c.face, win), out_attr)


def rasterize(xy: torch.Tensor, zkey: torch.Tensor, faces: torch.Tensor, height: int,
              width: int, *, attributes: torch.Tensor | None = None,
              inv_z: torch.Tensor | None = None, cull_backfaces: bool = False,
              valid: torch.Tensor | None = None) -> Fragments:
    """Z-buffered rasterisation of triangles at pixel centres, with attribute interpolation.

    Scanline spans instead of whole bounding boxes: for every (triangle, pixel row) the exact
    column interval inside the triangle is solved from the barycentric half-planes, so every
    enumerated pixel is covered (no per-pixel inside test, no integer division). Depth and
    attributes are affine in screen space (``attr * inv_z`` under perspective), so each span
    stores value-at-x=0 and slope and a pixel needs one gather plus one multiply-add.

    Args:
        xy: (T, V, 2) pixel coordinates (x right, y down; pixel (i, j) has centre
            (j + 0.5, i + 0.5)).
        zkey: (T, V) depth, smaller = nearer, affine in screen space.
        faces: (F, 3) int64.
        height, width: image size in pixels.
        attributes: optional (T, V, C) (or (V, C) shared by all frames) to interpolate.
        inv_z: optional (T, V) 1 / camera distance, for perspective-correct interpolation.
        cull_backfaces: drop triangles that wind clockwise as seen by the viewer (front faces
            are counter-clockwise in the head frame, OpenGL style).
        valid: optional (T, V) bool; triangles touching an invalid vertex are dropped.
    Returns:
        :class:`Fragments` of the visible triangle at each covered pixel.
    """
    T = xy.shape[0]
    F = faces.shape[0]
    dev, dt = xy.device, xy.dtype
    if F == 0:
        return _no_fragments(attributes, dev, dt)
    flat = faces.reshape(-1)
    tri, ok, bary = _triangle_setup(xy, flat, F, cull_backfaces, valid)
    fbits, qbits = _key_bits(F, dt)
    planes = _channel_planes(zkey, attributes, inv_z, flat, bary, qbits)
    spans = _row_spans(tri, ok, bary, planes, height)
    if spans is None:
        return _no_fragments(attributes, dev, dt)
    col_lo, ncols = _span_columns(spans, width)
    cands = _span_pixels(spans, col_lo, ncols, F, height, width, dt)
    if cands is None:
        return _no_fragments(attributes, dev, dt)
    return _depth_test(cands, T * height * width, fbits, qbits, attributes is not None,
                       inv_z is not None)


# --------------------------------------------------------------------------------------------
# shading
# --------------------------------------------------------------------------------------------
def sample_texture(texture: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear texture lookup with clamp-to-edge.

    Args:
        texture: (H, W, C) float.
        uv: (P, 2) in [0, 1]; u to the right, v UP (v = 0 is the bottom row, OpenGL/OBJ and
            trimesh convention). For a photo with pixel coordinates (x, y): u = x / W,
            v = 1 - y / H.
    Returns:
        (P, C).
    """
    H, W, C = texture.shape
    x = (uv[:, 0] * W - 0.5).clamp(0, W - 1)  # texel centres at +0.5
    y = ((1.0 - uv[:, 1]) * H - 0.5).clamp(0, H - 1)
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0f).unsqueeze(1), (y - y0f).unsqueeze(1)
    x0, y0 = x0f.long(), y0f.long()
    dx = (x0 < W - 1).long()  # clamp-to-edge: the right/bottom neighbour of the last texel
    dy = (y0 < H - 1).long() * W
    flat = texture.reshape(H * W, C)
    i00 = y0 * W + x0
    top = torch.lerp(_take(flat, i00), _take(flat, i00 + dx), fx)
    bot = torch.lerp(_take(flat, i00 + dy), _take(flat, i00 + dy + dx), fx)
    return torch.lerp(top, bot, fy)


def prepare_texture(texture: ArrayLike, device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Texture image (H, W, 3|4) uint8 (or float in [0, 1], or (H, W) grey) -> (H, W, 3)
    float in [0, 1] on ``device``; pass the result to render calls to convert only once."""
    tex = texture if isinstance(texture, torch.Tensor) else torch.as_tensor(np.asarray(texture))
    if tex.dim() == 2:
        tex = tex.unsqueeze(-1).expand(-1, -1, 3)
    if tex.dim() != 3 or tex.shape[-1] not in (3, 4) or tex.shape[0] < 1 or tex.shape[1] < 1:
        raise ValueError(f"texture must be (H, W, 3) uint8, got {tuple(tex.shape)}")
    scale = 255.0 if not tex.is_floating_point() else 1.0  # float textures are in [0, 1]
    return (tex[..., :3].to(device=device, dtype=dtype) / scale).contiguous()


def _mesh_tensors(vertices: ArrayLike, faces: ArrayLike) -> tuple[torch.Tensor, torch.Tensor,
                                                                  bool]:
    """Checked render inputs: vertices (T, V, 3) float, faces (F, 3) int64 on their device,
    and whether a single (V, 3) mesh was given."""
    v = _as_float_tensor(vertices, "vertices")
    single = v.dim() == 2
    if single:
        v = v.unsqueeze(0)
    if v.dim() != 3 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (V, 3) or (T, V, 3), got {tuple(v.shape)}")
    V = v.shape[1]
    f = torch.as_tensor(np.asarray(faces) if not isinstance(faces, torch.Tensor) else faces)
    f = f.to(device=v.device, dtype=torch.long)
    if f.dim() != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(f.shape)}")
    if f.numel() and (int(f.min()) < 0 or int(f.max()) >= V):
        raise ValueError(f"faces index vertices outside 0..{V - 1}")
    return v, f, single


def _project_mesh(v: torch.Tensor, poses: Any, camera: Camera, height: int, width: int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None,
                             torch.Tensor | None]:
    """Pose and project (T, V, 3) vertices onto a ``height`` x ``width`` image.

    Returns:
        p (T, V, 3) posed vertices (non-finite ones zeroed), xy (T, V, 2), zkey (T, V),
        inv_z (T, V) or None (see the cameras' ``project``), and valid (T, V) bool, or None
        when every vertex is finite and in front of the camera.
    """
    p = apply_poses(v, poses)
    finite = torch.isfinite(p).all(-1)
    p = torch.where(finite.unsqueeze(-1), p, torch.zeros_like(p))
    xy, zkey, inv_z = camera.project(p, width, height)
    valid = finite if inv_z is None else finite & (inv_z > 0)
    return p, xy, zkey, inv_z, None if bool(valid.all()) else valid


def _vertex_attributes(p: torch.Tensor, f: torch.Tensor, valid: torch.Tensor | None,
                       perspective: bool, uv: ArrayLike | None, texture: ArrayLike | None,
                       vertex_colors: ArrayLike | None
                       ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-vertex channels to interpolate, (T, V, C): normal (3) [+ position (3), under
    perspective, for the view vector] [+ uv (2) | colour (3)]; and the prepared texture
    (H, W, 3) float or None."""
    T, V, _ = p.shape
    dev, dt = p.device, p.dtype
    chans = [vertex_normals(p, f, valid)]
    if perspective:
        chans.append(p)
    tex = None
    if texture is not None:
        if uv is None:
            raise ValueError("texture given without uv")
        uvt = _as_float_tensor(uv, "uv", device=dev, dtype=dt)
        if uvt.shape != (V, 2):
            raise ValueError(f"uv must be (V, 2) = ({V}, 2), got {tuple(uvt.shape)}")
        tex = prepare_texture(texture, dev, dt)
        chans.append(uvt.expand(T, V, 2))
    elif vertex_colors is not None:
        vc = _as_float_tensor(vertex_colors, "vertex_colors", device=dev, dtype=dt)
        chans.append(vc.reshape(-1, V, 3).expand(T, V, 3))
    return torch.cat(chans, -1), tex


def _shade_fragments(frags: Fragments, n_pixels: int, camera: Camera, lights: list[Light],
                     tex: torch.Tensor | None, vertex_colors: bool, color: RGB,
                     background: RGB, perspective: bool, dtype: torch.dtype) -> torch.Tensor:
    """(n_pixels, 3) uint8 image: the background, with the covered pixels shaded.

    Shades straight to uint8 (no full-image float pass). ``frags.attributes`` are laid out as
    in :func:`_vertex_attributes`; ``vertex_colors`` says whether they end in a colour.
    """
    dev = frags.pixel.device
    bg = torch.tensor(background, device=dev, dtype=dtype).clamp(0, 1)
    img = ((bg * 255.0 + 0.5).to(torch.uint8)).expand(n_pixels, 3).clone()
    if frags.pixel.numel():
        a = frags.attributes
        assert a is not None
        n = a[:, :3]
        if not perspective:
            view = None  # orthographic: (0, 0, 1) everywhere
            rest = a[:, 3:]
        else:
            view = torch.tensor(camera.eye(), device=dev, dtype=dtype) - a[:, 3:6]
            view = view / torch.linalg.vector_norm(view, dim=-1, keepdim=True).clamp_min(1e-20)
            rest = a[:, 6:]
        if tex is not None:
            albedo = sample_texture(tex, rest[:, :2])
        elif vertex_colors:
            albedo = rest[:, :3]
        else:
            albedo = torch.tensor(color, device=dev, dtype=dtype)
        rgb = _shade(n, view, albedo, lights, frags.frame)
        img.index_copy_(0, frags.pixel, (rgb * 255.0 + 0.5).clamp_(0.0, 255.0).to(torch.uint8))
    return img


def _box_filter(img: torch.Tensor, ss: int) -> torch.Tensor:
    """(T, H * ss, W * ss, 3) uint8 -> (T, H, W, 3): mean over ss x ss blocks, rounded."""
    if ss == 1:
        return img
    T, Hs, Ws, _ = img.shape
    acc = img.reshape(T, Hs // ss, ss, Ws // ss, ss, 3).to(torch.int32).sum(dim=(2, 4))
    return ((acc + (ss * ss) // 2) // (ss * ss)).to(torch.uint8)


def render_frames(vertices: ArrayLike, faces: ArrayLike, *, camera: Camera | None = None,
                  light: Light | Sequence[Light] | None = None, poses: Any = None,
                  size: int | tuple[int, int] = 512, uv: ArrayLike | None = None,
                  texture: ArrayLike | None = None, vertex_colors: ArrayLike | None = None,
                  color: RGB = DEFAULT_COLOR, background: RGB = DEFAULT_BACKGROUND,
                  supersample: int = 1, cull_backfaces: bool = False) -> torch.Tensor:
    """Render one mesh or a batch of frames of one topology.

    Computation runs on the device and in the floating dtype of ``vertices``.

    Args:
        vertices: (V, 3) or (T, V, 3) metres, canonical head frame; non-finite vertices hide
            their triangles.
        faces: (F, 3) integer vertex indices.
        camera: default: :func:`frame_camera` over these frames (orthographic).
        light: one :class:`Light` for all frames or one per frame (length T).
        poses: optional per-frame rigid transforms (see :func:`apply_poses`).
        size: int or (width, height) in pixels.
        uv, texture: (V, 2) in [0, 1] (v up, see :func:`sample_texture`) and an (H, W, 3)
            uint8 image (see :func:`prepare_texture`): textured mode, still lit.
        vertex_colors: (V, 3) or (T, V, 3) RGB in [0, 1], used when there is no texture.
        color: albedo RGB in [0, 1] when neither texture nor vertex colours are given.
        background: RGB in [0, 1].
        supersample: render at this factor and box-filter down (2 = 4 samples per pixel).
        cull_backfaces: hide triangles facing away (the face mesh is open: default two-sided,
            shaded with the normal that faces the camera).
    Returns:
        uint8 tensor (H, W, 3) for (V, 3) input or (T, H, W, 3), on the vertices' device.
    """
    v, f, single = _mesh_tensors(vertices, faces)
    T = v.shape[0]
    H, W = _size_hw(size)
    ss = int(supersample)
    if ss < 1:
        raise ValueError("supersample must be >= 1")
    if camera is None:
        camera = frame_camera(v, size=(W, H), poses=poses)
    lights = _per_frame_lights(light, T)

    Hs, Ws = H * ss, W * ss
    p, xy, zkey, inv_z, valid = _project_mesh(v, poses, camera, Hs, Ws)
    perspective = inv_z is not None
    attrs, tex = _vertex_attributes(p, f, valid, perspective, uv, texture, vertex_colors)
    frags = rasterize(xy, zkey, f, Hs, Ws, attributes=attrs, inv_z=inv_z,
                      cull_backfaces=cull_backfaces, valid=valid)
    img = _shade_fragments(frags, T * Hs * Ws, camera, lights, tex, vertex_colors is not None,
                           color, background, perspective, v.dtype)
    out = _box_filter(img.reshape(T, Hs, Ws, 3), ss)
    return out[0] if single else out


def _per_frame_lights(light: Light | Sequence[Light] | None, T: int) -> list[Light]:
    if light is None:
        return [Light()]
    if isinstance(light, Light):
        return [light]
    lights = list(light)
    if len(lights) != T or not all(isinstance(x, Light) for x in lights):
        raise ValueError(f"light must be a Light or a sequence of {T} Lights")
    return lights


def _shade(n: torch.Tensor, view: torch.Tensor | None, albedo: torch.Tensor,
           lights: list[Light], frame: torch.Tensor) -> torch.Tensor:
    """Two-sided Lambert + Blinn-Phong, RGB in [0, 1] (unclamped).

    Args:
        n: (P, 3) interpolated (unnormalised) normals.
        view: (P, 3) unit vectors toward the camera, or None for orthographic (0, 0, 1).
        albedo: (P, 3) or (3,).
        lights: one light, or one per frame.
        frame: (P,) frame index of each pixel (used with per-frame lights).
    """
    dev, dt = n.device, n.dtype
    P = n.shape[0]
    inv_len = torch.rsqrt((n * n).sum(-1).clamp_min(1e-30))
    ldir = torch.tensor([li.direction for li in lights], device=dev, dtype=dt)
    ldir = ldir / torch.linalg.vector_norm(ldir, dim=-1, keepdim=True).clamp_min(1e-20)
    per_frame = len(lights) > 1
    if view is None and not per_frame:
        # orthographic + one light: half vector is constant -> all dots in one 3x3 matmul
        half = ldir[0] + torch.tensor([0.0, 0.0, 1.0], device=dev, dtype=dt)
        half = half / torch.linalg.vector_norm(half).clamp_min(1e-20)
        M = torch.stack([ldir[0], half, torch.tensor([0.0, 0.0, 1.0], device=dev, dtype=dt)],
                        1)
        d = n @ M
        ndl_raw, ndh_raw, ndv = d[:, 0], d[:, 1], d[:, 2]
    else:
        L = ldir[0].expand(P, 3) if not per_frame else _take(ldir, frame)
        Vw = view if view is not None else torch.tensor([0.0, 0.0, 1.0], device=dev,
                                                         dtype=dt).expand(P, 3)
        h = L + Vw
        h = h / torch.linalg.vector_norm(h, dim=-1, keepdim=True).clamp_min(1e-20)
        ndl_raw, ndh_raw, ndv = (n * L).sum(-1), (n * h).sum(-1), (n * Vw).sum(-1)
    # two-sided: flip the normal where it faces away from the camera, and normalise
    s = torch.copysign(inv_len, ndv)
    ndl = (ndl_raw * s).clamp_min_(0.0)
    ndh = (ndh_raw * s).clamp_min_(0.0)
    if not per_frame:
        li = lights[0]
        lc = torch.tensor(li.color, device=dev, dtype=dt)
        highlight = torch.where(ndl > 0, ndh.pow(li.shininess), torch.zeros_like(ndh))
        k_d = (li.diffuse * ndl).unsqueeze(-1) * lc + li.ambient
        k_s = (li.specular * highlight).unsqueeze(-1) * lc
        return albedo * k_d + k_s
    tab = torch.tensor([[*li.color, li.ambient, li.diffuse, li.specular, li.shininess]
                        for li in lights], device=dev, dtype=dt)
    lp = _take(tab, frame)
    lc = lp[:, :3]
    highlight = torch.where(ndl > 0, ndh.pow(lp[:, 6]), torch.zeros_like(ndh))
    k_d = (lp[:, 4] * ndl).unsqueeze(-1) * lc + lp[:, 3:4]
    k_s = (lp[:, 5] * highlight).unsqueeze(-1) * lc
    return albedo * k_d + k_s


# --------------------------------------------------------------------------------------------
# video
# --------------------------------------------------------------------------------------------
def render_sequence(vertices: ArrayLike, faces: ArrayLike, fps: float,
                    out_path: str | os.PathLike[str], *, audio: AudioInput | None = None,
                    uv: ArrayLike | None = None, texture: ArrayLike | None = None,
                    camera: Camera | None = None, light: Light | Sequence[Light] | None = None,
                    poses: Any = None, size: int | tuple[int, int] = 512, force: bool = False,
                    progress: Counter | None = None,
                    vertex_colors: ArrayLike | None = None, color: RGB = DEFAULT_COLOR,
                    background: RGB = DEFAULT_BACKGROUND, supersample: int = 1,
                    cull_backfaces: bool = False, chunk: int = 8, crf: int = 18,
                    preset: str = "veryfast", device: str | torch.device | None = None) -> Path:
    """Render a mesh sequence into an H.264 mp4 (streamed, atomic), optionally with audio.

    Args:
        vertices: (T, V, 3) metres (or (V, 3) for a one-frame video).
        faces: (F, 3) integer.
        fps: frames per second of ``vertices`` (= of the video).
        out_path: the .mp4 to write; an existing file is an error unless ``force``.
        audio: a file path (any format ffmpeg reads) or ``(samples, sample_rate)`` with samples
            (N,) or (N, channels); muxed as AAC with audio t = 0 at video frame 0.
        uv, texture, vertex_colors, color, background, supersample, cull_backfaces:
            see :func:`render_frames`.
        camera: default: one :func:`frame_camera` over the whole (posed) sequence.
        light: a :class:`Light` or one per frame (length T).
        poses: per-frame rigid transforms (see :func:`apply_poses`).
        size: int or (width, height); odd sizes are padded to even by the writer.
        progress: called as ``progress(frames_done, total)`` after each chunk.
        chunk: frames rasterised per batch (memory ~ chunk x 30 MB at 512 x 512).
        crf, preset: libx264 quality and speed.
        device: ``auto`` | ``cpu`` | ``cuda[:N]`` (default: where ``vertices`` live).
    Returns:
        the output path.
    Raises:
        InputError: unwritable output, existing output without ``force``, missing or
            undecodable audio, ffmpeg failure. Nothing is left at ``out_path`` on failure.
    """
    v = _as_float_tensor(vertices, "vertices")
    if device is not None:
        v = v.to(resolve_device(device))
    if v.dim() == 2:
        v = v.unsqueeze(0)
    if v.dim() != 3 or v.shape[-1] != 3 or v.shape[0] == 0:
        raise InputError(out_path, f"vertices must be (T, V, 3), got {tuple(v.shape)}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise InputError(out_path, f"fps must be a positive number, got {fps!r}")
    T = v.shape[0]
    check_output(out_path, force)  # before any work
    chunk = max(1, int(chunk))
    try:  # argument problems become one-line InputErrors before anything is written
        H, W = _size_hw(size)
        if camera is None:
            camera = frame_camera(v, size=(W, H), poses=poses)
        lights = _per_frame_lights(light, T)
        R_all, t_all = _split_poses(poses, v)
        vc = None
        if vertex_colors is not None:
            vc = _as_float_tensor(vertex_colors, "vertex_colors", device=v.device,
                                  dtype=v.dtype).reshape(-1, v.shape[1], 3)
        tex = None if texture is None else prepare_texture(texture, v.device, v.dtype)

        def frames(s: int) -> np.ndarray:
            e = min(T, s + chunk)
            return render_frames(
                v[s:e], faces, camera=camera,
                light=lights[0] if len(lights) == 1 else lights[s:e],
                poses=None if R_all is None else (R_all[s:e], t_all[s:e]),
                size=(W, H), uv=uv, texture=tex,
                vertex_colors=None if vc is None else (vc if vc.shape[0] == 1 else vc[s:e]),
                color=color, background=background, supersample=supersample,
                cull_backfaces=cull_backfaces).cpu().numpy()

        first = frames(0)
    except ValueError as e:
        raise InputError(out_path, str(e)) from None
    with Mp4Writer(out_path, fps, (W, H), audio=audio, force=force, crf=crf,
                   preset=preset) as writer:
        for s in range(0, T, chunk):
            writer.write(first if s == 0 else frames(s))
            if progress is not None:
                progress(min(T, s + chunk), T)
    return Path(out_path)


def _split_poses(poses: Any, v: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Normalise poses to R (T, 3, 3) and t (T, 3) so they can be sliced per chunk."""
    if poses is None:
        return None, None
    T = v.shape[0]
    R, t = _pose_parts(poses, T, v.device, v.dtype)
    return R.expand(T, 3, 3), t.expand(T, 3)


def render_mesh_sequence(seq: Any, out_path: str | os.PathLike[str],
                         audio: AudioInput | None = None, **kwargs: Any) -> Path:
    """Render any object with ``.vertices`` (T, V, 3), ``.faces`` (F, 3) and ``.fps``.

    Keyword arguments are those of :func:`render_sequence`. Duck-typed so that this module
    does not depend on the MeshSequence class.
    """
    for attr in ("vertices", "faces", "fps"):
        if not hasattr(seq, attr):
            raise TypeError(f"render_mesh_sequence needs .{attr} (got {type(seq).__name__})")
    return render_sequence(seq.vertices, seq.faces, float(seq.fps), out_path, audio=audio,
                           **kwargs)


__all__ = [
    "Camera", "DEFAULT_BACKGROUND", "DEFAULT_COLOR", "Fragments", "Light",
    "OrthographicCamera", "PerspectiveCamera", "apply_poses", "frame_camera", "random_light",
    "rasterize", "render_frames", "render_mesh_sequence", "render_sequence", "sample_texture",
    "vertex_normals",
]
