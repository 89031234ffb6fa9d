"""Dataset loaders: our corpora, FaceFormer-layout VOCASET/BIWI/generic fixtures, bad input,
safe templates.pkl, and the corpus from videos."""

from __future__ import annotations

import importlib.util
import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.model import datasets as D
from stylespeaker.model.corpus import layout as L

HAS_TTS = importlib.util.find_spec("espeakng_loader") is not None
HAS_MP = importlib.util.find_spec("mediapipe") is not None
V = 5  # tiny meshes


def _wav(path: Path, seconds: float, sr: int = 16000) -> None:
    t = np.arange(int(seconds * sr)) / sr
    L.write_wav(path, 0.3 * np.sin(2 * np.pi * 220 * t), sr)


def _faceformer(root: Path, names: list[str], frames: int, templates: dict[str, np.ndarray],
                fps: float, wav_sr: int = 16000) -> Path:
    """A FaceFormer-layout folder: vertices = template + frame index · 1e-3 on x."""
    (root / "wav").mkdir(parents=True)
    (root / "vertices_npy").mkdir()
    for n in names:
        subject = n.rsplit("_", 1)[0] if "_sentence" not in n else n[: n.rfind("_sentence")]
        t = templates[subject]
        v = np.repeat(t[None], frames, 0).copy()
        v[:, :, 0] += np.arange(frames)[:, None] * 1e-3
        np.save(root / "vertices_npy" / f"{n}.npy", v.reshape(frames, -1).astype(np.float32))
        _wav(root / "wav" / f"{n}.wav", frames / fps, wav_sr)
    with open(root / "templates.pkl", "wb") as fh:  # as the public preparations write it
        pickle.dump(templates, fh, protocol=2)
    return root


def _templates(subjects: list[str]) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {s: rng.normal(size=(V, 3)).astype(np.float32) for s in subjects}


VOCA_ALL = list(D.VOCASET_TRAIN + D.VOCASET_VAL + D.VOCASET_TEST)


@pytest.fixture()
def vocaset(tmp_path: Path) -> Path:
    names = [f"{s}_sentence{n:02d}" for s in VOCA_ALL for n in (1, 25)]
    return _faceformer(tmp_path / "vocaset", names, 12, _templates(VOCA_ALL), 60.0, 22050)


@pytest.fixture()
def biwi(tmp_path: Path) -> Path:
    subs = ["F2", "M3", "F1", "M6"]
    names = [f"{s}_e{n:02d}" for s in subs for n in (1, 33, 38)]
    return _faceformer(tmp_path / "biwi", names, 10, _templates(subs), 25.0)


# ---------------------------------------------------------------------------- VOCASET, BIWI

def test_vocaset_splits_and_30fps(vocaset: Path) -> None:
    ix = D.open_dataset(vocaset, "vocaset")
    assert ix.kind == "vocaset" and ix.fps == 30.0 and ix.units == "m" and len(ix) == 24
    assert ix.train_subjects == list(D.VOCASET_TRAIN)
    seq = ix.get("FaceTalk_170728_03272_TA_sentence01")
    assert (seq.subject, seq.sentence, seq.split) == ("FaceTalk_170728_03272_TA", "sentence01",
                                                       "train")
    assert len(ix.split("train")) == 16
    assert {s.id for s in ix.split("val")} == {f"{s}_sentence25" for s in D.VOCASET_VAL}
    assert {s.id for s in ix.split("test-b")} == {f"{s}_sentence25" for s in D.VOCASET_TEST}
    assert ix.split("test-a") == []
    assert ix.get("FaceTalk_170809_00138_TA_sentence01").split is None  # sentences 1-20
    sample = ix.load(seq)
    assert sample.vertices.shape == (6, V, 3) and sample.vertices.dtype == np.float32
    assert seq.frames == 6 and seq.fps == 30.0
    raw = np.load(seq.vertices).reshape(12, V, 3)
    np.testing.assert_array_equal(sample.vertices, raw[::2])  # every 2nd frame
    np.testing.assert_array_equal(sample.template, ix.templates[seq.subject])
    assert sample.sample_rate == 16000 and sample.audio.dtype == np.float32
    assert abs(len(sample.audio) - 16000 * 12 / 60) <= 1  # resampled from 22.05 kHz


def test_vocaset_unknown_subject(vocaset: Path) -> None:
    _wav(vocaset / "wav" / "FaceTalk_999_TA_sentence01.wav", 0.2)
    np.save(vocaset / "vertices_npy" / "FaceTalk_999_TA_sentence01.npy",
            np.zeros((12, 3 * V), np.float32))
    with pytest.raises(InputError, match="not one of VOCASET's 12 subjects"):
        D.open_dataset(vocaset, "vocaset")


def test_biwi(biwi: Path) -> None:
    ix = D.open_dataset(biwi, "biwi")
    assert ix.fps == 25.0 and ix.units == "biwi"
    split = {s.id: s.split for s in ix}
    assert split["F2_e01"] == "train" and split["M3_e33"] == "val"
    assert split["F2_e38"] == "test-a" and split["F1_e38"] == "test-b"
    assert split["M6_e01"] is None
    assert ix.train_subjects == ["F2", "M3"]
    s = ix.load("F1_e38")
    assert s.vertices.shape == (10, V, 3) and s.info.units == "biwi"


def test_generic(biwi: Path) -> None:
    with pytest.raises(InputError, match="--fps"):
        D.open_dataset(biwi, "generic")
    ix = D.open_dataset(biwi, "generic", fps=25.0)
    assert {s.split for s in ix} == {"train"} and ix.fps == 25.0
    sf = biwi / "splits.json"
    sf.write_text(json.dumps({"train": ["F2_e01"], "test-b": ["F1_e38"]}))
    ix = D.open_dataset(biwi, "generic", fps=25.0)
    assert [s.id for s in ix.split("train")] == ["F2_e01"] and ix.get("M3_e01").split is None
    sf.write_text(json.dumps({"train": ["nope_e01"]}))
    with pytest.raises(InputError, match="nope_e01"):
        D.open_dataset(biwi, "generic", fps=25.0)


# ------------------------------------------------------------------------------- bad input

def test_missing_folders(tmp_path: Path, biwi: Path) -> None:
    with pytest.raises(InputError, match="dataset folder not found") as e:
        D.open_dataset(tmp_path / "nothing", "biwi")
    assert e.value.path == os.fspath(tmp_path / "nothing")
    with pytest.raises(InputError, match="no metadata.json"):
        D.open_dataset(biwi)
    (biwi / "wav").rename(biwi / "wav_gone")
    with pytest.raises(InputError, match="missing wav/") as e:
        D.open_dataset(biwi, "biwi")
    assert e.value.path == os.fspath(biwi / "wav")
    (biwi / "wav_gone").rename(biwi / "wav")
    (biwi / "vertices_npy").rename(biwi / "v_gone")
    with pytest.raises(InputError, match="missing vertices_npy/"):
        D.open_dataset(biwi, "biwi")


def test_unpaired_files(biwi: Path) -> None:
    (biwi / "wav" / "F2_e01.wav").unlink()
    with pytest.raises(InputError, match="vertices without audio") as e:
        D.open_dataset(biwi, "biwi")
    assert e.value.path.endswith("F2_e01.npy")
    (biwi / "vertices_npy" / "F2_e01.npy").unlink()
    (biwi / "vertices_npy" / "F2_e33.npy").unlink()
    with pytest.raises(InputError, match="audio without vertices") as e:
        D.open_dataset(biwi, "biwi")
    assert e.value.path.endswith("F2_e33.wav")


def test_templates_missing_subject_and_shape(biwi: Path) -> None:
    t = L.read_templates(biwi / "templates.pkl")
    del t["M6"]
    L.write_templates(biwi / "templates.pkl", t)
    with pytest.raises(InputError, match="no template for subject 'M6'") as e:
        D.open_dataset(biwi, "biwi")
    assert e.value.path == os.fspath(biwi / "templates.pkl")
    t["M6"] = np.zeros((V + 1, 3), np.float32)
    L.write_templates(biwi / "templates.pkl", t)
    with pytest.raises(InputError, match="rows have 15 values but the template of 'M6' has 6"):
        D.open_dataset(biwi, "biwi")


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


class _CodecEvil:
    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        import codecs

        return (codecs.encode, ("abc", "rot13"))


class _EvalEvil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (eval, ("1+1",))


def test_malicious_pickle_refused(biwi: Path, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    tpl = L.read_templates(biwi / "templates.pkl")
    for evil, name in ((_Evil(marker), "system"), (_EvalEvil(), "builtins.eval")):
        with open(biwi / "templates.pkl", "wb") as fh:
            pickle.dump({**tpl, "F2": evil}, fh)
        with pytest.raises(InputError, match=f"pickle holds .*{name}, refusing to load") as e:
            D.open_dataset(biwi, "biwi")
        assert e.value.path == os.fspath(biwi / "templates.pkl")
    assert not marker.exists()
    with open(biwi / "templates.pkl", "wb") as fh:
        pickle.dump({"F2": _CodecEvil()}, fh)
    with pytest.raises(InputError, match="only as encode"):
        L.read_templates(biwi / "templates.pkl")
    (biwi / "templates.pkl").write_bytes(b"\x80\x04garbage")
    with pytest.raises(InputError, match="not a readable pickle"):
        L.read_templates(biwi / "templates.pkl")
    with open(biwi / "templates.pkl", "wb") as fh:
        pickle.dump({"F2": np.array([object()], dtype=object)}, fh)
    with pytest.raises(InputError, match="refusing to load"):
        L.read_templates(biwi / "templates.pkl")


def test_templates_roundtrip(tmp_path: Path) -> None:
    t = {"a": np.arange(9, dtype=np.float64).reshape(3, 3), "b": np.ones(6)}
    p = L.write_templates(tmp_path / "templates.pkl", t)
    back = L.read_templates(p)
    assert back["a"].dtype == np.float32 and back["b"].shape == (2, 3)
    np.testing.assert_array_equal(back["a"], t["a"])
    assert p.read_bytes()[:2] == b"\x80\x04"  # protocol 4


# ---------------------------------------------------------------------------- our corpora

@pytest.mark.skipif(not HAS_TTS, reason="espeakng_loader (tts extra) missing")
def test_synthetic_read_back(tmp_path: Path) -> None:
    from stylespeaker.model.corpus.synth import synth_corpus

    root = synth_corpus(tmp_path / "c", small=True)
    ix = D.open_dataset(root)
    assert ix.kind == "synthetic" and ix.fps == 30.0 and ix.units == "m" and len(ix) == 36
    assert [len(ix.split(s)) for s in L.SPLITS] == [16, 4, 4, 12]
    assert ix.train_subjects == ["S01", "S02", "S03", "S04"]
    assert ix.faces is not None and ix.faces.shape[1] == 3
    ds = D.TalkingFaceDataset(ix, "test-b")
    s = ds[0]
    assert s.vertices.shape == (s.info.frames, ix.num_vertices, 3)
    assert abs(len(s.audio) / 16000 - s.info.frames / 30.0) < 1 / 30.0
    assert float(np.abs(s.motion).max()) > 1e-4  # the face moves
    assert D.TalkingFaceDataset(ix, "train").subject_index("S03") == 2
    # a corrupted corpus is refused
    (root / "wav" / "S01_sentence01.wav").unlink()
    with pytest.raises(InputError, match="vertices without audio"):
        D.open_dataset(root)
    (root / "vertices_npy" / "S01_sentence01.npy").unlink()
    with pytest.raises(InputError, match="lists 'S01_sentence01'"):
        D.open_dataset(root)
    (root / "metadata.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        D.open_dataset(root)


@pytest.mark.real
@pytest.mark.skipif(not HAS_MP, reason="mediapipe missing")
def test_corpus_from_videos(real_dir: Path, tmp_path: Path, device) -> None:
    from stylespeaker.model.corpus.from_videos import corpus_from_videos, split_rule

    assert [split_rule(n) for n in (1, 2, 3, 10, 25)] == [
        (1, 0, 0), (1, 0, 1), (1, 1, 1), (8, 1, 1), (19, 3, 3)]
    vd = tmp_path / "videos"
    clips = {"anna": ["grid_bbaf2n", "grid_brbk7n"], "ben": ["grid_lbax4n", "grid_lbbc2a"]}
    for sp, names in clips.items():
        (vd / sp).mkdir(parents=True)
        for n in names:
            (vd / sp / f"{n}.mpg").symlink_to(real_dir / "video" / f"{n}.mpg")
    (vd / "unseen.txt").write_text("# unseen speakers\nben\n")
    with pytest.raises(InputError, match="video folder not found"):
        corpus_from_videos(tmp_path / "none", tmp_path / "x")
    root = corpus_from_videos(vd, tmp_path / "corpus", device=device)
    ix = D.open_dataset(root)
    assert {s.id: s.split for s in ix} == {
        "anna_grid-bbaf2n": "train", "anna_grid-brbk7n": "test-a",
        "ben_grid-lbax4n": "test-b", "ben_grid-lbbc2a": "test-b"}
    assert ix.train_subjects == ["anna"] and set(ix.templates) == {"anna", "ben"}
    meta = ix.metadata
    assert meta is not None and meta["kind"] == "from-videos"
    for seq in ix:
        s = ix.load(seq)
        assert s.vertices.shape[1:] == (468, 3) and s.info.frames > 60
        assert len(s.audio) == round(s.info.frames / 30.0 * 16000)
        assert float(np.sqrt(np.mean(s.audio ** 2))) > 1e-3  # speech, not silence
    with pytest.raises(InputError, match="output exists"):
        corpus_from_videos(vd, root)
    (vd / "unseen.txt").write_text("carl\n")
    with pytest.raises(InputError, match="lists speaker 'carl'"):
        corpus_from_videos(vd, tmp_path / "corpus2")
    assert not (tmp_path / "corpus2").exists()


@pytest.mark.real
def test_audio_aligned_to_first_video_frame(real_dir: Path) -> None:
    from stylespeaker.model.corpus.from_videos import aligned_audio
    from stylespeaker.reconstruction.video import extract_audio

    clip = real_dir / "video" / "talk_1.mp4"  # video starts 33 ms after the audio
    audio, offset = aligned_audio(clip, 150, 30.0)
    assert abs(offset - 0.033) < 0.002 and len(audio) == 80000
    full, _ = extract_audio(clip, 16000)
    k = round(offset * 16000)
    np.testing.assert_array_equal(audio[:1000], full[k:k + 1000])
