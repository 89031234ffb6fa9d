"""Issue 5 item 10: 10 minutes of speech animate in bounded memory, with no seam.

One ``animate`` call on 600 s of speech (the real recordings of ``../shared/data/real/speech``
looped, or a synthetic signal where they are absent), with the shipped default checkpoint when
the package has one, else the tiny fixture checkpoint (``tiny_run``). Checked:

(a) T = ceil(600 s · fps) frames;
(b) every ``model.generate`` call covers ≤ one window (20 s) of frames and audio, and there is
    one call per window: the decoder's work and memory are bounded by construction;
(c) the velocity jump J_t = mean over vertices of ‖v_t − v_{t−1}‖ (v_t = x_t − x_{t−1}) in the
    seam regions (each cross-fade overlap ± 2 frames) stays within the 99th percentile of J
    over frames inside windows, away from the seams (≥ one overlap length from any overlap).

Two details of (c), both measured while writing this test (tiny checkpoint and a 3-epoch
default-size one):

- The decoder's periodic positional encoding wraps every ``decoder.period`` frames (30 = 1 s),
  and the motion has a kink there (J at t ≡ 0, 1 mod 30 is 3–4× the median), a property of the
  model, not of the windowing. Every overlap edge falls on such a frame (20 s and 18 s are
  whole periods), so each seam frame is compared with the 99th percentile of the interior
  frames of the *same phase* t mod period.
- A seamless signal still has 1 % of its frames above its own 99th percentile, so "every seam
  frame ≤ p99" would fail on ~20 of the ~2000 seam frames without any seam. The test asks
  instead that at most 3 % of the seam frames exceed it (a hard cut puts 2–5 frames per seam
  above it: ≥ 25 % of the frames around the cuts), and that no frame within ± 2 frames of an
  overlap edge exceeds it by more than 2×.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import extract_style, load_model
from stylespeaker.model.checkpoint import shipped_checkpoint_dir
from stylespeaker.model.inference import windows
from stylespeaker.reconstruction.audio import Audio, load_audio
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

SECONDS = 600.0
SPEECH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "speech"

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture(scope="module")
def model_and_style(request, small_corpus, device):
    """(InferenceModel, StyleFile): the shipped checkpoint if any, else the tiny fixture one;
    style from speaker U01's first corpus sentence."""
    from stylespeaker.model.corpus.layout import read_templates

    shipped = shipped_checkpoint_dir()
    if (shipped / "model.safetensors").is_file():
        ckpt = shipped
    else:
        ckpt = request.getfixturevalue("tiny_run") / "best"
    lm = load_model(ckpt, device)
    templates = read_templates(small_corpus / "templates.pkl")
    ref = MeshSequence.from_faceformer_npy(
        small_corpus / "vertices_npy" / "U01_sentence01.npy",
        template=np.asarray(templates["U01"]), faces=np.load(small_corpus / "faces.npy"),
        fps=30.0)
    return lm, extract_style([ref], lm, name="u01")


def long_speech(seconds: float, sr: int) -> Audio:
    """Real recordings looped to ``seconds``; a syllable-rate modulated tone with pauses when
    ``../shared/data/real/speech`` is absent."""
    wavs = sorted(SPEECH.glob("*.wav")) if SPEECH.is_dir() else []
    n = int(round(seconds * sr))
    if wavs:
        x = np.concatenate([load_audio(w, sr).samples for w in wavs])
        return Audio(samples=np.resize(x, n).astype(np.float32), sample_rate=sr,
                     source="real speech looped")
    t = np.arange(n) / sr
    env = np.clip(np.sin(2 * np.pi * 4 * t), 0, None) * (np.sin(2 * np.pi * 0.23 * t) > -0.5)
    x = 0.3 * env * np.sin(2 * np.pi * (140 + 40 * np.sin(2 * np.pi * 0.7 * t)) * t)
    return Audio(samples=x.astype(np.float32), sample_rate=sr, source="synthetic")


def velocity_jumps(motion: np.ndarray) -> np.ndarray:
    """(T,) J_t = mean over vertices of ‖v_t − v_{t−1}‖, v_t = x_t − x_{t−1}; J_0 = J_1 = nan."""
    m = motion.astype(np.float64)
    J = np.full(len(m), np.nan)
    J[2:] = np.linalg.norm(m[2:] - 2 * m[1:-1] + m[:-2], axis=2).mean(1)
    return J


def test_ten_minutes_bounded_and_seamless(model_and_style, monkeypatch):
    lm, style = model_and_style
    cfg = lm.checkpoint.config
    sr, fps, period = cfg.audio.sample_rate, float(cfg.mesh.fps), cfg.decoder.period
    audio = long_speech(SECONDS, sr)

    calls: list[tuple[int, int]] = []
    generate = lm.network.generate

    def spy(audio_t, *args, **kwargs):
        calls.append((int(kwargs["num_frames"]), int(audio_t.shape[1])))
        return generate(audio_t, *args, **kwargs)

    monkeypatch.setattr(lm.network, "generate", spy)
    seq = animate(audio, [style], lm, on_warning=lambda _m: None)
    monkeypatch.undo()

    # (a) every frame whose time falls inside the audio
    T = seq.num_frames
    assert T == math.ceil(SECONDS * fps - 1e-9)
    assert np.isfinite(seq.vertices).all()

    # (b) one generate call per window, none longer than a window
    W = int(round(lm.settings.window_s * fps))
    ov = int(round(lm.settings.overlap_s * fps))
    spans = windows(T, W, ov)
    assert len(spans) > 20
    assert [c[0] for c in calls] == [b - a for a, b in spans]
    assert max(c[0] for c in calls) <= W
    assert max(c[1] for c in calls) <= math.ceil(W / fps * sr) + 1

    # (c) no seam
    J = velocity_jumps(seq.motion)
    t = np.arange(T)
    seam = np.zeros(T, bool)
    near_edge = np.zeros(T, bool)
    interior = np.ones(T, bool)
    for (_, end), (start, _) in zip(spans, spans[1:], strict=False):  # overlap [start, end)
        seam[max(start - 2, 0): end + 2] = True
        for e in (start, end):
            near_edge[max(e - 2, 0): e + 3] = True
        interior[max(start - ov, 0): end + ov] = False
    interior[:2 + ov] = False        # the first window's start: no history, not a seam
    interior[T - ov:] = False
    valid = ~np.isnan(J)
    q99 = np.array([np.percentile(J[interior & valid & (t % period == p)], 99)
                    for p in range(period)])
    ratio = J / q99[t % period]
    seam_ratio, edge_ratio = ratio[seam & valid], ratio[near_edge & valid]
    frac = float((seam_ratio > 1).mean())
    assert frac <= 0.03, (f"{100 * frac:.1f} % of {seam_ratio.size} seam frames jump more than "
                          "the interior's 99th percentile (same phase)")
    assert edge_ratio.max() <= 2.0, (f"jump at an overlap edge = {edge_ratio.max():.2f} × the "
                                     "interior's 99th percentile")
