"""model.corpus.grid_corpus: bilabial closure compensation and ``corpus grid``."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stylespeaker.cli.main import app
from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus import grid
from stylespeaker.model.corpus import grid_corpus as GC
from stylespeaker.model.corpus.tts import PhoneSegment
from stylespeaker.reconstruction.face_model import load_face_model

GRID_S1 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid_s1"
FPS = 30.0

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "lipsync_check.py"
_spec = importlib.util.spec_from_file_location("lipsync_check", _PATH)
assert _spec is not None and _spec.loader is not None
lc = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = lc  # dataclasses look their module up while being created
_spec.loader.exec_module(lc)

try:
    import mediapipe  # noqa: F401
    HAS_MP = True
except ImportError:
    HAS_MP = False


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


def _ph(sym: str, start: float, end: float) -> PhoneSegment:
    return PhoneSegment(symbol=sym, start_s=start, end_s=end, stressed=False, word_index=0)


def _jaw_clip(fm, n: int = 60) -> np.ndarray:
    """(n, V, 3): the template with jawOpen so that o ≈ 3 mm at frame 28, wider elsewhere."""
    t = fm.arrays.template
    jaw = fm.arrays.shapes[fm.shape_index("jawOpen")]
    per_unit = GC.opening_mm((t + jaw)[None], t)[0]             # mm of o per unit jawOpen
    o = 3.0 + 6.0 * np.sin(np.pi * (np.arange(n) - 28) / 30.0) ** 2
    return (t[None] + (o / per_unit)[:, None, None] * jaw[None]).astype(np.float32)


def test_closure_field_closes_one_mm(fm):
    t = fm.arrays.template
    field = GC.closure_field(fm)
    assert field.shape == t.shape and field.dtype == np.float32
    assert GC.opening_mm((t + field)[None], t)[0] == pytest.approx(-1.0, abs=1e-3)
    assert GC.opening_mm((t + 2.5 * field)[None], t)[0] == pytest.approx(-2.5, abs=1e-3)


def test_padded_frames_match_the_benchmark():
    for start, end in ((0.9, 1.0), (0.0, 0.05), (2.95, 3.1), (1.234, 1.236)):
        np.testing.assert_array_equal(GC.padded_frames(start, end, FPS, 90),
                                      lc.phone_frames(start, end, FPS, 90, pad=True))


def test_compensation_closes_the_bilabial(fm):
    v = _jaw_clip(fm)
    t = fm.arrays.template
    phones = [_ph("AH", 0.6, 0.9), _ph("B", 0.9, 1.0), _ph("IH1", 1.0, 1.2)]
    before = lc.closure_scores(GC.opening_mm(v, t), phones, FPS)
    assert before["bilabial_min_mm"][0] == pytest.approx(3.0, abs=0.05)
    assert before["closure_abs"] == 0.0
    out, info = GC.compensate_closures(v, t, phones, FPS)
    after = lc.closure_scores(GC.opening_mm(out, t), phones, FPS)
    assert after["closure_abs"] == 1.0 and after["bilabial_min_mm"][0] <= lc.CLOSED_MM
    target = GC.ClosureCompensation().target_mm                  # the face model's lip press
    assert info["bilabials"] == 1
    assert info["max_closure_mm"] == pytest.approx(3.0 - target, abs=0.05)
    assert info["min_after_mm"][0] == pytest.approx(target, abs=1e-3)
    # held frames 26..31 (phone ± 1 frame); the 60 ms ramp reaches one frame further
    changed = np.flatnonzero(np.any(out != v, axis=(1, 2)))
    assert changed.tolist() == list(range(25, 33)) and info["frames_touched"] == 8
    far = np.r_[0:24, 34:60]
    assert out[far].tobytes() == v[far].tobytes()               # bitwise unchanged
    # the held span is lowered by the same amount: the motion's shape is kept there
    d = GC.opening_mm(v, t) - GC.opening_mm(out, t)
    np.testing.assert_allclose(d[26:32], d[28], atol=1e-3)
    assert 0 < d[25] < d[28] and 0 < d[32] < d[28]


def test_compensation_leaves_other_clips_alone(fm):
    v = _jaw_clip(fm)
    t = fm.arrays.template
    out, info = GC.compensate_closures(v, t, [_ph("AH", 0.6, 0.9), _ph("S", 0.9, 1.0)], FPS)
    assert out.tobytes() == v.tobytes() and info["bilabials"] == 0
    already = v.copy()
    already[:] = t                                               # lips at rest: o = 0
    at_rest = GC.ClosureCompensation(target_mm=0.0)              # already at the target
    out, info = GC.compensate_closures(already, t, [_ph("M", 0.9, 1.0)], FPS, at_rest)
    assert out.tobytes() == already.tobytes() and info["frames_touched"] == 0
    off = GC.ClosureCompensation(enabled=False)
    out, info = GC.compensate_closures(v, t, [_ph("P", 0.9, 1.0)], FPS, off)
    assert out.tobytes() == v.tobytes() and info["min_after_mm"] == info["min_before_mm"]


def test_grid_splits():
    ids = [f"c{i:03d}" for i in range(450)]
    s = GC.grid_splits(ids[::-1])
    held = set(grid.validation_ids(ids))
    assert {i for i, sp in s.items() if sp == "test-a"} == held
    assert sum(sp == "val" for sp in s.values()) == 40
    assert sum(sp == "train" for sp in s.values()) == 360 and s["c001"] == "val"


def test_bad_grid_folders(tmp_path):
    d = tmp_path / "g"
    with pytest.raises(InputError, match="GRID folder not found"):
        GC.corpus_from_grid(d, tmp_path / "o")
    (d / "align").mkdir(parents=True)
    with pytest.raises(InputError, match="video/"):
        GC.corpus_from_grid(d, tmp_path / "o")
    (d / "video").mkdir()
    (d / "align" / "bbaf2n.align").write_text("0 11500 sil\n11500 17500 bin\n")
    with pytest.raises(InputError, match="no video/bbaf2n"):
        GC.corpus_from_grid(d, tmp_path / "o")
    (d / "video" / "bbaf2n.mpg").write_bytes(b"")
    (d / "align" / "bbaf2n.align").write_text("0 11500 sil\n11500 bin\n")
    with pytest.raises(InputError, match="line 2"):
        GC.corpus_from_grid(d, tmp_path / "o")
    (d / "align" / "bbaf2n.align").write_text("0 11500 hello\n")
    with pytest.raises(InputError, match="'hello' is not a GRID word"):
        GC.corpus_from_grid(d, tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_cli_missing_align_dir(tmp_path):
    (tmp_path / "g" / "video").mkdir(parents=True)
    r = CliRunner().invoke(app, ["corpus", "grid", str(tmp_path / "g"), str(tmp_path / "o")])
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {tmp_path / 'g' / 'align'}: ")
    assert "Traceback" not in r.output and not (tmp_path / "o").exists()


@pytest.mark.real
@pytest.mark.skipif(not HAS_MP, reason="mediapipe missing")
def test_corpus_from_grid_end_to_end(tmp_path, device):
    from stylespeaker.model.datasets import open_dataset
    from stylespeaker.reconstruction.reconstruct import reconstruct_video

    aligns = sorted((GRID_S1 / "align").glob("*.align"))
    if not aligns:
        pytest.skip("../shared/data/grid_s1 is not available")
    ids = [a.stem for a in aligns[:3]]      # ids[0] is held out by the benchmark's split
    assert grid.validation_ids([a.stem for a in aligns])[0] == ids[0]
    g = tmp_path / "grid_s1"
    for sub, ext in (("align", "align"), ("video", "mpg")):
        (g / sub).mkdir(parents=True)
        for i in ids:
            (g / sub / f"{i}.{ext}").symlink_to(GRID_S1 / sub / f"{i}.{ext}")
    seq, _ = reconstruct_video(g / "video" / f"{ids[1]}.mpg", fps=FPS, device=device)
    (tmp_path / "cache").mkdir()
    seq.save(tmp_path / "cache" / f"{ids[1]}.npz")
    (tmp_path / "bad").mkdir()
    seq.resample(25.0).save(tmp_path / "bad" / f"{ids[1]}.npz")

    with pytest.raises(InputError, match=f"{ids[1]}.npz: reconstruction at 25 fps"):
        GC.corpus_from_grid(g, tmp_path / "x", reconstructions=tmp_path / "bad", device=device)
    assert not (tmp_path / "x").exists()
    root = GC.corpus_from_grid(g, tmp_path / "corpus", reconstructions=tmp_path / "cache",
                               device=device)
    ix = open_dataset(root)
    assert {s.id: s.split for s in ix} == {
        f"grid_s1_{ids[0]}": "test-a", f"grid_s1_{ids[1]}": "val", f"grid_s1_{ids[2]}": "train"}
    assert ix.train_subjects == ["grid_s1"] and ix.kind == "from-videos"
    meta = json.loads((root / "metadata.json").read_text())
    assert meta["splits"]["test-a"] == [f"grid_s1_{ids[0]}"]
    utt = meta["utterances"]
    assert utt[f"grid_s1_{ids[1]}"]["reconstruction"].endswith(f"{ids[1]}.npz")
    assert utt[f"grid_s1_{ids[0]}"]["reconstruction"] == "front end"
    summary = meta["compensation"]["train_summary"]
    assert summary["clips"] == 1 and summary["closed_after"] == 1.0
    assert meta["compensation"]["parameters"]["target_mm"] == -0.7
    s = ix.load(next(q for q in ix if q.split == "train"))
    assert s.vertices.shape[1:] == (468, 3)
    assert len(s.audio) == round(s.info.frames / FPS * 16000)
    # the written vertices close at every aligned bilabial (the benchmark's definition)
    tpl = ix.templates["grid_s1"]
    phones = grid.word_phones(grid.read_align(g / "align" / f"{ids[2]}.align"))
    o = GC.opening_mm(s.vertices.reshape(len(s.vertices), -1, 3), tpl)
    assert lc.closure_scores(o, phones, FPS)["closure_abs"] == 1.0
