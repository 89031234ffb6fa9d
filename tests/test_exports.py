"""Exports of animated sequences (adapt.exports): every format, the glb and csv contents, errors."""

from __future__ import annotations

import csv
import json
import re
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from stylespeaker.adapt import exports as ex
from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

T = 10
FPS = 30.0


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


@pytest.fixture(scope="module")
def coeffs(fm) -> np.ndarray:
    """(T, K) smooth rig weights in [0, 0.6] (a mouth opening and closing, some smiles)."""
    K = fm.num_shapes
    t = np.linspace(0, 1, T)[:, None]
    phase = np.linspace(0, np.pi, K)[None]
    return (0.3 + 0.3 * np.sin(2 * np.pi * t + phase)).astype(np.float32)


@pytest.fixture(scope="module")
def seq(fm, coeffs) -> MeshSequence:
    """A rig-driven sequence on the default topology, *without* coefficients (as animate)."""
    template = fm.template.numpy() + np.float32(0.002)  # a speaker's own neutral face
    v = fm(torch.from_numpy(coeffs), template=torch.from_numpy(template)).numpy()
    return MeshSequence(vertices=v, faces=fm.faces, fps=FPS, template=template)


def _other_topology(with_coeffs: bool = False) -> MeshSequence:
    rng = np.random.default_rng(1)
    tmpl = rng.normal(size=(5, 3)).astype(np.float32)
    v = tmpl[None] + 0.01 * rng.normal(size=(T, 5, 3)).astype(np.float32)
    kw = {}
    if with_coeffs:
        kw = {"coefficients": np.tile(np.array([[0.25, 1.5, -0.5]], np.float32), (T, 1)),
              "coefficient_names": ("jawOpen", "MouthSmileLeft", "notAnArkitShape")}
    return MeshSequence(vertices=v, faces=[[0, 1, 2], [2, 3, 4]], fps=FPS, template=tmpl, **kw)


# ------------------------------------------------------------------------------- glb parsing

def _read_glb(path: Path) -> tuple[dict, bytes]:
    """Parse a GLB by hand (glTF 2.0 section 4.4): header, JSON chunk, BIN chunk."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and data[:4] == b"glTF"
    assert version == 2
    assert length == len(data) and length % 4 == 0
    js_len, js_type = struct.unpack_from("<II", data, 12)
    assert js_type == 0x4E4F534A and js_len % 4 == 0
    doc = json.loads(data[20:20 + js_len].decode("utf-8"))
    off = 20 + js_len
    bin_len, bin_type = struct.unpack_from("<II", data, off)
    assert bin_type == 0x004E4942 and bin_len % 4 == 0
    binary = data[off + 8: off + 8 + bin_len]
    assert off + 8 + bin_len == length
    assert doc["buffers"][0]["byteLength"] <= bin_len
    return doc, binary


def _accessor(doc: dict, binary: bytes, i: int) -> np.ndarray:
    acc = doc["accessors"][i]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = {5126: "<f4", 5123: "<u2", 5125: "<u4"}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    assert start % np.dtype(dtype).itemsize == 0  # alignment the spec requires
    a = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start)
    assert a.nbytes <= view["byteLength"]
    return a.reshape(acc["count"], width) if width > 1 else a


def _check_min_max(doc: dict, binary: bytes, i: int) -> None:
    acc = doc["accessors"][i]
    assert "min" in acc and "max" in acc
    a = _accessor(doc, binary, i).reshape(acc["count"], -1)
    np.testing.assert_allclose(acc["min"], a.min(0), rtol=0, atol=1e-7)
    np.testing.assert_allclose(acc["max"], a.max(0), rtol=0, atol=1e-7)


# --------------------------------------------------------------------------------- formats

def test_resolve_format() -> None:
    assert ex.resolve_format("a/b.GLB") == "glb"
    assert ex.resolve_format("x.Csv") == "csv"
    assert ex.resolve_format("x.mp4", "npz") == "npz"
    assert ex.resolve_format("frames", ".OBJ") == "obj"
    with pytest.raises(ValueError, match="unknown format"):
        ex.resolve_format("x.fbx")
    with pytest.raises(ValueError, match="unknown format"):
        ex.resolve_format("x.npz", "fbx")
    with pytest.raises(ValueError, match="no suffix"):
        ex.resolve_format("frames")


def test_unknown_format_writes_nothing(tmp_path: Path, seq: MeshSequence) -> None:
    with pytest.raises(ValueError):
        ex.export(seq, tmp_path / "x.fbx")
    assert list(tmp_path.iterdir()) == []


def test_npz_npy_frames(tmp_path: Path, seq: MeshSequence) -> None:
    calls: list[tuple[int, int]] = []
    out = ex.export(seq, tmp_path / "a.NPZ", progress=lambda d, n: calls.append((d, n)))
    assert MeshSequence.load(out) == seq
    assert calls == [(T, T)]
    arr = np.load(ex.export(seq, tmp_path / "a.npy"))
    assert arr.shape == (T, seq.num_vertices * 3) and arr.dtype == np.float32
    np.testing.assert_array_equal(arr.reshape(T, -1, 3), seq.vertices)
    for fmt in ("obj", "ply"):
        folder = ex.export(seq, tmp_path / f"frames_{fmt}", fmt)
        files = sorted(folder.iterdir())
        assert [f.name for f in files] == [f"frame_{i:06d}.{fmt}" for i in range(T)]
        m = trimesh.load(files[3], process=False)
        np.testing.assert_allclose(m.vertices, seq.vertices[3], atol=1e-5)


def test_existing_output_needs_force(tmp_path: Path, seq: MeshSequence) -> None:
    for name in ("a.npz", "a.npy", "a.glb", "a.csv", "a.mp4", "a.obj"):
        out = tmp_path / name
        out.mkdir() if name.endswith(".obj") else out.write_bytes(b"old")
        with pytest.raises(InputError, match="exists"):
            ex.export(seq, out)
    ex.export(seq, tmp_path / "a.csv", force=True)
    ex.export(seq, tmp_path / "a.glb", force=True)
    ex.export(seq, tmp_path / "a.obj", force=True)
    assert (tmp_path / "a.csv").read_text().startswith("Timecode,")
    assert len(list((tmp_path / "a.obj").iterdir())) == T
    assert not [p for p in tmp_path.iterdir() if ".part" in p.name]


# --------------------------------------------------------------------------------------- glb

def test_glb_loads_with_trimesh_and_follows_the_spec(tmp_path: Path, seq: MeshSequence,
                                                      fm) -> None:
    out = ex.export(seq, tmp_path / "anim.glb")
    loaded = trimesh.load(out)
    meshes = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    assert len(meshes) == 1
    assert meshes[0].vertices.shape == (seq.num_vertices, 3)
    assert meshes[0].faces.shape == seq.faces.shape

    doc, binary = _read_glb(out)
    assert doc["asset"]["version"] == "2.0"
    K = fm.num_shapes
    mesh = doc["meshes"][0]
    prim = mesh["primitives"][0]
    assert mesh["extras"]["targetNames"] == list(fm.shape_names)
    assert len(mesh["weights"]) == K and len(prim["targets"]) == K
    pos = prim["attributes"]["POSITION"]
    assert doc["accessors"][pos]["count"] == seq.num_vertices
    _check_min_max(doc, binary, pos)
    np.testing.assert_array_equal(_accessor(doc, binary, pos), seq.template)
    normals = _accessor(doc, binary, prim["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    faces = _accessor(doc, binary, prim["indices"]).reshape(-1, 3)
    np.testing.assert_array_equal(faces, seq.faces)
    shapes = np.stack([_accessor(doc, binary, t["POSITION"]) for t in prim["targets"]])
    for t in prim["targets"]:
        _check_min_max(doc, binary, t["POSITION"])
    np.testing.assert_array_equal(shapes, fm.shapes.numpy())

    anim = doc["animations"][0]
    assert anim["channels"] == [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
    sampler = anim["samplers"][0]
    assert sampler["interpolation"] == "LINEAR"
    assert doc["accessors"][sampler["input"]]["count"] == T
    _check_min_max(doc, binary, sampler["input"])
    times = _accessor(doc, binary, sampler["input"])
    np.testing.assert_allclose(times, np.arange(T) / FPS, atol=1e-6)
    assert doc["accessors"][sampler["output"]]["count"] == T * K
    w = _accessor(doc, binary, sampler["output"]).reshape(T, K)
    assert w.min() >= 0 and w.max() <= 1  # bounded fit within the rig's shape bounds

    # The animation the file plays reproduces the sequence's vertices (within the fit).
    played = seq.template[None] + np.einsum("tk,kvc->tvc", w, shapes)
    assert np.abs(played - seq.vertices).max() < 1e-3
    extras = doc["asset"]["extras"]["stylespeaker"]
    assert extras["coefficients"] == "fitted" and extras["residual_mean"] < 1e-4


def test_glb_uses_own_coefficients_by_name(tmp_path: Path, seq: MeshSequence, coeffs,
                                           fm) -> None:
    names = fm.shape_names[::-1]  # another order: matched by name, not position
    s = seq.replace(coefficients=coeffs[:, ::-1], coefficient_names=names)
    doc, binary = _read_glb(ex.write_glb(s, tmp_path / "own.glb"))
    sampler = doc["animations"][0]["samplers"][0]
    w = _accessor(doc, binary, sampler["output"]).reshape(T, fm.num_shapes)
    np.testing.assert_array_equal(w, coeffs)
    extras = doc["asset"]["extras"]["stylespeaker"]
    assert extras["coefficients"] == "sequence" and extras["residual_max"] < 1e-5


def test_glb_per_frame_targets_any_topology(tmp_path: Path) -> None:
    s = _other_topology()
    out = ex.write_glb(s, tmp_path / "frames.glb", targets="frames")
    doc, binary = _read_glb(out)
    prim = doc["meshes"][0]["primitives"][0]
    assert len(prim["targets"]) == T
    w = _accessor(doc, binary, doc["animations"][0]["samplers"][0]["output"]).reshape(T, T)
    shapes = np.stack([_accessor(doc, binary, t["POSITION"]) for t in prim["targets"]])
    played = s.template[None] + np.einsum("tk,kvc->tvc", w, shapes)
    np.testing.assert_allclose(played, s.vertices, atol=1e-6)
    assert trimesh.load(out).geometry  # loads


def test_other_topology_without_coefficients_is_an_input_error(tmp_path: Path) -> None:
    s = _other_topology()
    for name in ("x.glb", "x.csv"):
        with pytest.raises(InputError) as e:
            ex.export(s, tmp_path / name)
        assert str(e.value).startswith(str(tmp_path / name) + ": ")
        assert "\n" not in str(e.value) and "468" in str(e.value)
    # coefficients of a foreign rig cannot drive the default rig's morph targets either
    with pytest.raises(InputError, match="morph targets"):
        ex.export(_other_topology(with_coeffs=True), tmp_path / "y.glb")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------- csv

def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_csv_columns_and_values(tmp_path: Path, seq: MeshSequence, coeffs, fm) -> None:
    own = coeffs.copy()
    own[0, fm.shape_index("jawOpen")] = 1.4   # clipped to 1
    own[1, fm.shape_index("cheekPuff")] = -0.3  # clipped to 0
    s = seq.replace(coefficients=own, coefficient_names=fm.shape_names)
    header, rows = _read_csv(ex.export(s, tmp_path / "face.CSV"))
    assert len(header) == 61 + 2 and tuple(header) == ex.LIVELINK_HEADER
    assert header[:2] == ["Timecode", "BlendShapeCount"]
    assert header[2:9] == ["EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft",
                           "EyeLookUpLeft", "EyeSquintLeft", "EyeWideLeft"]
    assert header[16:25] == ["JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose",
                             "MouthFunnel", "MouthPucker", "MouthRight", "MouthLeft"]
    assert header[53] == "TongueOut"
    assert header[54:] == ["HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch",
                           "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll"]
    assert len(rows) == T and all(len(r) == 63 for r in rows)
    assert all(r[1] == "61" for r in rows)
    assert [r[0] for r in rows[:3]] == ["00:00:00:00.000", "00:00:00:01.000", "00:00:00:02.000"]

    values = np.array([[float(x) for x in r[2:]] for r in rows])
    col = {h: i for i, h in enumerate(header[2:])}
    for k, name in enumerate(fm.shape_names):
        expected = np.clip(own[:, k], 0, 1)
        np.testing.assert_allclose(values[:, col[name[0].upper() + name[1:]]], expected,
                                   atol=5e-7, err_msg=name)
    assert values[0, col["JawOpen"]] == 1.0 and values[1, col["CheekPuff"]] == 0.0
    lacking = [h for h in header[2:54] if h[0].lower() + h[1:] not in fm.shape_names]
    assert sorted(lacking) == sorted(
        ["EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
         "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
         "TongueOut"])
    assert (values[:, [col[h] for h in lacking]] == 0).all()
    assert (values[:, 52:] == 0).all()  # head and eye rotations: head pose removed


def test_csv_fitted_from_vertices(tmp_path: Path, seq: MeshSequence, coeffs, fm) -> None:
    _, rows = _read_csv(ex.write_livelink_csv(seq, tmp_path / "fit.csv"))
    values = np.array([[float(x) for x in r[2:54]] for r in rows])
    assert values.min() >= 0 and values.max() <= 1
    jaw = ex.ARKIT_LIVELINK_ORDER.index("jawOpen")
    np.testing.assert_allclose(values[:, jaw], coeffs[:, fm.shape_index("jawOpen")], atol=0.05)


def test_csv_own_arkit_coefficients_of_any_topology(tmp_path: Path) -> None:
    header, rows = _read_csv(ex.export(_other_topology(with_coeffs=True), tmp_path / "o.csv"))
    col = {h: i for i, h in enumerate(header)}
    assert all(float(r[col["JawOpen"]]) == 0.25 for r in rows)
    assert all(float(r[col["MouthSmileLeft"]]) == 1.0 for r in rows)  # clipped
    assert sum(float(x) for x in rows[0][2:]) == 1.25  # the unknown name is left out


def test_timecode() -> None:
    pattern = re.compile(r"^\d\d:\d\d:\d\d:\d\d\.\d\d\d$")
    assert ex.livelink_timecode(0, 30) == "00:00:00:00.000"
    assert ex.livelink_timecode(29, 30) == "00:00:00:29.000"
    assert ex.livelink_timecode(30, 30) == "00:00:01:00.000"
    assert ex.livelink_timecode(60 * 60 * 25 + 61 * 25 + 3, 25) == "01:01:01:03.000"
    assert ex.livelink_timecode(1, 29.97) == "00:00:00:01.001"
    assert all(pattern.match(ex.livelink_timecode(i, 59.94)) for i in range(0, 5000, 7))


# --------------------------------------------------------------------------------------- mp4

def test_mp4_with_audio(tmp_path: Path, seq: MeshSequence) -> None:
    import imageio_ffmpeg

    sr = 16000
    audio = (0.1 * np.sin(np.linspace(0, 2 * np.pi * 220 * T / FPS, int(sr * T / FPS)))
             .astype(np.float32), sr)
    calls: list[tuple[int, int]] = []
    out = ex.export(seq, tmp_path / "a.mp4", audio=audio, size=64,
                    progress=lambda d, n: calls.append((d, n)))
    assert out.stat().st_size > 0 and calls[-1] == (T, T)
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert frames == T
    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(out)],
                           capture_output=True, text=True)
    assert "Audio:" in probe.stderr and "Video:" in probe.stderr
