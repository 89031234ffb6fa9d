"""model.corpus.pseudo_speakers: style transformations of one real speaker's motion."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stylespeaker.cli.main import app
from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus import layout as L
from stylespeaker.model.corpus import pseudo_speakers as P
from stylespeaker.model.datasets import open_dataset
from stylespeaker.reconstruction.face_model import load_face_model

FPS = 30.0


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


@pytest.fixture(scope="module")
def masks(fm):
    return P.region_masks(fm)


def _clip(fm, n: int, phase: float) -> np.ndarray:
    """(n, V, 3) motion: jaw opening and a brow raise, different timing per clip."""
    t = np.arange(n) / FPS
    jaw = fm.arrays.shapes[fm.shape_index("jawOpen")]
    brow = fm.arrays.shapes[fm.shape_index("browInnerUp")]
    a = 0.5 * (1 - np.cos(2 * np.pi * 3 * t + phase))
    b = 0.3 * (1 - np.cos(2 * np.pi * 0.7 * t + phase))
    return a[:, None, None] * jaw[None] + b[:, None, None] * brow[None]


def _source(root: Path, fm, subjects=("spk",), fingerprint: str | None = None) -> Path:
    """A hand-made corpus of ours: per subject 4 train, 2 val, 1 test-a sentences."""
    for d in (L.WAV_DIR, L.VERTICES_DIR, L.PHONEMES_DIR):
        (root / d).mkdir(parents=True)
    tpl = fm.arrays.template.astype(np.float32)
    utts, splits = {}, {"train": [], "val": [], "test-a": []}
    rng = np.random.default_rng(0)
    for subj in subjects:
        for k, split in enumerate(["train"] * 4 + ["val"] * 2 + ["test-a"]):
            sid = L.sequence_id(subj, f"s{k}")
            n = 40 + 5 * k
            L.write_vertices(root / L.VERTICES_DIR / f"{sid}.npy", tpl + _clip(fm, n, k))
            L.write_wav(root / L.WAV_DIR / f"{sid}.wav",
                        0.1 * rng.standard_normal(int(n / FPS * 16000)).astype(np.float32))
            L.write_json(root / L.PHONEMES_DIR / f"{sid}.json", {"phones": []})
            utts[sid] = {"subject": subj, "sentence": f"s{k}", "split": split, "frames": n}
            splits[split].append(sid)
    L.write_templates(root / L.TEMPLATES, {s: tpl for s in subjects})
    L.write_faces(root, fm.faces, fm.arrays.template)
    L.write_json(root / L.METADATA, {
        "format": L.FORMAT, "version": L.FORMAT_VERSION, "kind": "from-videos", "fps": FPS,
        "units": "m", "sample_rate": 16000,
        "face_model": {"id": fm.model_id, "num_vertices": fm.num_vertices,
                       "fingerprint": fingerprint or fm.arrays.fingerprint()},
        "subjects": {"train": list(subjects), "unseen": []},
        "splits": splits, "utterances": utts})
    return root


def test_smooth_mask_is_one_inside_and_falls_off(fm, masks):
    lower, upper = masks
    lips = fm.regions["lips"]
    assert np.all(lower[lips] == 1.0) and np.all((lower >= 0) & (lower <= 1))
    assert lower[fm.regions["forehead"]].max() == 0.0          # far from the mouth
    ring = (lower > 0) & (lower < 1)
    assert ring.sum() > 0                                       # a soft edge, no seam
    assert upper[fm.regions["eyebrows"]].min() == 1.0 and upper[lips].max() == 0.0


def test_scale_field_factors(fm, masks):
    lower, upper = masks
    tpl = fm.arrays.template
    S = P.scale_field(P.PseudoStyle(lower=2.0, upper=0.5, width=1.0, asymmetry=0.0,
                                    smoothing=0.0), tpl, lower, upper)
    lips, brows = fm.regions["lips"], fm.regions["eyebrows"]
    np.testing.assert_allclose(S[lips], 2.0)
    np.testing.assert_allclose(S[brows], 0.5)
    W = P.scale_field(P.PseudoStyle(1.0, 1.0, 1.5, 0.0, 0.0), tpl, lower, upper)
    np.testing.assert_allclose(W[lips, 0], 1.5)                # width: x only
    np.testing.assert_allclose(W[lips, 1:], 1.0)
    A = P.scale_field(P.PseudoStyle(1.0, 1.0, 1.0, 0.2, 0.0), tpl, lower, upper)
    x = tpl[lips, 0] - np.median(tpl[:, 0])
    left, right = lips[x > 0.01], lips[x < -0.01]
    assert A[left, 1].mean() > 1.1 and A[right, 1].mean() < 0.9   # one side more, one less


def test_gaussian_smooth():
    m = np.zeros((31, 2, 3))
    m[15] = 1.0
    s = P.gaussian_smooth(m, 1.5)
    assert s.sum() == pytest.approx(m.sum())                   # area kept
    assert s[15, 0, 0] < 0.5 and s[14, 0, 0] > 0.0             # peak spread
    np.testing.assert_array_equal(P.gaussian_smooth(m, 0.0), m)
    c = np.ones((10, 1, 3))
    np.testing.assert_allclose(P.gaussian_smooth(c, 1.0), c)   # constants unchanged


def test_corpus_end_to_end(tmp_path, fm, masks):
    src = _source(tmp_path / "src", fm)
    out = P.corpus_pseudo_speakers(src, tmp_path / "pseudo", speakers=3, train_per_speaker=2,
                                   val_per_speaker=1, seed=7)
    ix = open_dataset(out)
    assert ix.train_subjects == ["spk_p00", "spk_p01", "spk_p02"]
    meta = json.loads((out / L.METADATA).read_text())
    assert meta["kind"] == "pseudo-speakers" and not meta["splits"]["test-a"]
    assert len(meta["splits"]["train"]) == 6 and len(meta["splits"]["val"]) == 3
    source = json.loads((src / L.METADATA).read_text())["utterances"]
    tpl = L.read_templates(src / L.TEMPLATES)["spk"].astype(np.float64)
    for sid, u in meta["utterances"].items():
        assert source[u["source_utterance"]]["split"] == u["split"]   # test-a never used
        a, _ = L.read_wav(out / L.WAV_DIR / f"{sid}.wav")
        b, _ = L.read_wav(src / L.WAV_DIR / f"{u['source_utterance']}.wav")
        np.testing.assert_array_equal(a, b)                    # same speech
        st = P.PseudoStyle(**meta["speakers"][u["subject"]]["style"])
        v = L.read_vertices(out / L.VERTICES_DIR / f"{sid}.npy")
        m0 = L.read_vertices(src / L.VERTICES_DIR / f"{u['source_utterance']}.npy") - tpl
        want = tpl + P.transform_motion(m0, st, P.scale_field(st, tpl, *masks))
        np.testing.assert_allclose(v, want, atol=1e-6)
        assert (out / L.PHONEMES_DIR / f"{sid}.json").is_file()
    # the same seed gives the same corpus; another seed other manners
    again = P.corpus_pseudo_speakers(src, tmp_path / "again", speakers=3, train_per_speaker=2,
                                     val_per_speaker=1, seed=7)
    assert json.loads((again / L.METADATA).read_text())["speakers"] == meta["speakers"]
    other = P.corpus_pseudo_speakers(src, tmp_path / "other", speakers=3, train_per_speaker=2,
                                     val_per_speaker=1, seed=8)
    assert json.loads((other / L.METADATA).read_text())["speakers"] != meta["speakers"]


def test_manners_differ_where_they_should(tmp_path, fm):
    src = _source(tmp_path / "src", fm)
    out = P.corpus_pseudo_speakers(src, tmp_path / "p", speakers=6, train_per_speaker=4,
                                   val_per_speaker=0, seed=1)
    meta = json.loads((out / L.METADATA).read_text())
    tpl = L.read_templates(src / L.TEMPLATES)["spk"]
    lips = fm.regions["lips"]
    amp = {}
    for sid, u in meta["utterances"].items():
        if u["sentence"] != "s0":
            continue
        m = L.read_vertices(out / L.VERTICES_DIR / f"{sid}.npy") - tpl
        amp[u["subject"]] = (np.abs(m[:, lips]).max(), meta["speakers"][u["subject"]]["style"])
    base = np.abs(_clip(fm, 40, 0)[:, lips]).max()
    for a, st in amp.values():             # lip amplitude follows the speaker's lower factor
        assert a / base == pytest.approx(st["lower"] * max(1 + abs(st["asymmetry"]), 1)
                                         * max(st["width"], 1), rel=0.35)


def test_bad_sources(tmp_path, fm):
    two = _source(tmp_path / "two", fm, subjects=("a", "b"))
    with pytest.raises(InputError, match="one-speaker corpus, has 2 subjects"):
        P.corpus_pseudo_speakers(two, tmp_path / "x")
    other = _source(tmp_path / "other", fm, fingerprint="0" * 64)
    with pytest.raises(InputError, match="not made with this project's face model"):
        P.corpus_pseudo_speakers(other, tmp_path / "y")
    with pytest.raises(InputError, match="metadata.json"):
        P.corpus_pseudo_speakers(tmp_path / "missing", tmp_path / "z")
    assert not any((tmp_path / n).exists() for n in "xyz")


def test_cli(tmp_path, fm):
    src = _source(tmp_path / "src", fm)
    r = CliRunner().invoke(app, ["corpus", "pseudo-speakers", str(src), str(tmp_path / "out"),
                                 "--speakers", "2", "--train-per-speaker", "2",
                                 "--val-per-speaker", "1", "-q"])
    assert r.exit_code == 0, r.output
    assert open_dataset(tmp_path / "out").train_subjects == ["spk_p00", "spk_p01"]
    r = CliRunner().invoke(app, ["corpus", "pseudo-speakers", str(src), str(tmp_path / "out"),
                                 "-q"])
    assert r.exit_code != 0 and "exists" in r.output and "Traceback" not in r.output
    assert os.path.isdir(tmp_path / "out")
    r = CliRunner().invoke(app, ["corpus", "pseudo-speakers", str(src), str(tmp_path / "kr"),
                                 "--speakers", "2", "--train-per-speaker", "2", "--keep-rest",
                                 "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "kr" / L.METADATA).read_text())["keep_rest"] is True


def test_keep_rest_scales_about_the_source_mean(tmp_path, fm, masks):
    src = _source(tmp_path / "src", fm)
    tpl = L.read_templates(src / L.TEMPLATES)["spk"].astype(np.float64)
    smeta = json.loads((src / L.METADATA).read_text())
    rest = P.source_rest(src, smeta, tpl)
    frames = [L.read_vertices(src / L.VERTICES_DIR / f"{u}.npy") - tpl
              for u in smeta["splits"]["train"]]
    np.testing.assert_allclose(rest, np.concatenate(frames).mean(0), atol=1e-6)
    assert np.abs(rest).max() > 1e-3                       # the clips hold an expression
    out = P.corpus_pseudo_speakers(src, tmp_path / "kr", speakers=3, train_per_speaker=4,
                                   val_per_speaker=0, seed=7, keep_rest=True)
    meta = json.loads((out / L.METADATA).read_text())
    assert meta["keep_rest"] is True and meta["transform"].startswith("motion' = r + S")
    means = {}
    for sid, u in meta["utterances"].items():
        st = P.PseudoStyle(**meta["speakers"][u["subject"]]["style"])
        m0 = L.read_vertices(src / L.VERTICES_DIR / f"{u['source_utterance']}.npy") - tpl
        v = L.read_vertices(out / L.VERTICES_DIR / f"{sid}.npy") - tpl
        want = rest + P.transform_motion(m0 - rest, st, P.scale_field(st, tpl, *masks))
        np.testing.assert_allclose(v, want, atol=1e-6)
        means.setdefault(u["subject"], []).append(v)
    # over all its train sentences a pseudo-speaker rests where the source does (smoothing
    # only moves motion within a clip); without keep_rest its manner scales that rest too
    plain = P.corpus_pseudo_speakers(src, tmp_path / "plain", speakers=3, train_per_speaker=4,
                                     val_per_speaker=0, seed=7)
    pm = json.loads((plain / L.METADATA).read_text())
    assert pm["keep_rest"] is False
    pmeans = {}
    for sid, u in pm["utterances"].items():
        pmeans.setdefault(u["subject"], []).append(
            L.read_vertices(plain / L.VERTICES_DIR / f"{sid}.npy") - tpl)
    for subj, vs in means.items():
        kept = np.abs(np.concatenate(vs).mean(0) - rest).max()
        scaled = np.abs(np.concatenate(pmeans[subj]).mean(0) - rest).max()
        assert kept < 0.2 * scaled, subj


def test_rest_range_point_keeps_the_default_draws():
    # a point range draws nothing: every other factor is what the plain ranges give, so the
    # shipped corpus (rest (0, 0)) is unchanged by the option's existence
    plain = P.draw_styles(6, np.random.default_rng(3))
    point = P.draw_styles(6, np.random.default_rng(3), P.PseudoRanges(rest=(0.4, 0.4)))
    for a, b in zip(plain, point, strict=True):
        assert a.rest == 0.0 and b.rest == 0.4
        assert (a.lower, a.upper, a.width, a.asymmetry, a.smoothing) == \
               (b.lower, b.upper, b.width, b.asymmetry, b.smoothing)
    drawn = P.draw_styles(200, np.random.default_rng(3), P.PseudoRanges(rest=(0.2, 0.9)))
    rests = np.array([s.rest for s in drawn])
    assert rests.min() >= 0.2 and rests.max() <= 0.9 and rests.std() > 0.1
    # with ρ's own generator the manners and the generator's state are the plain draw's
    g1, g2 = np.random.default_rng(3), np.random.default_rng(3)
    own = P.draw_styles(6, g1, P.PseudoRanges(rest=(0.0, 1.0)),
                        rest_rng=np.random.default_rng(9))
    for a, b in zip(P.draw_styles(6, g2), own, strict=True):
        assert (a.lower, a.upper, a.width, a.asymmetry, a.smoothing) == \
               (b.lower, b.upper, b.width, b.asymmetry, b.smoothing)
    assert g1.uniform() == g2.uniform()


def test_rest_range_keeps_each_speakers_share_of_the_rest(tmp_path, fm, masks):
    src = _source(tmp_path / "src", fm)
    tpl = L.read_templates(src / L.TEMPLATES)["spk"].astype(np.float64)
    rest = P.source_rest(src, json.loads((src / L.METADATA).read_text()), tpl)
    out = P.corpus_pseudo_speakers(src, tmp_path / "part", speakers=4, train_per_speaker=3,
                                   val_per_speaker=0, seed=5,
                                   ranges=P.PseudoRanges(rest=(0.0, 1.0)))
    meta = json.loads((out / L.METADATA).read_text())
    assert meta["keep_rest"] is False and meta["transform"].startswith("motion' = ρr + S")
    assert meta["ranges"]["rest"] == [0.0, 1.0]
    rhos = set()
    for sid, u in meta["utterances"].items():
        st = P.PseudoStyle(**meta["speakers"][u["subject"]]["style"])
        rhos.add(st.rest)
        m0 = L.read_vertices(src / L.VERTICES_DIR / f"{u['source_utterance']}.npy") - tpl
        v = L.read_vertices(out / L.VERTICES_DIR / f"{sid}.npy") - tpl
        want = st.rest * rest + P.transform_motion(m0 - st.rest * rest, st,
                                                   P.scale_field(st, tpl, *masks))
        np.testing.assert_allclose(v, want, atol=1e-6)
    assert len(rhos) == 4 and all(0.0 <= r <= 1.0 for r in rhos)
    # only the rests differ from the plain corpus: same manners, same sentences
    plain = json.loads((P.corpus_pseudo_speakers(
        src, tmp_path / "plain", speakers=4, train_per_speaker=3, val_per_speaker=0,
        seed=5) / L.METADATA).read_text())
    assert sorted(plain["utterances"]) == sorted(meta["utterances"])
    for name, sp in plain["speakers"].items():
        assert {**meta["speakers"][name]["style"], "rest": 0.0} == sp["style"]
    # keep_rest is the range's end point 1 for every speaker
    kr = P.corpus_pseudo_speakers(src, tmp_path / "kr", speakers=2, train_per_speaker=2,
                                  val_per_speaker=0, seed=5, keep_rest=True)
    kmeta = json.loads((kr / L.METADATA).read_text())
    assert {s["style"]["rest"] for s in kmeta["speakers"].values()} == {1.0}


def test_rest_range_errors(tmp_path, fm):
    src = _source(tmp_path / "src", fm)
    with pytest.raises(InputError, match=r"rest range \(0.5, 0.2\)"):
        P.corpus_pseudo_speakers(src, tmp_path / "a", ranges=P.PseudoRanges(rest=(0.5, 0.2)))
    with pytest.raises(InputError, match=r"rest range \(0, 1.5\)"):
        P.corpus_pseudo_speakers(src, tmp_path / "b", ranges=P.PseudoRanges(rest=(0.0, 1.5)))
    with pytest.raises(InputError, match="exclude each other"):
        P.corpus_pseudo_speakers(src, tmp_path / "c", keep_rest=True,
                                 ranges=P.PseudoRanges(rest=(0.0, 1.0)))
    r = CliRunner().invoke(app, ["corpus", "pseudo-speakers", str(src), str(tmp_path / "d"),
                                 "--speakers", "2", "--train-per-speaker", "2",
                                 "--rest-range", "0.5", "0.2", "-q"])
    assert r.exit_code != 0 and "rest range" in r.output and "Traceback" not in r.output
    assert not any((tmp_path / n).exists() for n in "abcd")
    r = CliRunner().invoke(app, ["corpus", "pseudo-speakers", str(src), str(tmp_path / "e"),
                                 "--speakers", "2", "--train-per-speaker", "2",
                                 "--rest-range", "0", "1", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "e" / L.METADATA).read_text())["ranges"]["rest"] == [0, 1]
    # a point range above 0 is a partial rest too (every speaker the same ρ)
    pt = P.corpus_pseudo_speakers(src, tmp_path / "f", speakers=2, train_per_speaker=2,
                                  val_per_speaker=0, ranges=P.PseudoRanges(rest=(0.5, 0.5)))
    pm = json.loads((pt / L.METADATA).read_text())
    assert pm["transform"].startswith("motion' = ρr + S")
    assert {s["style"]["rest"] for s in pm["speakers"].values()} == {0.5}
