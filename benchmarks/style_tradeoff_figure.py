"""The spread bar against the rank bar, over every training run of issue 13 (figure + table).

    .venv/bin/python benchmarks/style_tradeoff_figure.py
    # reads docs/results/style_runs.json → docs/images/style_tradeoff.png,
    #                                      docs/results/style_tradeoff.md

Each run of ``docs/results/style_runs.json`` is one trained checkpoint scored by
``real_media_check.py`` (12 real clips; the rows of docs/results/default.md it names). A recipe
qualifies when the mean over its seeds meets the real-clip bars of issue 13 (own style ≥ 5 %
below the other styles, in the best quarter on ≥ 6 of 12 clips, real references spread ≥ 70 %
of the training centres') — the rule every comparison on that page was decided by. The figure
puts each seed (small) and each recipe's mean (large) on the two bars that have traded against
each other: spread (x) and best-quarter clips (y); the corner that meets both is shaded.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

RUNS = _bench.ROOT / "docs" / "results" / "style_runs.json"
PAGE = _bench.ROOT / "docs" / "results" / "style_tradeoff.md"
FIGURE = _bench.IMAGES / "style_tradeoff.png"


def recipes(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per recipe (in first-seen order): its runs, seeds, the seed means of spread, best
    quarter and margin, the fewest rendered speakers won by any seed (None if never
    measured)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault(r["recipe"], []).append(r)
    out = []
    for recipe, rs in groups.items():
        fe = [r["front_end_own_better"] for r in rs if r["front_end_own_better"] is not None]
        out.append({"recipe": recipe, "runs": rs, "seeds": len(rs),
                    "spread_pct": float(np.mean([r["spread_pct"] for r in rs])),
                    "best_quarter": float(np.mean([r["best_quarter"] for r in rs])),
                    "below_pct": float(np.mean([r["below_pct"] for r in rs])),
                    "front_end_min": min(fe) if fe else None})
    return out


def meets(rec: dict[str, Any], bars: dict[str, Any]) -> dict[str, bool]:
    """Which of the three real-clip bars a recipe's seed means meet."""
    return {"below": rec["below_pct"] >= bars["below_pct"],
            "best_quarter": rec["best_quarter"] >= bars["best_quarter"],
            "spread": rec["spread_pct"] >= bars["spread_pct"]}


def markdown(recs: list[dict[str, Any]], bars: dict[str, Any]) -> str:
    """The page: the docstring's explanation, the figure and one row per recipe."""
    ok = lambda b: "met" if b else "**not met**"   # noqa: E731
    lines = ["# Spread against rank: every training run of issue 13", "",
             _bench.generated_by("benchmarks/style_tradeoff_figure.py") + " from "
             "[style_runs.json](style_runs.json) (the rows of [default.md](default.md) it "
             "names).", "", (__doc__ or "").split("\n\n", 2)[2].strip(), "",
             "![spread against best quarter](../images/style_tradeoff.png)", "",
             "| recipe | seeds | own below other | best quarter (of 12) | spread | fewest "
             "rendered speakers won (of 16) | all three real-clip bars |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for r in recs:
        m = meets(r, bars)
        fe = "–" if r["front_end_min"] is None else str(r["front_end_min"])
        lines.append(f"| {r['recipe']} | {r['seeds']} | {r['below_pct']:.1f}% ({ok(m['below'])}) "
                     f"| {r['best_quarter']:.1f} ({ok(m['best_quarter'])}) | "
                     f"{r['spread_pct']:.0f}% ({ok(m['spread'])}) | {fe} | "
                     f"{'yes' if all(m.values()) else 'no'} |")
    return "\n".join(lines) + "\n"


def figure(recs: list[dict[str, Any]], bars: dict[str, Any], png: Path) -> None:
    """Each seed (dot) and each recipe's seed mean (diamond) on spread (x, %) against
    best-quarter clips (y), the corner meeting both bars shaded; written to ``png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=110)
    ax.fill_between([bars["spread_pct"], 105], bars["best_quarter"] - 0.3, 8.5,
                    color="#cfe8cf", zorder=0, label="spread and rank bars met")
    cmap = plt.get_cmap("tab20")
    for i, rec in enumerate(recs):
        c = cmap(i % 20)
        rs = rec["runs"]
        ax.scatter([r["spread_pct"] for r in rs], [r["best_quarter"] for r in rs], s=18,
                   color=c, alpha=0.7, zorder=2)
        ax.scatter([rec["spread_pct"]], [rec["best_quarter"]], s=90, color=c, marker="D",
                   edgecolor="k", zorder=3, label=f"{rec['recipe']} ({rec['seeds']})")
    ax.axvline(bars["spread_pct"], color="0.4", lw=0.8, ls="--")
    ax.axhline(bars["best_quarter"], color="0.4", lw=0.8, ls="--")
    ax.set_xlim(25, 105)
    ax.set_ylim(-0.5, 8.5)
    ax.set_xlabel("real references' spread / training centres' spread (%)")
    ax.set_ylabel("clips with the own style in the best quarter (of 12)")
    ax.set_title("each seed (dots) and each recipe's seed mean (diamonds)", fontsize=9)
    ax.legend(fontsize=6, loc="lower left", ncol=1, framealpha=0.9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def main() -> None:
    _bench.parser(__doc__).parse_args()
    data = json.loads(RUNS.read_text())
    recs = recipes(data["runs"])
    figure(recs, data["bars"], FIGURE)
    text = markdown(recs, data["bars"])
    _bench.write_text(PAGE, text)
    print(text)


if __name__ == "__main__":
    main()
