"""Training losses (model/losses.py): L_rec, L_s with running centres, L_tre, L_lcon."""

from __future__ import annotations

import pytest
import torch

from stylespeaker.model import losses as Lo
from stylespeaker.model.config import ModelConfig
from stylespeaker.model.network import StyleSpeaker

V = 6


def motion(B: int = 2, T: int = 12, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 0.01 * torch.randn(B, T, V, 3, generator=g, dtype=torch.float64)


def lengths_mask(lengths: list[int], T: int) -> torch.Tensor:
    return torch.arange(T)[None] < torch.tensor(lengths)[:, None]


# ─────────────────────────────── L_rec ───────────────────────────────


def test_rec_zero_at_target_and_matches_definition() -> None:
    m = motion()
    assert float(Lo.reconstruction_loss(m, m)) == 0.0
    p = m + 0.003
    # mean over frames and 3V coordinates of ((p − m) / scale)^2 = (0.003 / 0.01)^2
    assert float(Lo.reconstruction_loss(p, m, motion_scale=0.01)) == pytest.approx(0.09)


def test_rec_mask_ignores_padding_and_has_gradients() -> None:
    m, p = motion(seed=0), motion(seed=1)
    mask = lengths_mask([12, 7], 12)
    p2 = p.clone()
    p2[1, 7:] = 1e3                                     # garbage in the padding
    a = Lo.reconstruction_loss(p, m, mask, 0.01)
    b = Lo.reconstruction_loss(p2, m, mask, 0.01)
    assert float(a) == pytest.approx(float(b), rel=1e-12)
    # frame-pooled: equals the loss of the concatenated valid frames
    cat_p = torch.cat([p[0], p[1, :7]])[None]
    cat_m = torch.cat([m[0], m[1, :7]])[None]
    assert float(a) == pytest.approx(float(Lo.reconstruction_loss(cat_p, cat_m, None, 0.01)))
    q = p.clone().requires_grad_(True)
    Lo.reconstruction_loss(q, m, mask, 0.01).backward()
    assert q.grad is not None and bool(q.grad[0].abs().sum() > 0)
    assert bool((q.grad[1, 7:] == 0).all())


# ─────────────────────────────── L_tre ───────────────────────────────


def test_trend_definition_matches_eq8_per_order_means() -> None:
    m, p = motion(B=1, T=9, seed=2), motion(B=1, T=9, seed=3)
    R = 3
    want = 0.0
    for r in range(1, R + 1):
        e = [((p[0, t + r] - p[0, t]) - (m[0, t + r] - m[0, t])).square().mean()
             for t in range(9 - r)]
        want += float(torch.stack(e).mean())
    got = float(Lo.trend_loss(p, m, None, 1.0, orders=R))
    assert got == pytest.approx(want / R, rel=1e-12)


def test_trend_sees_only_differences() -> None:
    m = motion()
    assert float(Lo.trend_loss(m, m)) == 0.0
    # a constant offset has the same velocities and trends: zero trend loss, nonzero L_rec
    off = m + 0.05
    assert float(Lo.trend_loss(off, m)) == pytest.approx(0.0, abs=1e-20)
    assert float(Lo.reconstruction_loss(off, m)) > 0
    # a time-reversed copy has the same frames' statistics but wrong velocities
    assert float(Lo.trend_loss(m.flip(1), m, None, 0.01)) > 0.1
    # R = 1 is the velocity loss
    vel = ((m.flip(1)[:, 1:] - m.flip(1)[:, :-1]) - (m[:, 1:] - m[:, :-1])).div(0.01)
    assert float(Lo.trend_loss(m.flip(1), m, None, 0.01, orders=1)) == pytest.approx(
        float(vel.square().mean()), rel=1e-12)


def test_trend_mask_and_short_sequences() -> None:
    m, p = motion(seed=4), motion(seed=5)
    mask = lengths_mask([12, 3], 12)
    p2 = p.clone()
    p2[1, 3:] = -7.0
    assert float(Lo.trend_loss(p, m, mask)) == pytest.approx(float(Lo.trend_loss(p2, m, mask)))
    # sequences shorter than r + 1 frames contribute nothing at that order (no NaN)
    short = Lo.trend_loss(p[:, :2], m[:, :2], None, 1.0, orders=5)
    assert torch.isfinite(short)
    q = p.clone().requires_grad_(True)
    Lo.trend_loss(q, m, mask, 0.01).backward()
    assert bool((q.grad[1, 3:] == 0).all()) and bool(q.grad[0].abs().sum() > 0)


# ─────────────────────────────── L_s and the centres ───────────────────────────────


def test_initial_centres_one_hot_and_projection() -> None:
    c = Lo.initial_centres(4, 8)
    assert torch.equal(c, torch.eye(4, 8))
    p = Lo.initial_centres(10, 4, seed=3)
    assert p.shape == (10, 4)
    # rows are P e_k for a P (d_s × K) with orthonormal rows: P P^T = I
    assert torch.allclose(p.t() @ p, torch.eye(4), atol=1e-6)
    assert torch.equal(p, Lo.initial_centres(10, 4, seed=3))
    d = torch.cdist(p, p) + torch.eye(10)
    assert float(d.min()) > 1e-3                                     # no two centres equal


def test_style_loss_zero_and_pulls_speaker_style_to_centre() -> None:
    centres = Lo.initial_centres(3, 5)
    ids = torch.tensor([0, 2])
    s_r = centres[ids].clone()
    pred, cen = Lo.style_loss(s_r, s_r, s_r, centres, ids)
    assert float(pred) == 0.0 and float(cen) == 0.0
    x = torch.randn(2, 5, generator=torch.Generator().manual_seed(0), requires_grad=True)
    before = float((x.detach() - centres[ids]).norm())
    opt = torch.optim.SGD([x], lr=0.1)
    for _ in range(40):
        opt.zero_grad()
        Lo.style_loss(x, x.detach(), x, centres, ids)[1].backward()
        opt.step()
    assert float((x.detach() - centres[ids]).norm()) < 0.1 * before


def test_style_loss_target_detach_option() -> None:
    centres = Lo.initial_centres(2, 4)
    ids = torch.tensor([1])
    s_hat = torch.randn(1, 4, requires_grad=True)
    s_g = torch.randn(1, 4, requires_grad=True)
    Lo.style_loss(s_hat, s_g, s_hat, centres, ids)[0].backward()
    assert s_g.grad is not None and bool(s_g.grad.abs().sum() > 0)
    s_g2 = torch.randn(1, 4, requires_grad=True)
    Lo.style_loss(s_hat, s_g2, s_hat, centres, ids, detach_target=True)[0].backward()
    assert s_g2.grad is None


def test_centre_update_is_ema_of_batch_means() -> None:
    crit = Lo.StyleSpeakerCriterion(Lo.StyleSpeakerLoss(centre_momentum=0.25), d_a=4, d_m=4,
                                    num_speakers=3, d_s=4)
    before = crit.centres.clone()
    s = torch.tensor([[1.0, 0, 0, 0], [3.0, 0, 0, 0], [0, 0, 2.0, 0]])
    calls = []
    crit.update_centres(s, torch.tensor([0, 0, 2]), reduce=lambda a, b: calls.append(1))
    assert calls == [1]
    want0 = 0.75 * before[0] + 0.25 * torch.tensor([2.0, 0, 0, 0])
    want2 = 0.75 * before[2] + 0.25 * torch.tensor([0, 0, 2.0, 0])
    assert torch.allclose(crit.centres[0], want0) and torch.allclose(crit.centres[2], want2)
    assert torch.equal(crit.centres[1], before[1])                  # absent speaker unchanged


# ─────────────────────────────── L_lcon ───────────────────────────────


def features(T: int = 16, d: int = 6, seed: int = 0) -> torch.Tensor:
    return torch.randn(2, T, d, generator=torch.Generator().manual_seed(seed),
                       dtype=torch.float64)


def test_lcon_aligned_beats_misaligned_and_l1() -> None:
    a = features()
    W = torch.eye(6, dtype=torch.float64)
    aligned, l1 = Lo.local_contrastive_loss(a, a, W, None, window=3)
    shifted, _ = Lo.local_contrastive_loss(a, a.roll(1, dims=1), W, None, window=3)
    assert float(aligned) < float(shifted)
    assert float(l1) == pytest.approx(6.0)
    # window 0: only the frame itself in the softmax → zero contrastive term
    zero, _ = Lo.local_contrastive_loss(a, features(seed=1), W, None, window=0)
    assert float(zero) == pytest.approx(0.0, abs=1e-12)
    # window None = the whole sequence = any k >= T - 1
    g1, _ = Lo.local_contrastive_loss(a, features(seed=1), W, None, window=None)
    g2, _ = Lo.local_contrastive_loss(a, features(seed=1), W, None, window=100)
    assert float(g1) == pytest.approx(float(g2))
    # bounded by log(2k + 1) at uniform similarities
    u, _ = Lo.local_contrastive_loss(torch.ones(1, 10, 6, dtype=torch.float64),
                                     torch.ones(1, 10, 6, dtype=torch.float64), W, None, 2)
    assert float(u) < float(torch.log(torch.tensor(5.0))) + 1e-9


def test_lcon_window_matches_explicit_sum() -> None:
    a, z = features(T=7, d=3, seed=2)[:1], features(T=7, d=3, seed=3)[:1]
    W = torch.randn(3, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    k, tau = 2, 0.1
    zs = z[0] @ W.t()
    cos = torch.nn.functional.cosine_similarity
    total = 0.0
    for t in range(7):
        nb = [i for i in range(7) if abs(i - t) <= k]
        am = torch.stack([cos(a[0, t], zs[i], dim=0) for i in nb]) / tau
        ma = torch.stack([cos(zs[t], a[0, i], dim=0) for i in nb]) / tau
        j = nb.index(t)
        total += 0.5 * float(-torch.log_softmax(am, 0)[j]) + 0.5 * float(
            -torch.log_softmax(ma, 0)[j])
    got, l1 = Lo.local_contrastive_loss(a, z, W, None, window=k, temperature=tau)
    assert float(got) == pytest.approx(total / 7, rel=1e-9)
    assert float(l1) == pytest.approx(float(W.abs().sum()))


def test_lcon_mask_ignores_padding_and_gradients() -> None:
    a, z = features(seed=5), features(seed=6)
    W = torch.eye(6, dtype=torch.float64).requires_grad_(True)
    mask = lengths_mask([16, 9], 16)
    a2, z2 = a.clone(), z.clone()
    a2[1, 9:], z2[1, 9:] = 5.0, -3.0
    with torch.no_grad():
        c1, _ = Lo.local_contrastive_loss(a, z, W, mask, window=4)
        c2, _ = Lo.local_contrastive_loss(a2, z2, W, mask, window=4)
    assert float(c1) == pytest.approx(float(c2), rel=1e-12)
    zz = z.clone().requires_grad_(True)
    c, l1 = Lo.local_contrastive_loss(a, zz, W, mask, window=4)
    (c + l1).backward()
    assert W.grad is not None and bool(W.grad.abs().sum() > 0)
    assert bool((zz.grad[1, 9:] == 0).all()) and bool(zz.grad[0].abs().sum() > 0)


# ─────────────────────────────── the combined criterion ───────────────────────────────


def _tiny_model() -> StyleSpeaker:
    """A StyleSpeaker small enough for a unit test (mel audio, d_s 3, V vertices)."""
    return StyleSpeaker(ModelConfig.from_dict({
        "audio": {"kind": "mel", "n_mels": 16, "width": 16, "layers": 1},
        "decoder": {"d_model": 16, "heads": 2, "layers": 1, "ffn": 32, "dropout": 0.0},
        "style": {"d_s": 3, "primitives": 2, "tcn_layers": 1, "tcn_width": 8, "tcn_kernel": 3},
        "mesh": {"num_vertices": V, "fps": 30.0, "motion_scale": 0.01}}))


def test_criterion_on_network_output() -> None:
    torch.manual_seed(0)
    model = _tiny_model()
    crit = Lo.StyleSpeakerCriterion(Lo.StyleSpeakerLoss(), 16, 16, num_speakers=5, d_s=3)
    assert crit.centres.shape == (5, 3)                   # d_s < K: projected one-hot codes
    target = motion(T=10).float()
    audio = 0.1 * torch.randn(2, 5334)
    out = model(audio, torch.zeros(V, 3), target, target_motion=target,
                frame_lengths=torch.tensor([10, 6]), audio_lengths=torch.tensor([5334, 3200]))
    total, terms = crit(out, target, torch.tensor([0, 4]), 0.01)
    # zero-initialised mesh decoder: prediction = template, L_rec = mean square of the target
    mask = lengths_mask([10, 6], 10)
    want = Lo.reconstruction_loss(torch.zeros_like(target), target, mask, 0.01)
    assert float(terms["rec"]) == pytest.approx(float(want), rel=1e-5)
    w = Lo.StyleSpeakerLoss()
    expect = (terms["rec"] + w.style * terms["style"] + terms["trend"]
              + w.lcon * terms["lcon"])
    assert float(total.detach()) == pytest.approx(float(expect), rel=1e-5)
    total.backward()
    assert crit.projection.grad is not None
    assert model.speaking_extractor.head[-1].weight.grad is not None   # S_g is trained by L_s
    with pytest.raises(ValueError):
        Lo.StyleSpeakerLoss(trend_orders=0).validate()


def test_lip_gap_loss_measures_the_opening_only() -> None:
    from stylespeaker.model.losses import lip_gap_loss

    g = torch.Generator().manual_seed(0)
    target = torch.randn(2, 5, 6, 3, generator=g)
    pairs = torch.tensor([[0, 1], [2, 3]])
    assert float(lip_gap_loss(target, target, pairs)) == 0.0
    moved = target + torch.tensor([0.3, -0.2, 0.1])        # the whole mouth moves: no change
    assert float(lip_gap_loss(moved, target, pairs)) < 1e-12
    opened = target.clone()
    opened[:, 2:4, 0, 1] += 0.5                             # the lips part on frames 2-3
    full = float(lip_gap_loss(opened, target, pairs))
    assert abs(full - 0.25 / 3 / 2 * 2 / 5) < 1e-6          # 4 of 10 frames, 1 of 2 pairs, y
    mask = torch.zeros(2, 5, dtype=torch.bool)
    mask[:, :2] = True                                      # padding is ignored
    assert float(lip_gap_loss(opened, target, pairs, mask)) == 0.0
    assert abs(float(lip_gap_loss(opened, target, pairs, motion_scale=0.5)) - 4 * full) < 1e-6


# ─────────────────────────────── between-speaker style contrast ───────────────────────────────


def test_style_contrast_is_scale_free_and_rewards_separation() -> None:
    g = torch.Generator().manual_seed(0)
    centres = torch.randn(6, 4, generator=g, dtype=torch.float64)
    ids = torch.tensor([0, 1, 2, 3, 4, 5, 0, 3])
    noise = torch.randn(8, 4, generator=g, dtype=torch.float64)
    tight = centres[ids] + 0.05 * noise
    loose = centres[ids] + 0.8 * noise
    lt = float(Lo.style_contrast_loss(tight, centres, ids, 0.1))
    ll = float(Lo.style_contrast_loss(loose, centres, ids, 0.1))
    assert 0.0 <= lt < 0.1 and ll > 10 * lt          # references at their centre: ~ no loss
    # inflating the whole style space (styles and centres) changes nothing
    assert float(Lo.style_contrast_loss(10 * loose, 10 * centres, ids, 0.1)) == pytest.approx(ll)
    # matches the definition: CE over −d² / (τ · mean squared centre distance)
    d2 = ((loose[:, None] - centres[None]) ** 2).sum(-1)
    pair = ((centres[:, None] - centres[None]) ** 2).sum(-1)
    scale = pair.sum() / (6 * 5)
    want = torch.nn.functional.cross_entropy(-d2 / (0.1 * scale), ids)
    assert ll == pytest.approx(float(want), rel=1e-9)
    assert float(Lo.style_contrast_loss(loose[:1], centres[:1], ids[:1] * 0, 0.1)) == 0.0


def test_style_contrast_pushes_away_from_the_nearest_other_centre() -> None:
    centres = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]])
    ids = torch.tensor([0])
    x = torch.tensor([[0.4, 0.0]], requires_grad=True)   # between speaker 0 and its neighbour 1
    c = centres.clone().requires_grad_(True)
    Lo.style_contrast_loss(x, c, ids, 0.1).backward()
    assert c.grad is None                                  # centres are constants (EMA only)
    assert float(x.grad[0, 0]) > 0                         # descent moves x away from centre 1
    assert abs(float(x.grad[0, 1])) < 1e-3 * float(x.grad[0, 0])   # the far centre: ~ no say


def test_criterion_adds_the_style_contrast_only_when_weighted() -> None:
    torch.manual_seed(0)
    model = _tiny_model()
    target = motion(T=10).float()
    out = model(0.1 * torch.randn(2, 5334), torch.zeros(V, 3), target, target_motion=target)
    ids = torch.tensor([0, 4])
    off = Lo.StyleSpeakerCriterion(Lo.StyleSpeakerLoss(), 16, 16, num_speakers=5, d_s=3)
    on = Lo.StyleSpeakerCriterion(Lo.StyleSpeakerLoss(style_contrast=0.5), 16, 16,
                                  num_speakers=5, d_s=3)
    on.projection.data.copy_(off.projection.data)
    t_off, terms_off = off(out, target, ids, 0.01)
    t_on, terms_on = on(out, target, ids, 0.01)
    assert float(terms_off["style_contrast"]) == 0.0
    want = Lo.style_contrast_loss(out.speaker_style, on.centres, ids, 0.1)
    assert float(terms_on["style_contrast"]) == pytest.approx(float(want.detach()), rel=1e-6)
    assert float((t_on - t_off).detach()) == pytest.approx(0.5 * float(want.detach()), rel=1e-5)
    with pytest.raises(ValueError):
        Lo.StyleSpeakerLoss(style_contrast=-1.0).validate()
    with pytest.raises(ValueError):
        Lo.StyleSpeakerLoss(style_contrast_temperature=0.0).validate()


# ─────────────────────────────── group alignment of the styles ───────────────────────────────


def test_style_align_is_the_groups_objective_on_the_moved_centres() -> None:
    g = torch.Generator().manual_seed(1)
    mu = torch.randn(7, 3, generator=g, dtype=torch.float64)
    mu[4:] += 2.0                                              # group 1 sits apart
    groups = torch.tensor([0, 0, 0, 0, 1, 1, 1])

    def objective(c: torch.Tensor) -> torch.Tensor:
        m = torch.stack([c[:4].mean(0), c[4:].mean(0)])
        d2 = sum(((c[i] - c[j]) ** 2).sum() for i in range(7) for j in range(7) if i != j)
        return (m - m.mean(0)).square().sum() / (d2 / 42)

    ids = torch.tensor([0, 0, 5])                  # speaker 0 twice, speaker 5 once
    s = (mu[ids] + 0.1 * torch.randn(3, 3, generator=g, dtype=torch.float64)
         ).requires_grad_(True)
    a = Lo.style_align_loss(s, mu, ids, groups)
    moved = mu.clone()
    moved[0] = s[:2].mean(0)
    moved[5] = s[2]
    assert float(a.detach()) == pytest.approx(float(objective(moved.detach())), rel=1e-9)
    a.backward()
    assert float(s.grad.abs().sum()) > 0
    # scale-free: the same for an inflated space, and no gradient along the scale direction
    big = Lo.style_align_loss(10 * s.detach(), 10 * mu, ids, groups)
    assert float(big) == pytest.approx(float(a.detach()), rel=1e-9)
    full = mu.clone().requires_grad_(True)                 # every speaker once, at its centre
    Lo.style_align_loss(full, mu, torch.arange(7), groups).backward()
    assert abs(float((full.grad * mu).sum())) < 1e-9 * float(full.grad.norm() * mu.norm())
    # a descent step moves the groups' means together
    after = mu - 0.2 * full.grad
    gap = float((mu[:4].mean(0) - mu[4:].mean(0)).norm())
    assert float((after[:4].mean(0) - after[4:].mean(0)).norm()) < gap
    one = Lo.style_align_loss(s, mu, ids, torch.zeros(7, dtype=torch.long))
    assert float(one.detach()) == 0.0


def test_criterion_style_align_needs_groups() -> None:
    torch.manual_seed(0)
    model = _tiny_model()
    target = motion(T=10).float()
    out = model(0.1 * torch.randn(2, 5334), torch.zeros(V, 3), target, target_motion=target)
    crit = Lo.StyleSpeakerCriterion(Lo.StyleSpeakerLoss(style_align=0.1), 16, 16,
                                    num_speakers=4, d_s=3)
    with pytest.raises(ValueError, match="groups"):
        crit(out, target, torch.tensor([0, 3]), 0.01)
    crit.speaker_groups = torch.tensor([0, 0, 1, 1])
    total, terms = crit(out, target, torch.tensor([0, 3]), 0.01)
    want = Lo.style_align_loss(out.speaker_style, crit.centres, torch.tensor([0, 3]),
                               crit.speaker_groups)
    assert float(terms["style_align"]) == pytest.approx(float(want.detach()), rel=1e-6)
    assert float(want.detach()) > 0         # one-hot initial centres: group means differ
