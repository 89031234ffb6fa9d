"""Front-end views of a corpus (``model.corpus.views``) and training with them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus.views import (
    VIEWS_DIR,
    VIEWS_META,
    build_reference_views,
    load_view,
    load_view_index,
)
from stylespeaker.model.datasets import open_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def viewed(small_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the small corpus with one view per training speaker."""
    root = tmp_path_factory.mktemp("views") / "corpus"
    shutil.copytree(small_corpus, root)
    build_reference_views(root, per_speaker=1, workers=1)
    return root


@pytest.mark.slow
def test_views_are_front_end_reconstructions(viewed: Path) -> None:
    index = open_dataset(viewed)
    views = load_view_index(viewed / VIEWS_DIR)
    train = index.split("train")
    speakers = sorted({s.subject for s in train})
    # the first sentence (by id) of every training speaker, nothing else
    first = {sp: min(s.id for s in train if s.subject == sp) for sp in speakers}
    assert sorted(views) == sorted(first.values())
    meta = json.loads((viewed / VIEWS_DIR / VIEWS_META).read_text())
    for sid, path in views.items():
        v = load_view(path, index.num_vertices)
        clean = index.load(sid).motion
        assert meta["frames"][sid] == v.shape[0]
        assert abs(v.shape[0] - clean.shape[0]) <= 2  # the same sentence at the corpus fps
        # a reconstruction of that motion: same size, not a copy of it
        rms_v, rms_c = np.sqrt((v ** 2).mean()), np.sqrt((clean ** 2).mean())
        assert 0.3 < rms_v / rms_c < 3.0
        n = min(len(v), len(clean))
        assert not np.allclose(v[:n], clean[:n], atol=1e-4)
        # the inner-lip gap follows the clean one (the front end sees the mouth move)
        gap_v, gap_c = v[:n, 13, 1] - v[:n, 14, 1], clean[:n, 13, 1] - clean[:n, 14, 1]
        assert np.corrcoef(gap_v, gap_c)[0, 1] > 0.6


@pytest.mark.slow
def test_views_refuse_existing_and_bad_files(viewed: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="exists"):
        build_reference_views(viewed, per_speaker=1)
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((5, 7, 3), np.float32))
    with pytest.raises(InputError, match=r"\(T, 468, 3\)"):
        load_view(bad, 468)
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(InputError, match="not a readable"):
        load_view(tmp_path / "junk.npy", 468)
    with pytest.raises(InputError, match="not found"):
        load_view_index(tmp_path)
    (tmp_path / VIEWS_META).write_text(json.dumps({"format": "x"}))
    with pytest.raises(InputError, match="not a stylespeaker-reference-views"):
        load_view_index(tmp_path)


def _fake_views(corpus: Path, folder: Path) -> dict[str, np.ndarray]:
    """Views that are recognisable: every train sequence's motion × 0 + a constant."""
    index = open_dataset(corpus)
    folder.mkdir(parents=True)
    frames, arrays = {}, {}
    for k, s in enumerate(index.split("train")):
        a = np.full((10, index.num_vertices, 3), 0.001 * (k + 1), np.float32)
        np.save(folder / f"{s.id}.npy", a)
        frames[s.id], arrays[s.id] = 10, a
    (folder / VIEWS_META).write_text(json.dumps(
        {"format": "stylespeaker-reference-views", "version": 1, "frames": frames}))
    return arrays


def test_loader_draws_views_of_the_same_speaker(small_corpus: Path, tmp_path: Path) -> None:
    from stylespeaker.model.train import _Loader, _rng

    arrays = _fake_views(small_corpus, tmp_path / "v")
    index = open_dataset(small_corpus)
    loader = _Loader(index, float(index.fps), index.sample_rate)
    s = index.split("train")[0]
    assert loader.view_for(s, _rng(0, 0, 0)) is None  # no views: nothing drawn
    loader.set_views(load_view_index(tmp_path / "v"), 1.0)
    for j in range(5):
        rng = _rng(0, 0, j)
        ref = loader.view_for(s, rng)
        assert ref is not None and ref.subject == s.subject and ref.id != s.id
        item = loader.item(s, ref, 24, None, rng, view=True)
        np.testing.assert_array_equal(item.reference, arrays[ref.id])
    loader.set_views(load_view_index(tmp_path / "v"), 0.0)
    assert loader.view_for(s, _rng(0, 0, 0)) is None


def test_training_with_views(small_corpus: Path, tmp_path: Path, device) -> None:
    from conftest import TINY_TRAIN

    from stylespeaker.model.train import TrainConfig, train

    _fake_views(small_corpus, tmp_path / "v")
    cfg = TrainConfig.from_dict({**TINY_TRAIN, "reference_views": str(tmp_path / "v"),
                                 "reference_view_prob": 0.5})
    best = train(small_corpus, tmp_path / "run", cfg, device=device)
    assert (best / "model.safetensors").is_file()
    start = json.loads((tmp_path / "run" / "train_log.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start" and start["reference_views"] > 0
    with pytest.raises(InputError, match="reference_view_prob"):
        TrainConfig.from_dict({"reference_view_prob": 1.5})
    with pytest.raises(InputError, match="not found"):
        train(small_corpus, tmp_path / "run2",
              TrainConfig.from_dict({**TINY_TRAIN, "reference_views": "nowhere"}),
              device=device)
