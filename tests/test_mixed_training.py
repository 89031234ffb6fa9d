"""Training on several corpora at once, sampling weights, and the frozen-feature cache of a
pretrained audio encoder (model/train.py, model/datasets.py, model/feature_cache.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN, needs_whisper

from stylespeaker.common.errors import InputError
from stylespeaker.model.config import AudioEncoderConfig, ConfigError
from stylespeaker.model.corpus import layout as L
from stylespeaker.model.datasets import concat_datasets, open_dataset
from stylespeaker.model.train import TrainConfig, _weighted_pool, train


def renamed_copy(src: Path, dst: Path, prefix: str, keep: int | None = None) -> Path:
    """A copy of an our-layout corpus whose subjects are ``prefix + subject`` (so two copies
    can be trained on together); ``keep``: only the first n utterances of each subject."""
    meta = json.loads((src / L.METADATA).read_text())
    (dst / L.WAV_DIR).mkdir(parents=True)
    (dst / L.VERTICES_DIR).mkdir()
    templates = {prefix + k: v for k, v in L.read_templates(src / L.TEMPLATES).items()}
    L.write_templates(dst / L.TEMPLATES, templates)
    shutil.copy(src / L.FACES, dst / L.FACES)
    per_subject: dict[str, int] = {}
    utts, new_id = {}, {}
    for uid, u in sorted(meta["utterances"].items()):
        n = per_subject.get(u["subject"], 0)
        if keep is not None and n >= keep:
            continue
        per_subject[u["subject"]] = n + 1
        nid = L.sequence_id(prefix + u["subject"], u["sentence"])
        new_id[uid] = nid
        utts[nid] = {**u, "subject": prefix + u["subject"]}
        shutil.copy(src / L.WAV_DIR / f"{uid}.wav", dst / L.WAV_DIR / f"{nid}.wav")
        shutil.copy(src / L.VERTICES_DIR / f"{uid}.npy", dst / L.VERTICES_DIR / f"{nid}.npy")
    splits = {k: [new_id[i] for i in v if i in new_id] for k, v in meta["splits"].items()}
    subjects = {k: [prefix + s for s in v] for k, v in meta.get("subjects", {}).items()
                if isinstance(v, list)}
    L.write_json(dst / L.METADATA, {**meta, "utterances": utts, "splits": splits,
                                    "subjects": subjects})
    return dst


@pytest.fixture(scope="module")
def second_corpus(small_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return renamed_copy(small_corpus, tmp_path_factory.mktemp("second") / "c", "x", keep=4)


def test_concat_keeps_splits_and_orders_speakers(small_corpus: Path,
                                                 second_corpus: Path) -> None:
    a, b = open_dataset(small_corpus), open_dataset(second_corpus)
    both = concat_datasets([a, b])
    assert len(both) == len(a) + len(b)
    assert both.train_subjects == a.train_subjects + b.train_subjects
    for split in L.SPLITS:
        assert {s.id for s in both.split(split)} == \
            {s.id for s in a.split(split)} | {s.id for s in b.split(split)}
    np.testing.assert_array_equal(both.load(b.sequences[0].id).vertices,
                                  b.load(b.sequences[0]).vertices)


def test_concat_refuses_clashes(small_corpus: Path, tmp_path: Path) -> None:
    a = open_dataset(small_corpus)
    with pytest.raises(InputError, match="subject .* is also in"):
        concat_datasets([a, a])
    other = renamed_copy(small_corpus, tmp_path / "fps", "y", keep=2)
    meta = json.loads((other / L.METADATA).read_text())
    L.write_json(other / L.METADATA, {**meta, "fps": 25.0})
    with pytest.raises(InputError, match="fps 25.0 differs"):
        concat_datasets([a, open_dataset(other)])


def test_weighted_pool_sizes_and_repeats() -> None:
    sources = [0] * 10 + [1] * 4
    pool = _weighted_pool(sources, [5, 10], np.random.default_rng(0))
    assert len(pool) == 15
    first = [j for j in pool if j < 10]
    assert len(first) == len(set(first)) == 5           # half of folder 0, each once
    times = sorted(pool.count(j) for j in range(10, 14))
    assert times == [2, 2, 3, 3]           # all of folder 1 twice, plus 2 of its 4 again
    other = _weighted_pool(sources, [5, 10], np.random.default_rng(1))
    assert len(other) == 15 and other != pool           # a new subset each epoch


def test_two_corpora_train_with_weights(small_corpus: Path, second_corpus: Path,
                                        tmp_path: Path) -> None:
    cfg = TrainConfig.from_dict({**TINY_TRAIN, "data_weights": [1.0, 2.0]})
    best = train([small_corpus, second_corpus], tmp_path / "run", cfg, device="cpu")
    log = [json.loads(x) for x in (tmp_path / "run" / "train_log.jsonl").read_text().split("\n")
           if x]
    start = log[0]
    n_a = len(open_dataset(small_corpus).split("train"))
    n_b = len(open_dataset(second_corpus).split("train"))
    assert start["draws_per_epoch"] == [n_a, 2 * n_b]
    assert start["speakers"][-1].startswith("x")
    config = json.loads((best / "config.json").read_text())
    assert len(config["speakers"]["names"]) == len(start["speakers"])
    with pytest.raises(InputError, match="2 weights for 1 data folders"):
        train(small_corpus, tmp_path / "bad", TrainConfig.from_dict(
            {**TINY_TRAIN, "data_weights": [1.0, 1.0]}), device="cpu")
    with pytest.raises(ConfigError, match="data_weights"):
        TrainConfig.from_dict({"data_weights": [0.0]})
    with pytest.raises(ConfigError, match=r"data_weights\[1\] must be float"):
        TrainConfig.from_dict({"data_weights": [1.0, "x"]})


def test_data_groups_give_each_speaker_its_folders_group(small_corpus: Path,
                                                        second_corpus: Path,
                                                        tmp_path: Path) -> None:
    from stylespeaker.model.train import _RunData, _speaker_groups

    data = _RunData.open([small_corpus, second_corpus], "auto", None)
    groups = _speaker_groups([3, 5], data, [small_corpus, second_corpus])
    want = [5 if s.startswith("x") else 3 for s in data.speakers]
    assert groups.tolist() == want and 3 in want and 5 in want
    cfg = TrainConfig.from_dict({**TINY_TRAIN, "data_groups": [0, 1],
                                 "loss": {"style_align": 0.5}})
    train([small_corpus, second_corpus], tmp_path / "run", cfg, device="cpu")
    ep = [json.loads(x) for x in (tmp_path / "run" / "train_log.jsonl").read_text().split("\n")
          if '"event": "epoch"' in x]
    assert ep and ep[-1]["train_style_align"] > 0
    with pytest.raises(InputError, match="1 groups for 2 data folders"):
        train([small_corpus, second_corpus], tmp_path / "bad", TrainConfig.from_dict(
            {**TINY_TRAIN, "data_groups": [0], "loss": {"style_align": 0.5}}), device="cpu")
    with pytest.raises(ConfigError, match="style_align needs data_groups"):
        TrainConfig.from_dict({"loss": {"style_align": 0.5}})
    with pytest.raises(ConfigError, match="data_groups"):
        TrainConfig.from_dict({"data_groups": [-1]})


# ─────────────────────────── frozen features (Whisper) ───────────────────────────


def _speech(seconds: float, seed: int = 0) -> np.ndarray:
    """Vowel-like bursts of harmonics with pauses (enough for the encoder to react to)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * 16000)) / 16000
    f0 = 110 + 30 * np.sin(2 * np.pi * 0.7 * t + rng.uniform(0, 6))
    x = sum(np.sin(2 * np.pi * k * np.cumsum(f0) / 16000) / k for k in range(1, 8))
    return (0.1 * x * (np.sin(2 * np.pi * 3 * t) > 0)).astype(np.float32)


@needs_whisper
def test_cache_equals_the_encoder_and_reuses_files(tmp_path: Path) -> None:
    from stylespeaker.model.audio import build_audio_encoder
    from stylespeaker.model.feature_cache import FrozenFeatureCache

    torch.manual_seed(0)
    enc = build_audio_encoder(AudioEncoderConfig(kind="whisper", width=8, layers=1))
    audio = _speech(2.0)
    cache = FrozenFeatureCache(enc, 30.0, tmp_path / "f")
    feats = cache.get(audio, 60)
    assert feats.shape == (60, 384) and feats.dtype == np.float32 and cache.computed == 1
    assert cache.get(audio, 60) is feats and cache.computed == 1        # memory
    again = FrozenFeatureCache(enc, 30.0, tmp_path / "f")
    np.testing.assert_array_equal(again.get(audio, 60), feats)
    assert again.computed == 0                                           # disk
    assert len(list((tmp_path / "f").glob("*.npy"))) == 1
    other = audio.copy()
    other[100] += 0.01
    again.get(other, 60)
    assert again.computed == 1                                           # content-keyed
    # the adapter on cached features = the whole encoder on the waveform
    x = torch.from_numpy(audio)[None]
    direct = enc(x, None, 30.0, 60)
    cached = enc.adapt(torch.from_numpy(np.array(feats))[None], torch.tensor([60]))
    torch.testing.assert_close(cached, direct, rtol=0, atol=1e-6)


@needs_whisper
def test_whisper_training_uses_the_cache(small_corpus: Path, tmp_path: Path) -> None:
    over = {**TINY_TRAIN, "feature_cache": str(tmp_path / "feats")}
    over["model"] = {**TINY_TRAIN["model"], "audio": {"kind": "whisper", "width": 16,
                                                       "layers": 1}}
    best = train(small_corpus, tmp_path / "run", TrainConfig.from_dict(over), device="cpu")
    log = [json.loads(x) for x in (tmp_path / "run" / "train_log.jsonl").read_text().split("\n")
           if x]
    feats = next(r for r in log if r["event"] == "features")
    index = open_dataset(small_corpus)
    n = len(index.split("train")) + len(index.split("val"))
    assert feats["sequences"] == n and feats["computed"] == n
    assert json.loads((best / "config.json").read_text())["model"]["audio"]["kind"] == "whisper"
    train(small_corpus, tmp_path / "run2", TrainConfig.from_dict(over), device="cpu")
    log2 = [json.loads(x) for x in (tmp_path / "run2" / "train_log.jsonl").read_text()
            .split("\n") if x]
    assert next(r for r in log2 if r["event"] == "features")["computed"] == 0
    # the trained model animates from the waveform alone (the cache is training-only)
    from stylespeaker.model.inference import InferenceModel

    model = InferenceModel.load(best, "cpu")
    smp = index.load(index.split("test-a")[0])
    motion = model.generate_motion(smp.audio, model.speaker_style(smp.motion))
    assert motion.shape[0] == smp.vertices.shape[0] and np.isfinite(motion).all()


@needs_whisper
def test_windowed_inference_encodes_the_audio_once(small_corpus: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Generation windows slice one whole-waveform pass of the frozen encoder, so a window
    hears its context and the encoder runs once however many windows there are."""
    from stylespeaker.model import whisper as W
    from stylespeaker.model.inference import InferenceModel
    from stylespeaker.model.network import StyleSpeaker

    cfg = TrainConfig.from_dict(TINY_TRAIN).model
    cfg.audio.kind = "whisper"
    cfg.mesh.num_vertices = 12
    torch.manual_seed(0)
    net = StyleSpeaker(cfg).eval()
    calls: list[int] = []
    real = W.whisper_features
    monkeypatch.setattr(W, "whisper_features",
                        lambda a, n: calls.append(int(n[0])) or real(a, n))
    audio = _speech(3.0)
    style = np.zeros(cfg.style.d_s)
    whole = InferenceModel(net, "cpu")
    one = whole.generate_motion(audio, style)
    assert calls == [len(audio)]
    windowed = whole.with_settings(window_s=1.0, overlap_s=0.2)
    many = windowed.generate_motion(audio, style)
    assert calls == [len(audio)] * 2 and many.shape == one.shape
    # a window's motion is the whole pass's motion there, up to the cross-fades
    np.testing.assert_allclose(many[:20], one[:20], atol=1e-5)


def test_lip_gap_term_trains_and_is_logged(small_corpus: Path, tmp_path: Path) -> None:
    from stylespeaker.model.datasets import open_dataset as od
    from stylespeaker.model.train import _lip_pairs

    pairs = _lip_pairs(od(small_corpus))
    assert pairs.shape[1] == 2 and (13, 14) in [tuple(p) for p in pairs.tolist()]
    over = {**TINY_TRAIN, "loss": {"lip_gap": 1.0}}
    train(small_corpus, tmp_path / "run", TrainConfig.from_dict(over), device="cpu")
    log = [json.loads(x) for x in (tmp_path / "run" / "train_log.jsonl").read_text().split("\n")
           if x]
    epoch = next(r for r in log if r["event"] == "epoch")
    assert epoch["train_lip_gap"] > 0
    with pytest.raises(ConfigError, match="loss weights"):
        TrainConfig.from_dict({"loss": {"lip_gap": -1.0}})
