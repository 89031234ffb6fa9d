"""Training loop, checkpoints and resume state (model/train.py, model/checkpoint.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import TINY_TRAIN
from safetensors.torch import load_file, save_file

from stylespeaker.common.errors import InputError
from stylespeaker.model import checkpoint as C
from stylespeaker.model.config import ConfigError, ModelConfig
from stylespeaker.model.network import StyleSpeaker
from stylespeaker.model.train import TrainConfig, _Loader, motion_rms, train
from stylespeaker.reconstruction.face_model import MODEL_ID

TINY = {**TINY_TRAIN, "epochs": 2, "batch_size": 8}


def tiny(**over: object) -> TrainConfig:
    return TrainConfig.from_dict({**TINY, **over})


@pytest.fixture(scope="session")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The --small synthetic corpus (4 + 2 speakers × 6 sentences)."""
    from stylespeaker.model.corpus.synth import synth_corpus
    out = tmp_path_factory.mktemp("corpus") / "small"
    try:
        synth_corpus(out, small=True)
    except InputError as e:                     # e.g. espeak-ng missing
        pytest.skip(f"cannot synthesise the corpus: {e}")
    return out


def weights(run: Path, sub: str = "last") -> dict[str, torch.Tensor]:
    return load_file(str(run / sub / C.WEIGHTS))


def assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.fixture(scope="session")
def reference_run(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two uninterrupted epochs of the tiny config."""
    out = tmp_path_factory.mktemp("runs") / "ref"
    train(corpus, out, tiny(), device="cpu")
    return out


# ─────────────────────────────── config ───────────────────────────────


def test_train_config_strict_and_round_trip(tmp_path: Path) -> None:
    cfg = tiny()
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    for bad in ({"epoch": 3}, {"loss": {"recc": 1.0}}, {"model": {"decoder": {"depth": 2}}}):
        with pytest.raises(ConfigError, match="unknown key"):
            TrainConfig.from_dict(bad)
    with pytest.raises(ConfigError, match="must be int"):
        TrainConfig.from_dict({"epochs": "ten"})
    with pytest.raises(ConfigError, match="best_metric"):
        TrainConfig.from_dict({"best_metric": "loss"})
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"epochs": 3, "loss": {"trend_orders": 1}}))
    c = TrainConfig.from_file(p)
    assert c.epochs == 3 and c.loss.trend_orders == 1 and c.lr == 1e-4
    d = TrainConfig()
    assert (d.epochs, d.lr, d.lr_decay_epoch, d.lr_decay_factor) == (50, 1e-4, 40, 0.25)
    assert (d.loss.rec, d.loss.style, d.loss.trend, d.loss.lcon) == (1.0, 0.001, 1.0, 0.001)


def test_reference_is_another_sentence(corpus: Path) -> None:
    import numpy as np

    from stylespeaker.model.datasets import open_dataset
    index = open_dataset(corpus)
    loader = _Loader(index, index.fps, 16000)
    for s in index.split("train"):
        for seed in range(5):
            ref = loader.reference_for(s, np.random.default_rng(seed))
            assert ref.subject == s.subject and ref.id != s.id and ref.split == "train"
    for s in index.split("val"):
        ref = loader.reference_for(s, None)
        assert ref.subject == s.subject and ref.split == "train"
    scale = motion_rms(index, index.split("train"))
    assert 1e-4 < scale < 1e-2                                     # metres


# ─────────────────────────────── training ───────────────────────────────


def test_run_layout_log_and_metrics(reference_run: Path) -> None:
    for sub in ("best", "last"):
        ck = C.load_checkpoint(reference_run / sub)
        assert ck.face_model_id == MODEL_ID and ck.num_vertices == 468
        assert ck.speakers == ["S01", "S02", "S03", "S04"] and ck.centres.shape == (4, 8)
        assert ck.motion_scale > 0 and ck.fps == 30.0 and ck.units == "m"
        assert ck.sha256 == C.sha256_file(ck.path / C.WEIGHTS)
        assert "val_rec" in ck.metrics and "train_rec" in ck.metrics
    # a training folder resolves to its best checkpoint
    assert C.load_checkpoint(reference_run).path == reference_run / "best"
    recs = [json.loads(line) for line in (reference_run / "train_log.jsonl").read_text()
            .splitlines()]
    events = [r["event"] for r in recs]
    assert events[0] == "start" and events[-1] == "end" and events.count("epoch") == 2
    ep = [r for r in recs if r["event"] == "epoch"]
    assert ep[-1]["epoch"] == 2 and ep[-1]["val_lve_tf_mm"] > 0
    tensors, info = C.load_train_state(reference_run)
    assert info["epoch"] == 2 and info["batch_in_epoch"] == 0 and "rng.torch" in tensors
    assert any(k.startswith("optim.") for k in tensors)


def test_same_seed_same_weights(corpus: Path, reference_run: Path, tmp_path: Path) -> None:
    seen: list[float] = []
    train(corpus, tmp_path / "again", tiny(), device="cpu",
          progress=lambda p: seen.append(p.eta_s))
    assert_same(weights(reference_run), weights(tmp_path / "again"))
    assert len(seen) == 4 and seen[-1] == 0.0 and all(e >= 0 for e in seen)
    other = tmp_path / "seed1"
    train(corpus, other, tiny(epochs=1, seed=1), device="cpu")
    first = weights(other)
    assert not all(torch.equal(first[k], weights(reference_run)[k]) for k in first)


class KillError(Exception):
    pass


def test_resume_after_epoch_equals_uninterrupted(corpus: Path, reference_run: Path,
                                                 tmp_path: Path) -> None:
    out = tmp_path / "run"

    def kill_after_epoch_1(rec: dict) -> None:
        if rec["event"] == "epoch" and rec["epoch"] == 1:
            raise KillError

    with pytest.raises(KillError):
        train(corpus, out, tiny(), device="cpu", log=kill_after_epoch_1)
    assert C.load_train_state(out)[1]["epoch"] == 1
    with pytest.raises(InputError, match="output exists"):
        train(corpus, out, tiny(), device="cpu")
    train(corpus, out, None, resume=True, device="cpu")
    assert_same(weights(reference_run), weights(out))
    assert_same(C.load_train_state(reference_run)[0], C.load_train_state(out)[0])


def test_resume_mid_epoch_equals_uninterrupted(corpus: Path, reference_run: Path,
                                               tmp_path: Path) -> None:
    out = tmp_path / "run"

    def kill(p: object) -> None:
        if p.global_step == 4:          # type: ignore[attr-defined]  # last step of epoch 2
            raise KillError

    with pytest.raises(KillError):
        train(corpus, out, tiny(save_every_steps=1), device="cpu", progress=kill)
    info = C.load_train_state(out)[1]
    assert (info["epoch"], info["batch_in_epoch"]) == (1, 1)
    with pytest.raises(InputError, match="differs"):
        train(corpus, out, tiny(lr=1e-3), resume=True, device="cpu")
    train(corpus, out, tiny(save_every_steps=1), resume=True, device="cpu")
    assert_same(weights(reference_run), weights(out))


def test_resume_without_state_and_force(corpus: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="nothing to resume"):
        train(corpus, tmp_path / "none", tiny(), resume=True, device="cpu")
    out = tmp_path / "x"
    out.mkdir()
    (out / "junk.txt").write_text("x")
    best = train(corpus, out, tiny(epochs=1), device=torch.device("cpu"), force=True)
    assert best == out / "best" and not (out / "junk.txt").exists()


# ─────────────────────────────── checkpoints ───────────────────────────────


def tiny_model() -> StyleSpeaker:
    torch.manual_seed(0)
    cfg = ModelConfig.from_dict({**TINY["model"], "mesh": {"num_vertices": 10,
                                                           "motion_scale": 0.003}})
    m = StyleSpeaker(cfg)
    torch.nn.init.normal_(m.mesh_decoder.weight)
    return m


def saved(tmp_path: Path) -> Path:
    return C.save_checkpoint(tmp_path / "ck", tiny_model(), face_model_id="fm-test", units="m",
                             speakers=["a", "b"], centres=torch.eye(2, 8),
                             metrics={"val_rec": 0.5})


def test_checkpoint_round_trip_bitwise(tmp_path: Path) -> None:
    model = tiny_model()
    p = saved(tmp_path)
    assert sorted(os.listdir(p)) == ["config.json", "metrics.json", "model.safetensors"]
    ck = C.load_checkpoint(p)
    assert_same({k: v for k, v in model.state_dict().items()}, ck.state_dict)
    assert ck.config == model.config and ck.metrics == {"val_rec": 0.5}
    assert torch.equal(ck.centres, torch.eye(2, 8)) and ck.speakers == ["a", "b"]
    meta = json.loads((p / "config.json").read_text())
    assert meta["weights_sha256"] == C.sha256_file(p / C.WEIGHTS) == ck.sha256
    assert meta["face_model"] == {"id": "fm-test", "num_vertices": 10}
    assert meta["motion_normalisation"]["scale"] == 0.003
    rebuilt = ck.build_model()
    assert_same(model.state_dict(), rebuilt.state_dict())
    assert not rebuilt.training


def test_checkpoint_bytes_depend_on_the_weights_only(tmp_path: Path) -> None:
    """The same weights give the same model.safetensors bytes (so the same sha256 in style
    files) at every save; safetensors itself writes its metadata map in a random order."""
    import safetensors.torch as st

    digests = {C.sha256_file(saved(tmp_path / f"r{i}") / C.WEIGHTS) for i in range(6)}
    assert len(digests) == 1
    raw = (tmp_path / "r0" / "ck" / C.WEIGHTS).read_bytes()
    n = int.from_bytes(raw[:8], "little")
    assert n % 8 == 0 and raw[8:9] == b"{"
    header = json.loads(raw[8: 8 + n])
    assert list(header["__metadata__"]) == sorted(header["__metadata__"])
    assert_same(st.load(raw), tiny_model().state_dict())   # still a valid safetensors file


def one_line(e: pytest.ExceptionInfo[InputError]) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_checkpoint_other_face_model_or_vertex_count(tmp_path: Path) -> None:
    p = saved(tmp_path)
    with pytest.raises(InputError, match="face model") as e:
        C.load_checkpoint(p, face_model_id=MODEL_ID)
    one_line(e)
    with pytest.raises(InputError, match="5023 vertices"):
        C.load_checkpoint(p, num_vertices=5023)
    meta = json.loads((p / "config.json").read_text())
    meta["face_model"]["num_vertices"] = 468
    (p / "config.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="differs from model.mesh.num_vertices"):
        C.load_checkpoint(p)


def test_checkpoint_truncated_or_corrupted(tmp_path: Path) -> None:
    p = saved(tmp_path)
    w = p / C.WEIGHTS
    raw = w.read_bytes()
    w.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="truncated") as e:
        C.load_checkpoint(p)
    one_line(e)
    w.write_bytes(raw[:5])
    with pytest.raises(InputError, match="truncated"):
        C.load_checkpoint(p)
    w.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}" + raw[24:])
    with pytest.raises(InputError, match="corrupted"):
        C.load_checkpoint(p)
    flipped = bytearray(raw)
    flipped[-3] ^= 0xFF                                   # one weight byte
    w.write_bytes(bytes(flipped))
    with pytest.raises(InputError, match="sha256"):
        C.load_checkpoint(p)
    w.unlink()
    with pytest.raises(InputError, match="missing model.safetensors"):
        C.load_checkpoint(p)


def test_checkpoint_unknown_config_key_and_bad_json(tmp_path: Path) -> None:
    p = saved(tmp_path)
    meta = json.loads((p / "config.json").read_text())
    meta["model"]["decoder"]["depth"] = 3
    (p / "config.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="unknown key 'decoder.depth'") as e:
        C.load_checkpoint(p)
    one_line(e)
    (p / "config.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        C.load_checkpoint(p)


def test_checkpoint_nan_weights_and_shape_mismatch(tmp_path: Path) -> None:
    p = saved(tmp_path)
    w = p / C.WEIGHTS
    t = load_file(str(w))
    t["mesh_decoder.bias"][0] = float("nan")
    save_file(t, str(w))
    meta = json.loads((p / "config.json").read_text())
    meta["weights_sha256"] = C.sha256_file(w)             # a consistent but NaN file
    (p / "config.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="NaN") as e:
        C.load_checkpoint(p)
    one_line(e)
    t["mesh_decoder.bias"] = torch.zeros(3)
    save_file(t, str(w))
    meta["weights_sha256"] = C.sha256_file(w)
    (p / "config.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="shape"):
        C.load_checkpoint(p)
    with pytest.raises(InputError, match="NaN"):
        bad = tiny_model()
        with torch.no_grad():
            bad.start[0] = float("inf")
        C.save_checkpoint(tmp_path / "bad", bad, face_model_id="x", units="m",
                          speakers=["a"], centres=torch.zeros(1, 8))
    assert not (tmp_path / "bad").exists()


def test_not_a_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        C.load_checkpoint(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a checkpoint"):
        C.load_checkpoint(tmp_path / "empty")


# ─────────────────────────────── DDP ───────────────────────────────


def torchrun(*args: str, timeout: int = 240) -> subprocess.CompletedProcess[str]:
    """Two CPU processes under torchrun (one intra-op thread each)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc_per_node", "2", *args],
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_ddp_two_cpu_processes(corpus: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({**TINY, "epochs": 1, "batch_size": 4}))
    out = tmp_path / "ddp"
    out.mkdir()
    (out / "junk.txt").write_text("x")           # --force: rank 0 empties it, all ranks wait
    r = torchrun("-m", "stylespeaker.cli", "train", str(corpus), "-o", str(out),
                 "--config", str(cfg), "--device", "cpu", "--force")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "terminate called" not in r.stderr
    assert r.stdout.count("best checkpoint:") == 1             # rank 0 only
    assert f"best checkpoint: {out / 'best'}" in r.stdout
    assert not (out / "junk.txt").exists()
    ck = C.load_checkpoint(out)
    assert ck.path == out / "best"
    recs = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    start = recs[0]
    # 16 sequences over 2 ranks × batch 4 → 2 steps per epoch per rank
    assert start["world_size"] == 2 and start["steps_per_epoch"] == 2
    assert [r["event"] for r in recs].count("epoch") == 1     # only rank 0 writes
    assert C.load_train_state(out)[1]["world_size"] == 2


GLOO_THREADS_AFTER_CLOSE = r"""
import os, torch
from torch import nn
from stylespeaker.model.train import _setup_distributed
dd = _setup_distributed(torch.device("cpu"))
net = nn.parallel.DistributedDataParallel(nn.Linear(2, 2))
del net
dd.close()
names = []
for t in os.listdir("/proc/self/task"):
    try:
        names.append(open(f"/proc/self/task/{t}/comm").read().strip())
    except OSError:
        pass
os.write(1, f"gloo threads: {sorted(n for n in names if 'gloo' in n)}\n".encode())  # atomic
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="lists threads in /proc")
def test_ddp_teardown_stops_gloo_threads() -> None:
    """After the process group is destroyed no gloo thread may be left: threads still alive
    at interpreter shutdown made a rank abort now and then ("terminate called without an
    active exception"), because the group outlived destroy_process_group."""
    r = torchrun("--no-python", sys.executable, "-c", GLOO_THREADS_AFTER_CLOSE, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("gloo threads: []") == 2, r.stdout
