"""The bilabial closure detector and the lip closing it drives (model/closure.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN, needs_whisper

from stylespeaker.common.errors import InputError
from stylespeaker.model import closure as C
from stylespeaker.model.config import ClosureConfig, ConfigError, ModelConfig
from stylespeaker.model.corpus.grid_corpus import closure_field, opening_mm
from stylespeaker.reconstruction.face_model import load_face_model


def test_frame_labels_cover_bilabials_only() -> None:
    ph = [{"symbol": "a", "start_s": 0.0, "end_s": 0.2}, {"symbol": "m", "start_s": 0.2,
          "end_s": 0.3}, {"symbol": "B", "start_s": 0.5, "end_s": 0.51},
          {"symbol": "P", "start_s": 0.9, "end_s": 1.2}]
    y = C.frame_labels(ph, 30, 30.0)
    assert np.flatnonzero(y).tolist() == [6, 7, 8, 15, 27, 28, 29]   # 0.51 s → nearest frame


def test_detected_spans_are_runs_above_the_threshold() -> None:
    p = np.array([0.1, 0.6, 0.7, 0.2, 0.9, 0.1])
    spans = C.detected_spans(p, 0.5, 10.0)
    assert [(s.start_s, s.end_s) for s in spans] == [(0.1, 0.3), (0.4, 0.5)]
    assert C.detected_spans(np.zeros(4), 0.5, 10.0) == []


def test_close_lips_closes_detections_and_leaves_the_rest() -> None:
    fm = load_face_model()
    field = closure_field(fm)
    T = 60
    motion = np.zeros((T, 468, 3), np.float32)
    jaw = fm.arrays.shapes[list(fm.arrays.shape_names).index("jawOpen")]
    motion[:] = 0.4 * jaw                                    # the mouth open all along
    zero = np.zeros((468, 3), np.float32)
    o0 = opening_mm(motion + 0, zero)
    assert o0.min() > 2.0
    prob = np.zeros(T)
    prob[30:33] = 0.9
    cfg = ClosureConfig(enabled=True)
    out = C.close_lips(motion, prob, 30.0, cfg, field)
    o = opening_mm(out, zero)
    assert o[29:34].max() == pytest.approx(cfg.target_mm, abs=1e-3)   # held over run ± 1
    assert np.array_equal(out[:25], motion[:25]) and np.array_equal(out[38:], motion[38:])
    assert C.close_lips(motion, np.zeros(T), 30.0, cfg, field) is motion


def test_detection_scores() -> None:
    lab = [np.array([0, 1, 1, 0, 0, 1, 0], np.float32)]
    prob = [np.array([0, 0.9, 0.2, 0.8, 0, 0, 0])]
    s = C.detection_scores(prob, lab, 0.5)
    assert s["precision"] == 0.5 and s["recall"] == pytest.approx(1 / 3)
    assert s["bilabials"] == 2 and s["bilabials_found"] == 0.5


def test_config_needs_a_frozen_encoder() -> None:
    with pytest.raises(ConfigError, match="closure.enabled needs"):
        ModelConfig.from_dict({"closure": {"enabled": True}, "audio": {"kind": "mel"}})
    ModelConfig.from_dict({"closure": {"enabled": True}, "audio": {"kind": "whisper"}})
    with pytest.raises(ConfigError, match="closure.threshold"):
        ModelConfig.from_dict({"closure": {"threshold": 1.5}})
    assert "closure" not in ModelConfig().to_dict()       # old checkpoints' config.json


@pytest.fixture(scope="module")
def whisper_run(small_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from stylespeaker.model.train import TrainConfig, train

    out = tmp_path_factory.mktemp("wrun")
    over = {**TINY_TRAIN, "feature_cache": str(out / "feats")}
    over["model"] = {**TINY_TRAIN["model"], "audio": {"kind": "whisper", "width": 16,
                                                       "layers": 1}}
    return train(small_corpus, out / "run", TrainConfig.from_dict(over), device="cpu")


@needs_whisper
def test_train_closure_adds_the_detector(whisper_run: Path, small_corpus: Path,
                                         tmp_path: Path) -> None:
    from stylespeaker.model.checkpoint import load_checkpoint
    from stylespeaker.model.datasets import open_dataset
    from stylespeaker.model.inference import InferenceModel

    out = C.train_closure(whisper_run, [small_corpus], tmp_path / "ck",
                          C.ClosureTrainConfig(epochs=2),
                          feature_cache=tmp_path / "feats")
    ck = load_checkpoint(out)
    assert ck.config.closure.enabled
    assert any(k.startswith("closure_detector.") for k in ck.state_dict)
    before = load_checkpoint(whisper_run)
    for k, v in before.state_dict.items():                # the rest is unchanged
        assert torch.equal(ck.state_dict[k], v), k
    assert set(json.loads((out / "metrics.json").read_text())["closure_val"]) >= {
        "precision", "recall", "bilabials_found"}
    ix = open_dataset(small_corpus)
    smp = ix.load(ix.split("test-a")[0])
    with_det, without = InferenceModel.load(out, "cpu"), InferenceModel.load(whisper_run, "cpu")
    style = without.speaker_style(smp.motion)
    a = with_det.generate_motion(smp.audio, style)
    b = without.generate_motion(smp.audio, style)
    frozen = with_det._frozen(smp.audio, a.shape[0])
    prob = with_det.closure_probability(frozen)
    far = np.ones(len(a), bool)                           # frames no detection reaches
    for s in C.detected_spans(prob, ck.config.closure.threshold, 30.0):
        lo, hi = int(round(s.start_s * 30)) - 4, int(round(s.end_s * 30)) + 4
        far[max(lo, 0):hi] = False
    assert np.array_equal(a[far], b[far])
    with pytest.raises(InputError, match="exists"):
        C.train_closure(whisper_run, [small_corpus], out, C.ClosureTrainConfig(epochs=1))


def test_train_closure_refuses_a_mel_checkpoint(tiny_run: Path, small_corpus: Path,
                                                tmp_path: Path) -> None:
    with pytest.raises(InputError, match="closure.enabled needs"):
        C.train_closure(tiny_run, [small_corpus], tmp_path / "x")


def test_cli_train_closure_errors(tiny_run: Path, small_corpus: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from stylespeaker.cli.main import app

    r = CliRunner().invoke(app, ["train-closure", str(tiny_run), str(small_corpus), "-o",
                                 str(tmp_path / "x"), "-q"])
    assert r.exit_code != 0 and "closure.enabled needs" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "x").exists()
