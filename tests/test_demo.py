"""The offline demo (adapt.demo.run_demo and ``stylespeaker demo``) on a tiny checkpoint.

The media are kept very short (≈1 s reference, ≈1 s speech, 128 px render) so the whole file
runs in seconds after the shared ``tiny_run`` fixture.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import soundfile as sf
from PIL import Image
from typer.testing import CliRunner

from stylespeaker.adapt import demo as demo_mod
from stylespeaker.adapt.demo import make_speech, run_demo
from stylespeaker.adapt.style_file import load_style
from stylespeaker.cli.main import app
from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.mesh_sequence import MeshSequence, load_mesh_sequence

runner = CliRunner()
SHORT = {"reference_s": 1.0, "speech_s": 1.0, "size": 128}
EXPECTED = ("reference_video", "speech", "speech_text", "reference", "reference_report",
            "style", "animation", "video", "glb", "inspect_plot", "inspect_table",
            "inspect_json", "summary")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ckpt(tiny_run) -> Path:
    pytest.importorskip("espeakng_loader")
    return tiny_run / "best"


def check_outputs(paths: dict[str, Path], out: Path) -> None:
    """Every output exists, lies in ``out`` and loads with the project's own readers."""
    assert tuple(paths) == EXPECTED
    for p in paths.values():
        assert p.is_file() and p.stat().st_size > 0, p
        assert out in p.parents, p
    assert paths["reference_video"].parent == out / "examples"
    assert paths["speech"].parent == out / "examples"
    # example media: a video with frames, a speech wav of about the asked length
    frames, secs = imageio_ffmpeg.count_frames_and_secs(str(paths["reference_video"]))
    assert frames >= 25 and secs == pytest.approx(1.0, abs=0.1)
    audio, rate = sf.read(paths["speech"])
    assert rate == 16000 and audio.ndim == 1 and 0.3 < len(audio) / rate <= 1.0 + 1e-6
    assert np.abs(audio).max() > 0.01   # speech, not silence
    assert paths["speech_text"].read_text().strip()
    # reconstruction
    ref = load_mesh_sequence(paths["reference"])
    assert ref.num_vertices == 468 and ref.num_frames >= 25 and ref.units == "m"
    report = json.loads(paths["reference_report"].read_text())
    assert report["detection_rate"] > 0.5
    # style
    style = load_style(paths["style"])
    assert style.name == "demo_speaker" and style.checkpoint.style_dim == 8
    assert style.template.shape == (468, 3)
    np.testing.assert_allclose(style.primitive_weights.sum(), 1.0, atol=1e-6)
    # animation: npz, mp4 with audio, glb
    anim = MeshSequence.load(paths["animation"])
    T = int(np.ceil(len(audio) / rate * anim.fps - 1e-9))
    assert anim.num_frames == T and np.isfinite(anim.vertices).all()
    np.testing.assert_allclose(anim.template, style.template, atol=1e-6)
    vframes, _ = imageio_ffmpeg.count_frames_and_secs(str(paths["video"]))
    assert vframes == T
    probe = imageio_ffmpeg.read_frames(str(paths["video"]))
    info = next(probe)
    probe.close()
    assert tuple(info["size"]) == (128, 128) and info.get("audio_codec")
    glb = paths["glb"].read_bytes()
    assert glb[:4] == b"glTF"
    # inspection
    with Image.open(paths["inspect_plot"]) as im:
        im.verify()
        assert im.format == "PNG"
    rows = json.loads(paths["inspect_json"].read_text())
    assert len(rows) == 1 and rows[0]["name"] == "demo_speaker"
    assert "nearest training speakers" in paths["inspect_table"].read_text()
    summary = json.loads(paths["summary"].read_text())
    assert summary["reference"]["seed"] == demo_mod.REFERENCE_SEED
    assert summary["speech"]["text"] not in summary["reference"]["text"]
    assert set(summary["outputs"]) == set(EXPECTED) - {"summary"}
    assert summary["wall_s"]["total"] > 0


def test_run_demo_api(ckpt, tmp_path, device):
    out = tmp_path / "demo"
    seen: set[str] = set()
    paths = run_demo(out, checkpoint=ckpt, device=device,
                     progress=lambda stage, done, total: seen.add(stage), **SHORT)
    check_outputs(paths, out)
    assert {"examples", "landmarks", "windows", "render", "inspect"} <= seen
    # an existing output folder is refused before any work; nothing is touched
    before = {p: p.stat().st_mtime_ns for p in paths.values()}
    with pytest.raises(InputError) as e:
        run_demo(out, checkpoint=ckpt, device=device, **SHORT)
    assert e.value.path == os.fspath(out) and "--force" in e.value.problem
    assert {p: p.stat().st_mtime_ns for p in paths.values()} == before


def test_run_demo_refuses_bad_arguments(ckpt, tmp_path):
    with pytest.raises(InputError, match="reference_s"):
        run_demo(tmp_path / "a", checkpoint=ckpt, reference_s=0.1)
    with pytest.raises(InputError, match="size"):
        run_demo(tmp_path / "a", checkpoint=ckpt, size=8)
    afile = tmp_path / "file"
    afile.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        run_demo(afile, checkpoint=ckpt, force=True)
    with pytest.raises(InputError):   # an unusable checkpoint: nothing is created
        run_demo(tmp_path / "b", checkpoint=tmp_path / "no_ckpt")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_make_speech_whole_sentences(tmp_path):
    pytest.importorskip("espeakng_loader")
    wav, text, dur = make_speech(tmp_path / "s.wav", seconds=9.0)
    audio, rate = sf.read(wav)
    assert dur == pytest.approx(len(audio) / rate) and 2.0 < dur <= 9.0
    assert text.rstrip()[-1] in ".!?"
    with pytest.raises(InputError, match="--force"):
        make_speech(wav, seconds=9.0)


def test_cli_demo(ckpt, tmp_path, monkeypatch, device):
    # the CLI calls adapt.demo.run_demo; keep the media short for the test
    monkeypatch.setattr(demo_mod, "run_demo", functools.partial(run_demo, **SHORT))
    out = tmp_path / "cli_demo"
    r = runner.invoke(app, ["demo", "-o", str(out), "--checkpoint", str(ckpt),
                            "--device", device])
    assert r.exit_code == 0, r.output
    lines = r.stdout.strip().splitlines()
    printed = dict(ln.split(": ", 1) for ln in lines[-len(EXPECTED):])
    assert tuple(printed) == EXPECTED
    check_outputs({k: Path(v) for k, v in printed.items()}, out)
    assert lines[0].startswith("demo_speaker") and "π:" in r.stdout   # the inspect table
    # existing output: one error line, exit 1
    r = runner.invoke(app, ["demo", "-o", str(out), "--checkpoint", str(ckpt)])
    assert r.exit_code == 1
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert err == [f"error: {out}: output exists (use --force to overwrite)"]
    # --force overwrites, --quiet prints nothing
    r = runner.invoke(app, ["demo", "-o", str(out), "--checkpoint", str(ckpt), "--device",
                            device, "--force", "-q"])
    assert r.exit_code == 0, r.output
    assert r.stdout == ""


def test_cli_demo_without_default_checkpoint(tmp_path, monkeypatch):
    import stylespeaker.model.checkpoint as C

    monkeypatch.setattr(C, "shipped_checkpoint_dir", lambda: tmp_path / "nothing")
    out = tmp_path / "never"
    r = runner.invoke(app, ["demo", "-o", str(out)])
    assert r.exit_code == 1
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: --checkpoint: ")
    assert not out.exists()


def test_cli_demo_bad_device(tmp_path):
    r = runner.invoke(app, ["demo", "-o", str(tmp_path / "x"), "--device", "tpu"])
    assert r.exit_code == 1 and r.stderr.startswith("error: --device: ")


@pytest.mark.slow
def test_cli_demo_showcase(tmp_path):
    out = tmp_path / "showcase"
    r = runner.invoke(app, ["demo", "--showcase", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert (out / "face_model_showcase.mp4").stat().st_size > 10000
    seq = MeshSequence.load(out / "face_model_showcase.npz")
    assert seq.coefficients is not None and seq.num_frames > 100
    r = runner.invoke(app, ["demo", "--showcase", "-o", str(out)])
    assert r.exit_code == 1
    assert r.stderr.startswith(f"error: {out / 'face_model_showcase.npz'}: ")
