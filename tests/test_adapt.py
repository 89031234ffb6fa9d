"""adapt.extract / adapt.animate / adapt.inspect on a tiny checkpoint trained once."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch

from stylespeaker.adapt.animate import animate, animate_batch
from stylespeaker.adapt.extract import extract_style, extract_styles_batch, load_model
from stylespeaker.adapt.inspect import format_table, inspect_styles, plot_styles
from stylespeaker.adapt.style_file import CheckpointRef, load_style
from stylespeaker.common.errors import InputError
from stylespeaker.model.inference import reference_windows, windows
from stylespeaker.reconstruction.mesh_sequence import MeshSequence, load_mesh_sequence

SPEECH = "sense_and_sensibility_01_austen_64kb-0870.wav"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def world(tmp_path_factory, small_corpus, tiny_run, device):
    """(corpus dir, checkpoint dir, InferenceModel, two .npz references of speaker U01)."""
    from stylespeaker.model.corpus.layout import read_templates

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("adapt")
    data = small_corpus
    ckpt = tiny_run / "best"
    templates = read_templates(data / "templates.pkl")  # the restricted unpickler
    faces = np.load(data / "faces.npy")
    refs = []
    for i, sent in enumerate(("U01_sentence01", "U01_sentence02")):
        seq = MeshSequence.from_faceformer_npy(data / "vertices_npy" / f"{sent}.npy",
                                               template=np.asarray(templates["U01"]),
                                               faces=faces, fps=30.0)
        if i == 1:   # cut the second one so the two inputs have different frame counts
            seq = seq[: seq.num_frames // 2]
        p = tmp / f"{sent}.npz"
        seq.save(p)
        refs.append(p)
    return data, ckpt, load_model(ckpt, device), refs


@pytest.fixture(scope="module")
def style(world):
    return extract_style([world[3][0]], world[2], name="u01")


def _wav(path: Path, seconds: float, kind: str = "tone", rate: int = 22050) -> Path:
    t = np.arange(int(round(seconds * rate))) / rate
    if kind == "silence":
        x = np.zeros_like(t)
    else:
        x = 0.3 * np.sin(2 * np.pi * 180 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t))
    sf.write(path, np.stack([x, x], 1).astype(np.float32), rate)   # stereo, 22.05 kHz
    return path


# ─────────────────────────────── extract ───────────────────────────────


def test_extract_from_meshsequence(world, style, tmp_path):
    _, ckpt, lm, refs = world
    seq = load_mesh_sequence(refs[0])
    assert style.name == "u01"
    assert style.checkpoint.sha256 == lm.checkpoint.sha256
    assert style.checkpoint.style_dim == 8 and style.checkpoint.primitives == 4
    np.testing.assert_allclose(style.template, seq.template, atol=1e-6)
    np.testing.assert_allclose(style.speaker_style, lm.speaker_style(seq.motion), atol=1e-6)
    s = torch.as_tensor(style.speaker_style, dtype=torch.float32, device=lm.device)[None]
    np.testing.assert_allclose(style.primitive_weights,
                               lm.network.primitive_weights(s)[0].detach().cpu().numpy(), atol=1e-5)
    assert style.sources[0].frames == seq.num_frames == style.sources[0].valid_frames
    out = style.save(tmp_path / "s.json")
    back = load_style(out)
    np.testing.assert_allclose(back.speaker_style, style.speaker_style)
    assert back.sources == style.sources and back.checkpoint == style.checkpoint
    # a path to a checkpoint works as well as an InferenceModel; in-memory sequences too
    again = extract_style([seq], ckpt, device=lm.device)
    np.testing.assert_allclose(again.speaker_style, style.speaker_style, atol=1e-6)


def test_extract_pools_frame_weighted(world):
    lm, refs = world[2], world[3]
    a, b = (extract_style([r], lm) for r in refs)
    both = extract_style(refs, lm, name="both")
    fa, fb = a.sources[0].frames, b.sources[0].frames
    assert fa != fb and len(both.sources) == 2
    want = (fa * a.speaker_style + fb * b.speaker_style) / (fa + fb)
    np.testing.assert_allclose(both.speaker_style, want, atol=1e-9)
    np.testing.assert_allclose(both.template, (fa * a.template + fb * b.template) / (fa + fb),
                               atol=1e-6)
    assert abs(both.primitive_weights.sum() - 1) < 1e-6


def test_extract_valid_frames_and_resampling(world):
    lm, refs = world[2], world[3]
    seq = load_mesh_sequence(refs[0])
    valid = np.ones(seq.num_frames, bool)
    valid[5:15] = False
    st = extract_style([seq.replace(valid=valid)], lm)
    np.testing.assert_allclose(st.speaker_style, lm.speaker_style(seq.motion[valid]),
                               atol=1e-6)
    assert st.sources[0].valid_frames == valid.sum()
    st25 = extract_style([seq.resample(25.0)], lm)   # resampled back to 30 fps
    assert st25.sources[0].frames == seq.resample(25.0).resample(30.0).num_frames


def test_extract_windows_long_reference(world):
    lm, refs = world[2], world[3]
    motion = load_mesh_sequence(refs[0]).motion
    T = motion.shape[0]
    assert T > 50

    def net(m: np.ndarray) -> np.ndarray:   # the extractor on one window, directly
        x = torch.as_tensor(m, dtype=torch.float32, device=lm.device)[None]
        with torch.no_grad():
            return lm.network.speaker_style(x)[0].double().cpu().numpy()

    whole = lm.with_settings(reference_frames=10_000).speaker_style(motion)
    np.testing.assert_allclose(whole, net(motion), atol=1e-6)     # one window = one pass
    spans = reference_windows(T, 20)
    assert spans[0] == (0, 20) and spans[-1][1] == T
    assert all(b - a >= 10 for a, b in spans)                    # short tail merged
    want = sum((b - a) * net(motion[a:b]) for a, b in spans) / T  # frame-weighted mean
    parts = lm.with_settings(reference_frames=20).speaker_style(motion)
    np.testing.assert_allclose(parts, want, atol=1e-6)
    assert not np.allclose(parts, whole, atol=1e-4)   # the windows really cut the motion
    assert reference_windows(45, 20) == [(0, 20), (20, 45)]      # tail 5 < 10 → merged
    assert reference_windows(50, 20) == [(0, 20), (20, 40), (40, 50)]


def test_extract_errors(world, tmp_path):
    lm, refs = world[2], world[3]
    with pytest.raises(InputError, match="file not found"):
        extract_style([tmp_path / "nope.npz"], lm)
    with pytest.raises(InputError, match="no reference"):
        extract_style([], lm)
    seq = load_mesh_sequence(refs[0])
    small = MeshSequence(vertices=seq.vertices[:, :100], faces=np.zeros((0, 3), np.int32),
                         fps=30.0, template=seq.template[:100])
    with pytest.raises(InputError, match="100 vertices"):
        extract_style([small], lm)
    with pytest.raises(InputError, match="no valid"):
        extract_style([seq.replace(valid=np.zeros(seq.num_frames, bool))], lm)
    bad = tmp_path / "bad.npz"
    bad.write_text("not an archive")
    with pytest.raises(InputError):
        extract_style([bad], lm)


def test_extract_batch_reports_every_file(world, tmp_path):
    lm, refs = world[2], world[3]
    vids = tmp_path / "in"
    vids.mkdir()
    (vids / "a.npz").write_bytes(refs[0].read_bytes())
    (vids / "broken.mp4").write_bytes(b"not a video")
    (vids / "notes.txt").write_text("x")
    res = extract_styles_batch(vids, tmp_path / "out", lm)
    assert [p.name for p in res.written] == ["a.json"]
    assert [p.name for p, _ in res.errors] == ["broken.mp4"]
    assert [p.name for p in res.skipped] == ["notes.txt"]
    again = extract_styles_batch(vids, tmp_path / "out", lm)   # exists, no force
    assert "a.npz" in [p.name for p, _ in again.errors]
    with pytest.raises(InputError, match="no video"):
        extract_styles_batch(tmp_path / "out", tmp_path / "o2", lm)


@pytest.mark.real
def test_extract_from_real_video(world, real_dir):
    st = extract_style([real_dir / "video" / "grid_swwp2s.mpg"], world[2])
    assert st.name == "grid_swwp2s" and st.sources[0].frames > 30
    assert np.isfinite(st.speaker_style).all()


# ─────────────────────────────── animate ───────────────────────────────


@pytest.mark.real
def test_animate_real_speech(world, style, real_dir):
    lm = world[2]
    wav = real_dir / "speech" / SPEECH
    seq = animate(wav, [style], lm)
    dur = sf.info(wav).frames / sf.info(wav).samplerate
    assert seq.num_frames == math.ceil(dur * 30 - 1e-6)
    assert seq.fps == 30.0 and seq.units == "m" and seq.faces.shape[1] == 3
    np.testing.assert_array_equal(seq.template, style.template)
    assert seq.meta["styles"] == ["u01"] and seq.meta["alpha"] == 0.1
    assert seq.meta["checkpoint_sha256"] == lm.checkpoint.sha256
    assert np.isfinite(seq.vertices).all()
    json.dumps(seq.meta)


def test_animate_synthetic_wav_frames_fps_and_alpha(world, style, tmp_path):
    lm = world[2]
    wav = _wav(tmp_path / "tone.wav", 1.23)
    seq = animate(wav, [style], lm, alpha=0.1)
    assert seq.num_frames == math.ceil(1.23 * 30)
    other = animate(wav, [style], lm, alpha=1.0)
    assert not np.allclose(other.vertices, seq.vertices)
    assert animate(wav, [style], lm, fps=25).num_frames == math.ceil(1.23 * 25)


def test_animate_weights_blend(world, style, tmp_path):
    lm, refs = world[2], world[3]
    other = extract_style([refs[1]], lm, name="other")
    other = dataclasses.replace(other, speaker_style=other.speaker_style + 0.5,
                                template=other.template + 0.01)
    wav = _wav(tmp_path / "tone.wav", 0.8)
    mixed = animate(wav, [style, other], lm, weights=[3, 1])
    assert mixed.meta["weights"] == [0.75, 0.25]
    np.testing.assert_array_equal(mixed.template, style.template)   # first style's template
    pure = animate(wav, [style], lm)
    assert not np.allclose(mixed.vertices, pure.vertices)
    same = animate(wav, [style, other], lm, weights=[1, 0])
    np.testing.assert_allclose(same.vertices, pure.vertices, atol=1e-5)
    with pytest.raises(InputError, match="weights"):
        animate(wav, [style, other], lm, weights=[1])


def test_animate_too_short(world, style, tmp_path):
    lm = world[2]
    with pytest.raises(InputError, match=r"audio too short \(\d+\.\d ms < one frame"):
        animate(_wav(tmp_path / "short.wav", 0.01), [style], lm)


def _shipped_zero_style(device: str):
    """The shipped checkpoint (the one-epoch test model has not learnt to move yet) and a
    style with S_r = 0 on a zero template."""
    from stylespeaker.adapt.style_file import CheckpointRef, StyleFile
    from stylespeaker.model.checkpoint import shipped_checkpoint_dir

    im = load_model(shipped_checkpoint_dir(), device)
    c = im.checkpoint
    d = c.config.style.d_s
    st = StyleFile(name="zero", checkpoint=CheckpointRef("default", c.sha256, d,
                                                         c.config.style.primitives),
                   speaker_style=np.zeros(d), primitive_weights=im.primitive_weights(np.zeros(d)),
                   template=np.zeros((c.num_vertices, 3), np.float32))
    return im, st


def _spread_mm(seq: MeshSequence) -> float:      # the most any vertex moves (temporal std)
    return 1000 * float(seq.motion.std(axis=0).max())


def _lip_range_mm(seq: MeshSequence) -> float:   # inner-lip gap: 13 upper, 14 lower centre
    gap = seq.vertices[:, 13, 1] - seq.vertices[:, 14, 1]
    return 1000 * float(gap.max() - gap.min())


def test_animate_silence_is_a_still_face(tmp_path, device):
    """Digital silence gives an almost still face: a small steady offset from the template."""
    im, st = _shipped_zero_style(device)
    sil = animate(_wav(tmp_path / "s.wav", 2.0, "silence"), [st], im)
    assert sil.num_frames == 60 and np.isfinite(sil.vertices).all()
    # measured 0.62, 1.81 mm with the style-aware Whisper model (previous Whisper default 0.46,
    # 2.16; mel 0.14, 0.98): the lips relax slowly over the 2 s, no movement with the
    # syllable rhythm; training speakers' styles give 0.61–1.01 mm (a larger-amplitude style
    # relaxes by more), real speech ≥ 5× that (next test)
    assert _spread_mm(sil) < 0.8 and _lip_range_mm(sil) < 2.5
    assert 1000 * np.abs(sil.motion.mean(axis=0)).max() < 3.5         # a small offset (2.7)


@pytest.mark.real
def test_animate_speech_moves_where_silence_does_not(real_dir, tmp_path, device):
    """…while real speech opens and closes the mouth by millimetres."""
    im, st = _shipped_zero_style(device)
    sil = animate(_wav(tmp_path / "s.wav", 2.0, "silence"), [st], im)
    speech = animate(real_dir / "speech" / SPEECH, [st], im)
    assert _spread_mm(speech) > 5 * _spread_mm(sil)                   # measured 2.8 mm
    assert _lip_range_mm(speech) > 4.0                                # measured 8.6 mm


def test_animate_long_audio_windows(world, style, tmp_path):
    lm = world[2]
    assert windows(10, 20, 4) == [(0, 10)]
    spans = windows(100, 30, 6)
    assert spans[0] == (0, 30) and spans[-1][1] == 100
    assert all(b[0] == a[1] - 6 for a, b in zip(spans, spans[1:], strict=False))
    wav = _wav(tmp_path / "long.wav", 3.0)
    seq = animate(wav, [style], lm, window_s=1.0, overlap_s=0.3)
    assert seq.num_frames == 90 and np.isfinite(seq.vertices).all()


def test_animate_incompatible_and_sha_mismatch(world, style, tmp_path, caplog):
    lm = world[2]
    wav = _wav(tmp_path / "t.wav", 0.5)
    c = style.checkpoint
    wrong = dataclasses.replace(style, checkpoint=CheckpointRef(c.name, c.sha256, 16,
                                                                c.primitives),
                                speaker_style=np.zeros(16))
    p = tmp_path / "wrong.json"
    wrong.save(p)
    with pytest.raises(InputError, match="style dimension 16") as e:
        animate(wav, [p], lm)
    assert e.value.path == str(p)
    moved = dataclasses.replace(style, checkpoint=CheckpointRef(c.name, "0" * 64, c.style_dim,
                                                                c.primitives))
    got: list[str] = []
    seq = animate(wav, [moved], lm, on_warning=got.append)
    assert len(got) == 1 and "sha256" in got[0] and seq.meta["warnings"] == got
    with caplog.at_level(logging.WARNING):
        animate(wav, [moved], lm)
    assert "sha256" in caplog.text


def test_animate_batch(world, style, tmp_path):
    lm = world[2]
    d = tmp_path / "audio"
    d.mkdir()
    _wav(d / "a.wav", 0.5)
    _wav(d / "b.wav", 0.01)   # too short: reported, not fatal
    sp = style.save(tmp_path / "st.json")
    res = animate_batch(d, sp, tmp_path / "out", "npz", lm)
    assert [p.name for p in res.written] == ["a.npz"]
    assert [p.name for p, _ in res.errors] == ["b.wav"] and "too short" in res.errors[0][1]
    assert load_mesh_sequence(tmp_path / "out" / "a.npz").num_frames == 15


# ─────────────────────────────── inspect ───────────────────────────────


def test_inspect_and_plot(world, style, tmp_path):
    lm, refs = world[2], world[3]
    other = extract_style([refs[1]], lm, name="half")
    rows = inspect_styles([style, other], lm)
    assert [r["name"] for r in rows] == ["u01", "half"]
    r = rows[0]
    assert len(r["primitive_weights"]) == 4 and abs(sum(r["primitive_weights"]) - 1) < 1e-6
    np.testing.assert_allclose(r["primitive_weights"], style.primitive_weights, atol=1e-6)
    w = [t["weight"] for t in r["top_primitives"]]
    assert len(w) == 3 and w == sorted(w, reverse=True)
    near = r["nearest_speakers"]
    assert len(near) == 3 and all(n["speaker"] in lm.checkpoint.speakers for n in near)
    d = [n["distance"] for n in near]
    assert d == sorted(d)
    mu = lm.checkpoint.centres.double().numpy()
    assert abs(d[0] - np.linalg.norm(mu - style.speaker_style, axis=1).min()) < 1e-9
    json.dumps(rows)
    assert "nearest training speakers" in format_table(rows)
    png = plot_styles([style, other], lm, tmp_path / "p.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError, match="exists"):
        plot_styles([style], lm, png)
    assert not list(tmp_path.glob(".p.*"))   # no temporary left behind
