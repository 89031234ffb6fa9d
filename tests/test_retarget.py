"""Retargeting onto other meshes (issue 14, first slice): the issue's bars on test targets built
from the face model itself, the identity path, the point cache and the error messages."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stylespeaker.adapt import retarget as RT
from stylespeaker.adapt.pc2 import PC2_MAGIC, read_pc2, write_pc2
from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction import face_rig
from stylespeaker.reconstruction.face_model import build_face_model_arrays
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

SCALE = np.array([1.15, 0.85, 1.0])  # non-uniform ±15 %
ROT = Rotation.from_euler("xyz", [10, 30, -5], degrees=True).as_matrix()
UNITS = 100.0  # targets in centimetres: every mm bar below is scaled by this
SHIFT = np.array([3.0, -2.0, 1.0])
CLOSED = slice(62, 90)  # frames where the source's lips are closed


@pytest.fixture(scope="module")
def fm():
    return build_face_model_arrays()


def source_sequence(fm) -> MeshSequence:
    """jawOpen ramps 0 → 1 → 0.2, then mouthClose (and mouthPress) seal the lips at jaw 0.2;
    the eyes blink in frames 40-49 (the eyelids move, separate eyeballs must not)."""
    names, T = fm.shape_names, 90
    c = np.zeros((T, len(names)), np.float32)
    c[:, names.index("jawOpen")] = np.r_[np.linspace(0, 1, 30), np.linspace(1, 0.2, 30),
                                         np.full(30, 0.2)]
    c[60:, names.index("mouthClose")] = 0.5
    c[75:, names.index("mouthPressLeft")] = c[75:, names.index("mouthPressRight")] = 1.0
    c[40:50, names.index("eyeBlinkLeft")] = c[40:50, names.index("eyeBlinkRight")] = 1.0
    v = fm.template[None] + np.einsum("tk,kvc->tvc", c, fm.shapes)
    return MeshSequence(v, fm.faces, 30.0, fm.template, coefficients=c,
                        coefficient_names=names, meta={"source": "rig"})


@pytest.fixture(scope="module")
def source(fm) -> MeshSequence:
    return source_sequence(fm)


def _gap_mm(v: np.ndarray) -> np.ndarray:
    return (v[:, 13, 1] - v[:, 14, 1]) * 1000.0


def _transform(x: np.ndarray) -> np.ndarray:
    return (x * SCALE) @ ROT.T * UNITS + SHIFT


def _permute(v: np.ndarray, f: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Another vertex order: target vertex i is old vertex perm[i], faces remapped."""
    perm = np.random.default_rng(seed).permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(v))
    return v[perm], inv[f]


def _with_neck_and_eyes(fm, v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray, np.ndarray]:
    """Extrude the face's outer boundary backwards into a neck/scalp skirt (8 rings, 15 mm
    apart, connected to the face) and put a separate eyeball behind each eye.

    Returns vertices, faces, the skirt's vertex ids and the eyeballs' vertex ids.
    """
    base = face_rig.load_base()
    raw, _ = face_rig.canonical_landmarks(base)
    an = face_rig.find_anatomy(raw, base)
    oval = an.oval
    centre = v[oval].mean(0)
    verts, tris, prev, n0 = [v], [f], oval, len(v)
    for k in range(1, 9):
        ring = v[oval] + [0, 0, -0.015 * k] + (v[oval] - centre) * [0.03 * k, 0.03 * k, 0]
        idx = np.arange(n0, n0 + len(oval))
        verts.append(ring)
        nxt_prev, nxt = np.roll(prev, -1), np.roll(idx, -1)
        tris += [np.c_[prev, idx, nxt_prev], np.c_[nxt_prev, idx, nxt]]
        prev, n0 = idx, n0 + len(oval)
    skirt = np.arange(len(v), n0)
    for side in ("left", "right"):
        ball = trimesh.creation.icosphere(2, radius=0.012)
        verts.append(ball.vertices + v[an.eye_ring[side]].mean(0) + [0, 0, -0.013])
        tris.append(ball.faces + n0)
        n0 += len(ball.vertices)
    return np.concatenate(verts), np.concatenate(tris), skirt, np.arange(skirt[-1] + 1, n0)


def _build(fm, kind: str) -> tuple[RT.TargetMesh, bool, np.ndarray, np.ndarray]:
    """A test target: (mesh, transformed?, far skirt vertex ids, eyeball vertex ids)."""
    v, f = fm.template.astype(np.float64), fm.faces.astype(np.int64)
    far = eyes = np.zeros(0, np.int64)
    if kind in ("remeshed", "head"):
        v, f = trimesh.remesh.subdivide(v, f)
    if kind == "head":
        v, f, skirt, eyes = _with_neck_and_eyes(fm, v, f)
        # "outside the face region": skirt vertices > 20 % of the face height off the surface
        from trimesh.triangles import closest_point

        tris = fm.template.astype(np.float64)[fm.faces]
        d = np.array([np.linalg.norm(closest_point(tris, np.repeat(p[None], len(tris), 0))
                                     - p, axis=1).min() for p in v[skirt]])
        far = skirt[d > 0.2 * 0.151]
    moved = kind != "remeshed"
    if moved:
        v = _transform(v)
    perm = np.random.default_rng(1).permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(v))
    return RT.TargetMesh(v[perm], inv[f]), moved, inv[far], inv[eyes]


def _picked(fm, target: RT.TargetMesh, moved: bool) -> dict[str, int]:
    """Landmarks as a user picks them: the target vertex nearest each documented point."""
    pts = fm.template[list(RT.LANDMARK_POINTS.values())].astype(np.float64)
    _, idx = cKDTree(target.vertices).query(_transform(pts) if moved else pts)
    return dict(zip(RT.LANDMARK_POINTS, (int(i) for i in idx), strict=True))


@pytest.mark.parametrize("kind", ["remeshed", "scaled_rotated", "head"])
def test_bars_on_other_topologies(fm, source, kind):
    """Issue 14's bars: lip-gap r ≥ 0.95, closed where the source closes (≤ 0.5 mm), nothing
    outside the face region moves more than 0.5 mm, separate eyeballs do not move at all."""
    target, moved, far, eyes = _build(fm, kind)
    lm = _picked(fm, target, moved)
    plan = RT.plan_retarget(source.template, target, lm)
    out = plan.apply(source)
    assert np.array_equal(out.vertices, RT.retarget(source, target, lm).vertices)
    units = UNITS if moved else 1.0
    up = ROT[:, 1] if moved else np.array([0.0, 1.0, 0.0])
    assert out.num_vertices == target.num_vertices and np.array_equal(out.faces, target.faces)
    assert np.array_equal(out.template, target.vertices.astype(np.float32))
    gap_t = (out.vertices[:, lm["upper_lip_inner"]] - out.vertices[:, lm["lower_lip_inner"]]) \
        @ up / units * 1000.0
    gap_s = _gap_mm(source.vertices)
    assert gap_s.max() > 15 and (gap_s[CLOSED] <= 0.5).all()  # the source does open and close
    assert np.corrcoef(gap_t, gap_s)[0, 1] >= 0.95
    assert (gap_t[CLOSED] <= 0.5).all(), gap_t[CLOSED].max()
    assert gap_t.max() > 15  # the mouth really opens on the target
    move_mm = np.linalg.norm(out.vertices - out.template, axis=2).max(axis=0) / units * 1000
    if kind == "head":
        assert len(far) > 100 and move_mm[far].max() <= 0.5
        assert len(eyes) and not np.isin(eyes, plan.active).any()  # rigid separate parts
        assert (move_mm[eyes] == 0).all()
    rep = out.meta["retarget"]
    assert rep["method"] == "landmarks" and rep["landmarks"] == len(RT.LANDMARK_POINTS)
    assert rep["landmark_rms_rel"] < 0.01 and rep["closest_rms_rel"] < 0.01
    assert rep["face_coverage"] > 0.95 and rep["warnings"] == []
    assert rep["rigid_components"] == (2 if kind == "head" else 0)
    json.dumps(out.meta)


def test_identity_topology_is_a_frame_change(fm, source):
    """Same topology without landmarks: vertex i is vertex i and the motion is the source's,
    rotated and scaled by the similarity (a rigidly moved copy has no local rotation)."""
    target = RT.TargetMesh(fm.template.astype(np.float64) @ ROT.T * UNITS + SHIFT, fm.faces)
    out = RT.retarget(source, target)
    assert out.meta["retarget"]["method"] == "identity"
    expect = source.motion.astype(np.float64) @ ROT.T * UNITS
    assert np.allclose(out.motion, expect, atol=1e-4 * UNITS * 1e-3)
    other = RT.TargetMesh(*_permute(target.vertices, target.faces.astype(np.int64), 0))
    assert RT.retarget(source, other).meta["retarget"]["method"] == "auto"  # not the identity


def test_plan_reused_and_vectorised(fm, source):
    """One plan serves several clips; 1800 frames onto the 2.4k-vertex head take < 1.5 s."""
    target, moved, _, _ = _build(fm, "head")
    plan = RT.plan_retarget(source.template, target, _picked(fm, target, moved))
    long = source.replace(vertices=np.tile(source.vertices, (20, 1, 1)),
                          coefficients=np.tile(source.coefficients, (20, 1)))
    t0 = time.perf_counter()
    out = plan.apply(long)
    assert time.perf_counter() - t0 < 1.5
    assert np.array_equal(out.vertices[:90], plan.apply(source).vertices)


def test_report_and_pc2_round_trip(tmp_path, fm, source):
    target, moved, _, _ = _build(fm, "scaled_rotated")
    plan = RT.plan_retarget(source.template, target, _picked(fm, target, moved))
    rep = RT.write_report(plan.report, tmp_path / "retarget.json")
    assert json.loads(rep.read_text())["face_coverage"] > 0.95
    out = plan.apply(source)
    p = write_pc2(out, tmp_path / "anim.pc2")
    raw = p.read_bytes()
    assert raw[:12] == PC2_MAGIC and len(raw) == 32 + 12 * out.num_frames * out.num_vertices
    assert np.frombuffer(raw[12:20], "<i4").tolist() == [1, out.num_vertices]  # version, points
    assert np.frombuffer(raw[20:28], "<f4").tolist() == [0.0, 1.0]  # start frame, frame step
    assert np.frombuffer(raw[28:32], "<i4").tolist() == [out.num_frames]
    pts, start, rate = read_pc2(p)
    assert np.array_equal(pts, out.vertices) and (start, rate) == (0.0, 1.0)
    with pytest.raises(InputError, match="exists"):
        write_pc2(out, p)
    write_pc2(out, p, force=True)


def test_files_end_to_end(tmp_path, fm, source):
    """OBJ + landmarks JSON in, point cache out: the cache's vertex i is the file's ``v`` i."""
    target, moved, _, _ = _build(fm, "head")
    trimesh.Trimesh(target.vertices, target.faces, process=False).export(tmp_path / "head.obj")
    (tmp_path / "lm.json").write_text(json.dumps(_picked(fm, target, moved)))
    loaded = RT.load_target(tmp_path / "head.obj")
    out = RT.retarget(source, loaded, RT.read_landmarks(tmp_path / "lm.json", loaded))
    assert out.meta["target"] == str(tmp_path / "head.obj") and out.units == "target"
    pts, _, _ = read_pc2(write_pc2(out, tmp_path / "head.pc2"))
    assert np.allclose(pts[0], target.vertices, atol=1e-5 * UNITS)  # frame 0 = rest, same order


# ------------------------------------------------------------------------------------ errors

def _obj(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_load_target_formats(tmp_path, fm):
    m = trimesh.Trimesh(fm.template, fm.faces, process=False)
    m.export(tmp_path / "face.ply")
    t = RT.load_target(tmp_path / "face.ply")
    assert np.allclose(t.vertices, fm.template) and np.array_equal(t.faces, fm.faces)
    # glb: two meshes of a scene, one moved by its node transform, joined in world space
    a, b = trimesh.creation.box(), trimesh.creation.icosphere(1)
    scene = trimesh.Scene()
    scene.add_geometry(a)
    scene.add_geometry(b, transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    scene.export(tmp_path / "two.glb")
    g = RT.load_target(tmp_path / "two.glb")
    assert g.num_vertices == len(a.vertices) + len(b.vertices) and g.units == "m"
    assert g.vertices[:, 0].max() > 5.5
    # OBJ vertex order is the file's even with UV seams (a point cache relies on it)
    o = RT.load_target(_obj(tmp_path / "seam.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n"
                            "vt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt .5 .5\n"
                            "f 1/1 2/2 3/3\nf 2/5 4/4 3/3\n"))
    assert o.num_vertices == 4 and o.faces.tolist() == [[0, 1, 2], [1, 3, 2]]


@pytest.mark.parametrize("name, content, message", [
    ("missing.obj", None, "no such file"),
    ("empty.obj", "", "file is empty"),
    ("head.fbx", "x", "unsupported mesh format"),
    ("cloud.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "point cloud"),
    ("nan.obj", "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
    ("junk.ply", "ply\nformat nonsense\n", "not a readable mesh"),
    ("line.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero area"),
])
def test_bad_targets(tmp_path, name, content, message):
    p = tmp_path / name
    if content is not None:
        p.write_text(content)
    with pytest.raises(InputError, match=message) as e:
        RT.load_target(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)


def test_point_cloud_ply_and_vertex_limit(tmp_path, fm):
    trimesh.PointCloud(fm.template).export(tmp_path / "cloud.ply")
    with pytest.raises(InputError, match="point cloud"):
        RT.load_target(tmp_path / "cloud.ply")
    trimesh.Trimesh(fm.template, fm.faces, process=False).export(tmp_path / "face.obj")
    with pytest.raises(InputError, match="468 vertices is more than the limit of 100"):
        RT.load_target(tmp_path / "face.obj", max_vertices=100)


def test_landmark_files(tmp_path, fm):
    target, _, _, _ = _build(fm, "remeshed")
    lm = _picked(fm, target, False)
    (tmp_path / "lm.json").write_text(json.dumps(lm))
    assert RT.read_landmarks(tmp_path / "lm.json", target) == lm
    txt = "# one index per documented point\n" + "\n".join(str(i) for i in lm.values())
    (tmp_path / "lm.txt").write_text(txt.replace(str(lm["chin"]), "-1", 1))
    got = RT.read_landmarks(tmp_path / "lm.txt", target)
    assert "chin" not in got and len(got) == len(lm) - 1
    bad = {
        "name.json": ({**lm, "nose": 3}, "unknown landmark name 'nose'"),
        "range.json": ({"chin": 10 ** 6, **{k: lm[k] for k in list(lm)[:4]}}, "chin: vertex"),
        "float.json": ({"chin": 1.5}, "chin: vertex index must be an integer"),
        "twice.json": ({"chin": 5, "nose_tip": 5, "forehead_top": 1, "subnasale": 2},
                       "chin: vertex 5 is already nose_tip"),
        "few.json": ({"chin": 5, "nose_tip": 6}, "only 2 landmarks"),
    }
    for fname, (content, message) in bad.items():
        (tmp_path / fname).write_text(json.dumps(content))
        with pytest.raises(InputError, match=message) as e:
            RT.read_landmarks(tmp_path / fname, target)
        assert fname in str(e.value)
    (tmp_path / "short.txt").write_text("1 2 3")
    with pytest.raises(InputError, match="has 3 indices, expected 25"):
        RT.read_landmarks(tmp_path / "short.txt", target)
    (tmp_path / "word.txt").write_text(" ".join(["1"] * 24 + ["x"]))
    with pytest.raises(InputError, match="jaw_left: 'x' is not an integer"):
        RT.read_landmarks(tmp_path / "word.txt", target)


def test_swapped_or_collinear_landmarks(fm, source):
    """Left/right swapped picks are reported (the best fit is a mirror image); two points (on
    one line) cannot fix a similarity."""
    target, moved, _, _ = _build(fm, "head")
    lm = _picked(fm, target, moved)
    swap = {k: lm[k.replace("left", "@").replace("right", "left").replace("@", "right")]
            for k in lm}
    rep = RT.plan_retarget(source.template, target, swap).report
    assert any("mirrored" in w for w in rep.warnings)
    assert json.loads(json.dumps(rep.to_dict(), allow_nan=False))["method"] == "landmarks"
    with pytest.raises(InputError, match="2 landmarks on one line"):
        RT.plan_retarget(source.template, target, {k: lm[k] for k in ("nose_tip", "chin")})


def test_degenerate_targets_and_sources(fm, source):
    """A collapsed target, collapsed landmarks, a source in other units: one-line errors."""
    flat = RT.TargetMesh(np.zeros_like(fm.template, dtype=np.float64), fm.faces, "flat.obj")
    with pytest.raises(InputError, match="spans no area"):
        RT.plan_retarget(source.template, flat)
    target, moved, _, _ = _build(fm, "remeshed")
    one = dict.fromkeys(RT.LANDMARK_POINTS, 0)
    with pytest.raises(InputError, match="landmarks span no area"):
        RT.plan_retarget(source.template, target, one)
    with pytest.raises(InputError, match="metres"):
        RT.retarget(source.replace(units="cm"), target, _picked(fm, target, moved))
    with pytest.raises(InputError, match="face model's 468 vertices"):
        RT.plan_retarget(source.template[:100], target, _picked(fm, target, moved))


def test_source_must_be_on_the_face_model(fm, source):
    target, moved, _, _ = _build(fm, "scaled_rotated")
    other = MeshSequence(source.vertices[:, :100], np.zeros((0, 3), np.int32), 30.0,
                         source.template[:100])
    with pytest.raises(InputError, match="face model's topology"):
        RT.retarget(other, target, _picked(fm, target, moved))


# --------------------------------------------------------------------------------------- CLI


def _cli_files(tmp_path: Path, fm, source) -> tuple[Path, Path, Path]:
    target, moved, _, _ = _build(fm, "head")
    head = tmp_path / "head.obj"
    trimesh.Trimesh(target.vertices, target.faces, process=False).export(head)
    lm = tmp_path / "lm.json"
    lm.write_text(json.dumps(_picked(fm, target, moved)))
    seq = tmp_path / "anim.npz"
    source.save(seq)
    return seq, head, lm


def test_cli_retarget(tmp_path, fm, source, device):
    from typer.testing import CliRunner

    from stylespeaker.cli.main import app

    seq, head, lm = _cli_files(tmp_path, fm, source)
    run = CliRunner()
    out = tmp_path / "out" / "head.pc2"
    out.parent.mkdir()
    r = run.invoke(app, ["retarget", str(seq), "--target", str(head), "--landmarks", str(lm),
                         "-o", str(out), "--device", device])
    assert r.exit_code == 0, r.output
    pts, _, _ = read_pc2(out)
    assert pts.shape == (source.num_frames, len(RT.load_target(head).vertices), 3)
    rep = json.loads((out.parent / "retarget.json").read_text())
    assert rep["warnings"] == [] and 0 < rep["target_coverage"] <= 1
    npz = tmp_path / "out" / "head.npz"     # the report exists now: --force needed
    r = run.invoke(app, ["retarget", str(seq), "--target", str(head), "--landmarks", str(lm),
                         "-o", str(npz)])
    assert r.exit_code == 1 and "retarget.json" in r.stderr and not npz.exists()
    glb = tmp_path / "g" / "head.glb"      # the rig moved onto the head as morph targets
    glb.parent.mkdir()
    r = run.invoke(app, ["retarget", str(seq), "--target", str(head), "--landmarks", str(lm),
                         "-o", str(glb)])
    assert r.exit_code == 0, r.output
    gltf = _glb_json(glb)
    prim = gltf["meshes"][0]["primitives"][0]
    n = len(RT.load_target(head).vertices)
    assert gltf["accessors"][prim["attributes"]["POSITION"]]["count"] == n
    assert len(prim["targets"]) == len(fm.shape_names)
    for bad, msg in ((["-o", str(tmp_path / "x.mp3")], "unknown format"),
                     (["-o", str(tmp_path / "y.npz"), "--landmarks", str(seq)], "anim.npz")):
        args = ["retarget", str(seq), "--target", str(head), *bad]
        if "--landmarks" not in bad:
            args += ["--landmarks", str(lm)]
        r = run.invoke(app, args)
        assert r.exit_code in (1, 2) and msg in r.output, r.output
        assert "Traceback" not in r.output
    ball = tmp_path / "ball.obj"     # no face to find automatically: the views and the way out
    trimesh.creation.icosphere(3).export(ball)
    r = run.invoke(app, ["retarget", str(seq), "--target", str(ball), "-o",
                         str(tmp_path / "z.npz")])
    assert r.exit_code == 1 and "no face found" in r.stderr and "--landmarks" in r.stderr
    assert "Traceback" not in r.output and not (tmp_path / "z.npz").exists()


def test_cli_animate_onto_target(tmp_path, fm, source, tiny_run, device):
    """``animate --target``: the speech animated on the user's head, every frame with the
    target's own vertices and faces, and the report beside the output."""
    import soundfile as sf
    from typer.testing import CliRunner

    from stylespeaker.adapt.extract import extract_style
    from stylespeaker.cli.main import app
    from stylespeaker.reconstruction.mesh_sequence import load_mesh_sequence

    _, head, lm = _cli_files(tmp_path, fm, source)
    style = extract_style([source], tiny_run / "best", device=device).save(tmp_path / "s.json")
    t = np.arange(8000) / 16000
    sf.write(tmp_path / "a.wav", (0.3 * np.sin(2 * np.pi * 180 * t)).astype(np.float32), 16000)
    out = tmp_path / "o" / "anim.npz"
    out.parent.mkdir()
    common = ["--style", str(style), "--checkpoint", str(tiny_run / "best"), "--device", device,
              "--target", str(head)]
    r = CliRunner().invoke(app, ["animate", str(tmp_path / "a.wav"), "-o", str(out), *common,
                                 "--landmarks", str(lm), "-q"])
    assert r.exit_code == 0, r.output
    seq, mesh = load_mesh_sequence(out), RT.load_target(head)
    assert seq.num_frames == 15 and seq.vertices.shape[1:] == mesh.vertices.shape
    np.testing.assert_array_equal(seq.faces, mesh.faces)
    assert (out.parent / "retarget.json").is_file()
    glb = tmp_path / "g" / "anim.glb"
    glb.parent.mkdir()
    r = CliRunner().invoke(app, ["animate", str(tmp_path / "a.wav"), "-o", str(glb), *common,
                                 "--landmarks", str(lm), "-q"])
    assert r.exit_code == 0, r.output
    anim = _glb_json(glb)["animations"][0]
    assert anim["channels"][0]["target"]["path"] == "weights"
    csv = tmp_path / "c" / "anim.csv"      # ARKit weights fitted on the source first
    csv.parent.mkdir()
    r = CliRunner().invoke(app, ["animate", str(tmp_path / "a.wav"), "-o", str(csv), *common,
                                 "--landmarks", str(lm), "-q"])
    assert r.exit_code == 0, r.output
    assert len(csv.read_text().splitlines()) == 1 + 15
    rep = json.loads((csv.parent / "retarget.json").read_text())
    assert rep["source"] == str(style)


def _glb_json(path: Path) -> dict:
    """The JSON chunk of a .glb (glTF 2.0 binary)."""
    import struct

    raw = path.read_bytes()
    assert raw[:4] == b"glTF"
    n, kind = struct.unpack_from("<II", raw, 12)
    assert kind == 0x4E4F534A
    return json.loads(raw[20:20 + n])


@pytest.mark.parametrize("kind", ["scaled_rotated", "head"])
def test_rig_on_target_plays_back_the_retargeted_motion(fm, source, kind):
    """The rig moved onto the head, animated with the source's rig weights (what the glb
    carries), gives the retargeted vertices: the transfer is linear."""
    target, moved, _, _ = _build(fm, kind)
    plan = RT.plan_retarget(source.template, target, _picked(fm, target, moved))
    rig = plan.rig_on_target()
    assert rig.shapes.shape == (len(fm.shape_names), len(target.vertices), 3)
    out = plan.apply(source)
    played = out.template[None] + np.einsum("tk,kvc->tvc", source.coefficients, rig.shapes)
    scale = np.ptp(target.vertices, axis=0).max()
    assert np.abs(played - out.vertices).max() < 1e-5 * scale
    assert np.abs(rig.shapes).max() > 1e-3 * scale          # the shapes really move the face
    seq = RT.with_rig_weights(source.replace(coefficients=None, coefficient_names=None))
    assert seq.coefficients.shape == (source.num_frames, len(fm.shape_names))
