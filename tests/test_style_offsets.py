"""style.invariant_offsets: the speaker style ignores the split between neutral face and a
held expression that one video cannot make (model/offsets.py)."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import TINY_TRAIN

from stylespeaker.common.errors import InputError
from stylespeaker.model.config import ConfigError, ModelConfig
from stylespeaker.model.network import StyleSpeaker
from stylespeaker.model.offsets import rigid_modes, split_basis, split_rank
from stylespeaker.reconstruction.face_model import load_face_model


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


@pytest.fixture(scope="module")
def net(fm):
    torch.manual_seed(0)
    c = ModelConfig()
    c.audio.kind = "mel"
    c.mesh.num_vertices = fm.num_vertices
    c.mesh.motion_scale = 1e-3                     # motion in mm-sized network units
    c.style.invariant_offsets = split_rank(fm)
    m = StyleSpeaker(c).eval()
    m.set_offset_basis(split_basis(fm).float())
    return m


def test_split_basis(fm):
    B = split_basis(fm)
    assert B.shape == (3 * fm.num_vertices, fm.num_identity + 6) == (1404, 39)
    torch.testing.assert_close(B.T @ B, torch.eye(39, dtype=B.dtype), atol=1e-10, rtol=0)
    shift = torch.zeros(fm.num_vertices, 3, dtype=torch.float64)
    shift[:, 1] = 1.0
    for x in (shift, rigid_modes(fm.template)[4], fm.identity_basis[7].double()):
        v = x.reshape(-1)
        assert (v - B @ (B.T @ v)).norm() < 1e-8 * v.norm()     # in the span


def test_style_ignores_offsets_in_the_span_only(net, fm):
    g = torch.Generator().manual_seed(1)
    x = 2e-3 * torch.randn(2, 50, fm.num_vertices, 3, generator=g)
    s0 = net.speaker_style(x)
    held = (0.8 * fm.identity_basis[2] - 0.5 * fm.identity_basis[11]).float() * 3
    turn = 0.02 * rigid_modes(fm.template)[3].float()             # a constant head rotation
    for d in (held, turn, held + turn):
        torch.testing.assert_close(net.speaker_style(x + d), s0, atol=1e-5, rtol=1e-4)
    blink = 0.6 * fm.shapes[fm.shape_index("eyeBlinkLeft")].float()   # 90 % outside the span
    moved = (net.speaker_style(x + blink) - s0).abs().max()
    assert moved > 100 * (net.speaker_style(x + held) - s0).abs().max()
    faster = net.speaker_style(x[:, ::2].repeat_interleave(2, 1))    # dynamics still count
    assert (faster - s0).abs().max() > 1e-3


def test_padded_batch_keeps_the_invariance(net, fm):
    g = torch.Generator().manual_seed(2)
    x = 2e-3 * torch.randn(1, 30, fm.num_vertices, 3, generator=g)
    held = fm.identity_basis[5].float() * 2
    pad = torch.cat([x, 5e-3 * torch.ones(1, 10, fm.num_vertices, 3)], 1)
    a = net.speaker_style(x)
    b = net.speaker_style(pad + held, torch.tensor([30]))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_basis_errors(fm):
    c = ModelConfig()
    c.audio.kind = "mel"
    c.mesh.num_vertices = fm.num_vertices
    with pytest.raises(ValueError, match="invariant_offsets = 0"):
        StyleSpeaker(c).set_offset_basis(split_basis(fm).float())
    c.style.invariant_offsets = 5
    with pytest.raises(ValueError, match=r"must be \(1404, 5\)"):
        StyleSpeaker(c).set_offset_basis(split_basis(fm).float())
    c.style.invariant_offsets = -1
    with pytest.raises(ConfigError, match="invariant_offsets"):
        StyleSpeaker(c)
    assert "offset_basis" not in StyleSpeaker(ModelConfig()).state_dict()


def test_training_fills_and_saves_the_basis(small_corpus, tmp_path, device, fm):
    from stylespeaker.model.checkpoint import load_checkpoint
    from stylespeaker.model.train import TrainConfig, train

    cfg = copy.deepcopy(TINY_TRAIN)
    cfg["model"]["style"]["invariant_offsets"] = 39
    best = train(small_corpus, tmp_path / "run", TrainConfig.from_dict(cfg), device=device)
    ck = load_checkpoint(best)
    B = ck.state_dict["offset_basis"].double()
    torch.testing.assert_close(B @ B.T, split_basis(fm) @ split_basis(fm).T, atol=1e-5,
                               rtol=0)
    cfg["model"]["style"]["invariant_offsets"] = 12
    with pytest.raises(InputError, match="must be 39"):
        train(small_corpus, tmp_path / "bad", TrainConfig.from_dict(cfg), device=device)
