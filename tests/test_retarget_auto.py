"""Automatic correspondence for retargeting (issue 14, second slice): renders + MediaPipe +
ray casting on the test targets of ``test_retarget.py``, the axis search, and the errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

# the test targets and fixtures of the first slice (tests/ is on sys.path under pytest)
from test_retarget import (  # noqa: F401  (fm, source: fixtures)
    CLOSED,
    ROT,
    UNITS,
    _build,
    _gap_mm,
    _picked,
    _transform,
    fm,
    source,
)

from stylespeaker.adapt import retarget as RT
from stylespeaker.adapt import retarget_auto as A
from stylespeaker.common.errors import InputError


@pytest.mark.parametrize("kind", ["remeshed", "scaled_rotated", "head"])
def test_auto_landmarks_match_the_known_correspondence(fm, kind):  # noqa: F811
    """The lifted MediaPipe points lie within a few mm of the face-model vertices they name
    (the targets are the face model re-meshed/scaled/rotated, so the truth is known)."""
    target, moved, _, _ = _build(fm, kind)
    found = A.find_face(target.vertices, target.faces, fm.template)
    truth = fm.template[found.src].astype(np.float64)
    truth = _transform(truth) if moved else truth
    err_mm = np.linalg.norm(found.points - truth, axis=1) / (UNITS if moved else 1) * 1000
    assert len(found.src) > 300 and found.axis == "+z"
    assert np.median(err_mm) < 4.0 and np.percentile(err_mm, 90) < 8.0, np.median(err_mm)
    expect = ROT[:, 2] if moved else np.array([0.0, 0.0, 1.0])
    assert found.direction @ expect > np.cos(np.radians(10))


@pytest.mark.parametrize("kind", ["scaled_rotated", "head"])
def test_bars_on_an_automatic_run(fm, source, kind):  # noqa: F811
    """Issue 14's bars without a landmarks file: lip-gap r ≥ 0.95, the lips close where the
    source closes (≤ 0.5 mm), nothing outside the face region moves more than 0.5 mm."""
    target, moved, far, eyes = _build(fm, kind)
    plan = RT.plan_retarget(source.template, target)
    out = plan.apply(source)
    lm = _picked(fm, target, moved)   # only to measure the gap on the target
    gap_t = (out.vertices[:, lm["upper_lip_inner"]] - out.vertices[:, lm["lower_lip_inner"]]) \
        @ ROT[:, 1] / UNITS * 1000.0
    gap_s = _gap_mm(source.vertices)
    assert np.corrcoef(gap_t, gap_s)[0, 1] >= 0.95
    assert (gap_t[CLOSED] <= 0.5).all(), gap_t[CLOSED].max()
    assert gap_t.max() > 15
    move_mm = np.linalg.norm(out.vertices - out.template, axis=2).max(axis=0) / UNITS * 1000
    if kind == "head":
        assert len(far) > 100 and move_mm[far].max() <= 0.5
        assert not np.isin(eyes, plan.active).any()
    rep = out.meta["retarget"]
    assert rep["method"] == "auto" and rep["axis"] == "+z" and rep["landmarks"] > 300
    assert rep["views"][0].startswith("+z: face") and rep["warnings"] == []
    assert rep["closest_rms_rel"] < 0.01 and rep["face_coverage"] > 0.95


def test_face_along_x_is_found_and_reported(fm, tmp_path):  # noqa: F811
    """A head whose face points along +x (turned 90° about y): the +z and -z views find no
    face, the +x view does; the axis used is in retarget.json (and, the face being exactly
    along +x, the frontal second look is skipped)."""
    head = _build(fm, "head")[0]
    turn = Rotation.from_euler("y", 90, degrees=True).as_matrix() @ ROT.T  # ROT undone first
    target = RT.TargetMesh(head.vertices @ turn.T, head.faces)
    plan = RT.plan_retarget(fm.template, target)
    rep = json.loads(RT.write_report(plan.report, tmp_path / "retarget.json").read_text())
    assert rep["axis"] == "+x" and rep["method"] == "auto"
    assert [n.split(":")[0] for n in rep["views"]][:3] == ["+z", "-z", "+x"]
    assert rep["views"][-1].startswith("frontal: skipped")  # +x already looks straight at it
    assert rep["closest_rms_rel"] < 0.01 and rep["face_coverage"] > 0.95


def test_no_face_is_a_one_line_error(fm):  # noqa: F811
    """A sphere: every view is tried and named, and the error points to --landmarks."""
    ball = trimesh.creation.icosphere(3)
    with pytest.raises(InputError, match="no face found") as e:
        RT.plan_retarget(fm.template, RT.TargetMesh(ball.vertices, ball.faces, "ball.obj"))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("ball.obj")
    assert "+z, -z, +x, -x, -y, +y" in msg and "--landmarks FILE" in msg


def test_cast_rays_hits_the_nearest_surface():
    """Two stacked squares (z = 0 and z = 1, the camera at +z): rays hit the upper one at the
    right barycentric point; rays beside both miss; a huge triangle is found too."""
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    v = np.concatenate([sq, sq + [0, 0, 1], [[-50, -50, -1], [50, -50, -1], [0, 50, -1]]])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10]])
    xy = np.array([[0.25, 0.5], [0.9, 0.1], [3.0, 3.0], [80.0, 0.0]])
    hit, tri, bary = A.cast_rays(v, f, xy)
    assert hit.tolist() == [True, True, True, False]
    assert set(tri[:2]) <= {2, 3} and tri[2] == 4
    p = (v[f[tri[:3]]] * bary[:3, :, None]).sum(1)
    assert np.allclose(p, [[0.25, 0.5, 1], [0.9, 0.1, 1], [3.0, 3.0, -1]])


def test_mesh_warnings_for_degenerate_and_non_manifold(tmp_path: Path):
    """Zero-area triangles and edges shared by three triangles are warned about (and reach
    the report through TargetMesh.warnings); a mesh of only zero-area triangles is an error."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [0, 1, 5]])  # edge 0-1 x4, last one flat
    w = RT.mesh_warnings(v, f)
    assert any("1 of 4 triangles have zero area" in x for x in w)
    assert any("1 non-manifold edges" in x for x in w)
    m = tmp_path / "nm.obj"
    trimesh.Trimesh(v, f, process=False).export(m)
    assert RT.load_target(m).warnings == w
    ball = trimesh.creation.icosphere(1)
    assert RT.mesh_warnings(ball.vertices, ball.faces) == ()
    with pytest.raises(InputError, match="all 1 triangles have zero area"):
        RT.mesh_warnings(v, np.array([[0, 1, 5]]))


def test_same_render_gives_the_same_points_whatever_came_before(fm):  # noqa: F811
    """The search's landmarker runs in IMAGE mode: a view's points do not depend on the views
    tried before it (in tracking mode the same render twice differs by ~3 px)."""
    from stylespeaker.reconstruction.landmarks import FaceLandmarker

    head = _build(fm, "head")[0]
    front = A._render(head.vertices, head.faces, A.view_rotation((0, 0, 1), (0, 1, 0)))[0]
    side = A._render(head.vertices, head.faces, A.view_rotation((1, 0, 0), (0, 1, 0)))[0]
    with FaceLandmarker(static=True) as lmk:
        first = lmk.process(front)[0]
        lmk.process(side)
        again = lmk.process(front)[0]
    assert len(first) == 1 and np.array_equal(first[0], again[0])


def test_open3d_and_numpy_casters_agree(fm):  # noqa: F811
    """With the optional open3d extra, RaycastingScene finds the same triangles and points as
    the numpy grid caster (468 rays on the head seen from +z, plus rays that miss)."""
    pytest.importorskip("open3d")
    head = _build(fm, "head")[0]
    p = head.vertices - head.vertices.mean(0)
    rng = np.random.default_rng(0)
    lo, hi = p[:, :2].min(0), p[:, :2].max(0)
    xy = np.concatenate([lo + rng.random((468, 2)) * (hi - lo), [hi + 1.0, lo - 1.0]])
    h_np, t_np, b_np = A.cast_rays(p, head.faces, xy, backend="numpy")
    h_o3, t_o3, b_o3 = A.cast_rays(p, head.faces, xy, backend="open3d")
    assert h_np.sum() > 300 and not h_np[-2:].any()
    assert np.array_equal(h_np, h_o3)
    pt_np = (p[head.faces[t_np[h_np]]] * b_np[h_np, :, None]).sum(1)
    pt_o3 = (p[head.faces[t_o3[h_o3]]] * b_o3[h_o3, :, None]).sum(1)
    assert np.abs(pt_np - pt_o3).max() < 1e-5 * np.ptp(p)
