"""Training losses of StyleSpeaker (paper §3.4; ``docs/training.md``).

    crit = StyleSpeakerCriterion(StyleSpeakerLoss(), d_a=64, d_m=64, num_speakers=36, d_s=64)
    out = model(audio, template, reference, target_motion=motion, ...)
    total, terms = crit(out, motion, speaker_ids, motion_scale)
    crit.update_centres(out.speaker_style, speaker_ids)          # after the optimiser step

Shapes: B batch, T frames at the motion frame rate (``mesh.fps``), V vertices, d_a audio
feature size, d_m = ``decoder.d_model``, d_s = ``style.d_s``, K training speakers.
``mask`` is (B, T) bool, True at valid (not padded) frames.

**Normalisation.** Every motion term is computed on motion / ``motion_scale`` (the checkpoint
config's ``mesh.motion_scale``: the RMS of all coordinates of ``vertices − template`` over the
training frames, so normalised motion has unit mean square) and *averaged* — over valid frames
and the 3V coordinates (L_rec), and over valid frame pairs, coordinates and orders (L_tre) —
rather than summed as the paper's eq. 6/8 write. With these constants L_rec starts near 1
(prediction = template), L_tre below 1, λ_s·L_s and λ_lcon·L_lcon around 10⁻³…10⁻¹, which is
what the paper's weights 1 / 0.001 / 1 / 0.001 ("all loss terms at a similar scale") need;
a sum over T·3V would instead make the motion terms 10⁵× larger than the style terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .network import StyleSpeakerOutput

# ─────────────────────────────────── helpers ───────────────────────────────────


def _frame_mask(mask: Tensor | None, x: Tensor) -> Tensor:
    """(B, T) float mask (all ones when ``mask`` is None) for x (B, T, ...)."""
    if mask is None:
        return x.new_ones(x.shape[:2])
    return mask.to(device=x.device, dtype=x.dtype)


def _flat(motion: Tensor) -> Tensor:
    """(B, T, V, 3) → (B, T, 3V)."""
    B, T = motion.shape[:2]
    return motion.reshape(B, T, -1)


# ─────────────────────────────────── the four terms ───────────────────────────────────


def reconstruction_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None,
                        motion_scale: float = 1.0) -> Tensor:
    """L_rec (eq. 6): mean squared error of normalised motion over valid frames.

    Args:
        pred, target: (B, T, V, 3) predicted / ground-truth motion (vertices − template),
            data units (metres for the default face model).
        mask: (B, T) bool, True = valid frame (None = all valid).
        motion_scale: data units per normalised unit (``mesh.motion_scale``).
    Returns:
        scalar: Σ_valid t ‖m̂_t − m_t‖² / (scale² · 3V · number of valid frames).
    """
    m = _frame_mask(mask, pred)
    err = (_flat(pred) - _flat(target)).div(motion_scale).square().mean(-1)   # (B, T)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def lip_gap_loss(pred: Tensor, target: Tensor, pairs: Tensor, mask: Tensor | None = None,
                 motion_scale: float = 1.0) -> Tensor:
    """Squared error of the lip opening: for each (upper, lower) inner-lip vertex pair the
    vector m[upper] − m[lower] (motion, so the template's own opening cancels).

    A closure moves a few lip vertices by a few mm for a few frames, which L_rec averages
    over 3V coordinates and all frames; this term measures exactly that opening.

    Args:
        pred, target: (B, T, V, 3) motion, data units. pairs: (P, 2) long vertex indices.
        mask: (B, T) bool valid frames. motion_scale: data units per normalised unit.
    Returns:
        scalar: mean over valid frames, pairs and x/y/z of ((ĝ − g) / scale)².
    """
    m = _frame_mask(mask, pred)
    up, lo = pairs[:, 0].to(pred.device), pairs[:, 1].to(pred.device)
    d = (pred[:, :, up] - pred[:, :, lo]) - (target[:, :, up] - target[:, :, lo])
    err = d.div(motion_scale).square().mean((-1, -2))                          # (B, T)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def trend_loss(pred: Tensor, target: Tensor, mask: Tensor | None = None,
               motion_scale: float = 1.0, orders: int = 5) -> Tensor:
    """L_tre (eq. 8): differences at intervals r = 1 … R, R = ``orders`` (paper: 5).

    For each r, the squared error of (m̂_{t+r} − m̂_t) − (m_{t+r} − m_t) is averaged over
    the pairs (t, t + r) whose two frames are both valid and over the 3V coordinates; the R
    averages are then averaged (the paper's 1/R Σ_r). r = 1 alone is the velocity loss.

    Args:
        pred, target: (B, T, V, 3) motion, data units. mask: (B, T) bool (None = all valid;
            padding must be at the end of each row). motion_scale: as in
            :func:`reconstruction_loss`. orders: R ≥ 1.
    Returns:
        scalar. Orders with no valid pair in the batch (all sequences shorter than r + 1
        frames) contribute 0.
    """
    if orders < 1:
        raise ValueError("orders must be >= 1")
    d = (_flat(pred) - _flat(target)) / motion_scale                    # (B, T, 3V)
    m = _frame_mask(mask, pred)
    total = d.new_zeros(())
    for r in range(1, orders + 1):
        if r >= d.shape[1]:
            continue                                  # no pair at this order: contributes 0
        e = (d[:, r:] - d[:, :-r]).square().mean(-1)                     # (B, T − r)
        w = m[:, r:] * m[:, :-r]
        total = total + (e * w).sum() / w.sum().clamp(min=1.0)
    return total / orders


def style_loss(style: Tensor, target_style: Tensor, speaker_style: Tensor, centres: Tensor,
               speaker_ids: Tensor, detach_target: bool = False) -> tuple[Tensor, Tensor]:
    """L_s (eq. 7): ‖Ŝ_g − S_g‖² + ‖S_r − μ(S_r)‖², squared L2 over d_s, mean over the batch.

    Args:
        style: Ŝ_g (B, d_s), eq. 2. target_style: S_g (B, d_s), from the ground truth.
        speaker_style: S_r (B, d_s). centres: μ (K, d_s), the running speaker centres
            (used as constants: no gradient reaches them).
        speaker_ids: (B,) long, each item's one-hot index into ``centres``.
        detach_target: stop the gradient into S_g (then the speaking style extractor, which
            only this term trains, stays at its initialisation).
    Returns:
        (prediction term, centre term), each a scalar; L_s is their sum.
    """
    s_g = target_style.detach() if detach_target else target_style
    pred_term = (style - s_g).square().sum(-1).mean()
    mu = centres.detach()[speaker_ids.to(centres.device)]
    centre_term = (speaker_style - mu.to(speaker_style.dtype)).square().sum(-1).mean()
    return pred_term, centre_term


def _mean_pair_sq(c: Tensor) -> Tensor:
    """D²: the mean of ‖c_i − c_j‖² over the K(K − 1) ordered pairs of rows of c (K, d),
    = 2 Σ_k ‖c_k − c̄‖² / (K − 1) (no square root: smooth where two rows coincide); K ≥ 2."""
    return 2.0 * (c - c.mean(0)).square().sum() / (c.shape[0] - 1)


def style_contrast_loss(speaker_style: Tensor, centres: Tensor, speaker_ids: Tensor,
                        temperature: float) -> Tensor:
    """Between-speaker contrast of S_r against all K centres (not in the paper).

    L = CE(softmax_k(−‖S_r − μ_k‖² / (τ · D²)), own speaker), D² = the mean squared distance
    between two centres. The centre term of L_s only pulls a reference towards its own
    speaker; nothing pushes it away from the neighbours, and the styles of similar speakers
    (the real pseudo-speakers of one person) may then sit close together. Dividing by D²
    makes the term blind to the scale of the style space: it is lowered only by references
    of one speaker lying closer together *relative to* the distances between speakers, not by
    inflating every style.

    Args:
        speaker_style: S_r (B, d_s). centres: μ (K, d_s), constants (no gradient), K ≥ 2.
        speaker_ids: (B,) long. temperature: τ > 0.
    Returns:
        the mean cross-entropy, a scalar (0 when K < 2).
    """
    mu = centres.detach().to(speaker_style)
    K = mu.shape[0]
    if K < 2:
        return speaker_style.sum() * 0.0
    d2 = (speaker_style[:, None] - mu[None]).square().sum(-1)              # (B, K)
    logits = -d2 / (temperature * _mean_pair_sq(mu).clamp(min=1e-12))
    return F.cross_entropy(logits, speaker_ids.to(logits.device).long())


def style_align_loss(speaker_style: Tensor, centres: Tensor, speaker_ids: Tensor,
                     groups: Tensor) -> Tensor:
    """Alignment of the speaker groups' mean styles (not in the paper).

    With two kinds of training data (synthetic speakers and real-looking ones made from
    reconstructed video), the style space can spend its main direction on *which kind* a
    reference is; a real person's reference then sits on one side, and the spread of real
    people can never match that of all training speakers. The term is
    A(μ') = Σ_g ‖μ̄'_g − μ̄'‖² / D'², μ̄'_g the mean centre of group g, μ̄' the mean of the
    group means, D'² the mean squared distance between two centres, evaluated on the centres
    with each batch speaker's row replaced by the batch mean of its S_r (the centres are EMAs
    of S_r, so this is where the step moves them). Being a ratio, A is blind to the scale of
    the style space and its gradient has no component that shrinks or inflates it.

    Args:
        speaker_style: S_r (B, d_s). centres: μ (K, d_s), constants. speaker_ids: (B,) long.
        groups: (K,) long, each training speaker's group (TrainConfig.data_groups).
    Returns:
        A, a scalar (0 with one group).
    """
    mu = centres.detach().to(speaker_style)
    K = mu.shape[0]
    g = groups.to(mu.device).long()
    present = torch.unique(g)
    if present.numel() < 2:                          # also covers K < 2
        return speaker_style.sum() * 0.0
    ids = speaker_ids.to(mu.device).long()
    sums = torch.zeros_like(mu).index_add(0, ids, speaker_style)
    counts = torch.bincount(ids, minlength=K).to(mu.dtype)
    seen = (counts > 0)[:, None]
    cur = torch.where(seen, sums / counts.clamp(min=1)[:, None], mu)      # μ' (K, d_s)
    means = torch.stack([cur[g == k].mean(0) for k in present])           # (G, d_s)
    return (means - means.mean(0)).square().sum() / _mean_pair_sq(cur).clamp(min=1e-12)


def local_contrastive_loss(audio_features: Tensor, motion_features: Tensor,
                           projection: Tensor, mask: Tensor | None = None, window: int | None = 5,
                           temperature: float = 0.1, lam: float = 0.5) -> tuple[Tensor, Tensor]:
    """L_lcon (eq. 9–11): local CLIP-style contrast of a_t against W_l z^s_i, |i − t| ≤ k.

    For each valid frame t of a sequence, with c(x, y) the cosine similarity / τ:
        a→m: −log softmax over i ∈ N_k(t) of c(a_t, W_l z^s_i), taken at i = t;
        m→a: −log softmax over i ∈ N_k(t) of c(W_l z^s_t, a_i), taken at i = t;
    N_k(t) = the valid frames i of the same sequence with |i − t| ≤ k (2k + 1 at most). The
    paper's eq. 10 prints a_t and z_t in its denominator; the sum over i only makes sense with
    z_i there (as eq. 11 has a_i), which is what is computed. The loss is the mean over valid
    frames of λ·a→m + (1 − λ)·m→a, plus ‖W_l‖₁ (sum of absolute entries).

    Args:
        audio_features: A (B, T, d_a). motion_features: Z^s (B, T, d_m).
        projection: W_l (d_a, d_m). mask: (B, T) bool (None = all valid).
        window: k in frames; None = the whole sequence (plain, global contrastive loss).
        temperature: τ (paper 0.1). lam: λ (paper 0.5).
    Returns:
        (contrastive term, ‖W_l‖₁); L_lcon is their sum.
    """
    B, T, _ = audio_features.shape
    a = F.normalize(audio_features, dim=-1, eps=1e-8)
    z = F.normalize(motion_features @ projection.t(), dim=-1, eps=1e-8)   # (B, T, d_a)
    valid = (torch.ones(B, T, dtype=torch.bool, device=a.device) if mask is None
             else mask.to(a.device).bool())
    k = T - 1 if window is None else min(int(window), T - 1)
    t = torch.arange(T, device=a.device)
    idx = t[:, None] + torch.arange(-k, k + 1, device=a.device)             # (T, W)
    inside = (idx >= 0) & (idx < T)
    idx = idx.clamp(0, T - 1)
    ok = inside[None] & valid[:, idx] & valid[:, :, None]                   # (B, T, W)
    # neighbours i of frame t: (B, T, W, d_a)
    z_nb, a_nb = z[:, idx], a[:, idx]
    logits_am = torch.einsum("btd,btwd->btw", a, z_nb) / temperature
    logits_ma = torch.einsum("btd,btwd->btw", z, a_nb) / temperature
    neg = torch.finfo(logits_am.dtype).min
    lam_am = -torch.log_softmax(logits_am.masked_fill(~ok, neg), dim=-1)[..., k]
    lam_ma = -torch.log_softmax(logits_ma.masked_fill(~ok, neg), dim=-1)[..., k]
    per_frame = lam * lam_am + (1.0 - lam) * lam_ma                          # (B, T)
    m = valid.to(per_frame.dtype)
    contrast = (per_frame * m).sum() / m.sum().clamp(min=1.0)
    return contrast, projection.abs().sum()


# ─────────────────────────────────── style centres ───────────────────────────────────


def initial_centres(num_speakers: int, d_s: int, seed: int = 0) -> Tensor:
    """μ at the start of training: the one-hot codes of the K training speakers.

    d_s ≥ K: row k is e_k (zero-padded to d_s). d_s < K: row k is P e_k, with P (d_s × K) a
    fixed matrix with orthonormal rows (QR of a Gaussian drawn with ``seed``) — the
    orthogonal projection of the one-hot codes onto a random d_s-dimensional subspace, so
    the centres stay as spread as d_s allows (equal norms in expectation, no two equal).

    Returns:
        (K, d_s) float32.
    """
    if num_speakers < 1 or d_s < 1:
        raise ValueError("num_speakers and d_s must be >= 1")
    if d_s >= num_speakers:
        return torch.eye(num_speakers, d_s)
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(num_speakers, d_s, generator=g, dtype=torch.float64))
    return q.to(torch.float32)                    # (K, d_s): columns orthonormal = P^T


# ─────────────────────────────────── the combined criterion ───────────────────────────────────


@dataclass
class StyleSpeakerLoss:
    """Weights and hyper-parameters of L_total = λ_rec L_rec + λ_s L_s + λ_tre L_tre
    + λ_lcon L_lcon (eq. 12).

    Attributes:
        rec, style, trend, lcon: λ_rec, λ_s, λ_tre, λ_lcon (paper: 1, 0.001, 1, 0.001).
        trend_orders: R of eq. 8 (paper: 5; 1 = the velocity-loss ablation).
        lcon_window: k of eq. 10–11 in frames (paper silent; 5 = ±0.17 s at 30 fps,
            11 frames, about one syllable either side); None = global contrast (ablation).
        lcon_temperature: τ (paper: 0.1). lcon_lambda: λ (paper: 0.5).
        centre_momentum: β of the centre update μ_k ← (1 − β) μ_k + β · mean(S_r of k).
        detach_target_style: stop the gradient into S_g in ‖Ŝ_g − S_g‖² (default False:
            S_g is trained by this term, see ``docs/training.md``).
        style_contrast: λ of the between-speaker style contrast (not in the paper; 0 = off,
            :func:`style_contrast_loss`). style_contrast_temperature: its τ.
        style_align: λ of the alignment of the speaker groups' mean styles (not in the
            paper; 0 = off, :func:`style_align_loss`; needs ``TrainConfig.data_groups``).
        lip_gap: λ of the lip-gap term (not in the paper; 0 = off): the squared error of the
            upper-minus-lower inner-lip vectors (:func:`lip_gap_loss`), which weighs a lip
            closure as much as the whole face's L_rec does (``docs/training.md``).
    """

    rec: float = 1.0
    style: float = 0.001
    trend: float = 1.0
    lcon: float = 0.001
    trend_orders: int = 5
    lcon_window: int | None = 5
    lcon_temperature: float = 0.1
    lcon_lambda: float = 0.5
    centre_momentum: float = 0.1
    detach_target_style: bool = False
    lip_gap: float = 0.0
    style_contrast: float = 0.0
    style_contrast_temperature: float = 0.1
    style_align: float = 0.0

    def validate(self) -> None:
        """Raise ValueError on impossible values."""
        if min(self.rec, self.style, self.trend, self.lcon, self.lip_gap,
               self.style_contrast, self.style_align) < 0:
            raise ValueError("loss weights must be >= 0")
        if self.style_contrast_temperature <= 0:
            raise ValueError("loss.style_contrast_temperature must be > 0")
        if self.trend_orders < 1:
            raise ValueError("loss.trend_orders must be >= 1")
        if self.lcon_window is not None and self.lcon_window < 0:
            raise ValueError("loss.lcon_window must be >= 0 or null")
        if self.lcon_temperature <= 0 or not 0.0 <= self.lcon_lambda <= 1.0:
            raise ValueError("loss.lcon_temperature > 0 and 0 <= loss.lcon_lambda <= 1")
        if not 0.0 < self.centre_momentum <= 1.0:
            raise ValueError("loss.centre_momentum must be in (0, 1]")


class StyleSpeakerCriterion(nn.Module):
    """L_total with its trainable and running state: W_l (parameter) and μ (buffer).

    Args:
        weights: a :class:`StyleSpeakerLoss`.
        d_a: audio feature size. d_m: ``decoder.d_model``.
        num_speakers: K (the training speakers, in one-hot order). d_s: ``style.d_s``.
        seed: seed of the fixed projection when d_s < K.

    W_l (d_a × d_m) starts like a ``nn.Linear(d_m, d_a)`` weight (uniform ±1/√d_m). It is
    needed only for training, so it lives in the training state, not in the checkpoint.
    """

    def __init__(self, weights: StyleSpeakerLoss, d_a: int, d_m: int, num_speakers: int,
                 d_s: int, seed: int = 0, lip_pairs: Tensor | None = None) -> None:
        super().__init__()
        weights.validate()
        self.weights = weights
        if weights.lip_gap > 0 and lip_pairs is None:
            raise ValueError("loss.lip_gap needs the face model's inner-lip vertex pairs")
        # a plain attribute, not a buffer: it is fixed by the face model, not training state
        self.lip_pairs = lip_pairs
        bound = 1.0 / d_m ** 0.5
        self.projection = nn.Parameter(torch.empty(d_a, d_m).uniform_(-bound, bound))
        self.register_buffer("centres", initial_centres(num_speakers, d_s, seed))
        # each speaker's group for style_align (a plain attribute: fixed by the data)
        self.speaker_groups: Tensor | None = None

    def forward(self, out: StyleSpeakerOutput, target_motion: Tensor, speaker_ids: Tensor,
                motion_scale: float) -> tuple[Tensor, dict[str, Tensor]]:
        """L_total for one batch.

        Args:
            out: the network's :class:`~stylespeaker.model.network.StyleSpeakerOutput`
                (teacher-forced, so ``target_style`` is set).
            target_motion: (B, T, V, 3) ground truth, data units.
            speaker_ids: (B,) long one-hot indices. motion_scale: ``mesh.motion_scale``.
        Returns:
            (total, terms): terms has ``rec``, ``lip_gap``, ``style_contrast`` and
            ``style_align`` (each 0 when off), ``style`` (= ``style_pred`` +
            ``style_centre``), ``trend``, ``lcon`` (= ``lcon_contrast`` + ``lcon_l1``),
            unweighted, detached except ``total``.
        """
        w = self.weights
        mask, pred = out.frame_mask, out.displacement
        rec = reconstruction_loss(pred, target_motion, mask, motion_scale)
        tre = trend_loss(pred, target_motion, mask, motion_scale, w.trend_orders)
        if out.target_style is None:
            raise ValueError("the criterion needs a teacher-forced output (target_style)")
        s_pred, s_centre = style_loss(out.style, out.target_style, out.speaker_style,
                                      self.centres, speaker_ids, w.detach_target_style)
        contrast, l1 = local_contrastive_loss(
            out.audio_features, out.styled, self.projection, mask, w.lcon_window,
            w.lcon_temperature, w.lcon_lambda)
        total = (w.rec * rec + w.style * (s_pred + s_centre) + w.trend * tre
                 + w.lcon * (contrast + l1))
        gap = torch.zeros((), dtype=rec.dtype, device=rec.device)
        if w.lip_gap > 0:
            gap = lip_gap_loss(pred, target_motion, self.lip_pairs, mask, motion_scale)
            total = total + w.lip_gap * gap
        sc = torch.zeros((), dtype=rec.dtype, device=rec.device)
        if w.style_contrast > 0:
            sc = style_contrast_loss(out.speaker_style, self.centres, speaker_ids,
                                     w.style_contrast_temperature)
            total = total + w.style_contrast * sc
        al = torch.zeros((), dtype=rec.dtype, device=rec.device)
        if w.style_align > 0:
            if self.speaker_groups is None:
                raise ValueError("loss.style_align needs the speakers' groups (data_groups)")
            al = style_align_loss(out.speaker_style, self.centres, speaker_ids,
                                  self.speaker_groups)
            total = total + w.style_align * al
        terms = {"rec": rec, "lip_gap": gap, "style_contrast": sc, "style_align": al,
                 "trend": tre,
                 "style": s_pred + s_centre, "style_pred": s_pred, "style_centre": s_centre,
                 "lcon": contrast + l1, "lcon_contrast": contrast, "lcon_l1": l1}
        return total, {k: v.detach() for k, v in terms.items()}

    @torch.no_grad()
    def update_centres(self, speaker_style: Tensor, speaker_ids: Tensor,
                       reduce: object | None = None) -> None:
        """EMA of per-speaker batch means of S_r: μ_k ← (1 − β) μ_k + β · mean_b S_r,b for
        each speaker k present in the batch (β = ``centre_momentum``); others unchanged.

        Args:
            speaker_style: S_r (B, d_s) (detached here). speaker_ids: (B,) long.
            reduce: optional callable applied in place to the per-speaker (sums (K, d_s),
                counts (K,)) before the update — e.g. an all-reduce, so that every DDP rank
                updates μ with the global batch and the centres stay identical.
        """
        K, d_s = self.centres.shape
        ids = speaker_ids.to(self.centres.device).long()
        s = speaker_style.detach().to(self.centres)
        sums = torch.zeros(K, d_s, dtype=s.dtype, device=s.device).index_add_(0, ids, s)
        counts = torch.zeros(K, dtype=s.dtype, device=s.device).index_add_(
            0, ids, torch.ones_like(ids, dtype=s.dtype))
        if reduce is not None:
            reduce(sums, counts)                                     # type: ignore[operator]
        present = counts > 0
        means = sums[present] / counts[present, None]
        beta = self.weights.centre_momentum
        self.centres[present] = (1.0 - beta) * self.centres[present] + beta * means


__all__ = ["StyleSpeakerCriterion", "StyleSpeakerLoss", "initial_centres", "lip_gap_loss",
           "local_contrastive_loss", "reconstruction_loss", "style_align_loss",
           "style_contrast_loss", "style_loss",
           "trend_loss"]
