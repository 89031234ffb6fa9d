"""StyleFile: round trip, validation, pooling, mixing, compatibility."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stylespeaker.adapt.style_file import (
    CheckpointRef,
    StyleFile,
    StyleSource,
    check_compatible,
    load_style,
    mix_styles,
    pool_styles,
    softmax,
)
from stylespeaker.common.errors import InputError

REF = CheckpointRef(name="default", sha256="ab" * 32, style_dim=4, primitives=3)


def make(seed: int, frames: int = 10, name: str = "s") -> StyleFile:
    rng = np.random.default_rng(seed)
    return StyleFile(name=name, checkpoint=REF, speaker_style=rng.normal(size=4),
                     primitive_weights=softmax(rng.normal(size=3)),
                     template=rng.normal(size=(5, 3)).astype(np.float32),
                     sources=(StyleSource(f"{name}.mp4", frames, frames - 1),))


def test_round_trip_and_contract_keys(tmp_path):
    s = make(0)
    p = s.save(tmp_path / "a.json")
    d = json.loads(p.read_text())
    assert set(d) == {"format", "version", "name", "checkpoint", "speaker_style",
                      "primitive_weights", "template", "sources"}
    assert d["format"] == "stylespeaker-style" and d["version"] == 1
    assert set(d["checkpoint"]) == {"name", "sha256", "style_dim", "primitives"}
    back = load_style(p)
    assert np.allclose(back.speaker_style, s.speaker_style)
    assert np.allclose(back.template, s.template, atol=1e-6)
    assert back.sources == s.sources


def test_existing_needs_force(tmp_path):
    s = make(0)
    s.save(tmp_path / "a.json")
    with pytest.raises(InputError, match="exists"):
        s.save(tmp_path / "a.json")
    s.save(tmp_path / "a.json", force=True)


@pytest.mark.parametrize("mutate,problem", [
    (lambda d: d.update(format="other"), "not a style file"),
    (lambda d: d.update(version=9), "unsupported style file version"),
    (lambda d: d["checkpoint"].pop("sha256"), "missing key checkpoint.'sha256'"),
    (lambda d: d.update(speaker_style=[1, 2]), "speaker_style has 2 values"),
    (lambda d: d.update(speaker_style=["a", "b", "c", "d"]), "must hold numbers"),
    (lambda d: d.update(primitive_weights=[0.5, 0.5, 0.5]), "sum to 1"),
    (lambda d: d.update(template=[[0, 0]]), "template must be"),
    (lambda d: d.update(speaker_style=[float("nan")] * 4), "NaN"),
])
def test_malformed(tmp_path, mutate, problem):
    d = make(0).to_json()
    mutate(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=problem) as e:
        load_style(p)
    assert str(e.value).startswith(str(p))


def test_not_json_and_missing(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{nope")
    with pytest.raises(InputError, match="not valid JSON"):
        load_style(p)
    with pytest.raises(InputError, match="file not found"):
        load_style(tmp_path / "none.json")
    b = tmp_path / "bin.json"
    b.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InputError, match="not UTF-8"):
        load_style(b)


def test_pool_is_frame_weighted():
    a, b = make(1, frames=30), make(2, frames=10)
    p = pool_styles([a, b])
    assert np.allclose(p.speaker_style, 0.75 * a.speaker_style + 0.25 * b.speaker_style)
    assert p.frames == 40 and len(p.sources) == 2


def test_mix_normalises_and_keeps_first_template():
    a, b = make(1), make(2)
    m = mix_styles([a, b], [0.7, 0.3])
    assert np.allclose(m.speaker_style, 0.7 * a.speaker_style + 0.3 * b.speaker_style)
    assert np.array_equal(m.template, a.template)
    m2 = mix_styles([a, b], [7, 3])
    assert np.allclose(m2.speaker_style, m.speaker_style)
    with pytest.raises(ValueError, match="weights"):
        mix_styles([a, b], [1.0])
    with pytest.raises(ValueError, match="non-negative"):
        mix_styles([a, b], [1.0, -1.0])


def test_compatibility(tmp_path):
    s = make(0)
    assert check_compatible(s, "s.json", sha256=REF.sha256, style_dim=4, primitives=3,
                            num_vertices=5) == []
    warn = check_compatible(s, "s.json", sha256="cd" * 32, style_dim=4, primitives=3,
                            num_vertices=5)
    assert len(warn) == 1 and "checkpoint" in warn[0]
    with pytest.raises(InputError, match="style dimension"):
        check_compatible(s, "s.json", sha256=REF.sha256, style_dim=8, primitives=3,
                         num_vertices=5)
    with pytest.raises(InputError, match="primitives"):
        check_compatible(s, "s.json", sha256=REF.sha256, style_dim=4, primitives=5,
                         num_vertices=5)
    with pytest.raises(InputError, match="vertices"):
        check_compatible(s, "s.json", sha256=REF.sha256, style_dim=4, primitives=3,
                         num_vertices=468)
