"""The checkpoint shipped in the package (model/assets/default; docs/results/default.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stylespeaker.cli.main import app
from stylespeaker.model.checkpoint import default_checkpoint, load_checkpoint
from stylespeaker.reconstruction.audio import load_audio
from stylespeaker.reconstruction.face_model import MODEL_ID, load_face_model
from stylespeaker.reconstruction.mesh_sequence import MeshSequence


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(default_checkpoint())


def test_shipped_and_small(shipped):
    path = default_checkpoint()
    size = sum(p.stat().st_size for p in path.iterdir())
    assert size <= 10 * 2 ** 20                       # goal: ≤ 10 MB
    cfg = shipped.config
    assert cfg.audio.kind == "mel" and cfg.decoder.feedback == "none"
    assert cfg.style.source == "reference" and cfg.style.infusion == "primitives"
    assert shipped.face_model_id == MODEL_ID and shipped.num_vertices == 468
    assert len(shipped.speakers) == 36 and shipped.centres.shape == (36, cfg.style.d_s)
    metrics = json.loads((path / "metrics.json").read_text())
    assert metrics["epoch"] == 50                     # the full default schedule


def test_trained_not_a_placeholder(shipped, real_dir):
    """Real speech opens and closes the mouth by millimetres, and styles change π."""
    model = shipped.build_model("cpu").eval()
    wav = sorted((real_dir / "speech").glob("*.wav"))[0]
    au = load_audio(wav, sample_rate=16000)
    x = torch.as_tensor(au.samples[None], dtype=torch.float32)
    fm = load_face_model()
    with torch.no_grad():
        out = model.generate(x, fm.template, speaker_style=shipped.centres[0])
    gap = (out.vertices[0, :, 13, 1] - out.vertices[0, :, 14, 1]).numpy() * 1000
    assert np.isfinite(gap).all()
    assert np.percentile(gap, 95) - np.percentile(gap, 5) > 3.0   # mm of lip motion
    pi = model.primitive_weights(shipped.centres)
    assert (pi.argmax(1).unique().numel() >= 3)     # not one π for every speaker


def test_commands_use_it_without_checkpoint(tmp_path, real_dir):
    """extract-style on a real clip → animate real speech → inspect, no --checkpoint: the
    shipped checkpoint is used end to end."""
    clip = real_dir / "video" / "grid_bbaf2n.mpg"
    runner = CliRunner()
    r = runner.invoke(app, ["extract-style", str(clip), "-o", str(tmp_path / "me.json"), "-q"])
    assert r.exit_code == 0, r.output
    wav = sorted((real_dir / "speech").glob("*.wav"))[0]
    r = runner.invoke(app, ["animate", str(wav), "--style", str(tmp_path / "me.json"), "-o",
                            str(tmp_path / "out.npz"), "-q"])
    assert r.exit_code == 0, r.output
    out = MeshSequence.load(tmp_path / "out.npz")
    assert out.num_frames == int(np.ceil(load_audio(wav).duration * 30 - 1e-9))
    r = runner.invoke(app, ["inspect", str(tmp_path / "me.json"), "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    assert rows[0]["same_checkpoint"] is True
