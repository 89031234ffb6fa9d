"""Audio encoders: waveform (B, N) at 16 kHz → features A (B, T, d_a) at the motion frame rate.

Three encoders share one interface (:class:`AudioEncoder`):

- ``mel`` (built in): log-mel spectrogram (STFT and mel filterbank in plain torch, 100 frames/s)
  followed by a small residual dilated-conv network trained from scratch. Convolutions only,
  so cost and memory are linear in the audio length.
- ``wavlm``: transformers' ``WavLMModel.from_pretrained`` (local directory or hub id) with its
  convolutional feature encoder frozen (the paper), features at ~50 frames/s.
- ``whisper``: Whisper tiny.en's encoder (CTranslate2, frozen, 50 frames/s) with a small
  trainable adapter; in :mod:`stylespeaker.model.whisper` (extra ``whisper``).

All resample their features to the motion frames by linear interpolation *in time*: motion
frame t (time t / fps seconds) reads the feature frame at position (t / fps − offset) · rate,
where ``rate`` is the feature frame rate and ``offset`` the time of feature frame 0.

Padding: waveforms in a batch are zero-padded to a common length and ``lengths`` gives the
valid samples. The mel encoder zeroes every padded position after each layer and mel frames
use zero (not reflect) STFT padding, so the valid outputs of a padded batch equal those of
each waveform alone. WavLM is only approximately padding-invariant (its group norm sees the
padding; transformers' own caveat).
"""

from __future__ import annotations

import math
import os

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import AudioEncoderConfig, ConfigError


def length_mask(lengths: Tensor, size: int) -> Tensor:
    """(B,) valid lengths → (B, size) bool, True at valid positions."""
    return torch.arange(size, device=lengths.device)[None, :] < lengths[:, None]


def frames_for_samples(samples: int | Tensor, sample_rate: int, fps: float) -> Tensor:
    """Motion frames covered by audio: ceil(samples · fps / sample_rate), at least 1.

    Frame t sits at t / fps seconds, so it exists while t / fps < duration.
    """
    s = torch.as_tensor(samples, dtype=torch.float64)
    return torch.clamp(torch.ceil(s * fps / sample_rate - 1e-9), min=1).long()


def interpolate_to_frames(features: Tensor, feature_lengths: Tensor, rate: float, offset: float,
                          fps: float, num_frames: int) -> Tensor:
    """Linear interpolation in time of feature frames to motion frames.

    Args:
        features: (B, L, C) feature frames; frame j is at ``offset + j / rate`` seconds.
        feature_lengths: (B,) valid feature frames per item (≥ 1); positions are clamped to
            each item's own valid range, so padding never leaks in.
        rate: feature frames per second. offset: seconds. fps: motion frames per second.
        num_frames: T, motion frames to produce.
    Returns:
        (B, T, C) features at motion frames 0 … T − 1.
    """
    B, L, C = features.shape
    t = torch.arange(num_frames, device=features.device, dtype=torch.float64)
    pos = (t / fps - offset) * rate                                    # (T,)
    last = (feature_lengths.to(features.device) - 1).clamp(min=0).double()  # (B,)
    pos = torch.minimum(pos[None].clamp(min=0.0), last[:, None])       # (B, T)
    lo = pos.floor().long()
    hi = torch.minimum(lo + 1, last.long()[:, None])
    w = (pos - lo.double()).to(features.dtype)[..., None]              # (B, T, 1)
    f_lo = torch.gather(features, 1, lo[..., None].expand(B, num_frames, C))
    f_hi = torch.gather(features, 1, hi[..., None].expand(B, num_frames, C))
    return f_lo + w * (f_hi - f_lo)


class AudioEncoder(nn.Module):
    """Base class: subclasses implement :meth:`features` and set ``output_dim``, ``rate``,
    ``offset``; :meth:`forward` resamples to the motion frame rate."""

    output_dim: int
    """d_a, the feature size."""
    rate: float
    """Feature frames per second."""
    offset: float
    """Time in seconds of feature frame 0."""
    frozen_dim: int | None = None
    """Width of a frozen (not trained) first stage whose output training may precompute
    per utterance (:meth:`frozen` → :meth:`adapt`); None = no such stage."""

    def features(self, audio: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N) waveform, (B,) valid samples → ((B, L, d_a) features, (B,) valid frames)."""
        raise NotImplementedError

    def frozen(self, audio: Tensor, lengths: Tensor | None, fps: float,
               num_frames: int) -> Tensor:
        """(B, N) waveform → (B, T, frozen_dim) frozen features at ``fps`` (encoders with a
        frozen stage only)."""
        raise NotImplementedError(f"{type(self).__name__} has no frozen stage")

    def adapt(self, frozen: Tensor, frame_lengths: Tensor) -> Tensor:
        """(B, T, frozen_dim) frozen features, (B,) valid frames → (B, T, d_a)."""
        raise NotImplementedError(f"{type(self).__name__} has no frozen stage")

    def forward(self, audio: Tensor, lengths: Tensor | None, fps: float,
                num_frames: int, frame_lengths: Tensor | None = None) -> Tensor:
        """Encode and resample.

        Args:
            audio: (B, N) float waveform at the configured sample rate (16 kHz), in [-1, 1].
            lengths: (B,) valid samples, or None when all are N.
            fps: motion frame rate. num_frames: T, motion frames to produce.
            frame_lengths: (B,) valid motion frames (used by encoders that adapt at the
                motion rate; the others mask by ``lengths``).
        Returns:
            (B, T, d_a) audio features at the motion frame rate.
        """
        if audio.dim() != 2:
            raise ValueError(f"audio must be (B, N), got {tuple(audio.shape)}")
        if lengths is None:
            lengths = torch.full((audio.shape[0],), audio.shape[1], device=audio.device)
        lengths = lengths.to(audio.device).long()
        feats, feat_lengths = self.features(audio, lengths)
        return interpolate_to_frames(feats, feat_lengths, self.rate, self.offset, fps,
                                     num_frames)


def mel_filterbank(n_mels: int, n_fft: int, sample_rate: int, f_min: float,
                   f_max: float | None) -> Tensor:
    """Triangular mel filters (HTK mel scale, unit peak), (n_fft // 2 + 1, n_mels) float32."""
    f_max = sample_rate / 2 if f_max is None else f_max

    def hz_to_mel(f: Tensor) -> Tensor:
        return 2595.0 * torch.log10(1.0 + f / 700.0)

    def mel_to_hz(m: Tensor) -> Tensor:
        return 700.0 * (10.0 ** (m / 2595.0) - 1.0)

    bins = torch.linspace(0, sample_rate / 2, n_fft // 2 + 1, dtype=torch.float64)
    edges = mel_to_hz(torch.linspace(float(hz_to_mel(torch.tensor(f_min))),
                                     float(hz_to_mel(torch.tensor(f_max))), n_mels + 2,
                                     dtype=torch.float64))
    lo, mid, hi = edges[:-2], edges[1:-1], edges[2:]
    up = (bins[:, None] - lo[None]) / (mid - lo)[None]
    down = (hi[None] - bins[:, None]) / (hi - mid)[None]
    return torch.clamp(torch.minimum(up, down), min=0.0).float()


class LogMel(nn.Module):
    """Waveform → natural-log mel energies, (B, N) → (B, L, n_mels), L = 1 + N // hop.

    Frame j is centred on sample j · hop (zero padding at both ends), i.e. at j · hop / sr s.
    Buffers follow ``.to(dtype)``, so the transform runs in float32 or float64.
    """

    def __init__(self, cfg: AudioEncoderConfig) -> None:
        super().__init__()
        self.n_fft, self.hop = cfg.n_fft, cfg.hop_length
        self.register_buffer("window", torch.hann_window(cfg.n_fft), persistent=False)
        self.register_buffer("filters", mel_filterbank(cfg.n_mels, cfg.n_fft, cfg.sample_rate,
                                                       cfg.f_min, cfg.f_max), persistent=False)

    def forward(self, audio: Tensor) -> Tensor:
        spec = torch.stft(audio, self.n_fft, self.hop, window=self.window.to(audio.dtype),
                          center=True, pad_mode="constant", return_complex=True)
        power = spec.real.square() + spec.imag.square()               # (B, F, L)
        mel = torch.einsum("bfl,fm->blm", power, self.filters.to(audio.dtype))
        return torch.log(mel.clamp(min=1e-5))                         # floor ≈ −11.5 (silence)


class ConvBlock(nn.Module):
    """Pre-norm residual block: LayerNorm → dilated Conv1d → GELU → 1×1 Conv1d, on (B, L, C).

    Shared by the mel network and the style extractors' TCN. Non-causal ('same' padding):
    audio and reference motion are known in full.
    """

    def __init__(self, width: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.conv = nn.Conv1d(width, width, kernel, dilation=dilation,
                              padding=dilation * (kernel - 1) // 2)
        self.mix = nn.Conv1d(width, width, 1)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """x: (B, L, C); mask: (B, L, 1) 1 at valid frames. Padded frames stay exactly 0."""
        # mask after the norm too: LayerNorm maps a zero frame to its bias, and a lone
        # sequence's conv padding sees zeros
        h = (self.norm(x) * mask).transpose(1, 2)
        h = self.mix(F.gelu(self.conv(h), approximate="tanh")).transpose(1, 2)
        return (x + h) * mask


class MelAudioEncoder(AudioEncoder):
    """Built-in encoder: log-mel (100 frames/s) → Conv1d → residual dilated conv blocks.

    Receptive field with the defaults (kernel 3, 4 blocks, dilations 1–8): ±33 mel frames =
    ±0.33 s of context around each frame. Output d_a = ``cfg.width``.
    """

    def __init__(self, cfg: AudioEncoderConfig) -> None:
        super().__init__()
        self.output_dim = cfg.width
        self.rate = cfg.sample_rate / cfg.hop_length
        self.offset = 0.0
        self.hop = cfg.hop_length
        self.logmel = LogMel(cfg)
        self.proj = nn.Conv1d(cfg.n_mels, cfg.width, cfg.kernel_size,
                              padding=cfg.kernel_size // 2)
        self.blocks = nn.ModuleList(ConvBlock(cfg.width, cfg.kernel_size, 2 ** i)
                                    for i in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.width)

    def features(self, audio: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        # zero the padding so padded items see exactly the zeros a lone waveform's STFT pads with
        audio = audio * length_mask(lengths, audio.shape[1]).to(audio.dtype)
        mel = self.logmel(audio)                                       # (B, L, n_mels)
        feat_lengths = lengths // self.hop + 1
        mask = length_mask(feat_lengths, mel.shape[1])[..., None].to(mel.dtype)
        # log-mel ≈ −11.5 … +10: a fixed 1/4 keeps the first conv's input near unit scale
        x = self.proj((0.25 * mel * mask).transpose(1, 2)).transpose(1, 2) * mask
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x) * mask, feat_lengths


class WavLMAudioEncoder(AudioEncoder):
    """transformers' WavLM (local directory or hub id), convolutional feature encoder frozen.

    Needs the optional ``transformers`` package (extra ``wavlm``). Output d_a = the model's
    ``hidden_size``; frame rate = 16000 / Π conv strides (50 frames/s for WavLM base/large).
    Set ``HF_HUB_OFFLINE=1`` to be sure nothing is downloaded when loading a local directory.
    """

    def __init__(self, cfg: AudioEncoderConfig) -> None:
        super().__init__()
        try:
            from transformers import WavLMModel
        except ImportError as err:  # optional dependency: say which extra provides it
            raise ConfigError(cfg.wavlm or "<wavlm>", "the wavlm audio encoder needs the "
                              "'transformers' package: pip install 'stylespeaker[wavlm]'"
                              ) from err
        if not cfg.wavlm:
            raise ConfigError("<wavlm>", "audio.wavlm (a local directory or hub id) is not set")
        try:
            self.wavlm = WavLMModel.from_pretrained(cfg.wavlm)
        except (OSError, ValueError) as err:
            raise ConfigError(cfg.wavlm, f"cannot load WavLM: {str(err).splitlines()[0]}"
                              ) from err
        if cfg.freeze_feature_encoder:
            self.wavlm.freeze_feature_encoder()
        c = self.wavlm.config
        self.output_dim = int(c.hidden_size)
        stride = math.prod(c.conv_stride)
        field, jump = 1, 1  # receptive field of the conv stack, for the time of frame 0
        for k, s in zip(c.conv_kernel, c.conv_stride, strict=True):
            field += (k - 1) * jump
            jump *= s
        self.rate = cfg.sample_rate / stride
        self.offset = (field - 1) / 2 / cfg.sample_rate
        self.normalize = cfg.normalize_waveform
        # Group-norm feature encoders must not get an attention mask (transformers' advice).
        self.use_mask = getattr(c, "feat_extract_norm", "group") == "layer"

    def features(self, audio: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        mask = length_mask(lengths, audio.shape[1])
        if self.normalize:
            m = mask.to(audio.dtype)
            n = m.sum(1, keepdim=True).clamp(min=1)
            mean = (audio * m).sum(1, keepdim=True) / n
            var = ((audio - mean).square() * m).sum(1, keepdim=True) / n
            audio = (audio - mean) / torch.sqrt(var + 1e-7) * m
        out = self.wavlm(audio, attention_mask=mask.long() if self.use_mask else None)
        feats = out.last_hidden_state
        feat_lengths = self.wavlm._get_feat_extract_output_lengths(lengths).long()
        return feats, feat_lengths.clamp(min=1, max=feats.shape[1])


def build_audio_encoder(cfg: AudioEncoderConfig) -> AudioEncoder:
    """The encoder named by ``cfg.kind`` (``mel``, ``wavlm`` or ``whisper``)."""
    if cfg.kind == "mel":
        return MelAudioEncoder(cfg)
    if cfg.kind == "wavlm":
        return WavLMAudioEncoder(cfg)
    if cfg.kind == "whisper":
        # imported here: whisper.py builds on this module (and needs an optional extra)
        from .whisper import WhisperAudioEncoder

        return WhisperAudioEncoder(cfg)
    raise ConfigError(os.fspath("<audio>"), f"unknown audio encoder kind {cfg.kind!r}")
