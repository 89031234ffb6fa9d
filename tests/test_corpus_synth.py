"""Synthetic corpus: complete, deterministic, consistent with its metadata (needs the tts extra)."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus import layout as L
from stylespeaker.model.corpus.synth import SMALL, split_counts, synth_corpus

pytest.importorskip("espeakng_loader")

from stylespeaker.model.corpus.styles import SpeakerStyle, SpeechCondition  # noqa: E402
from stylespeaker.reconstruction.face_model import load_face_model  # noqa: E402

N_UTT = (SMALL["speakers"] + SMALL["unseen"]) * SMALL["sentences"]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_corpus(tmp_path_factory.mktemp("synth") / "small", small=True)


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_split_counts() -> None:
    assert split_counts(40) == (32, 4, 4)
    assert split_counts(6) == (4, 1, 1)
    assert split_counts(20) == (16, 2, 2)
    assert split_counts(3) == (1, 1, 1)
    with pytest.raises(InputError):
        split_counts(2)


def test_complete(corpus: Path) -> None:
    for sub in (L.WAV_DIR, L.VERTICES_DIR, L.PHONEMES_DIR, L.COEFFICIENTS_DIR):
        assert len(list((corpus / sub).iterdir())) == N_UTT
    for f in (L.TEMPLATES, L.FACES, L.TEMPLATE_OBJ, L.METADATA):
        assert (corpus / f).is_file()
    assert not list(corpus.parent.glob(".*.part"))  # the temporary folder was renamed
    meta = json.loads((corpus / L.METADATA).read_text())
    assert meta["format"] == L.FORMAT and meta["fps"] == 30.0 and meta["units"] == "m"
    assert meta["sample_rate"] == 16000 and meta["seed"] == 0
    fm = load_face_model()
    assert meta["face_model"]["id"] == fm.model_id
    assert meta["face_model"]["num_vertices"] == fm.num_vertices
    sp = meta["splits"]
    assert [len(sp[s]) for s in L.SPLITS] == [16, 4, 4, 12]
    assert meta["subjects"] == {"train": ["S01", "S02", "S03", "S04"], "unseen": ["U01", "U02"]}
    assert all(i.startswith("U") for i in sp["test-b"])
    assert not any(i.startswith("U") for s in ("train", "val", "test-a") for i in sp[s])
    assert len({i for s in L.SPLITS for i in sp[s]}) == N_UTT
    # styles and voices differ per speaker and round-trip
    styles = [SpeakerStyle.from_dict(v["style"]) for v in meta["speakers"].values()]
    assert len({s.jaw_lip_ratio for s in styles}) == 6
    assert len({(v["voice"]["voice"], v["voice"]["variant"], v["voice"]["pitch"])
                for v in meta["speakers"].values()}) > 1
    texts = [u["text"] for u in meta["utterances"].values()]
    assert len(set(texts)) == N_UTT  # different sentences per speaker


def test_files_match_metadata(corpus: Path) -> None:
    meta = json.loads((corpus / L.METADATA).read_text())
    fm = load_face_model()
    with open(corpus / L.TEMPLATES, "rb") as fh:
        templates = pickle.load(fh)  # plain pickle: what FaceFormer does
    assert set(templates) == set(meta["speakers"])
    faces = np.load(corpus / L.FACES)
    assert faces.dtype == np.int32 and faces.shape == fm.faces.shape
    shapes = fm.arrays.shapes.reshape(fm.num_shapes, -1).astype(np.float64)
    for sid, u in list(meta["utterances"].items())[::7]:
        v = np.load(corpus / L.VERTICES_DIR / f"{sid}.npy")
        assert v.dtype == np.float32 and v.shape == (u["frames"], fm.num_vertices * 3)
        audio, sr = L.read_wav(corpus / L.WAV_DIR / f"{sid}.wav", None)
        assert sr == 16000
        assert u["frames"] == math.ceil(len(audio) / sr * 30.0 - 1e-9)
        c = np.load(corpus / L.COEFFICIENTS_DIR / f"{sid}.npy")
        t = templates[u["subject"]].reshape(-1).astype(np.float64)
        np.testing.assert_allclose(v, t + c.astype(np.float64) @ shapes, atol=2e-7)
        cond = SpeechCondition.from_dict(u["condition"])
        assert u["voice"]["rate_wpm"] == round(175 * cond.rate)
        assert u["voice"]["volume"] == round(50 * 10 ** (cond.loudness_db / 20))
        ph = json.loads((corpus / L.PHONEMES_DIR / f"{sid}.json").read_text())
        assert ph["text"] == u["text"] and ph["phonemes"][-1]["end_s"] <= len(audio) / sr + 1e-3
    # louder utterances are louder in the wav
    rms = {sid: float(np.sqrt(np.mean(L.read_wav(corpus / L.WAV_DIR / f"{sid}.wav")[0] ** 2)))
           for sid in meta["utterances"]}
    db = [meta["utterances"][s]["condition"]["loudness_db"] for s in rms]
    assert np.corrcoef(db, np.log(list(rms.values())))[0, 1] > 0.5


def test_deterministic(corpus: Path, tmp_path: Path) -> None:
    again = synth_corpus(tmp_path / "again", small=True)
    a, b = _files(corpus), _files(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    other = synth_corpus(tmp_path / "seed1", small=True, seed=1)
    k = "vertices_npy/S01_sentence01.npy"
    assert (other / k).read_bytes() != a[k]


def test_bad_input(corpus: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="output exists"):
        synth_corpus(corpus, small=True)
    with pytest.raises(InputError, match="speakers"):
        synth_corpus(tmp_path / "x", speakers=0)
    with pytest.raises(InputError, match="sentences"):
        synth_corpus(tmp_path / "x", sentences=2)
    assert not (tmp_path / "x").exists()


def test_voices_per_utterance(tmp_path):
    """--voices utterance: voices vary within a speaker; motion draws are unchanged."""
    import json

    pytest.importorskip("espeakng_loader")
    from stylespeaker.model.corpus.synth import synth_corpus

    a = synth_corpus(tmp_path / "a", small=True, seed=2)
    b = synth_corpus(tmp_path / "b", small=True, seed=2, voices="utterance")
    ma = json.loads((a / "metadata.json").read_text())
    mb = json.loads((b / "metadata.json").read_text())
    assert all(s["voice"] is None for s in mb["speakers"].values())
    assert ma["speakers"]["S01"]["style"] == mb["speakers"]["S01"]["style"]
    voices = {json.dumps(u["voice"], sort_keys=True) for sid, u in mb["utterances"].items()
              if sid.startswith("S01_")}
    assert len(voices) > 1
