"""benchmarks/style_tradeoff_figure.py and docs/results/style_runs.json."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import style_tradeoff_figure as st  # noqa: E402

DATA = json.loads((ROOT / "docs" / "results" / "style_runs.json").read_text())
TABLES = (ROOT / "docs" / "results" / "default.md").read_text().splitlines()
B = r"(?:\*\*)?"   # a value may be bold in the tables


def _row(label: str) -> str:
    rows = [x for x in TABLES if x.startswith(f"| {label} |") and re.search(r"\d+/12", x)]
    assert len(rows) == 1, f"{label!r}: {len(rows)} scored rows in docs/results/default.md"
    return rows[0]


@pytest.mark.parametrize("run", DATA["runs"], ids=lambda r: r["row"])
def test_each_run_is_the_row_it_names(run):
    row = _row(run["row"])
    assert float(re.search(rf"\({B}(-?\d+\.\d)%{B}\)", row).group(1)) == run["below_pct"]
    assert int(re.search(r"(\d+)/12", row).group(1)) == run["best_quarter"]
    assert int(re.search(rf"(\d+)%{B} \(", row).group(1)) == run["spread_pct"]
    fe = re.search(r"(\d+)/16", row)
    assert (int(fe.group(1)) if fe else None) == run["front_end_own_better"]


def test_recipe_means_and_bars():
    runs = [{"recipe": "a", "spread_pct": 60, "best_quarter": 7, "below_pct": 6.0,
             "front_end_own_better": 15},
            {"recipe": "b", "spread_pct": 80, "best_quarter": 5, "below_pct": 4.0,
             "front_end_own_better": None},
            {"recipe": "a", "spread_pct": 80, "best_quarter": 5, "below_pct": 4.0,
             "front_end_own_better": 13}]
    a, b = st.recipes(runs)
    assert (a["recipe"], a["seeds"], a["spread_pct"], a["best_quarter"]) == ("a", 2, 70.0, 6.0)
    assert a["below_pct"] == pytest.approx(5.0) and a["front_end_min"] == 13
    assert b["front_end_min"] is None
    assert st.meets(a, DATA["bars"]) == {"below": True, "best_quarter": True, "spread": True}
    assert st.meets(b, DATA["bars"]) == {"below": False, "best_quarter": False, "spread": True}


def test_the_committed_page_is_what_the_runs_give():
    page = (ROOT / "docs" / "results" / "style_tradeoff.md").read_text()
    assert page == st.markdown(st.recipes(DATA["runs"]), DATA["bars"])
