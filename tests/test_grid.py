"""model.corpus.grid: the GRID grammar, alignments and the held-out split."""

from __future__ import annotations

from pathlib import Path

import pytest

from stylespeaker.common.errors import InputError
from stylespeaker.model.corpus import grid

GRID_S1 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid_s1"


def test_words_and_names():
    assert len(grid.WORDS) == 51
    assert grid.decode_name("bbaf2n") == ["bin", "blue", "at", "f", "two", "now"]
    assert grid.decode_name("grid_swwp2s") == ["set", "white", "with", "p", "two", "soon"]
    assert grid.decode_name("lrbzza")[3:5] == ["z", "zero"]
    for bad in ("bbaf2", "xbaf2n", "bbawzn"):     # too short, no command x, no letter w
        with pytest.raises(ValueError, match="not a GRID sentence code"):
            grid.decode_name(bad)


def test_word_phones_share_the_word_span():
    phones = grid.word_phones([("place", 1.0, 1.4), ("m", 2.0, 2.2)])
    assert [p.symbol for p in phones] == ["P", "L", "EY", "S", "EH", "M"]
    assert phones[0].start_s == 1.0 and phones[0].end_s == pytest.approx(1.1)
    assert phones[3].end_s == pytest.approx(1.4)
    assert phones[5].start_s == pytest.approx(2.1) and phones[5].word_index == 1
    with pytest.raises(KeyError):
        grid.word_phones([("hello", 0.0, 1.0)])


def test_read_align_and_errors(tmp_path):
    f = tmp_path / "x.align"
    f.write_text("0 11500 sil\n11500 17500 bin\n17500 24000 blue\n24000 75000 sil\n")
    assert grid.read_align(f) == [("bin", 0.46, 0.7), ("blue", 0.7, 0.96)]
    f.write_text("0 11500 sil\n11500 bin\n")
    with pytest.raises(InputError, match="line 2"):
        grid.read_align(f)
    with pytest.raises(InputError, match="cannot read"):
        grid.read_align(tmp_path / "missing.align")


def test_validation_ids_rule():
    ids = [f"c{i:03d}" for i in range(450)][::-1]          # any order in
    held = grid.validation_ids(ids)
    assert len(held) == 50 and held[0] == "c000" and held[1] == "c009"
    assert grid.validation_ids(ids) == held                 # deterministic


@pytest.mark.real
def test_every_grid_s1_name_spells_its_alignment():
    """Each of the 450 clips' file name decodes to exactly the words of its .align file."""
    aligns = sorted((GRID_S1 / "align").glob("*.align"))
    if not aligns:
        pytest.skip("../shared/data/grid_s1 is not available")
    assert len(aligns) == 450
    for a in aligns:
        words = [w for w, _, _ in grid.read_align(a)]
        assert words == grid.decode_name(a.stem), a.name
    assert len(grid.validation_ids([a.stem for a in aligns])) == 50
