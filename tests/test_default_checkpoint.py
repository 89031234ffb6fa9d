"""The checkpoint shipped in the package (model/assets/default; docs/results/default.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stylespeaker.cli.main import app
from stylespeaker.model.checkpoint import default_checkpoint, load_checkpoint
from stylespeaker.reconstruction.audio import load_audio
from stylespeaker.reconstruction.face_model import MODEL_ID, load_face_model
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(default_checkpoint())


def test_shipped_and_small(shipped):
    path = default_checkpoint()
    size = sum(p.stat().st_size for p in path.iterdir())
    assert size <= 10 * 2 ** 20                       # goal: ≤ 10 MB
    cfg = shipped.config
    assert cfg.audio.kind == "whisper" and cfg.decoder.feedback == "none"
    assert cfg.closure.enabled                        # the /p b m/ detector (model/closure.py)
    assert cfg.style.source == "reference" and cfg.style.infusion == "primitives"
    assert shipped.face_model_id == MODEL_ID and shipped.num_vertices == 468
    # 36 synthetic speakers + the real GRID speaker of `corpus grid` + its 24 pseudo-speakers
    assert len(shipped.speakers) == 61 and shipped.centres.shape == (61, cfg.style.d_s)
    assert shipped.speakers[36] == "grid_s1"
    assert shipped.speakers[37:] == [f"grid_s1_p{k:02d}" for k in range(24)]
    # the split invariance (model/offsets.py), its basis saved with the weights
    assert cfg.style.invariant_offsets == 39
    B = shipped.state_dict["offset_basis"].double()
    assert torch.allclose(B.T @ B, torch.eye(39, dtype=B.dtype), atol=1e-5)
    metrics = json.loads((path / "metrics.json").read_text())
    recipe = json.loads((ROOT / "docs" / "results" / "default_recipe.json").read_text())
    assert shipped.meta["training"]["epochs"] == recipe["epochs"]   # the whole schedule ran
    assert metrics["closure_val"]["bilabials_found"] > 0.9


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


def test_lips_close_at_real_bilabials(shipped, real_dir):
    """On a real voice the shipped model closes the lips (≤ 0.5 mm, the benchmark's rule) at
    most /p b m/ of the forced alignment, thanks to its closure detector; the network alone
    leaves them apart (docs/benchmarks/lipsync.md)."""
    from stylespeaker.model.corpus.articulation import load_phone_json
    from stylespeaker.model.inference import InferenceModel

    wav = real_dir / "speech" / "sense_and_sensibility_01_austen_64kb-0920.wav"
    phones = load_phone_json(wav.with_suffix(".phone.json"))
    au = load_audio(wav, sample_rate=16000)
    model = InferenceModel.load(shipped, "cpu")
    motion = model.generate_motion(au.samples, shipped.centres[0].numpy())
    o = (motion[:, 13, 1] - motion[:, 14, 1]) * 1000
    model.network.closure_detector, det = None, model.network.closure_detector
    try:
        plain = model.generate_motion(au.samples, shipped.centres[0].numpy())
    finally:
        model.network.closure_detector = det
    o_plain = (plain[:, 13, 1] - plain[:, 14, 1]) * 1000
    closed = closed_plain = n = 0
    for p in phones:
        if p.symbol.upper().rstrip("012") in ("P", "B", "M"):
            lo, hi = max(int(np.ceil(p.start_s * 30 - 1)), 0), int(np.floor(p.end_s * 30 + 1))
            n += 1
            closed += o[lo:hi + 1].min() <= 0.5
            closed_plain += o_plain[lo:hi + 1].min() <= 0.5
    assert n >= 8 and closed >= 0.8 * n and closed_plain < closed
