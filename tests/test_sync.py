"""Audio–video offset search (model/sync.py)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import needs_whisper

from stylespeaker.adapt.extract import load_model
from stylespeaker.common.errors import InputError
from stylespeaker.model.checkpoint import default_checkpoint
from stylespeaker.model.sync import AVOffset, estimate_av_offset, lip_gap
from stylespeaker.reconstruction.audio import load_audio
from stylespeaker.reconstruction.face_model import load_face_model
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

pytestmark = [needs_whisper, pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture(scope="module")
def model():
    return load_model(default_checkpoint(), "cpu")


@pytest.fixture(scope="module")
def talk(model, real_dir):
    """A 'video' whose mouth follows real speech exactly: the model's own animation of it."""
    au = load_audio(real_dir / "speech" / "sense_and_sensibility_01_austen_64kb-0870.wav",
                    sample_rate=model.sample_rate)
    mean = model.checkpoint.centres.double().mean(0).numpy()
    motion = model.generate_motion(au.samples, mean)
    fm = load_face_model()
    seq = MeshSequence(vertices=fm.template[None] + motion, faces=fm.faces, fps=model.fps,
                       template=fm.template, meta={"source": "talk"})
    return seq, au.samples


def test_in_sync_is_zero(model, talk):
    seq, x = talk
    off = estimate_av_offset(seq, x, model.sample_rate, model)
    assert off.frames == 0 and off.offset_s == 0 and off.r > 0.99
    assert len(off.curve) == 2 * round(0.4 * model.fps) + 1
    assert off.curve[(len(off.curve) - 1) // 2] == off.r_zero


@pytest.mark.parametrize("k", [5, -3])
def test_recovers_a_known_offset_and_aligns(model, talk, k):
    """k > 0: the audio is late by k frames (silence in front); k < 0: early (its start cut)."""
    seq, x = talk
    n = int(round(abs(k) / model.fps * model.sample_rate))
    shifted = np.concatenate([np.zeros(n, x.dtype), x]) if k > 0 else x[n:]
    off = estimate_av_offset(seq, shifted, model.sample_rate, model)
    assert off.frames == k and off.offset_s == pytest.approx(k / model.fps)
    assert off.r > 0.85 and off.r > off.r_zero + 0.3
    fixed = off.align(shifted, model.sample_rate)
    assert estimate_av_offset(seq, fixed, model.sample_rate, model).frames == 0


def test_other_rate_and_fps(model, talk):
    """The audio is resampled and the reconstruction resampled to the model's rates."""
    from stylespeaker.reconstruction.audio import resample

    seq, x = talk
    n = int(round(4 / model.fps * model.sample_rate))
    late = np.concatenate([np.zeros(n, x.dtype), x])
    off = estimate_av_offset(seq.resample(25.0), resample(late, model.sample_rate, 22050),
                             22050, model)
    assert off.frames == 4


def test_align_pads_an_early_audio():
    off = AVOffset(offset_s=-0.5, frames=-15, fps=30.0, r=1.0, r_zero=0.0, curve=(1.0,))
    y = off.align(np.ones(10, np.float32), 10)
    assert y.tolist() == [0.0] * 5 + [1.0] * 10


def test_bad_inputs(model, talk):
    seq, x = talk
    short = seq.slice(0, 40)
    with pytest.raises(InputError, match="too few"):
        estimate_av_offset(short, x, model.sample_rate, model)
    still = MeshSequence(vertices=np.repeat(seq.template[None], seq.num_frames, 0),
                         faces=seq.faces, fps=seq.fps, template=seq.template,
                         meta={"source": "still.npz"})
    with pytest.raises(InputError, match="still.npz: no lip motion"):
        estimate_av_offset(still, x, model.sample_rate, model)
    other = MeshSequence(vertices=seq.vertices[:, :100], faces=np.zeros((0, 3), np.int32),
                         fps=seq.fps, template=seq.template[:100])
    with pytest.raises(InputError, match="100 vertices"):
        estimate_av_offset(other, x, model.sample_rate, model)


@pytest.mark.slow
@pytest.mark.real
def test_real_videos(model, real_dir):
    """The MEAD sample's audio is ≈ 5 frames (167 ms) behind its picture (also what the
    forced alignment's /p b m/ say: docs/benchmarks/real_media.md); GRID is in sync."""
    from stylespeaker.reconstruction.reconstruct import reconstruct_video
    from stylespeaker.reconstruction.video import extract_audio

    found = {}
    for name in ("mead_m003.mp4", "grid_brbk7n.mpg"):
        video = real_dir / "video" / name
        seq, _ = reconstruct_video(video, fps=model.fps, device="cpu")
        x, sr = extract_audio(video, 16000)
        found[name] = estimate_av_offset(seq, x, sr, model)
        assert np.isfinite(lip_gap(seq.vertices)).all()
    assert 4 <= found["mead_m003.mp4"].frames <= 6
    assert found["mead_m003.mp4"].r > found["mead_m003.mp4"].r_zero + 0.3
    assert abs(found["grid_brbk7n.mpg"].frames) <= 1


def test_cli(model, talk, tmp_path):
    import json

    import soundfile as sf
    from typer.testing import CliRunner

    from stylespeaker.cli.main import app

    seq, x = talk
    seq.save(tmp_path / "talk.npz")
    n = int(round(5 / model.fps * model.sample_rate))
    sf.write(tmp_path / "late.wav", np.concatenate([np.zeros(n, x.dtype), x]),
             model.sample_rate)
    r = CliRunner().invoke(app, ["av-offset", str(tmp_path / "talk.npz"), "--audio",
                                 str(tmp_path / "late.wav"), "--fix-audio",
                                 str(tmp_path / "fixed.wav"), "--json", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output.strip().splitlines()[-1])
    assert out["frames"] == 5 and abs(out["offset_s"] - 5 / model.fps) < 1e-9
    r = CliRunner().invoke(app, ["av-offset", str(tmp_path / "talk.npz"), "--audio",
                                 str(tmp_path / "fixed.wav"), "--device", "cpu"])
    assert r.exit_code == 0 and "in sync (+0 frames at 30 fps)" in r.output
    r = CliRunner().invoke(app, ["av-offset", str(tmp_path / "talk.npz")])
    assert r.exit_code == 1 and r.output.strip() == \
        f"error: {tmp_path / 'talk.npz'}: a reconstruction has no audio: give --audio"
    r = CliRunner().invoke(app, ["corpus", "from-videos", str(tmp_path), str(tmp_path / "c"),
                                 "--checkpoint", str(default_checkpoint())])
    assert r.exit_code == 1 and "only used with --av-sync" in r.output
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
@pytest.mark.real
def test_corpus_from_videos_av_sync(model, real_dir, tmp_path):
    """``corpus from-videos --av-sync``: the late MEAD clip's wav is moved into sync (its
    first 167 ms cut, silence at the end), an in-sync GRID clip is left (within a frame)."""
    from stylespeaker.model.corpus import layout as L
    from stylespeaker.model.corpus.from_videos import aligned_audio, corpus_from_videos
    from stylespeaker.model.datasets import open_dataset

    vd = tmp_path / "videos" / "anna"
    vd.mkdir(parents=True)
    for n in ("mead_m003.mp4", "grid_brbk7n.mpg"):
        (vd / n).symlink_to(real_dir / "video" / n)
    root = corpus_from_videos(vd.parent, tmp_path / "corpus", device="cpu", av_sync=model)
    ix = open_dataset(root)
    meta = ix.metadata
    assert meta["av_sync"]["sha256"] == model.checkpoint.sha256
    u = meta["utterances"]
    mead, grid = u["anna_mead-m003"], u["anna_grid-brbk7n"]
    assert 4 / 30 - 1e-6 <= mead["av_offset_s"] <= 6 / 30 + 1e-6
    assert abs(grid["av_offset_s"]) <= 1 / 30 + 1e-6
    s = ix.load("anna_mead-m003")
    raw, _ = aligned_audio(real_dir / "video" / "mead_m003.mp4", mead["frames"], 30.0)
    k = round(mead["av_offset_s"] * L.SAMPLE_RATE)
    assert len(s.audio) == len(raw)
    np.testing.assert_allclose(s.audio[:4000], raw[k:k + 4000], atol=1e-4)   # PCM-16 wav
    assert np.abs(s.audio[-k + 10:]).max() == 0
