"""MeshSequence: the type, the .npz contract, resampling, exports and bad input."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.mesh_sequence import (
    MeshSequence,
    load_mesh_sequence,
)

T, V = 12, 7  # deliberately not 468: nothing may assume the MediaPipe topology
FACES = np.array([[0, 1, 2], [0, 2, 3], [3, 4, 5], [1, 4, 5]], dtype=np.int64)  # 6 unreferenced


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _poses(n: int, fps: float, mirror: bool = False) -> np.ndarray:
    """Similarities with angle, scale and translation linear in time (t = i / fps)."""
    out = np.zeros((n, 4, 4))
    flip = np.diag([1.0, -1.0, 1.0]) if mirror else np.eye(3)  # image y points down
    for i in range(n):
        t = i / fps
        out[i, :3, :3] = (2000 + 300 * t) * _rot_z(0.1 + 0.9 * t) @ flip
        out[i, :3, 3] = [320 + 50 * t, 240 - 30 * t, 10 * t]
        out[i, 3, 3] = 1
    return out


def make_seq(n: int = T, fps: float = 30.0, full: bool = True, linear: bool = False,
             seed: int = 0) -> MeshSequence:
    rng = np.random.default_rng(seed)
    template = rng.normal(scale=0.05, size=(V, 3))
    t = np.arange(n) / fps
    if linear:  # motion linear in time: reproduced exactly by linear resampling
        vel = rng.normal(scale=0.01, size=(V, 3))
        verts = template[None] + t[:, None, None] * vel[None]
    else:
        verts = template[None] + rng.normal(scale=0.002, size=(n, V, 3))
    kw = {}
    if full:
        valid = np.ones(n, dtype=bool)
        valid[n // 2] = False
        lm = 100 + 5 * t[:, None, None] + np.arange(5 * 3).reshape(1, 5, 3)
        coef = np.stack([t, 2 * t, 1 - t], axis=1)
        kw = dict(valid=valid, pose=_poses(n, fps), landmarks=lm, coefficients=coef,
                  coefficient_names=["jawOpen", "mouthClose", "eyeBlinkLeft"],
                  meta={"source": "clip.mp4", "face_model": "test", "n": 3})
    return MeshSequence(vertices=verts, faces=FACES, fps=fps, template=template, **kw)


# ----------------------------------------------------------------------------------- type

def test_normalises_dtypes_and_properties() -> None:
    s = make_seq()
    assert s.vertices.dtype == np.float32 and s.template.dtype == np.float32
    assert s.faces.dtype == np.int32 and s.pose.dtype == np.float32
    assert s.landmarks.dtype == np.float32 and s.coefficients.dtype == np.float32
    assert isinstance(s.fps, float) and s.coefficient_names == ("jawOpen", "mouthClose",
                                                                "eyeBlinkLeft")
    assert s.num_frames == T and s.num_vertices == V and len(s) == T
    assert s.duration == pytest.approx(T / 30)
    np.testing.assert_allclose(s.times, np.arange(T) / 30)
    np.testing.assert_allclose(s.motion, s.vertices - s.template[None])
    assert s.valid_mask.sum() == T - 1
    assert make_seq(full=False).valid_mask.all()
    assert "T=12" in repr(s)


@pytest.mark.parametrize("change, match", [
    (dict(vertices=np.zeros((T, V))), "vertices must have shape"),
    (dict(vertices=np.zeros((T, V, 2))), "vertices must have shape"),
    (dict(vertices=np.zeros((0, V, 3))), "no frames"),
    (dict(vertices=np.full((T, V, 3), np.nan)), "non-finite"),
    (dict(vertices=np.full((T, V, 3), 1e300)), "non-finite"),  # overflows float32
    (dict(vertices=np.zeros((T, V, 3), dtype=bool)), "real numbers"),
    (dict(vertices=np.full((T, V, 3), "a")), "real numbers"),
    (dict(template=np.zeros((V + 1, 3))), "template has 8 vertices"),
    (dict(faces=np.array([[0, 1, V]])), "outside"),
    (dict(faces=np.array([[0, -1, 2]])), "outside"),
    (dict(faces=np.array([[0.0, 1.0, 2.0]])), "integers"),
    (dict(faces=np.array([0, 1, 2])), "faces must have shape"),
    (dict(fps=0), "fps"),
    (dict(fps=-25.0), "fps"),
    (dict(fps=float("nan")), "fps"),
    (dict(fps=True), "fps"),
    (dict(units=""), "units"),
    (dict(valid=np.ones(T - 1, dtype=bool)), "valid"),
    (dict(valid=np.full(T, 2)), "valid"),
    (dict(pose=np.zeros((T, 3, 4))), "pose"),
    (dict(pose=np.zeros((T - 1, 4, 4))), "pose has 11 frames"),
    (dict(landmarks=np.zeros((T + 1, 5, 3))), "landmarks has 13 frames"),
    (dict(coefficient_names=["a", "b"]), "2 names"),
    (dict(coefficient_names=["a", "a", "b"]), "repeats a"),
    (dict(coefficients=None), "without coefficients"),
    (dict(meta={"x": object()}), "JSON"),
    (dict(meta=[1]), "dict"),
])
def test_constructor_refuses(change: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_seq().replace(**change)


def test_slice_and_replace() -> None:
    s = make_seq()
    a = s[2:8]
    assert a.num_frames == 6 and a.fps == s.fps
    np.testing.assert_array_equal(a.vertices, s.vertices[2:8])
    np.testing.assert_array_equal(a.valid, s.valid[2:8])
    np.testing.assert_array_equal(a.pose, s.pose[2:8])
    np.testing.assert_array_equal(a.landmarks, s.landmarks[2:8])
    np.testing.assert_array_equal(a.coefficients, s.coefficients[2:8])
    b = s.slice(0, None, 2)
    assert b.num_frames == 6 and b.fps == 15.0
    with pytest.raises(ValueError, match="no frames"):
        s[5:5]
    with pytest.raises(TypeError):
        s[3]  # type: ignore[index]
    w = s.with_vertices(s.vertices * 2)
    np.testing.assert_allclose(w.vertices, s.vertices * 2)
    assert w.pose is s.pose  # untouched fields are shared, not re-derived
    with pytest.raises(ValueError, match="valid has"):
        s.with_vertices(s.vertices[:3])  # extras would no longer match T
    c = s.copy()
    assert c == s and c.vertices is not s.vertices


# ----------------------------------------------------------------------------- npz format

def test_round_trip_full_and_minimal(tmp_path: Path) -> None:
    for full in (True, False):
        s = make_seq(full=full)
        p = tmp_path / f"seq_{full}.npz"
        assert s.save(p) == p
        back = load_mesh_sequence(p)
        assert back == s
        assert MeshSequence.load(p) == s
        if not full:
            assert back.valid is None and back.pose is None and back.meta == {}


def test_file_keys_and_dtypes_are_the_contract(tmp_path: Path) -> None:
    p = tmp_path / "seq.npz"
    make_seq().save(p)
    with np.load(p, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    expected = {
        "version": (np.int64, ()), "vertices": (np.float32, (T, V, 3)),
        "faces": (np.int32, (4, 3)), "fps": (np.float64, ()), "template": (np.float32, (V, 3)),
        "valid": (np.bool_, (T,)), "pose": (np.float32, (T, 4, 4)),
        "landmarks": (np.float32, (T, 5, 3)), "coefficients": (np.float32, (T, 3)),
    }
    assert set(a) == set(expected) | {"units", "coefficient_names", "meta"}
    for k, (dtype, shape) in expected.items():
        assert a[k].dtype == dtype and a[k].shape == shape, k
    assert int(a["version"]) == 1 and float(a["fps"]) == 30.0
    for k in ("units", "meta", "coefficient_names"):  # fixed-width unicode, never object
        assert a[k].dtype.kind == "U", k
    assert a["units"].shape == () and str(a["units"]) == "m"
    assert a["meta"].shape == () and '"source": "clip.mp4"' in str(a["meta"])
    assert a["coefficient_names"].shape == (3,)

    make_seq(full=False).save(tmp_path / "min.npz")
    with np.load(tmp_path / "min.npz", allow_pickle=False) as z:
        assert set(z.files) == {"version", "vertices", "faces", "fps", "template", "units"}


def test_save_writes_exactly_the_given_name(tmp_path: Path) -> None:
    p = tmp_path / "animation.seq"  # no .npz suffix: numpy must not append one
    make_seq(full=False).save(p)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["animation.seq"]
    assert load_mesh_sequence(p) == make_seq(full=False)


def test_load_converts_float64_and_ignores_unknown_keys(tmp_path: Path) -> None:
    s = make_seq(full=False)
    a = s.to_arrays()
    a["vertices"] = a["vertices"].astype(np.float64)
    a["faces"] = a["faces"].astype(np.int64)
    a["fps"] = np.array(30)  # an int scalar is a fine frame rate
    a["future_field"] = np.arange(3)
    p = tmp_path / "x.npz"
    np.savez(p, **a)
    back = load_mesh_sequence(p)
    assert back.vertices.dtype == np.float32 and back.faces.dtype == np.int32
    assert back == s and not hasattr(back, "future_field")


def test_existing_output_needs_force(tmp_path: Path) -> None:
    p = tmp_path / "seq.npz"
    p.write_bytes(b"keep me")
    with pytest.raises(InputError, match="exists") as e:
        make_seq().save(p)
    assert str(p) in str(e.value) and p.read_bytes() == b"keep me"
    make_seq().save(p, force=True)
    assert load_mesh_sequence(p) == make_seq()


def test_failed_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from stylespeaker.reconstruction import mesh_sequence as ms

    def broken(fh, arrays):  # writes half a file, then fails
        fh.write(b"PK\x03\x04 half")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(ms, "_write_npz", broken)
    with pytest.raises(RuntimeError):
        make_seq().save(tmp_path / "seq.npz")
    assert list(tmp_path.iterdir()) == []


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    good = tmp_path / "good.npz"
    make_seq().save(good)
    raw = good.read_bytes()
    arrays = make_seq(full=False).to_arrays()
    cases: dict[str, tuple[Path, str]] = {}

    def add(name: str, match: str, data: bytes | None = None, **arr: np.ndarray | None) -> None:
        p = tmp_path / f"{name}.npz"
        if data is not None:
            p.write_bytes(data)
        else:
            a = {**arrays, **arr}
            np.savez(p, **{k: v for k, v in a.items() if v is not None})
        cases[name] = (p, match)

    cases["missing"] = (tmp_path / "nope.npz", "no such file")
    (tmp_path / "folder.npz").mkdir()
    cases["folder"] = (tmp_path / "folder.npz", "is a folder")
    add("empty", "empty", data=b"")
    add("truncated", "truncated or corrupt", data=raw[: len(raw) // 2])
    add("text", "not a MeshSequence .npz", data=b"hello, I am text\n")
    npy = tmp_path / "array.npz"
    np.save(npy.with_suffix(".npy"), np.zeros(3))
    npy.write_bytes(npy.with_suffix(".npy").read_bytes())
    cases["npy"] = (npy, "is a .npy array")
    add("no_vertices", "missing required key.*vertices", vertices=None)
    add("no_vertices_units", "vertices, units", vertices=None, units=None)
    add("version2", "unsupported MeshSequence format version 2", version=np.array(2))
    add("shape", "vertices must have shape", vertices=np.zeros((T, V * 3), np.float32))
    add("nan", "vertices contains 1 non-finite", vertices=np.where(
        np.arange(T * V * 3).reshape(T, V, 3) == 5, np.nan, arrays["vertices"]))
    add("template_v", "template has 6 vertices", template=np.zeros((V - 1, 3), np.float32))
    add("str_vertices", "vertices must be real numbers",
        vertices=np.full((T, V, 3), "x"))
    add("bool_vertices", "vertices must be real numbers",
        vertices=np.zeros((T, V, 3), bool))
    add("float_faces", "faces must be integers", faces=FACES.astype(np.float32))
    add("bad_faces", "outside", faces=FACES + V)
    add("units_bytes", "'units' must be a unicode string", units=np.array(b"m"))
    add("fps_vec", "'fps' must be a numeric scalar", fps=np.array([30.0, 30.0]))
    add("meta_json", "not valid JSON", meta=np.array("{oops"))
    add("valid_int", "'valid' must be bool", valid=np.ones(T, np.int8))
    # an object array needs pickle: write it with allow_pickle=True, as a careless tool would
    obj = tmp_path / "object.npz"
    np.savez(obj, **{**arrays, "coefficient_names": np.array(["a", None], dtype=object)})
    cases["object"] = (obj, "object array .*pickle")
    return cases


BAD_CASES = ["missing", "folder", "empty", "truncated", "text", "npy", "no_vertices",
             "no_vertices_units", "version2", "shape", "nan", "template_v", "str_vertices",
             "bool_vertices", "float_faces", "bad_faces", "units_bytes", "fps_vec", "meta_json",
             "valid_int", "object"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_is_one_line_input_error(tmp_path: Path, case: str) -> None:
    path, match = _bad_files(tmp_path)[case]
    with pytest.raises(InputError, match=match) as e:
        load_mesh_sequence(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg


def test_corrupt_member_is_input_error(tmp_path: Path) -> None:
    """A zip whose central directory is fine but whose data is damaged (CRC/zlib error)."""
    p = tmp_path / "seq.npz"
    make_seq().save(p)
    with zipfile.ZipFile(p) as z:
        info = z.getinfo("vertices.npy")
    raw = bytearray(p.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 10
    raw[start:start + 40] = bytes(40)
    p.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="truncated or corrupt file: cannot read 'vertices'"):
        load_mesh_sequence(p)


# ------------------------------------------------------------------------------- resample

@pytest.mark.parametrize("fps_out", [60.0, 50.0, 25.0, 20.0, 7.5, 29.97])
def test_resample_reproduces_linear_motion(fps_out: float) -> None:
    s = make_seq(n=31, fps=30.0, linear=True)
    r = s.resample(fps_out)
    n = int(np.floor(30 * fps_out / 30.0 + 1e-6)) + 1  # covers [0, (T-1)/fps_src] = [0, 1 s]
    assert r.num_frames == n and r.fps == fps_out
    assert r.times[-1] <= s.times[-1] + 1e-9
    t = r.times
    vel = (s.vertices[1] - s.vertices[0]).astype(np.float64) * 30.0
    expected = s.template[None].astype(np.float64) + t[:, None, None] * vel[None]
    np.testing.assert_allclose(r.vertices, expected, atol=1e-6)
    np.testing.assert_allclose(r.landmarks, 100 + 5 * t[:, None, None]
                               + np.arange(15).reshape(1, 5, 3), atol=1e-3)
    np.testing.assert_allclose(r.coefficients, np.stack([t, 2 * t, 1 - t], 1), atol=1e-6)
    assert r.coefficient_names == s.coefficient_names and r.meta == s.meta
    np.testing.assert_array_equal(r.template, s.template)


def test_resample_same_fps_is_a_copy_and_num_frames() -> None:
    s = make_seq()
    c = s.resample(30.0)
    assert c == s and c.vertices is not s.vertices
    r = s.resample(60.0, num_frames=2 * T)  # match e.g. audio length: hold the last frame
    assert r.num_frames == 2 * T
    np.testing.assert_array_equal(r.vertices[-1], s.vertices[-1])
    np.testing.assert_array_equal(r.vertices[0], s.vertices[0])
    with pytest.raises(ValueError):
        s.resample(0)


def test_resample_valid_rule() -> None:
    s = make_seq(n=10, fps=30.0, full=False)
    valid = np.ones(10, dtype=bool)
    valid[3] = False
    s = s.replace(valid=valid)
    up = s.resample(60.0)  # output j at source position j / 2
    assert up.num_frames == 19
    # 5 -> 2.5 (blends 2, 3), 6 -> 3 (frame 3 alone), 7 -> 3.5 (3, 4); 4 -> 2 is exactly frame 2
    assert np.flatnonzero(~up.valid).tolist() == [5, 6, 7]
    down = s.resample(20.0)  # output j at source position 1.5 j
    # 1 -> 1.5 (1, 2) valid, 2 -> 3.0 exactly frame 3 -> invalid, 3 -> 4.5 (4, 5) valid
    assert np.flatnonzero(~down.valid).tolist() == [2]
    odd = s.resample(25.0)  # position 1.2 j: 2 -> 2.4 (2, 3), 3 -> 3.6 (3, 4)
    assert np.flatnonzero(~odd.valid).tolist() == [2, 3]
    assert s.replace(valid=None).resample(25.0).valid is None


@pytest.mark.parametrize("mirror", [False, True])
def test_resample_pose_is_a_similarity(mirror: bool) -> None:
    s = make_seq(n=16, fps=30.0).replace(pose=_poses(16, 30.0, mirror=mirror))
    r = s.resample(45.0)
    expected = _poses(r.num_frames, 45.0, mirror=mirror)  # angle/scale/translation linear
    np.testing.assert_allclose(r.pose, expected, rtol=1e-5, atol=1e-2)
    A = r.pose[:, :3, :3].astype(np.float64)
    scale = np.linalg.norm(A[:, :, 0], axis=1)
    Rm = A / scale[:, None, None]
    np.testing.assert_allclose(Rm @ np.swapaxes(Rm, 1, 2), np.broadcast_to(np.eye(3), Rm.shape),
                               atol=1e-5)
    assert np.all(np.sign(np.linalg.det(A)) == (-1 if mirror else 1))
    np.testing.assert_array_equal(r.pose[0], s.pose[0])  # coincident sample: copied exactly


def test_resample_pose_rotation_midpoint_not_shrunk() -> None:
    """Blending 0 and 90 degrees must give 45 degrees at unit scale, not a shrunk matrix."""
    pose = np.zeros((2, 4, 4))
    pose[0, :3, :3] = _rot_z(0.0)
    pose[1, :3, :3] = _rot_z(np.pi / 2)
    pose[:, 3, 3] = 1
    s = make_seq(n=2, fps=1.0, full=False).replace(pose=pose)
    r = s.resample(2.0)
    np.testing.assert_allclose(r.pose[1, :3, :3], _rot_z(np.pi / 4), atol=1e-6)


# -------------------------------------------------------------------------------- exports

def test_faceformer_npy_round_trip(tmp_path: Path) -> None:
    s = make_seq()
    p = tmp_path / "seq.npy"
    s.to_faceformer_npy(p)
    a = np.load(p, allow_pickle=False)
    assert a.shape == (T, V * 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a[2, 3:6], s.vertices[2, 1])
    back = MeshSequence.from_faceformer_npy(p, s.template, s.faces, fps=30.0)
    np.testing.assert_array_equal(back.vertices, s.vertices)
    assert back.fps == 30.0 and back.units == "m"
    with pytest.raises(InputError, match="exists"):
        s.to_faceformer_npy(p)


def test_faceformer_npy_bad_input(tmp_path: Path) -> None:
    s = make_seq(full=False)
    p = tmp_path / "seq.npy"
    np.save(p, s.vertices.reshape(T, -1))
    with pytest.raises(InputError, match="template has 8 vertices") as e:
        MeshSequence.from_faceformer_npy(p, np.zeros((V + 1, 3)), s.faces, fps=30)
    assert str(e.value).startswith(str(p))
    np.save(p, np.zeros((T, 5)))
    with pytest.raises(InputError, match="rows have 5 values"):
        MeshSequence.from_faceformer_npy(p, s.template, s.faces, fps=30)
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match=str(p)):
        MeshSequence.from_faceformer_npy(p, s.template, s.faces, fps=30)
    z = tmp_path / "seq2.npy"
    s.save(z)
    with pytest.raises(InputError, match="not a .npy array"):
        MeshSequence.from_faceformer_npy(z, s.template, s.faces, fps=30)
    with pytest.raises(InputError, match="no such file"):
        MeshSequence.from_faceformer_npy(tmp_path / "none.npy", s.template, s.faces, fps=30)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_export_frames_keeps_vertex_order(tmp_path: Path, fmt: str) -> None:
    import trimesh

    s = make_seq(n=3)
    out = tmp_path / "frames"
    s.export_frames(out, fmt=fmt)
    files = sorted(out.iterdir())
    assert [f.name for f in files] == [f"frame_{i:06d}.{fmt}" for i in range(3)]
    for i, f in enumerate(files):
        m = trimesh.load(f, process=False, maintain_order=True, force="mesh")
        assert m.vertices.shape == (V, 3)  # the unreferenced vertex 6 is kept
        np.testing.assert_allclose(m.vertices, s.vertices[i], atol=1e-6)
        np.testing.assert_array_equal(m.faces, s.faces)
    with pytest.raises(InputError, match="exists"):
        s.export_frames(out, fmt=fmt)
    s.export_frames(out, fmt=fmt.upper(), force=True)
    with pytest.raises(ValueError, match="unknown frame format"):
        s.export_frames(tmp_path / "x", fmt="stl")


def test_export_frames_failure_leaves_nothing(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import trimesh

    calls = {"n": 0}
    real = trimesh.Trimesh.export

    def flaky(self, *a, **kw):  # the second frame fails
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("boom")
        return real(self, *a, **kw)

    monkeypatch.setattr(trimesh.Trimesh, "export", flaky)
    with pytest.raises(RuntimeError):
        make_seq(n=3).export_frames(tmp_path / "frames")
    assert list(tmp_path.iterdir()) == []


def test_large_float_arrays_are_stored_small_ones_deflated(tmp_path: Path) -> None:
    import zipfile

    seq = make_seq()
    big = np.repeat(seq.vertices, 1 + (1 << 20) // seq.vertices.nbytes, axis=0)
    long = MeshSequence(vertices=big, faces=seq.faces, fps=seq.fps, template=seq.template)
    long.save(tmp_path / "long.npz")
    with zipfile.ZipFile(tmp_path / "long.npz") as zf:
        kinds = {i.filename: i.compress_type for i in zf.infolist()}
    assert kinds["vertices.npy"] == zipfile.ZIP_STORED
    assert kinds["faces.npy"] == zipfile.ZIP_DEFLATED
    back = MeshSequence.load(tmp_path / "long.npz")
    assert np.array_equal(back.vertices, big) and np.array_equal(back.faces, seq.faces)

