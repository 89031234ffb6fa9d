"""model.inference: one inference path — evaluate and animate give the same motion for the same
checkpoint, audio and style, with the checkpoint's α and windows."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import extract_style
from stylespeaker.common.errors import InputError
from stylespeaker.model.datasets import open_dataset
from stylespeaker.model.evaluate import default_regions, evaluate, evaluation_plan
from stylespeaker.model.inference import (
    InferenceModel,
    InferenceSettings,
    crossfade_weights,
    windows,
)
from stylespeaker.model.metrics import sequence_metrics
from stylespeaker.reconstruction.audio import Audio
from stylespeaker.reconstruction.mesh_sequence import MeshSequence

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _with_alpha(ckpt: Path, alpha: float, out: Path) -> Path:
    """A copy of a checkpoint whose config says it was trained with another α."""
    shutil.copytree(ckpt, out)
    cfg = json.loads((out / "config.json").read_text())
    cfg["model"]["style"]["alpha"] = alpha
    (out / "config.json").write_text(json.dumps(cfg))
    return out


def _animate_like_evaluate(im: InferenceModel, index, split: str) -> dict[str, dict]:
    """Score ``animate``'s output with the evaluation protocol's pairs, by hand: the style
    from the reference sentence's motion, the sentence's audio animated in it."""
    regions = default_regions(index)
    rate = im.sample_rate
    rows = {}
    for info, ref in evaluation_plan(index, split):
        r, s = index.load(ref, rate), index.load(info, rate)
        ref_seq = MeshSequence(vertices=r.vertices, faces=np.zeros((0, 3), np.int32),
                               fps=index.fps, template=r.template, units=info.units)
        style = extract_style([ref_seq], im, name=ref.subject)
        seq = animate(Audio(samples=s.audio, sample_rate=s.sample_rate, source=info.id),
                      [style], im)
        assert seq.num_frames == s.vertices.shape[0]    # ceil(duration · fps) = GT frames
        m = sequence_metrics(s.motion, seq.vertices - seq.template, lip=regions["lips"],
                             upper_face=regions["upper_face"], units=info.units)
        rows[info.id] = m.to_dict() | {"alpha": seq.meta["alpha"]}
    return rows


@pytest.mark.parametrize("split,windowed", [("test-a", False), ("test-b", False),
                                            ("test-b", True)])
def test_evaluate_equals_animate(small_corpus, tiny_run, split, windowed, device):
    """Also with windows shorter than the sentences and the references, so that the windowed
    paths (audio cross-fades, reference windows) are the ones both callers must share."""
    index = open_dataset(small_corpus)
    im = InferenceModel.load(tiny_run / "best", device)
    if windowed:
        whole = evaluate(im, index, split)
        im = im.with_settings(window_s=1.0, overlap_s=0.3, reference_frames=20)
        longest = max(index.load(i).vertices.shape[0] for i in index.split(split))
        assert longest > 2 * 30 * im.settings.window_s       # several windows per sentence
    result = evaluate(im, index, split)
    if windowed:   # the windows really changed the motion
        assert result["metrics"]["lve_mm"] != whole["metrics"]["lve_mm"]
    by_hand = _animate_like_evaluate(im, index, split)
    assert [r["id"] for r in result["per_sequence"]] == list(by_hand)
    for row in result["per_sequence"]:
        want = by_hand[row["id"]]
        assert want["alpha"] == im.settings.alpha
        for k in ("lve_mm", "fve_mm", "fdtw_mm", "ffe", "fdd"):
            assert row[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), (row["id"], k)


def test_alpha_comes_from_the_checkpoint(small_corpus, tiny_run, tmp_path, device):
    """A checkpoint trained with another α is evaluated and animated with that α."""
    index = open_dataset(small_corpus)
    base = InferenceModel.load(tiny_run / "best", device)
    other = InferenceModel.load(_with_alpha(tiny_run / "best", 5.0, tmp_path / "a5"), device)
    assert base.settings.alpha == pytest.approx(0.1) and other.settings.alpha == 5.0
    r_other = evaluate(other, index, "test-b")
    by_hand = _animate_like_evaluate(other, index, "test-b")
    for row in r_other["per_sequence"]:
        assert by_hand[row["id"]]["alpha"] == 5.0
        assert row["lve_mm"] == pytest.approx(by_hand[row["id"]]["lve_mm"], rel=1e-9)
    # α really changes the motion (a little, for this one-epoch model), so the test above
    # would see a hard-coded 0.1
    r_base = evaluate(base, index, "test-b")
    assert r_base["metrics"]["lve_mm"] != r_other["metrics"]["lve_mm"]
    # an explicit α overrides the checkpoint's, the same way everywhere
    assert evaluate(other, index, "test-b", alpha=0.1)["metrics"] == r_base["metrics"]


def test_settings_defaults_and_overrides(tiny_run, device):
    im = InferenceModel.load(tiny_run / "best", device)
    cfg = im.config
    assert im.settings == InferenceSettings(alpha=cfg.style.alpha,
                                            window_s=cfg.inference.window_s,
                                            overlap_s=cfg.inference.overlap_s,
                                            reference_frames=cfg.inference.reference_frames)
    im2 = im.with_settings(alpha=0.25, window_s=4.0)
    assert im2.network is im.network                       # shared, not copied
    assert (im2.settings.alpha, im2.settings.window_s) == (0.25, 4.0)
    assert im2.settings.overlap_s == im.settings.overlap_s
    assert im.with_settings(alpha=None) is im
    assert InferenceModel.load(im, alpha=0.3).settings.alpha == 0.3
    with pytest.raises(InputError, match="--alpha"):
        im.with_settings(alpha=float("nan"))
    with pytest.raises(InputError, match="window"):
        im.with_settings(window_s=1.0, overlap_s=1.0)
    with pytest.raises(InputError, match="--device"):
        InferenceModel.load(tiny_run / "best", "tpu")


def test_windows_and_crossfade_sum_to_one():
    assert windows(10, 20, 4) == [(0, 10)]
    spans = windows(100, 30, 6)
    assert spans[0] == (0, 30) and spans[-1][1] == 100
    assert all(b[0] == a[1] - 6 for a, b in zip(spans, spans[1:], strict=False))
    total = np.zeros(100)
    for a, b in spans:
        w = crossfade_weights(a, b, 100, 6)
        assert w.shape == (b - a,) and (w > 0).all() and (w <= 1).all()
        total[a:b] += w
    np.testing.assert_allclose(total, 1.0, atol=1e-12)


def test_long_audio_is_generated_in_windows(small_corpus, tiny_run, device):
    """Audio longer than ``window_s`` runs window by window (reported as progress), and the
    result differs from one pass (the seam behaviour itself: tests/test_long_audio.py)."""
    index = open_dataset(small_corpus)
    im = InferenceModel.load(tiny_run / "best", device)
    info = index.split("test-b")[0]
    s = index.load(info, im.sample_rate)
    style = im.speaker_style(s.motion)
    T = s.vertices.shape[0]
    one = im.generate_motion(s.audio, style, num_frames=T)
    win_s = (T // 2) / im.fps
    cut = im.with_settings(window_s=win_s, overlap_s=0.2)
    two = cut.generate_motion(s.audio, style, num_frames=T)
    assert two.shape == one.shape and np.isfinite(two).all()
    assert not np.array_equal(one, two)           # the windows really ran separately
    progress: list[tuple[str, int, int]] = []
    cut.generate_motion(s.audio, style, num_frames=T, progress=lambda *a: progress.append(a))
    n = len(windows(T, max(int(round(win_s * im.fps)), 2), int(round(0.2 * im.fps))))
    assert n >= 2 and progress == [("windows", k + 1, n) for k in range(n)]
