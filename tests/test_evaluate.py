"""Evaluation protocol (Test-A / Test-B references), the JSON contract, baselines, the tiny
model on the small synthetic corpus, determinism, output files and bad input."""

from __future__ import annotations

import importlib.util
import json
import pickle
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from stylespeaker.common.errors import InputError
from stylespeaker.model import evaluate as E
from stylespeaker.model import metrics as M
from stylespeaker.model.config import ModelConfig
from stylespeaker.model.corpus import layout as L
from stylespeaker.model.datasets import DatasetIndex, open_dataset
from stylespeaker.model.network import StyleSpeaker

HAS_TTS = importlib.util.find_spec("espeakng_loader") is not None
TOP_KEYS = {"split", "checkpoint", "n_sequences", "metrics", "per_sequence"}
ROW_KEYS = {"id", "subject", "reference", "frames", "frames_gt", "frames_pred", "units",
            "lve_mm", "lve_sq", "fve_mm", "fdd", "fdtw_mm", "ffe", "lve_sum_mm", "lve_sq_sum",
            "fve_sum_mm"}


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Batch-1 autoregressive decoding of a tiny model is fastest on one thread (the 2 cores
    are shared); restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_model(num_vertices: int = 468, seed: int = 0) -> StyleSpeaker:
    """An untrained few-thousand-parameter model with a randomised (non-zero) mesh decoder."""
    cfg = ModelConfig.from_dict({
        "audio": {"kind": "mel", "n_mels": 16, "width": 16, "layers": 1},
        "decoder": {"d_model": 16, "heads": 2, "layers": 1, "ffn": 32, "period": 5,
                    "dropout": 0.0},
        "style": {"d_s": 8, "primitives": 2, "tcn_layers": 1, "tcn_width": 8, "tcn_kernel": 3},
        "mesh": {"num_vertices": num_vertices, "fps": 30.0, "motion_scale": 0.002},
    })
    torch.manual_seed(seed)
    model = StyleSpeaker(cfg)
    torch.nn.init.normal_(model.mesh_decoder.weight, std=0.1)
    return model


def check_contract(r: dict[str, Any], split: str, n: int) -> None:
    assert set(r) == TOP_KEYS
    assert r["split"] == split and r["n_sequences"] == n == len(r["per_sequence"])
    assert list(r["metrics"]) == list(M.METRIC_KEYS)
    assert all(isinstance(v, float) and np.isfinite(v) for v in r["metrics"].values())
    for row in r["per_sequence"]:
        assert set(row) == ROW_KEYS
    assert json.loads(json.dumps(r, allow_nan=False)) == r


# ──────────────────────────────── the small synthetic corpus ────────────────────────────────

@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> DatasetIndex:
    if not HAS_TTS:
        pytest.skip("espeakng_loader (tts extra) missing")
    from stylespeaker.model.corpus.synth import synth_corpus

    return open_dataset(synth_corpus(tmp_path_factory.mktemp("ev") / "c", small=True))


def test_plan_follows_the_reference_protocol(corpus: DatasetIndex) -> None:
    a = E.evaluation_plan(corpus, "test-a")
    # 4 seen speakers × 1 Test-A sentence, each with its first training sentence
    assert [(s.id, r.id) for s, r in a] == [(f"S0{k}_sentence06", f"S0{k}_sentence01")
                                            for k in range(1, 5)]
    assert all(r.split == "train" for _, r in a)
    b = E.evaluation_plan(corpus, "test-b")
    # 2 unseen speakers × 6 sentences, sentence01 of each is the reference and is not scored
    assert len(b) == 10
    assert {r.id for _, r in b} == {"U01_sentence01", "U02_sentence01"}
    assert not {s.id for s, _ in b} & {"U01_sentence01", "U02_sentence01"}
    assert all(s.subject == r.subject for s, r in b)
    v = E.evaluation_plan(corpus, "val")
    assert len(v) == 4 and all(r.split == "train" for _, r in v)


@pytest.mark.parametrize(("split", "n"), [("test-a", 4), ("test-b", 10)])
def test_model_result_contract_and_determinism(corpus: DatasetIndex, split: str, n: int) -> None:
    model = tiny_model()
    model.train()
    calls: list[tuple[str, int, int]] = []
    r = E.evaluate(model, corpus, split, progress=lambda *a: calls.append(a),
                   checkpoint="tiny.safetensors")
    check_contract(r, split, n)
    assert r["checkpoint"] == "tiny.safetensors"
    assert model.training                                   # flag restored
    assert calls == [("sequences", i, n) for i in range(1, n + 1)]
    for row in r["per_sequence"]:
        assert row["units"] == "mm"
        assert row["frames"] == row["frames_gt"] == row["frames_pred"] \
            == corpus.get(row["id"]).frames
        assert row["reference"] != row["id"]
    # the model moves the face (randomised output layer), so it is not the template
    assert r["metrics"]["fve_mm"] > 0
    if split == "test-a":                                    # deterministic (a fresh model)
        again = E.evaluate(tiny_model(), corpus, split, checkpoint="tiny.safetensors")
        assert again == r


def test_baselines_and_cross_check(corpus: DatasetIndex) -> None:
    zero = E.evaluate(E.ZeroMotionPredictor(), corpus, "test-b")
    check_contract(zero, "test-b", 10)
    assert zero["checkpoint"] == "baseline:zero-motion"
    # the zero-motion baseline equals the metrics of "prediction = 0 motion" computed directly
    regions = E.default_regions(corpus)
    seqs = []
    for row in zero["per_sequence"]:
        gt = corpus.load(row["id"]).motion
        seqs.append(M.sequence_metrics(gt, np.zeros_like(gt), lip=regions["lips"],
                                       upper_face=regions["upper_face"], units="m"))
    for k, v in M.pool(seqs).items():
        assert zero["metrics"][k] == pytest.approx(v, rel=1e-9), k
    # a still prediction: FDD is the ground truth's own dynamics (positive), FDTW = FVE per
    # sequence (pooled FVE weighs frames, FDTW sequences)
    assert zero["metrics"]["fdd"] > 0
    assert zero["metrics"]["fdd"] == pytest.approx(zero["metrics"]["fdd_abs"])
    for row in zero["per_sequence"]:
        assert row["fdtw_mm"] == pytest.approx(row["fve_mm"], rel=1e-5)
    ref_mean = E.evaluate(E.MeanMotionPredictor(), corpus, "test-b")
    train_mean = E.evaluate(E.MeanMotionPredictor.fit(corpus), corpus, "test-a")
    check_contract(ref_mean, "test-b", 10)
    check_contract(train_mean, "test-a", 4)
    assert ref_mean["metrics"]["fve_mm"] < zero["metrics"]["fve_mm"]
    table = E.metrics_table_markdown([zero, ref_mean, train_mean])
    lines = table.strip().splitlines()
    assert len(lines) == 5 and "LVE (mm)" in lines[0] and "FFE (mm²)" in lines[0]
    assert lines[2].startswith("| baseline:zero-motion | test-b | 10 |")


def test_write_metrics(corpus: DatasetIndex, tmp_path: Path) -> None:
    r = E.evaluate(E.ZeroMotionPredictor(), corpus, "test-a")
    out = E.write_metrics(r, tmp_path / "m.json")
    assert json.loads(out.read_text()) == r
    with pytest.raises(InputError, match="exists"):
        E.write_metrics(r, out)
    E.write_metrics({**r, "checkpoint": "x"}, out, force=True)
    assert json.loads(out.read_text())["checkpoint"] == "x"
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]      # no temporary left


def test_model_that_does_not_fit(corpus: DatasetIndex) -> None:
    with pytest.raises(InputError, match="vertices"):
        E.evaluate(tiny_model(num_vertices=12), corpus, "test-a")


# ───────────────────────── a hand-made BIWI-layout dataset (no TTS) ─────────────────────────

NV = 6
OFFSET = np.array([0.3, 0.4, 0.0], np.float32)     # |OFFSET| = 0.5 BIWI units


def biwi(root: Path, frames: int = 12) -> DatasetIndex:
    """F2 (seen: e01, e02 train, e37, e38 Test-A), F1 (unseen: e37 … e40 Test-B), M6 (unseen,
    one sentence). Every frame = template + a constant OFFSET on every vertex."""
    names = ["F2_e01", "F2_e02", "F2_e37", "F2_e38", "F1_e37", "F1_e38", "F1_e39", "F1_e40",
             "M6_e40"]
    (root / "wav").mkdir(parents=True)
    (root / "vertices_npy").mkdir()
    rng = np.random.default_rng(0)
    templates = {s: rng.normal(size=(NV, 3)).astype(np.float32) for s in ("F2", "F1", "M6")}
    for n in names:
        v = np.repeat((templates[n.split("_")[0]] + OFFSET)[None], frames, 0)
        np.save(root / "vertices_npy" / f"{n}.npy", v.reshape(frames, -1))
        t = np.arange(int(frames / 25.0 * 16000)) / 16000
        L.write_wav(root / "wav" / f"{n}.wav", 0.3 * np.sin(2 * np.pi * 220 * t), 16000)
    with open(root / "templates.pkl", "wb") as fh:
        pickle.dump(templates, fh, protocol=2)
    return open_dataset(root, "biwi")


REGIONS = {"lip_region": np.array([0, 1]), "upper_face_region": np.array([4, 5])}


def test_hand_values_in_biwi_units(tmp_path: Path) -> None:
    ix = biwi(tmp_path / "biwi")
    r = E.evaluate(E.ZeroMotionPredictor(), ix, "test-b", **REGIONS)
    check_contract(r, "test-b", 3)                   # F1: 4 − reference; M6: only a reference
    assert [row["id"] for row in r["per_sequence"]] == ["F1_e38", "F1_e39", "F1_e40"]
    assert {row["reference"] for row in r["per_sequence"]} == {"F1_e37"}
    assert {row["units"] for row in r["per_sequence"]} == {"biwi"}
    m = r["metrics"]
    assert m["lve_mm"] == pytest.approx(0.5, rel=1e-6)      # biwi units, not scaled
    assert m["lve_sq"] == pytest.approx(0.25, rel=1e-6)
    assert m["fve_mm"] == pytest.approx(0.5, rel=1e-6)
    assert m["fdtw_mm"] == pytest.approx(0.5, rel=1e-6)
    assert m["fdd"] == pytest.approx(0.0, abs=1e-9)
    assert m["ffe"] == pytest.approx((0.3 ** 2 + 0.4 ** 2) / 3, rel=1e-5)
    # the reference's mean motion is exactly the offset: a perfect prediction
    perfect = E.evaluate(E.MeanMotionPredictor(), ix, "test-b", **REGIONS)
    assert all(v == pytest.approx(0.0, abs=1e-6) for v in perfect["metrics"].values())
    assert "LVE (biwi)" in E.metrics_table_markdown([r, perfect])
    a = E.evaluate(E.ZeroMotionPredictor(), ix, "test-a", **REGIONS)
    check_contract(a, "test-a", 2)
    assert {row["reference"] for row in a["per_sequence"]} == {"F2_e01"}


def test_reference_override(tmp_path: Path) -> None:
    ix = biwi(tmp_path / "biwi")
    plan = E.evaluation_plan(ix, "test-b", references={"F1": "F1_e40"})
    assert [(s.id, r.id) for s, r in plan] == [("F1_e37", "F1_e40"), ("F1_e38", "F1_e40"),
                                               ("F1_e39", "F1_e40")]
    plan_a = E.evaluation_plan(ix, "test-a", references={"F2": "F2_e02"})
    assert {r.id for _, r in plan_a} == {"F2_e02"}
    with pytest.raises(InputError, match="not a sentence of"):
        E.evaluation_plan(ix, "test-b", references={"F1": "F2_e01"})


def test_protocol_errors(tmp_path: Path) -> None:
    ix = biwi(tmp_path / "biwi")
    with pytest.raises(ValueError, match="unknown split"):
        E.evaluation_plan(ix, "train")
    with pytest.raises(InputError, match="no sequences"):
        E.evaluation_plan(ix, "val")
    with pytest.raises(InputError, match="not the default"):
        E.evaluate(E.ZeroMotionPredictor(), ix, "test-b")            # V = 6: regions needed
    with pytest.raises(TypeError):
        E.evaluate(object(), ix, "test-b", **REGIONS)  # type: ignore[arg-type]

    class Broken:
        name = "broken"
        sample_rate = None

        def __init__(self, out: np.ndarray) -> None:
            self.out = out

        def predict(self, inp: E.PredictionInput) -> np.ndarray:
            return self.out

    with pytest.raises(ValueError, match="shape"):
        E.evaluate(Broken(np.zeros((5, NV + 1, 3))), ix, "test-b", **REGIONS)
    with pytest.raises(ValueError, match="non-finite"):
        E.evaluate(Broken(np.full((5, NV, 3), np.nan)), ix, "test-b", **REGIONS)
    # a short prediction is scored on the common frames
    short = E.evaluate(Broken(np.zeros((5, NV, 3))), ix, "test-b", **REGIONS)
    assert {(row["frames"], row["frames_pred"]) for row in short["per_sequence"]} == {(5, 5)}


def test_seen_speaker_without_training_sentence(tmp_path: Path) -> None:
    ix = biwi(tmp_path / "biwi")
    for n in ("F2_e01", "F2_e02"):
        (ix.root / "wav" / f"{n}.wav").unlink()
        (ix.root / "vertices_npy" / f"{n}.npy").unlink()
    with pytest.raises(InputError, match="no training sentence"):
        E.evaluation_plan(open_dataset(ix.root, "biwi"), "test-a")


def test_tiny_model_on_biwi_layout(tmp_path: Path, device: str) -> None:
    ix = biwi(tmp_path / "biwi")
    with pytest.raises(InputError, match="fps"):
        E.evaluate(tiny_model(num_vertices=NV), ix, "test-b", **REGIONS)
    model = tiny_model(num_vertices=NV)
    model.config.mesh.fps = 25.0
    r = E.evaluate(model, ix, "test-b", device=device, **REGIONS)
    check_contract(r, "test-b", 3)
    assert r["checkpoint"] == "stylespeaker"
    assert all(row["frames_pred"] == 12 for row in r["per_sequence"])


def test_read_region(tmp_path: Path) -> None:
    p = tmp_path / "lve.txt"
    p.write_text("3\n1\n2\n3\n")
    np.testing.assert_array_equal(E.read_region(p, 5), [1, 2, 3])
    p.write_text("0, 4; 2")
    np.testing.assert_array_equal(E.read_region(p), [0, 2, 4])
    np.save(tmp_path / "r.npy", np.array([5, 0]))
    np.testing.assert_array_equal(E.read_region(tmp_path / "r.npy"), [0, 5])
    for bad, match in (("1 x 2", "integer"), ("", "empty"), ("9", "0 … 4")):
        p.write_text(bad)
        with pytest.raises(InputError, match=match):
            E.read_region(p, 5)
    with pytest.raises(InputError, match="cannot read"):
        E.read_region(tmp_path / "missing.txt")
