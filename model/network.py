"""The StyleSpeaker network in one file (paper §3.3; ``docs/model.md``).

    model = StyleSpeaker(ModelConfig())
    out = model(audio, template, reference_motion, target_motion=motion)   # training
    out = model.generate(audio, template, reference_motion)                # inference
    out.vertices                                                           # (B, T, V, 3)

Data flow (B batch, N audio samples at 16 kHz, T motion frames at ``mesh.fps``, V vertices):

    audio (B, N) ─audio encoder─▶ A (B, T, d_a) ─┬─ viseme decoder D_v ─▶ Z (B, T, d_m)
                                                 └─ audio condition extractor ─▶ S_a (B, d_s)
    reference motion (B, T_r, V, 3) ─speaker style extractor─▶ S_r (B, d_s)
    target motion (B, T, V, 3) ─speaking style extractor─▶ S_g (B, d_s)     (training only)
    S_bias = W_s [S_r; S_a] + b_s,  Ŝ_g = S_r + α·S_bias                    (eq. 1–2)
    π = softmax(P Ŝ_g) (B, e);  W = Σ π_i W_i, b = Σ π_i b_i;  z^s_t = W z_t + b  (eq. 4–5)
    mesh decoder: z^s_t ─linear (zero-initialised)─▶ displacement m̂_t;  vertices = m̂_t + template

Motion = vertices − template, in data units (metres for the default face model); the network
works on motion / ``mesh.motion_scale``. The viseme decoder is autoregressive: its input at
frame t is the (normalised) motion of frame t − 1 (a learned start vector at t = 0), plus the
periodic positional encoding. Training uses teacher forcing (ground-truth previous frames, all
frames in parallel); inference feeds back its own predictions, with a key/value cache so each
frame costs one decoder step. Style never enters the decoder directly — only through the fed-back
motion and the style infusion — so Z stays the style-agnostic "coarse motion" of the paper.

Padding: a batch is padded at the end; ``audio_lengths`` (samples), ``frame_lengths``
(frames) and ``reference_lengths`` (frames) give the valid parts. Causal self-attention never
looks ahead, cross-attention masks audio frames past each item's length, and the extractors'
convolutions and pooling are masked, so the valid outputs of a padded batch equal those of each
item alone; outputs at padded frames are zero displacement (vertices = template).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .audio import ConvBlock, build_audio_encoder, frames_for_samples, length_mask
from .config import ConfigError, DecoderConfig, ModelConfig, StyleConfig

# ───────────────────────────── positional encoding and masks ─────────────────────────────


def periodic_positional_encoding(num: int, d_model: int, period: int,
                                 device: torch.device | None = None,
                                 dtype: torch.dtype = torch.float32) -> Tensor:
    """FaceFormer's periodic positional encoding: a sinusoid of position mod ``period``.

    Returns:
        (num, d_model): row t is the usual sin/cos encoding of position ``t % period``.
    """
    pos = (torch.arange(num, device=device) % period).to(torch.float64)[:, None]
    freq = torch.exp(torch.arange(0, d_model, 2, device=device, dtype=torch.float64)
                     * (-math.log(10000.0) / d_model))
    pe = torch.zeros(num, d_model, device=device, dtype=torch.float64)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq[: d_model // 2])
    return pe.to(dtype)


def alibi_slopes(heads: int) -> Tensor:
    """ALiBi's per-head slopes: a geometric sequence 2^(−8/n), 2^(−16/n), … (n = heads rounded
    down to a power of two; the remaining heads interleave the slopes of 2n). (heads,) float64."""

    def geometric(n: int) -> list[float]:
        first = 2.0 ** (-8.0 / n)
        return [first ** (i + 1) for i in range(n)]

    n = 2 ** int(math.floor(math.log2(heads)))
    slopes = geometric(n)
    if n < heads:
        slopes += geometric(2 * n)[0::2][: heads - n]
    return torch.tensor(slopes, dtype=torch.float64)


def biased_causal_mask(num: int, slopes: Tensor, period: int,
                       dtype: torch.dtype = torch.float32) -> Tensor:
    """Periodic ALiBi bias of the decoder's self-attention, built for any length.

    bias[h, i, j] = −slope_h · floor((i − j) / period) for j ≤ i, −inf for j > i (causal):
    frames within one period of the query are not penalised, older ones linearly more.

    Returns:
        (H, num, num) additive attention bias.
    """
    i = torch.arange(num, device=slopes.device)
    dist = i[:, None] - i[None, :]
    steps = torch.div(dist.clamp(min=0), period, rounding_mode="floor").to(torch.float64)
    bias = -slopes[:, None, None] * steps[None]
    bias = bias.masked_fill((dist < 0)[None], float("-inf"))
    return bias.to(dtype)


def alignment_mask(num_frames: int, num_audio: int, window: int,
                   audio_lengths: Tensor | None = None) -> Tensor:
    """Cross-attention alignment mask (dense form, for reference and tests).

    Motion frame t may attend to audio frame s (both at the motion frame rate) iff
    |s − t| ≤ ``window`` and s < the item's audio length. ``window = 0`` is FaceFormer's
    diagonal mask. The decoder itself uses the equivalent banded form (O(T·(2w+1)) memory).

    Returns:
        (B, num_frames, num_audio) bool, True = may attend (B = 1 without ``audio_lengths``).
    """
    device = audio_lengths.device if audio_lengths is not None else None
    t = torch.arange(num_frames, device=device)[:, None]
    s = torch.arange(num_audio, device=device)[None, :]
    band = ((s - t).abs() <= window)[None]
    if audio_lengths is None:
        return band
    return band & (s[None] < audio_lengths[:, None, None])


# ─────────────────────────────────── viseme decoder ───────────────────────────────────


@dataclass
class DecoderCache:
    """Key/value cache of incremental decoding, preallocated for T frames.

    Attributes:
        keys, values: per layer (B·H, d_model / H, T), time last (see
            :meth:`BiasedSelfAttention.step`).
        audio: per layer (keys, values) of the audio memory, (B, H, T, d_model / H) each.
        bias: (H, T) self-attention bias by *reversed* distance, so that frame t's row over
            keys 0 … t is the slice ``bias[:, T - 1 - t:]``.
    """

    keys: list[Tensor]
    values: list[Tensor]
    audio: list[tuple[Tensor, Tensor]]
    bias: Tensor

    @property
    def nbytes(self) -> int:
        """Bytes held by the cache (linear in T)."""
        ts = self.keys + self.values + [x for kv in self.audio for x in kv] + [self.bias]
        return sum(x.numel() * x.element_size() for x in ts)


class BiasedSelfAttention(nn.Module):
    """Multi-head causal self-attention with an additive periodic ALiBi bias."""

    def __init__(self, d_model: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dh, self.dropout = heads, d_model // heads, dropout
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def _split(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        B, T, _ = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.heads, self.dh).permute(2, 0, 3, 1, 4)
        return q, k, v                                                 # (B, H, T, dh) each

    def _merge(self, y: Tensor) -> Tensor:
        B, H, T, dh = y.shape
        return self.out(y.transpose(1, 2).reshape(B, T, H * dh))

    def _attend(self, q: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> Tensor:
        # plain attention (not F.scaled_dot_product_attention, whose CPU path for a float bias
        # costs ~0.1 ms per call): the cached step and the parallel pass share this code
        p = torch.softmax((q @ k.transpose(-1, -2)) * self.dh ** -0.5 + bias, dim=-1)
        if self.training and self.dropout > 0:
            p = F.dropout(p, self.dropout)
        return self._merge(p @ v)

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        """All frames at once. x: (B, T, d); bias: (H, T, T) → (B, T, d)."""
        return self._attend(*self._split(x), bias)

    def step(self, x: Tensor, t: int, keys: Tensor, values: Tensor, bias: Tensor) -> Tensor:
        """Frame t only.

        Args:
            x: (B, 1, d). keys, values: (B·H, dh, T) caches, column t filled here. They are
                stored transposed because on CPU the products with a (dh, t + 1) slice are
                ~20× faster than with a (t + 1, dh) one (measured; 1 × t GEMMs thread badly).
            bias: (H, 1, t + 1).
        Returns:
            (B, 1, d).
        """
        q, k, v = self._split(x)                                       # (B, H, 1, dh)
        B, H = q.shape[:2]
        keys[:, :, t] = k.reshape(B * H, self.dh)
        values[:, :, t] = v.reshape(B * H, self.dh)
        scores = torch.bmm(q.reshape(B * H, 1, self.dh), keys[:, :, : t + 1])
        scores = scores.view(B, H, 1, t + 1) * self.dh ** -0.5 + bias
        p = torch.softmax(scores, dim=-1)
        if self.training and self.dropout > 0:
            p = F.dropout(p, self.dropout)
        y = torch.bmm(values[:, :, : t + 1], p.view(B * H, t + 1, 1))  # (B·H, dh, 1)
        return self._merge(y.view(B, H, 1, self.dh))


class AlignedCrossAttention(nn.Module):
    """Cross-modal attention: motion frame t attends to audio frames t − w … t + w only.

    Implemented on the band (gathered windows), so memory is O(T · (2w + 1)), never T × T.
    """

    def __init__(self, d_model: int, heads: int, window: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dh, self.window, self.dropout = heads, d_model // heads, window, dropout
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def memory(self, audio: Tensor) -> tuple[Tensor, Tensor]:
        """Audio (B, S, d) → keys, values (B, H, S, dh): computed once per sequence."""
        B, S, _ = audio.shape
        k, v = self.kv(audio).view(B, S, 2, self.heads, self.dh).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: Tensor, start: int, memory: tuple[Tensor, Tensor],
                audio_lengths: Tensor) -> Tensor:
        """x: (B, Tq, d) frames start … start + Tq − 1; memory from :meth:`memory`;
        audio_lengths: (B,) valid audio frames → (B, Tq, d). Frames with no valid audio
        frame in their window (padding) get zero attention output."""
        k, v = memory
        B, Tq, _ = x.shape
        S = k.shape[2]
        q = self.q(x).view(B, Tq, self.heads, self.dh).transpose(1, 2)  # (B, H, Tq, dh)
        t = torch.arange(start, start + Tq, device=x.device)
        idx = t[:, None] + torch.arange(-self.window, self.window + 1, device=x.device)
        valid = (idx >= 0)[None] & (idx[None] < audio_lengths[:, None, None])  # (B, Tq, W)
        idx = idx.clamp(0, S - 1)
        kw, vw = k[:, :, idx], v[:, :, idx]                            # (B, H, Tq, W, dh)
        scores = torch.einsum("bhqd,bhqwd->bhqw", q, kw) / math.sqrt(self.dh)
        scores = scores.masked_fill(~valid[:, None], torch.finfo(scores.dtype).min)
        p = torch.softmax(scores, dim=-1)
        if self.training and self.dropout > 0:
            p = F.dropout(p, self.dropout)
        y = torch.einsum("bhqw,bhqwd->bhqd", p, vw)
        y = y * valid.any(-1)[:, None, :, None].to(y.dtype)
        return self.out(y.transpose(1, 2).reshape(B, Tq, self.heads * self.dh))

    def step(self, x: Tensor, t: int, memory: tuple[Tensor, Tensor], audio_lengths: Tensor,
             min_length: int) -> Tensor:
        """Frame t only: the window is a contiguous slice of the memory, no gather.
        x: (B, 1, d); min_length: the smallest audio length of the batch (a Python int, so
        the padding mask is built only where a window reaches past it) → (B, 1, d)."""
        k, v = memory
        B = x.shape[0]
        lo, hi = max(0, t - self.window), min(k.shape[2], t + self.window + 1)
        q = self.q(x).view(B, 1, self.heads, self.dh).transpose(1, 2)  # (B, H, 1, dh)
        scores = (q @ k[:, :, lo:hi].transpose(-1, -2)) / math.sqrt(self.dh)  # (B, H, 1, W)
        valid = None
        if hi > min_length:
            valid = torch.arange(lo, hi, device=x.device)[None] < audio_lengths[:, None]
            scores = scores.masked_fill(~valid[:, None, None], torch.finfo(scores.dtype).min)
        p = torch.softmax(scores, dim=-1)
        if self.training and self.dropout > 0:
            p = F.dropout(p, self.dropout)
        y = p @ v[:, :, lo:hi]
        if valid is not None:
            y = y * valid.any(-1)[:, None, None, None].to(y.dtype)
        return self.out(y.transpose(1, 2).reshape(B, 1, self.heads * self.dh))

    def reference_dense(self, x: Tensor, audio: Tensor, audio_lengths: Tensor) -> Tensor:
        """The same attention with the dense :func:`alignment_mask` (O(T·S); tests only).
        x: (B, T, d) frames 0 … T − 1; audio: (B, S, d) → (B, T, d)."""
        k, v = self.memory(audio)
        B, T, _ = x.shape
        q = self.q(x).view(B, T, self.heads, self.dh).transpose(1, 2)
        mask = alignment_mask(T, audio.shape[1], self.window, audio_lengths)[:, None]
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(self.dh)
        p = torch.softmax(scores.masked_fill(~mask, float("-inf")), dim=-1).nan_to_num(0.0)
        y = p @ v
        return self.out(y.transpose(1, 2).reshape(B, T, self.heads * self.dh))


class DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer: biased causal self-attention → aligned
    cross-attention → feed-forward, each residual."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = BiasedSelfAttention(d, cfg.heads, cfg.dropout)
        self.cross_attn = AlignedCrossAttention(d, cfg.heads, cfg.align_window, cfg.dropout)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.ffn, d))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, bias: Tensor, memory: tuple[Tensor, Tensor],
                audio_lengths: Tensor) -> Tensor:
        """x: (B, T, d) frames 0 … T − 1 → (B, T, d)."""
        x = x + self.drop(self.self_attn(self.norm1(x), bias))
        x = x + self.drop(self.cross_attn(self.norm2(x), 0, memory, audio_lengths))
        return x + self.drop(self.ffn(self.norm3(x)))

    def step(self, x: Tensor, t: int, keys: Tensor, values: Tensor, bias: Tensor,
             memory: tuple[Tensor, Tensor], audio_lengths: Tensor, min_length: int) -> Tensor:
        """x: (B, 1, d) frame t → (B, 1, d), using and filling the cache."""
        x = x + self.drop(self.self_attn.step(self.norm1(x), t, keys, values, bias))
        x = x + self.drop(self.cross_attn.step(self.norm2(x), t, memory, audio_lengths,
                                               min_length))
        return x + self.drop(self.ffn(self.norm3(x)))


class VisemeDecoder(nn.Module):
    """D_v: a stack of :class:`DecoderLayer` → viseme features Z (d_m = ``d_model``).

    Masks and biases are built for whatever length is asked for (no maximum length).
    """

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.d_model)
        self.register_buffer("slopes", alibi_slopes(cfg.heads), persistent=False)
        self._table: Tensor | None = None  # (H, n) bias by distance, grown on demand

    def distance_bias(self, n: int, dtype: torch.dtype) -> Tensor:
        """(H, n): −slope_h · floor(d / period) for distances d = 0 … n − 1."""
        tab = self._table
        if tab is None or tab.shape[1] < n or tab.dtype != dtype or tab.device != \
                self.slopes.device:
            size = max(n, self.cfg.max_len, 0 if tab is None else 2 * tab.shape[1])
            d = torch.arange(size, device=self.slopes.device)
            steps = torch.div(d, self.cfg.period, rounding_mode="floor").to(torch.float64)
            tab = (-self.slopes[:, None] * steps[None]).to(dtype)
            self._table = tab
        return tab[:, :n]

    def memory(self, audio: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Audio (B, S, d_model) → per-layer cross-attention keys/values."""
        return [layer.cross_attn.memory(audio) for layer in self.layers]

    def forward(self, x: Tensor, memory: list[tuple[Tensor, Tensor]],
                audio_lengths: Tensor, bias: Tensor | None = None) -> Tensor:
        """All frames in parallel (teacher forcing, or one full recomputation).

        Args:
            x: (B, T, d_model) decoder inputs of frames 0 … T − 1 (positional encoding added).
            memory: from :meth:`memory`. audio_lengths: (B,) valid audio frames.
            bias: (H, T, T) self-attention bias, when the caller has it (a slice of a larger
                :func:`biased_causal_mask`); built here otherwise.
        Returns:
            (B, T, d_model) viseme features Z.
        """
        if bias is None:
            bias = biased_causal_mask(x.shape[1], self.slopes, self.cfg.period, x.dtype)
        for layer, mem in zip(self.layers, memory, strict=True):
            x = layer(x, bias, mem, audio_lengths)
        return self.norm(x)

    def new_cache(self, memory: list[tuple[Tensor, Tensor]], num_frames: int) -> DecoderCache:
        """An empty cache for ``num_frames`` frames (shape, device and dtype of the memory)."""
        k0 = memory[0][0]
        shape = (k0.shape[0] * k0.shape[1], k0.shape[3], num_frames)
        return DecoderCache(
            keys=[k0.new_zeros(shape) for _ in self.layers],
            values=[k0.new_zeros(shape) for _ in self.layers], audio=memory,
            bias=self.distance_bias(num_frames, k0.dtype).flip(-1).contiguous())

    def step(self, x: Tensor, t: int, cache: DecoderCache, audio_lengths: Tensor,
             min_length: int | None = None) -> Tensor:
        """Frame t given frames < t in the cache.

        Args:
            x: (B, 1, d_model) input of frame t (positional encoding added).
            cache: from :meth:`new_cache`, holding frames 0 … t − 1; frame t is added.
            audio_lengths: (B,) valid audio frames; min_length: ``int(audio_lengths.min())``
                (pass it to avoid a per-step reduction).
        Returns:
            (B, 1, d_model) viseme feature z_t.
        """
        if min_length is None:
            min_length = int(audio_lengths.min())
        T = cache.bias.shape[1]
        bias = cache.bias[:, None, T - 1 - t:]                            # (H, 1, t + 1)
        for i, layer in enumerate(self.layers):
            x = layer.step(x, t, cache.keys[i], cache.values[i], bias, cache.audio[i],
                           audio_lengths, min_length)
        return self.norm(x)


# ─────────────────────────────────── style encoder ───────────────────────────────────


class StyleExtractor(nn.Module):
    """TCN + feature layers: a sequence (B, L, C_in) → one style vector (B, d_s).

    Linear input projection, ``tcn_layers`` residual dilated-conv blocks (dilations 1, 2, 4 …),
    masked mean-and-std pooling over the valid frames (statistics pooling: the std carries the
    amplitude of the dynamics, the cue the paper's §3.1 finds most speaker-specific), then an MLP.
    The same structure serves the speaker style extractor (reference motion), the speaking
    style extractor (target motion) and the audio condition extractor (audio features).
    Any length ≥ 1 works; padded frames never change the result.
    """

    def __init__(self, in_dim: int, cfg: StyleConfig) -> None:
        super().__init__()
        w = cfg.tcn_width
        self.proj = nn.Linear(in_dim, w)
        self.blocks = nn.ModuleList(ConvBlock(w, cfg.tcn_kernel, 2 ** i)
                                    for i in range(cfg.tcn_layers))
        self.norm = nn.LayerNorm(w)
        self.head = nn.Sequential(nn.Linear(2 * w, w), nn.GELU(approximate="tanh"),
                                  nn.Linear(w, cfg.d_s))

    def forward(self, x: Tensor, lengths: Tensor) -> Tensor:
        """x: (B, L, C_in); lengths: (B,) valid frames (≥ 1) → (B, d_s)."""
        mask = length_mask(lengths.to(x.device), x.shape[1])[..., None].to(x.dtype)
        h = self.proj(x) * mask
        for block in self.blocks:
            h = block(h, mask)
        h = self.norm(h) * mask
        n = mask.sum(1).clamp(min=1.0)
        mean = h.sum(1) / n
        var = ((h - mean[:, None]).square() * mask).sum(1) / n
        return self.head(torch.cat([mean, torch.sqrt(var + 1e-5)], dim=-1))


# ─────────────────────────────────── style infusion ───────────────────────────────────


class StyleInfusion(nn.Module):
    """Primitive attention + style infusion layer (eq. 4–5).

    π = softmax(P Ŝ_g + p) over e primitives; W = Σ π_i W_i (d_m × d_m), b = Σ π_i b_i;
    z^s_t = W z_t + b. The W_i start near the identity (plus small noise so primitives differ),
    so at initialisation z^s ≈ z whatever the style.

    ``kind="additive"`` is the "w/o style primitives" ablation: z^s_t = z_t + Linear(Ŝ_g)
    (zero-initialised, so z^s = z at the start too); π is then a single weight 1.
    """

    def __init__(self, d_s: int, d_m: int, primitives: int, kind: str = "primitives") -> None:
        super().__init__()
        self.kind = kind
        if kind == "additive":
            self.shift = nn.Linear(d_s, d_m)
            nn.init.zeros_(self.shift.weight)
            nn.init.zeros_(self.shift.bias)
            return
        self.attention = nn.Linear(d_s, primitives)
        eye = torch.eye(d_m).expand(primitives, d_m, d_m)
        self.weights = nn.Parameter(eye + 0.02 * torch.randn(primitives, d_m, d_m))
        self.biases = nn.Parameter(0.02 * torch.randn(primitives, d_m))

    def primitive_weights(self, style: Tensor) -> Tensor:
        """Ŝ_g (B, d_s) → π (B, e), rows on the simplex ((B, 1) ones when additive)."""
        if self.kind == "additive":
            return style.new_ones(style.shape[0], 1)
        return torch.softmax(self.attention(style), dim=-1)

    def combine(self, pi: Tensor, style: Tensor | None = None) -> tuple[Tensor | None, Tensor]:
        """π (B, e) → W (B, d_m, d_m), b (B, d_m). Additive: (None, Linear(style))."""
        if self.kind == "additive":
            if style is None:
                raise ValueError("the additive infusion needs the style")
            return None, self.shift(style)
        return (torch.einsum("be,eij->bij", pi, self.weights),
                pi @ self.biases)

    @staticmethod
    def apply(z: Tensor, W: Tensor | None, b: Tensor) -> Tensor:
        """z (B, T, d_m) → z^s (B, T, d_m) = W z + b per frame (z + b when W is None)."""
        if W is None:
            return z + b[:, None]
        return torch.baddbmm(b[:, None], z, W.transpose(1, 2))


# ─────────────────────────────────── the model ───────────────────────────────────


@dataclass
class StyleSpeakerOutput:
    """What :class:`StyleSpeaker` returns (B batch, T frames at ``mesh.fps``, V vertices).

    Attributes:
        vertices: (B, T, V, 3) template + displacement, data units.
        displacement: (B, T, V, 3) predicted motion m̂ (zero at padded frames).
        frame_mask: (B, T) bool, True at valid frames.
        speaker_style: S_r (B, d_s), from the reference motion (or given).
        audio_condition: S_a (B, d_s), from the audio features.
        style_bias: S_bias (B, d_s) = W_s [S_r; S_a] + b_s (eq. 1).
        style: Ŝ_g (B, d_s) = S_r + α·S_bias (eq. 2).
        target_style: S_g (B, d_s) from the target motion (training), else None.
        primitive_weights: π (B, e).
        viseme: Z (B, T, d_m), the decoder's style-agnostic features.
        styled: Z^s (B, T, d_m), after style infusion (input of the mesh decoder).
        audio_features: A (B, T, d_a), at the motion frame rate.
    """

    vertices: Tensor
    displacement: Tensor
    frame_mask: Tensor
    speaker_style: Tensor
    audio_condition: Tensor
    style_bias: Tensor
    style: Tensor
    target_style: Tensor | None
    primitive_weights: Tensor
    viseme: Tensor
    styled: Tensor
    audio_features: Tensor


class StyleSpeaker(nn.Module):
    """Speech-driven 3D facial animation with a style taken from a reference motion.

    Args:
        config: a :class:`ModelConfig` (validated here).

    Device and dtype follow the module (``model.to(device, dtype)``); inputs must match.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        dc, sc, mc = config.decoder, config.style, config.mesh
        d, V3 = dc.d_model, 3 * mc.num_vertices
        self.audio_encoder = build_audio_encoder(config.audio)
        d_a = self.audio_encoder.output_dim
        self.audio_proj = nn.Linear(d_a, d)
        # fed-back previous frame → decoder input (FaceFormer); absent with feedback "none"
        self.motion_proj = nn.Linear(V3, d) if dc.feedback == "motion" else None
        self.start = nn.Parameter(0.02 * torch.randn(d))  # decoder input of frame 0
        self.input_drop = nn.Dropout(dc.dropout)
        self.decoder = VisemeDecoder(dc)
        # reference motion → S_r; the one-hot baseline looks S_r up by speaker instead
        self.speaker_extractor = StyleExtractor(V3, sc) if sc.source == "reference" else None
        self.speaker_embedding = None
        if sc.source == "onehot":
            if sc.num_speakers < 1:
                raise ConfigError("<model config>", "style.num_speakers >= 1 is required when "
                                                    "style.source is 'onehot'")
            emb = torch.zeros(sc.num_speakers, sc.d_s)
            k = min(sc.num_speakers, sc.d_s)
            emb[torch.arange(k), torch.arange(k)] = 1.0
            if sc.num_speakers > sc.d_s:   # more speakers than dimensions: random unit codes
                emb[sc.d_s:] = nn.functional.normalize(torch.randn(sc.num_speakers - sc.d_s,
                                                                   sc.d_s), dim=-1)
            self.speaker_embedding = nn.Parameter(emb)
        self.speaking_extractor = StyleExtractor(V3, sc)  # target motion → S_g
        # orthonormal (3V, k) basis of the constant offsets the style ignores; filled by
        # training (set_offset_basis) and saved with the weights
        self.register_buffer("offset_basis", torch.zeros(V3, sc.invariant_offsets)
                             if sc.invariant_offsets > 0 else None)
        self.audio_extractor = StyleExtractor(d_a, sc)    # audio features → S_a
        self.enhance = nn.Linear(2 * sc.d_s, sc.d_s)      # W_s, b_s of eq. 1
        self.infusion = StyleInfusion(sc.d_s, d, sc.primitives, sc.infusion)
        self.mesh_decoder = nn.Linear(d, V3)
        self.closure_detector: nn.Module | None = None
        if config.closure.enabled:  # a head on the frozen audio features (model/closure.py)
            from .closure import ClosureDetector

            self.closure_detector = ClosureDetector(self.audio_encoder.frozen_dim,
                                                    config.closure)
        # zero-initialised output: at initialisation every frame is exactly the template
        nn.init.zeros_(self.mesh_decoder.weight)
        nn.init.zeros_(self.mesh_decoder.bias)

    # ── pieces usable on their own (style extraction, inspection) ──

    @property
    def num_vertices(self) -> int:
        return self.config.mesh.num_vertices

    def _motion(self, motion: Tensor) -> Tensor:
        """(B, T, V, 3) data units → (B, T, 3V) normalised."""
        B, T, V, _ = motion.shape
        if V != self.num_vertices:
            raise ValueError(f"motion has {V} vertices, the model {self.num_vertices}")
        return motion.reshape(B, T, 3 * V) / self.config.mesh.motion_scale

    def speaker_style(self, reference_motion: Tensor,
                      reference_lengths: Tensor | None = None) -> Tensor:
        """S_r from reference motion (B, T_r, V, 3) (vertices − template, any T_r ≥ 1)
        → (B, d_s)."""
        if self.speaker_extractor is None:
            raise ValueError("this model (style.source 'onehot') has no speaker style "
                             "extractor; give speaker_ids")
        lengths = _full(reference_lengths, reference_motion)
        return self.speaker_extractor(self._style_input(reference_motion, lengths), lengths)

    def _style_input(self, motion: Tensor, lengths: Tensor) -> Tensor:
        """Normalised (B, T, 3V) input of a motion style extractor; with
        ``style.centre_motion`` each vertex's mean over the valid frames is removed, so the
        style depends on the dynamics, not on how a reconstruction split the rest face
        between template and motion; with ``style.invariant_offsets`` only the mean's
        component in ``offset_basis`` (the directions a monocular fit cannot separate from the
        face's shape) is removed, and the rest of a held expression still counts."""
        x = self._motion(motion)
        if not self.config.style.centre_motion and self.offset_basis is None:
            return x
        mask = length_mask(lengths.to(x.device), x.shape[1])[..., None].to(x.dtype)
        mean = (x * mask).sum(1, keepdim=True) / mask.sum(1, keepdim=True).clamp(min=1.0)
        if self.config.style.centre_motion:
            return (x - mean) * mask
        B_ = self.offset_basis.to(x.dtype)                                   # (3V, k)
        return (x - (mean @ B_) @ B_.T) * mask

    def set_offset_basis(self, basis: Tensor) -> None:
        """Set the subspace of constant offsets the style ignores (``style.invariant_offsets``):
        (3V, k) with any scale; it is orthonormalised here."""
        if self.offset_basis is None:
            raise ValueError("this model has style.invariant_offsets = 0")
        if tuple(basis.shape) != tuple(self.offset_basis.shape):
            raise ValueError(f"offset basis must be {tuple(self.offset_basis.shape)}, got "
                             f"{tuple(basis.shape)}")
        q, _ = torch.linalg.qr(basis.to(torch.float64))
        self.offset_basis.copy_(q.to(self.offset_basis))

    def embedded_style(self, speaker_ids: Tensor) -> Tensor:
        """One-hot baseline: S_r of training speakers (B,) long → (B, d_s); id −1 (an unseen
        speaker) → the mean training speaker."""
        if self.speaker_embedding is None:
            raise ValueError("speaker_ids need a model with style.source 'onehot'")
        emb = self.speaker_embedding
        ids = speaker_ids.to(emb.device).long()
        seen = emb[ids.clamp(min=0)]
        return torch.where((ids >= 0)[:, None], seen, emb.mean(0, keepdim=True).expand_as(seen))

    def speaking_style(self, motion: Tensor, lengths: Tensor | None = None) -> Tensor:
        """S_g from target motion (B, T, V, 3) → (B, d_s) (supervision of Ŝ_g)."""
        lengths = _full(lengths, motion)
        return self.speaking_extractor(self._style_input(motion, lengths), lengths)

    def encode_audio(self, audio: Tensor, num_frames: int,
                     audio_lengths: Tensor | None = None,
                     frame_lengths: Tensor | None = None,
                     frozen_audio: Tensor | None = None) -> Tensor:
        """A: waveform (B, N) at 16 kHz → (B, num_frames, d_a) at ``mesh.fps``.

        ``frozen_audio``: the encoder's frozen stage already computed, (B, num_frames,
        ``audio_encoder.frozen_dim``) at ``mesh.fps`` (training caches it per utterance);
        then only the trainable part runs and ``audio`` gives the batch size only.
        """
        if frozen_audio is not None:
            if frame_lengths is None:
                frame_lengths = torch.full((frozen_audio.shape[0],), num_frames,
                                           device=frozen_audio.device)
            return self.audio_encoder.adapt(frozen_audio, frame_lengths)
        return self.audio_encoder(audio, audio_lengths, self.config.mesh.fps, num_frames,
                                  frame_lengths)

    def enhance_style(self, s_r: Tensor, s_a: Tensor,
                      alpha: float | None = None) -> tuple[Tensor, Tensor]:
        """Eq. 1–2: (S_r, S_a) (B, d_s) → (S_bias, Ŝ_g), each (B, d_s)."""
        alpha = self.config.style.alpha if alpha is None else alpha
        s_bias = self.enhance(torch.cat([s_r, s_a], dim=-1))
        return s_bias, s_r + alpha * s_bias

    def primitive_weights(self, style: Tensor) -> Tensor:
        """π for a style Ŝ_g (B, d_s) → (B, e) (for a style file: Ŝ_g = S_r)."""
        return self.infusion.primitive_weights(style)

    # ── training: teacher forcing ──

    def forward(self, audio: Tensor, template: Tensor, reference_motion: Tensor | None = None,
                *, target_motion: Tensor, speaker_style: Tensor | None = None,
                speaker_ids: Tensor | None = None,
                audio_lengths: Tensor | None = None, frame_lengths: Tensor | None = None,
                reference_lengths: Tensor | None = None, teacher_motion: Tensor | None = None,
                alpha: float | None = None,
                frozen_audio: Tensor | None = None) -> StyleSpeakerOutput:
        """Training forward with teacher forcing: all T frames in parallel.

        Args:
            audio: (B, N) waveform, 16 kHz. template: (B, V, 3) or (V, 3), data units.
            reference_motion: (B, T_r, V, 3) motion of another sentence of the same speaker
                (or pass ``speaker_style`` = S_r (B, d_s) instead).
            speaker_ids: (B,) long, the one-hot baseline's training-speaker indices (−1 =
                unseen: the mean speaker); only used when ``style.source`` is ``"onehot"``.
            target_motion: (B, T, V, 3) ground-truth motion (vertices − template) at
                ``mesh.fps``; it sets T and gives S_g (and, with ``decoder.feedback``
                ``"motion"``, is the teacher input).
            audio_lengths: (B,) valid samples; frame_lengths: (B,) valid frames;
                reference_lengths: (B,) valid reference frames (None = all).
            teacher_motion: (B, T, V, 3) motion fed to the decoder instead of
                ``target_motion`` (e.g. a mix with the model's own detached predictions, for
                scheduled sampling); frame t's input is teacher frame t − 1.
            alpha: α of eq. 2 (default ``style.alpha``).
            frozen_audio: (B, T, ``audio_encoder.frozen_dim``) precomputed frozen audio
                features at ``mesh.fps`` (:meth:`encode_audio`), or None.
        Returns:
            :class:`StyleSpeakerOutput` (``target_style`` = S_g).
        """
        B, T = target_motion.shape[:2]
        frame_lengths = _full(frame_lengths, target_motion)
        A, mem, s_r, s_a, s_bias, s_hat, pi, W, b = self._prepare(
            audio, T, audio_lengths, frame_lengths, reference_motion, reference_lengths,
            speaker_style, alpha, speaker_ids, frozen_audio)
        if self.motion_proj is None:  # Z = D_v(A): every frame's input is the start token
            x = self.start.expand(B, T, -1)
        else:
            teacher = self._motion(target_motion if teacher_motion is None
                                   else teacher_motion)
            prev = self.motion_proj(teacher[:, :-1])                 # (B, T − 1, d)
            x = torch.cat([self.start.expand(B, 1, -1), prev], dim=1)
        x = x + periodic_positional_encoding(T, x.shape[-1], self.config.decoder.period,
                                             x.device, x.dtype)
        z = self.decoder(self.input_drop(x), mem, frame_lengths)
        z_s = self.infusion.apply(z, W, b)
        s_g = self.speaking_style(target_motion, frame_lengths)
        return self._output(template, self.mesh_decoder(z_s), z, z_s, A, frame_lengths,
                            s_r, s_a, s_bias, s_hat, s_g, pi)

    # ── inference: autoregressive ──

    @torch.no_grad()
    def generate(self, audio: Tensor, template: Tensor, reference_motion: Tensor | None = None,
                 *, speaker_style: Tensor | None = None, speaker_ids: Tensor | None = None,
                 audio_lengths: Tensor | None = None,
                 num_frames: int | None = None, frame_lengths: Tensor | None = None,
                 reference_lengths: Tensor | None = None, alpha: float | None = None,
                 use_cache: bool = True, parallel: bool | None = None,
                 frozen_audio: Tensor | None = None) -> StyleSpeakerOutput:
        """Inference (no gradients). With ``decoder.feedback = "motion"`` it is autoregressive
        (each frame's prediction is the next frame's decoder input); with ``"none"`` all
        frames are decoded in one parallel causal pass unless ``parallel=False``.

        Args:
            audio, template, reference_motion, speaker_style, speaker_ids, audio_lengths,
                reference_lengths, alpha, frozen_audio: as in :meth:`forward`.
            num_frames: T (default: the frames the longest audio covers at ``mesh.fps``,
                ceil(N · fps / 16000)). frame_lengths: (B,) valid frames (default from
                ``audio_lengths`` the same way).
            use_cache: True = one cached decoder step per frame (O(T) work per frame, memory
                linear in T); False = FaceFormer's full recomputation of the whole prefix at
                every frame (O(T²) per frame; kept as the reference and for benchmarks).
            parallel: with ``decoder.feedback = "none"`` no frame's input depends on an
                earlier output, so all frames can be decoded in one causal pass (the same
                function as stepping, within float rounding; tested). None (default) = do so
                whenever the feedback is "none"; False = step frame by frame (``use_cache``
                applies); True with feedback "motion" is an error.
        Returns:
            :class:`StyleSpeakerOutput` (``target_style`` = None).
        """
        sr = self.config.audio.sample_rate
        fps = self.config.mesh.fps
        if frame_lengths is None:
            n = torch.full((audio.shape[0],), audio.shape[1]) if audio_lengths is None \
                else audio_lengths.cpu()
            frame_lengths = frames_for_samples(n, sr, fps)
        frame_lengths = frame_lengths.to(audio.device).long()
        T = int(frame_lengths.max()) if num_frames is None else num_frames
        A, mem, s_r, s_a, s_bias, s_hat, pi, W, b = self._prepare(
            audio, T, audio_lengths, frame_lengths, reference_motion, reference_lengths,
            speaker_style, alpha, speaker_ids, frozen_audio)
        B, d, period = audio.shape[0], self.config.decoder.d_model, self.config.decoder.period
        if parallel is None:
            parallel = self.motion_proj is None
        if parallel:
            if self.motion_proj is not None:
                raise ValueError("parallel decoding needs decoder.feedback 'none'")
            x = self.start.expand(B, T, d) + periodic_positional_encoding(
                T, d, period, audio.device, A.dtype)
            z = self.decoder(x, mem, frame_lengths)
            z_s = self.infusion.apply(z, W, b)
            return self._output(template, self.mesh_decoder(z_s), z, z_s, A, frame_lengths,
                                s_r, s_a, s_bias, s_hat, None, pi)
        pe = periodic_positional_encoding(min(T, period), d, period, audio.device, A.dtype)
        z = A.new_zeros(B, T, d)
        z_s = A.new_zeros(B, T, d)
        out = A.new_zeros(B, T, 3 * self.num_vertices)                 # normalised motion
        x_prev = self.start.expand(B, 1, d)
        cache = self.decoder.new_cache(mem, T) if use_cache else None
        # full recomputation slices one T × T mask per frame, as FaceFormer does
        full_bias = None if use_cache else biased_causal_mask(T, self.decoder.slopes, period,
                                                              A.dtype)
        min_length = int(frame_lengths.min())
        for t in range(T):
            if cache is not None:
                z_t = self.decoder.step(x_prev + pe[t % period], t, cache, frame_lengths,
                                        min_length)
            else:  # rebuild inputs 0 … t and rerun the decoder on the whole prefix
                x = self.start.expand(B, t + 1, d) if self.motion_proj is None else \
                    torch.cat([self.start.expand(B, 1, d), self.motion_proj(out[:, :t])], 1)
                x = x + periodic_positional_encoding(t + 1, d, period, x.device, x.dtype)
                z_t = self.decoder(x, mem, frame_lengths,
                                   full_bias[:, : t + 1, : t + 1])[:, -1:]
            zs_t = self.infusion.apply(z_t, W, b)
            m_t = self.mesh_decoder(zs_t)                              # (B, 1, 3V)
            z[:, t: t + 1], z_s[:, t: t + 1], out[:, t: t + 1] = z_t, zs_t, m_t
            if self.motion_proj is not None:
                x_prev = self.motion_proj(m_t)
        return self._output(template, out, z, z_s, A, frame_lengths, s_r, s_a, s_bias, s_hat,
                            None, pi)

    # ── shared ──

    def _prepare(self, audio: Tensor, T: int, audio_lengths: Tensor | None,
                 frame_lengths: Tensor, reference_motion: Tensor | None,
                 reference_lengths: Tensor | None, speaker_style: Tensor | None,
                 alpha: float | None, speaker_ids: Tensor | None = None,
                 frozen_audio: Tensor | None = None) -> tuple[Tensor, ...]:
        """Audio features, decoder memory and every style quantity for a batch."""
        A = self.encode_audio(audio, T, audio_lengths, frame_lengths,
                              frozen_audio)                    # (B, T, d_a)
        mask = length_mask(frame_lengths, T)[..., None].to(A.dtype)
        A = A * mask
        mem = self.decoder.memory(self.audio_proj(A))
        if speaker_style is not None:
            s_r = speaker_style.expand(audio.shape[0], -1) if speaker_style.dim() == 1 \
                else speaker_style
        elif self.speaker_embedding is not None:      # one-hot baseline: S_r by speaker id
            ids = speaker_ids if speaker_ids is not None else torch.full(
                (audio.shape[0],), -1, dtype=torch.long, device=audio.device)
            s_r = self.embedded_style(ids).to(A.dtype)
        elif reference_motion is not None:
            s_r = self.speaker_style(reference_motion, reference_lengths)
        else:
            raise ValueError("give reference_motion or speaker_style")
        s_a = self.audio_extractor(A, frame_lengths)
        s_bias, s_hat = self.enhance_style(s_r, s_a, alpha)
        pi = self.primitive_weights(s_hat)
        W, b = self.infusion.combine(pi, s_hat)
        return A, mem, s_r, s_a, s_bias, s_hat, pi, W, b

    def _output(self, template: Tensor, motion: Tensor, z: Tensor, z_s: Tensor, A: Tensor,
                frame_lengths: Tensor, s_r: Tensor, s_a: Tensor, s_bias: Tensor,
                s_hat: Tensor, s_g: Tensor | None, pi: Tensor) -> StyleSpeakerOutput:
        """Normalised motion (B, T, 3V) → data units, masked, plus the template."""
        B, T, _ = motion.shape
        mask = length_mask(frame_lengths, T)
        m = mask[..., None].to(motion.dtype)
        disp = (motion * m * self.config.mesh.motion_scale).view(B, T, self.num_vertices, 3)
        tpl = template if template.dim() == 3 else template[None]
        return StyleSpeakerOutput(
            vertices=tpl[:, None] + disp, displacement=disp, frame_mask=mask,
            speaker_style=s_r, audio_condition=s_a, style_bias=s_bias, style=s_hat,
            target_style=s_g, primitive_weights=pi, viseme=z * m, styled=z_s * m,
            audio_features=A)


def _full(lengths: Tensor | None, x: Tensor) -> Tensor:
    """``lengths`` as long on x's device, or all ``x.shape[1]`` when None. (B,)"""
    if lengths is None:
        return torch.full((x.shape[0],), x.shape[1], device=x.device, dtype=torch.long)
    return lengths.to(x.device).long()


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with ``requires_grad``)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
