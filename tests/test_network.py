"""The StyleSpeaker network (model/network.py, model/audio.py, model/config.py), tiny configs."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from stylespeaker.model import audio as AU
from stylespeaker.model import network as N
from stylespeaker.model.config import ConfigError, ModelConfig

HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None
SR, FPS, V = 16000, 30.0, 12


def tiny_config(**decoder: object) -> ModelConfig:
    """A few-thousand-parameter model: V = 12, d_m = 16, period 5 (so the bias matters)."""
    cfg = {
        "audio": {"kind": "mel", "n_mels": 16, "width": 16, "layers": 2},
        "decoder": {"d_model": 16, "heads": 2, "layers": 2, "ffn": 32, "period": 5,
                    "align_window": 1, "dropout": 0.0, **decoder},
        "style": {"d_s": 8, "primitives": 4, "tcn_layers": 2, "tcn_width": 16, "tcn_kernel": 3},
        "mesh": {"num_vertices": V, "fps": FPS, "motion_scale": 0.01},
    }
    return ModelConfig.from_dict(cfg)


def make_model(seed: int = 0, dtype: torch.dtype = torch.float32, **decoder: object
               ) -> N.StyleSpeaker:
    """A tiny model whose zero-initialised mesh decoder is randomised (else outputs are 0)."""
    torch.manual_seed(seed)
    model = N.StyleSpeaker(tiny_config(**decoder))
    torch.nn.init.normal_(model.mesh_decoder.weight, std=0.3)
    torch.nn.init.normal_(model.mesh_decoder.bias, std=0.3)
    return model.to(dtype).eval()


def samples(frames: int) -> int:
    return int(frames * SR / FPS)


def batch(frames: list[int], ref_frames: list[int], seed: int = 1,
          dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """Padded batch: audio (B, N), target/reference motion (B, T, V, 3), lengths, template."""
    g = torch.Generator().manual_seed(seed)
    B, T, Tr, Na = len(frames), max(frames), max(ref_frames), samples(max(frames))
    audio = torch.zeros(B, Na, dtype=dtype)
    target = torch.zeros(B, T, V, 3, dtype=dtype)
    ref = torch.zeros(B, Tr, V, 3, dtype=dtype)
    for i, (t, r) in enumerate(zip(frames, ref_frames, strict=True)):
        audio[i, : samples(t)] = 0.1 * torch.randn(samples(t), generator=g, dtype=dtype)
        target[i, :t] = 0.01 * torch.randn(t, V, 3, generator=g, dtype=dtype)
        ref[i, :r] = 0.01 * torch.randn(r, V, 3, generator=g, dtype=dtype)
    return {"audio": audio, "template": torch.randn(B, V, 3, generator=g, dtype=dtype),
            "target": target, "reference": ref,
            "audio_lengths": torch.tensor([samples(t) for t in frames]),
            "frame_lengths": torch.tensor(frames), "reference_lengths": torch.tensor(ref_frames)}


def item(b: dict[str, torch.Tensor], i: int) -> dict[str, torch.Tensor]:
    """Item i of a padded batch, unpadded, as a batch of one."""
    t, r, n = int(b["frame_lengths"][i]), int(b["reference_lengths"][i]), \
        int(b["audio_lengths"][i])
    return {"audio": b["audio"][i:i + 1, :n], "template": b["template"][i:i + 1],
            "target": b["target"][i:i + 1, :t], "reference": b["reference"][i:i + 1, :r],
            "audio_lengths": None, "frame_lengths": None, "reference_lengths": None}


def train_fwd(model: N.StyleSpeaker, b: dict[str, torch.Tensor]) -> N.StyleSpeakerOutput:
    return model(b["audio"], b["template"], b["reference"], target_motion=b["target"],
                 audio_lengths=b["audio_lengths"], frame_lengths=b["frame_lengths"],
                 reference_lengths=b["reference_lengths"])


def gen(model: N.StyleSpeaker, b: dict[str, torch.Tensor], **kw: object) -> N.StyleSpeakerOutput:
    return model.generate(b["audio"], b["template"], b["reference"],
                          audio_lengths=b["audio_lengths"], frame_lengths=b["frame_lengths"],
                          reference_lengths=b["reference_lengths"], **kw)


class TestShapesAndPadding:
    def test_forward_shapes_batch_of_two(self) -> None:
        model, b = make_model(), batch([20, 31], [17, 25])
        cfg = model.config
        for out in (train_fwd(model, b), gen(model, b)):
            assert out.vertices.shape == (2, 31, V, 3) == out.displacement.shape
            assert out.frame_mask.tolist()[0] == [True] * 20 + [False] * 11
            for s in (out.speaker_style, out.audio_condition, out.style_bias, out.style):
                assert s.shape == (2, cfg.style.d_s)
            assert out.primitive_weights.shape == (2, cfg.style.primitives)
            assert out.viseme.shape == out.styled.shape == (2, 31, cfg.decoder.d_model)
            assert out.audio_features.shape == (2, 31, cfg.audio.width)
            # padded frames: zero displacement, i.e. the template
            assert torch.equal(out.vertices[0, 20:], b["template"][0, None].expand(11, V, 3))
        assert train_fwd(model, b).target_style.shape == (2, cfg.style.d_s)
        assert gen(model, b).target_style is None

    @pytest.mark.parametrize("mode", ["train", "generate"])
    def test_padding_does_not_change_valid_outputs(self, mode: str) -> None:
        model, b = make_model(), batch([20, 31], [25, 17])
        run = train_fwd if mode == "train" else gen
        out = run(model, b)
        for i in range(2):
            alone = run(model, item(b, i))
            t = int(b["frame_lengths"][i])
            torch.testing.assert_close(out.vertices[i, :t], alone.vertices[0], atol=1e-5,
                                       rtol=0)
            torch.testing.assert_close(out.style[i], alone.style[0], atol=1e-5, rtol=0)
            if mode == "train":
                torch.testing.assert_close(out.target_style[i], alone.target_style[0],
                                           atol=1e-5, rtol=0)

    def test_reference_of_another_length(self) -> None:
        model, b = make_model(), batch([40], [7])
        out = train_fwd(model, b)
        assert out.vertices.shape == (1, 40, V, 3) and torch.isfinite(out.vertices).all()
        long_ref = batch([40], [90], seed=2)["reference"]
        s_long = model.speaker_style(long_ref)
        assert s_long.shape == out.speaker_style.shape
        assert not torch.allclose(s_long, out.speaker_style)  # the reference matters
        # a one-frame reference works too
        assert torch.isfinite(model.speaker_style(long_ref[:, :1])).all()

    def test_given_speaker_style_equals_reference(self) -> None:
        model, b = make_model(), batch([15], [9])
        s_r = model.speaker_style(b["reference"])
        a = gen(model, b)
        c = model.generate(b["audio"], b["template"], speaker_style=s_r[0])
        torch.testing.assert_close(a.vertices, c.vertices)
        with pytest.raises(ValueError, match="reference_motion or speaker_style"):
            model.generate(b["audio"], b["template"])

    def test_does_not_assume_468_vertices(self) -> None:
        model = make_model()
        with pytest.raises(ValueError, match="12"):
            model.speaker_style(torch.zeros(1, 5, 468, 3))


class TestDecoding:
    @pytest.mark.parametrize("feedback", ["none", "motion"])
    def test_kv_cache_equals_full_recomputation(self, feedback: str) -> None:
        model, b = make_model(feedback=feedback), batch([50, 37], [20, 30])
        cached = gen(model, b, use_cache=True, parallel=False)
        full = gen(model, b, use_cache=False, parallel=False)
        assert cached.vertices.shape[1] == 50
        assert cached.displacement.abs().max() > 0.01  # not trivially zero
        torch.testing.assert_close(cached.displacement, full.displacement, atol=1e-5, rtol=0)
        torch.testing.assert_close(cached.viseme, full.viseme, atol=1e-5, rtol=0)

    @pytest.mark.parametrize("feedback", ["none", "motion"])
    def test_teacher_forcing_on_own_output_equals_generation(self, feedback: str) -> None:
        """The training path (one causal pass, teacher-forced) fed the motion that frame-by-
        frame cached generation produced reproduces it: training and inference are one
        function. (With feedback "none" the parallel generate() would be the training pass
        itself, so the stepped, KV-cached loop is the one compared.)"""
        model, b = make_model(feedback=feedback), batch([30, 22], [10, 12])
        g = gen(model, b, use_cache=True, parallel=False)
        assert g.displacement.abs().max() > 0.01
        tf = model(b["audio"], b["template"], b["reference"], target_motion=g.displacement,
                   audio_lengths=b["audio_lengths"], frame_lengths=b["frame_lengths"],
                   reference_lengths=b["reference_lengths"])
        torch.testing.assert_close(tf.displacement, g.displacement, atol=1e-5, rtol=0)

    def test_parallel_decoding_equals_stepping(self) -> None:
        """feedback "none": one causal pass = the KV-cached frame-by-frame loop."""
        model, b = make_model(), batch([40, 23], [20, 30])
        par = gen(model, b)                                   # default: parallel
        step = gen(model, b, parallel=False)
        assert par.displacement.abs().max() > 0.01
        torch.testing.assert_close(par.displacement, step.displacement, atol=1e-5, rtol=0)
        torch.testing.assert_close(par.styled, step.styled, atol=1e-5, rtol=0)
        with pytest.raises(ValueError, match="parallel"):
            gen(make_model(feedback="motion"), b, parallel=True)

    def test_no_feedback_ignores_the_target_motion(self) -> None:
        """feedback "none": Z = D_v(A) — the ground truth is only supervision (S_g), never an
        input of the decoder, so no style can leak from it; "motion" does read it."""
        b = batch([20, 16], [10, 12])
        for feedback, same in (("none", True), ("motion", False)):
            model = make_model(feedback=feedback)
            outs = [model(b["audio"], b["template"], b["reference"], target_motion=t,
                          audio_lengths=b["audio_lengths"], frame_lengths=b["frame_lengths"],
                          reference_lengths=b["reference_lengths"])
                    for t in (b["target"], 3 * b["target"].flip(1))]
            assert torch.allclose(outs[0].displacement, outs[1].displacement) == same
        assert make_model(feedback="none").motion_proj is None

    def test_unknown_feedback_refused(self) -> None:
        with pytest.raises(ConfigError, match="feedback"):
            tiny_config(feedback="audio")

    def test_2000_frames_bounded_memory(self) -> None:
        model = make_model(layers=1)
        T = 2000  # past FaceFormer's 600-frame mask
        audio = 0.1 * torch.randn(1, samples(T))
        out = model.generate(audio, torch.zeros(V, 3), torch.zeros(1, 30, V, 3))
        assert out.vertices.shape == (1, T, V, 3) and torch.isfinite(out.vertices).all()
        mem = model.decoder.memory(torch.zeros(1, T, 16))
        cache = model.decoder.new_cache(mem, T)
        # 2 (self k, v) + 2 (audio k, v) per layer of T × d_m floats, + the (H, T) bias:
        # linear in T (FaceFormer's full recomputation builds T × T biases)
        assert cache.nbytes == (4 * T * 16 + 2 * T) * 4

    def test_alignment_mask(self) -> None:
        m = N.alignment_mask(6, 6, 1, torch.tensor([6, 4]))
        assert m.shape == (2, 6, 6)
        for t in range(6):
            for s in range(6):
                assert bool(m[0, t, s]) == (abs(s - t) <= 1)
                assert bool(m[1, t, s]) == (abs(s - t) <= 1 and s < 4)
        assert torch.equal(N.alignment_mask(4, 4, 0)[0], torch.eye(4, dtype=torch.bool))

    @pytest.mark.parametrize("window", [0, 2])
    def test_banded_cross_attention_equals_dense_mask(self, window: int) -> None:
        torch.manual_seed(0)
        att = N.AlignedCrossAttention(16, 2, window, 0.0)
        x, a = torch.randn(2, 9, 16), torch.randn(2, 9, 16)
        lens = torch.tensor([9, 5])
        banded = att(x, 0, att.memory(a), lens)
        torch.testing.assert_close(banded, att.reference_dense(x, a, lens), atol=1e-6, rtol=0)

    def test_biased_causal_mask(self) -> None:
        slopes = N.alibi_slopes(4)
        assert torch.allclose(slopes, torch.tensor([2.0 ** -2, 2.0 ** -4, 2.0 ** -6, 2.0 ** -8],
                                                   dtype=torch.float64))
        bias = N.biased_causal_mask(7, slopes, period=3)
        assert bias.shape == (4, 7, 7)
        assert torch.isinf(bias[:, 0, 1:]).all() and (bias[:, 6, :] > -1e9).all()
        assert bias[0, 6, 6] == 0 and bias[0, 6, 4] == 0 and bias[0, 6, 3] == -0.25
        assert bias[0, 6, 0] == -0.5 and bias[3, 6, 0] == -2.0 ** -7
        assert N.alibi_slopes(6).shape == (6,)

    def test_periodic_positional_encoding(self) -> None:
        pe = N.periodic_positional_encoding(12, 16, 5)
        assert pe.shape == (12, 16)
        assert torch.equal(pe[0], pe[5]) and torch.equal(pe[2], pe[12 - 5])
        assert not torch.equal(pe[0], pe[1])


class TestInitAndTraining:
    def test_zero_init_output_is_template(self) -> None:
        torch.manual_seed(0)
        model = N.StyleSpeaker(tiny_config()).eval()
        b = batch([12, 9], [8, 8])
        for out in (gen(model, b), train_fwd(model, b)):
            assert torch.equal(out.displacement, torch.zeros_like(out.displacement))
            assert torch.equal(out.vertices, b["template"][:, None].expand_as(out.vertices))

    def test_primitive_weights_on_simplex(self) -> None:
        model, b = make_model(), batch([10, 14], [5, 9])
        pi = gen(model, b).primitive_weights
        assert (pi >= 0).all()
        torch.testing.assert_close(pi.sum(-1), torch.ones(2))
        s = torch.randn(3, model.config.style.d_s) * 10
        torch.testing.assert_close(model.primitive_weights(s).sum(-1), torch.ones(3))

    def test_enhancement_follows_eq_1_2(self) -> None:
        model = make_model()
        s_r, s_a = torch.randn(2, 8), torch.randn(2, 8)
        s_bias, s_hat = model.enhance_style(s_r, s_a, alpha=0.1)
        W, c = model.enhance.weight, model.enhance.bias
        torch.testing.assert_close(s_bias, torch.cat([s_r, s_a], -1) @ W.T + c)
        torch.testing.assert_close(s_hat, s_r + 0.1 * s_bias)
        assert torch.equal(model.enhance_style(s_r, s_a, alpha=0.0)[1], s_r)

    def test_gradients_reach_every_parameter(self) -> None:
        """Teacher-forced training forward: rec + style losses touch all parameters (the
        mesh decoder is randomised first: at zero init nothing before it gets a gradient)."""
        model = make_model().train()
        b = batch([16, 11], [9, 13])
        out = train_fwd(model, b)
        m = out.frame_mask[..., None, None].float()
        loss = ((out.displacement - b["target"]) ** 2 * m).sum() \
            + (out.style - out.target_style).square().sum() \
            + out.styled.square().mean() + out.audio_features.square().mean()
        loss.backward()
        missing = [n for n, p in model.named_parameters()
                   if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
        assert missing == []

    def test_float64(self) -> None:
        model = make_model(dtype=torch.float64)
        b = batch([25, 18], [10, 14], dtype=torch.float64)
        out = train_fwd(model, b)
        assert out.vertices.dtype == torch.float64 and out.style.dtype == torch.float64
        a, f = gen(model, b, parallel=False), gen(model, b, use_cache=False, parallel=False)
        assert a.vertices.dtype == torch.float64
        torch.testing.assert_close(a.displacement, f.displacement, atol=1e-10, rtol=0)

    def test_deterministic_under_seed(self) -> None:
        b = batch([20, 13], [9, 11])
        o1, o2 = gen(make_model(seed=3), b), gen(make_model(seed=3), b)
        assert torch.equal(o1.vertices, o2.vertices)
        o3 = gen(make_model(seed=4), b)
        assert not torch.equal(o1.vertices, o3.vertices)


def ablation_model(**style: object) -> N.StyleSpeaker:
    """A tiny model with style-config overrides (the ablations), mesh decoder randomised."""
    cfg = tiny_config().to_dict()
    cfg["style"].update(style)
    torch.manual_seed(0)
    model = N.StyleSpeaker(ModelConfig.from_dict(cfg))
    torch.nn.init.normal_(model.mesh_decoder.weight, std=0.3)
    return model.eval()


class TestAblations:
    def test_additive_infusion_starts_as_identity_and_follows_the_style(self) -> None:
        model, b = ablation_model(infusion="additive"), batch([12, 9], [8, 8])
        out = gen(model, b)
        torch.testing.assert_close(out.styled, out.viseme)     # zero-initialised shift
        assert out.primitive_weights.shape == (2, 1)
        torch.nn.init.normal_(model.infusion.shift.weight)
        out = gen(model, b)
        m = out.frame_mask[..., None].float()
        shift = model.infusion.shift(out.style)[:, None] * m
        torch.testing.assert_close(out.styled, out.viseme + shift)

    def test_onehot_baseline_looks_up_speakers_and_ignores_the_reference(self) -> None:
        model, b = ablation_model(source="onehot", num_speakers=3), batch([10, 10], [6, 6])
        assert model.speaker_extractor is None
        torch.nn.init.normal_(model.speaker_embedding)
        ids = torch.tensor([2, -1])
        out = gen(model, b, speaker_ids=ids)
        torch.testing.assert_close(out.speaker_style[0], model.speaker_embedding[2])
        torch.testing.assert_close(out.speaker_style[1], model.speaker_embedding.mean(0))
        other = dict(b, reference=torch.randn_like(b["reference"]))
        torch.testing.assert_close(gen(model, other, speaker_ids=ids).displacement,
                                   out.displacement)
        with pytest.raises(ValueError, match="onehot"):
            model.speaker_style(b["reference"])

    def test_centred_style_ignores_a_constant_offset(self) -> None:
        """style.centre_motion: S_r and S_g depend on the dynamics only — a constant
        per-vertex offset (another rest-face split) changes nothing; padding neither."""
        b = batch([12, 9], [10, 7])
        off = 0.01 * torch.randn(1, 1, V, 3)
        for centre, same in ((True, True), (False, False)):
            model = ablation_model(centre_motion=centre)
            ref, lens = b["reference"], b["reference_lengths"]
            moved = ref + off * (torch.arange(ref.shape[1]) < lens[:, None])[..., None, None]
            a = model.speaker_style(ref, lens)
            assert torch.allclose(a, model.speaker_style(moved, lens), atol=1e-5) == same
            assert torch.allclose(model.speaking_style(ref, lens),
                                  model.speaking_style(moved, lens), atol=1e-5) == same
        model = ablation_model(centre_motion=True)
        one = model.speaker_style(b["reference"][1:, :7])
        both = model.speaker_style(b["reference"], b["reference_lengths"])
        torch.testing.assert_close(one, both[1:], atol=1e-5, rtol=0)

    def test_onehot_embedding_starts_at_the_one_hot_codes(self) -> None:
        model = ablation_model(source="onehot", num_speakers=3)
        torch.testing.assert_close(model.speaker_embedding.detach(), torch.eye(3, 8))

    @pytest.mark.parametrize("style", [{"infusion": "film"}, {"source": "video"},
                                       {"num_speakers": -1}])
    def test_bad_ablation_configs_refused(self, style: dict[str, object]) -> None:
        cfg = tiny_config().to_dict()
        cfg["style"].update(style)
        with pytest.raises(ConfigError):
            ModelConfig.from_dict(cfg)

    def test_onehot_needs_its_speakers(self) -> None:
        cfg = tiny_config().to_dict()
        cfg["style"]["source"] = "onehot"          # a valid config: training fills K in
        with pytest.raises(ConfigError, match="num_speakers"):
            N.StyleSpeaker(ModelConfig.from_dict(cfg))


class TestAudio:
    def test_interpolation_in_time(self) -> None:
        feats = torch.arange(10.0)[None, :, None]  # value = feature index, 100 frames/s
        out = AU.interpolate_to_frames(feats, torch.tensor([10]), 100.0, 0.0, 30.0, 4)
        torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 10 / 3, 20 / 3, 9.0]))
        # clamped to each item's valid frames
        out = AU.interpolate_to_frames(feats.expand(2, 10, 1), torch.tensor([10, 4]), 100.0,
                                       0.0, 30.0, 3)
        assert out[1, 2, 0] == 3.0

    def test_frames_for_samples(self) -> None:
        assert AU.frames_for_samples(16000, 16000, 30.0).item() == 30
        assert AU.frames_for_samples(16001, 16000, 30.0).item() == 31
        assert AU.frames_for_samples(0, 16000, 30.0).item() == 1

    def test_mel_filterbank(self) -> None:
        fb = AU.mel_filterbank(40, 400, 16000, 20.0, None)
        assert fb.shape == (201, 40) and (fb >= 0).all() and fb.max() <= 1.0
        assert (fb.sum(0) > 0).all()  # no empty band

    def test_missing_transformers_names_the_extra(self, monkeypatch: pytest.MonkeyPatch
                                                  ) -> None:
        monkeypatch.setitem(sys.modules, "transformers", None)  # import fails
        cfg = ModelConfig.from_dict({"audio": {"kind": "wavlm", "wavlm": "some/dir"}})
        with pytest.raises(ConfigError, match=r"stylespeaker\[wavlm\]"):
            N.StyleSpeaker(cfg)

    @pytest.mark.skipif(not HAS_TRANSFORMERS, reason="transformers (extra 'wavlm') absent")
    def test_wavlm_encoder_from_local_dir(self, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setenv("HF_HUB_OFFLINE", "1")
        from transformers import WavLMConfig, WavLMModel

        torch.manual_seed(0)
        wcfg = WavLMConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                           intermediate_size=64, conv_dim=(16,) * 7,
                           num_conv_pos_embeddings=16, num_conv_pos_embedding_groups=2)
        WavLMModel(wcfg).save_pretrained(tmp_path / "wavlm")
        cfg = tiny_config().to_dict()
        cfg["audio"] = {"kind": "wavlm", "wavlm": str(tmp_path / "wavlm")}
        model = N.StyleSpeaker(ModelConfig.from_dict(cfg)).eval()
        enc = model.audio_encoder
        assert enc.output_dim == 32 and enc.rate == 50.0
        assert all(not p.requires_grad for p in enc.wavlm.feature_extractor.parameters())
        assert any(p.requires_grad for p in enc.wavlm.encoder.parameters())
        b = batch([20, 15], [8, 8])
        out = train_fwd(model, b)
        assert out.audio_features.shape == (2, 20, 32) and torch.isfinite(out.vertices).all()
        with pytest.raises(ConfigError, match="cannot load WavLM"):
            cfg["audio"]["wavlm"] = str(tmp_path / "missing")
            N.StyleSpeaker(ModelConfig.from_dict(cfg))


class TestConfig:
    def test_round_trip(self) -> None:
        cfg = tiny_config()
        again = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg and again.to_dict() == cfg.to_dict()
        assert ModelConfig.from_dict({}) == ModelConfig()

    @pytest.mark.parametrize("data, key", [
        ({"decoderr": {}}, "'decoderr'"),
        ({"decoder": {"depth": 3}}, "'decoder.depth'"),
        ({"style": {"alpha": 0.1, "beta": 1}}, "'style.beta'"),
    ])
    def test_unknown_keys_rejected(self, data: dict, key: str) -> None:
        with pytest.raises(ConfigError, match=key) as err:
            ModelConfig.from_dict(data, source="cfg.json")
        assert str(err.value).startswith("cfg.json: unknown key") and "known:" in str(err.value)

    @pytest.mark.parametrize("data, match", [
        ({"decoder": {"layers": "2"}}, "decoder.layers must be int"),
        ({"decoder": {"layers": 2.5}}, "decoder.layers must be int"),
        ({"mesh": {"fps": True}}, "mesh.fps must be float"),
        ({"audio": []}, "audio must be a mapping"),
        ({"decoder": {"d_model": 30, "heads": 4}}, "multiple of decoder.heads"),
        ({"audio": {"kind": "hubert"}}, "audio.kind must be one of"),
        ({"audio": {"kind": "wavlm"}}, "audio.wavlm"),
        ({"mesh": {"fps": 200.0}}, "below mesh.fps"),
    ])
    def test_bad_values_rejected(self, data: dict, match: str) -> None:
        with pytest.raises(ConfigError, match=match):
            ModelConfig.from_dict(data)
        assert ModelConfig.from_dict({"mesh": {"fps": 25}}).mesh.fps == 25.0  # int for float

    def test_default_model_is_small(self) -> None:
        n = N.count_parameters(N.StyleSpeaker(ModelConfig()))
        assert n * 4 <= 10 * 2 ** 20  # float32 checkpoint under 10 MB
