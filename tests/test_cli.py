"""The command line: help, errors as one line with exit 1, render (demo: test_demo.py)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stylespeaker.cli.main import app
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

runner = CliRunner()


def one_error_line(result, path: str | os.PathLike[str]) -> str:
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"error: {os.fspath(path)}: "), lines[0]
    assert "Traceback" not in result.output
    return lines[0]


@pytest.fixture(scope="module")
def small_seq(tmp_path_factory) -> Path:
    fm = load_face_model()
    c = np.zeros((12, fm.num_shapes), np.float32)
    c[:, fm.shape_index("jawOpen")] = np.linspace(0, 0.8, 12)
    verts = fm(__import__("torch").from_numpy(c)).numpy()
    seq = MeshSequence(vertices=verts, faces=fm.faces, fps=30.0, template=fm.template.numpy())
    p = tmp_path_factory.mktemp("cli") / "small.npz"
    seq.save(p)
    return p


def test_help_lists_commands_with_examples():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for cmd in ("render", "demo"):
        assert cmd in r.output
    r = runner.invoke(app, ["render", "--help"])
    assert r.exit_code == 0 and "Example" in r.output


def test_version():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.startswith("stylespeaker ")


def test_unknown_option_is_usage_error():
    r = runner.invoke(app, ["render", "--bogus"])
    assert r.exit_code == 2


def test_render_writes_mp4(small_seq, tmp_path):
    out = tmp_path / "out.mp4"
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(out), "--size", "128", "-q"])
    assert r.exit_code == 0, r.output
    assert out.stat().st_size > 1000


def test_render_textured(small_seq, tmp_path):
    """--textured puts the astronaut texture on the face: every frame written at the asked
    size, the face visibly unlike the smooth-shaded render, and moving with the jaw."""
    from stylespeaker.reconstruction.video import read_video

    paths = {}
    for mode in ("--textured", "--shaded"):
        out = tmp_path / f"{mode[2:]}.mp4"
        r = runner.invoke(app, ["render", str(small_seq), "-o", str(out), "--size", "128",
                                mode, "-q"])
        assert r.exit_code == 0, r.output
        paths[mode] = out
    tex, _ = read_video(paths["--textured"])
    grey, _ = read_video(paths["--shaded"])
    assert tex.shape == grey.shape == (12, 128, 128, 3)
    bg = grey[0, 0, 0].astype(np.float32)
    face = np.abs(grey[0].astype(np.float32) - bg).sum(-1) > 10   # pixels the face covers
    assert 0.2 < face.mean() < 0.9
    diff = np.abs(tex.astype(np.float32) - grey)[:, face].mean()
    assert diff > 10, f"textured and shaded renders differ by only {diff:.1f} on the face"
    # the jaw opens over the 12 frames: the textured face moves too
    assert np.abs(tex[-1].astype(np.float32) - tex[0])[face].mean() > 2


def test_render_missing_input(tmp_path):
    missing = tmp_path / "nope.npz"
    r = runner.invoke(app, ["render", str(missing), "-o", str(tmp_path / "o.mp4")])
    one_error_line(r, missing)
    assert not (tmp_path / "o.mp4").exists()


def test_render_malformed_input(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_text("not an archive")
    r = runner.invoke(app, ["render", str(bad), "-o", str(tmp_path / "o.mp4")])
    one_error_line(r, bad)
    assert not (tmp_path / "o.mp4").exists()


def test_render_truncated_input(small_seq, tmp_path):
    data = small_seq.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    r = runner.invoke(app, ["render", str(cut), "-o", str(tmp_path / "o.mp4")])
    one_error_line(r, cut)


def test_render_existing_output_needs_force(small_seq, tmp_path):
    out = tmp_path / "exists.mp4"
    out.write_bytes(b"keep")
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(out), "--size", "64"])
    one_error_line(r, out)
    assert out.read_bytes() == b"keep"
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(out), "--size", "64",
                            "--force", "-q"])
    assert r.exit_code == 0 and out.stat().st_size > 100


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_render_unwritable_output(small_seq, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    out = ro / "o.mp4"
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(out)])
    one_error_line(r, out)


def test_render_output_in_missing_folder_under_a_file(small_seq, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "o.mp4"
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(out)])
    one_error_line(r, out)


def test_render_wrong_suffix(small_seq, tmp_path):
    out = tmp_path / "o.avi"
    one_error_line(runner.invoke(app, ["render", str(small_seq), "-o", str(out)]), out)


def test_render_bad_audio(small_seq, tmp_path):
    audio = tmp_path / "a.wav"
    audio.write_text("no audio here")
    out = tmp_path / "o.mp4"
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(out), "--audio", str(audio)])
    one_error_line(r, audio)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]  # no temp left


def test_bad_device(small_seq, tmp_path):
    r = runner.invoke(app, ["render", str(small_seq), "-o", str(tmp_path / "o.mp4"),
                            "--device", "tpu"])
    one_error_line(r, "--device")


def test_installed_entry_point():
    exe = shutil.which("stylespeaker", path=str(Path(sys.executable).parent))
    assert exe, "the console script is not installed next to the interpreter"
    r = subprocess.run([exe, "--help"], capture_output=True, text=True, check=False)
    assert r.returncode == 0 and "render" in r.stdout
    r = subprocess.run([exe, "render", "/nonexistent.npz", "-o", "/tmp/x_never.mp4"],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith("error: /nonexistent.npz: ")


@pytest.mark.real
def test_reconstruct_real_clip(real_dir, tmp_path):
    clip = real_dir / "video" / "grid_swwp2s.mpg"
    out, rep = tmp_path / "r.npz", tmp_path / "r.json"
    r = runner.invoke(app, ["reconstruct", str(clip), "-o", str(out), "--report", str(rep),
                            "--fps", "25", "-q"])
    assert r.exit_code == 0, r.output
    seq = MeshSequence.load(out)
    assert seq.fps == 25 and seq.num_frames >= 74 and seq.pose is not None
    report = __import__("json").loads(rep.read_text())
    assert report["detection_rate"] == 1.0 and report["mirror_landmarks"] is True
    r = runner.invoke(app, ["reconstruct", str(clip), "-o", str(tmp_path / "n.npz"), "--report",
                            str(tmp_path / "n.json"), "--no-mirror", "-q"])
    assert r.exit_code == 0, r.output
    assert __import__("json").loads((tmp_path / "n.json").read_text())["mirror_landmarks"] \
        is False


def test_reconstruct_errors(tmp_path):
    missing = tmp_path / "none.mp4"
    one_error_line(runner.invoke(app, ["reconstruct", str(missing), "-o",
                                       str(tmp_path / "o.npz")]), missing)
    text = tmp_path / "text.mp4"
    text.write_text("hello")
    one_error_line(runner.invoke(app, ["reconstruct", str(text), "-o",
                                       str(tmp_path / "o.npz")]), text)
    assert not (tmp_path / "o.npz").exists()
    one_error_line(runner.invoke(app, ["reconstruct", str(text), "-o", str(tmp_path / "o.npz"),
                                       "--fps", "0"]), "--fps")


def test_corpus_synth_small(tmp_path):
    pytest.importorskip("espeakng_loader")
    out = tmp_path / "corpus"
    r = runner.invoke(app, ["corpus", "synth", str(out), "--small", "--seed", "1", "-q"])
    assert r.exit_code == 0, r.output
    meta = __import__("json").loads((out / "metadata.json").read_text())
    assert meta["splits"]["test-b"]
    assert len(list((out / "vertices_npy").glob("*.npy"))) == len(list((out / "wav").glob("*")))
    one_error_line(runner.invoke(app, ["corpus", "synth", str(out), "--small"]), out)
    one_error_line(runner.invoke(app, ["corpus", "synth", str(tmp_path / "x"),
                                       "--speakers", "0"]), "--speakers")


def test_corpus_from_videos_errors(tmp_path):
    missing = tmp_path / "videos"
    one_error_line(runner.invoke(app, ["corpus", "from-videos", str(missing),
                                       str(tmp_path / "o")]), missing)
    assert not (tmp_path / "o").exists()


def test_train_then_evaluate(tmp_path, small_corpus, device):
    import json

    from conftest import TINY_TRAIN

    data = small_corpus
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(TINY_TRAIN))
    run = tmp_path / "run"
    r = runner.invoke(app, ["train", str(data), "-o", str(run), "--config", str(cfg), "-q",
                            "--device", device])
    assert r.exit_code == 0, r.output
    assert (run / "best" / "model.safetensors").is_file()
    out = tmp_path / "m.json"
    r = runner.invoke(app, ["evaluate", str(data), "--checkpoint", str(run / "best"),
                            "--split", "test-b", "--json", "-o", str(out), "--device", device])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["split"] == "test-b" and res["n_sequences"] > 0
    assert set(res["metrics"]) == {"lve_mm", "lve_sq", "fve_mm", "fdd", "fdd_abs", "fdtw_mm",
                                   "ffe"}
    assert json.loads(out.read_text())["metrics"] == res["metrics"]
    # errors: unknown config key, existing run without --resume/--force, bad split
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"epochz": 1}))
    one_error_line(runner.invoke(app, ["train", str(data), "-o", str(tmp_path / "r2"),
                                       "--config", str(bad)]), bad)
    one_error_line(runner.invoke(app, ["evaluate", str(data), "--checkpoint",
                                       str(run / "best"), "--split", "test-c"]), "--split")


def test_evaluate_missing_checkpoint(tmp_path):
    missing = tmp_path / "nock"
    r = runner.invoke(app, ["evaluate", str(tmp_path), "--checkpoint", str(missing)])
    assert r.exit_code == 1 and r.stderr.startswith("error: ")
    assert "Traceback" not in r.output


def test_extract_animate_inspect(tmp_path, real_dir, tiny_run, device):
    """The adaptation workflow end to end on real media with a tiny trained checkpoint."""
    import json

    run = tiny_run
    ck = ["--checkpoint", str(run / "best"), "--device", device, "-q"]
    clip = real_dir / "video" / "grid_swwp2s.mpg"
    style = tmp_path / "me.json"
    r = runner.invoke(app, ["extract-style", str(clip), "-o", str(style), "--name", "me", *ck])
    assert r.exit_code == 0, r.output
    assert json.loads(style.read_text())["format"] == "stylespeaker-style"
    speech = real_dir / "speech" / "sense_and_sensibility_01_austen_64kb-0870.wav"
    for suffix in (".npz", ".csv", ".glb"):
        out = tmp_path / f"anim{suffix}"
        r = runner.invoke(app, ["animate", str(speech), "--style", str(style), "-o", str(out),
                                *ck])
        assert r.exit_code == 0, r.output
        assert out.exists()
    seq = MeshSequence.load(tmp_path / "anim.npz")
    assert np.allclose(seq.template, np.asarray(json.loads(style.read_text())["template"]),
                       atol=1e-5)
    r = runner.invoke(app, ["inspect", str(style), "--json", "--plot", str(tmp_path / "p.png"),
                            "--checkpoint", str(run / "best"), "--device", device])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    assert len(rows) == 1 and rows[0]["name"] == "me"
    assert abs(sum(rows[0]["primitive_weights"]) - 1) < 1e-4
    assert len(rows[0]["nearest_speakers"]) == 3 and len(rows[0]["top_primitives"]) == 3
    assert (tmp_path / "p.png").stat().st_size > 1000
    # bad input
    one_error_line(runner.invoke(app, ["animate", str(speech), "--style",
                                       str(tmp_path / "none.json"), "-o",
                                       str(tmp_path / "x.npz"), *ck]), tmp_path / "none.json")
    r = runner.invoke(app, ["animate", str(speech), "--style", str(style), "-o",
                            str(tmp_path / "x.xyz"), *ck])
    assert r.exit_code == 2
    one_error_line(runner.invoke(app, ["animate", str(speech), "--style", str(style),
                                       "--weights", "0.5,0.5", "-o", str(tmp_path / "y.npz"),
                                       *ck]), "--weights")
