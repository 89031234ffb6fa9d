"""Time the synthetic corpus generator (``docs/benchmarks/corpus.md``).

    .venv/bin/python benchmarks/bench_corpus.py            # small corpus ×3, extrapolate
    .venv/bin/python benchmarks/bench_corpus.py --full     # also build the default corpus once

The small corpus (4 + 2 speakers × 6 sentences = 36 utterances) is built three times (the
median is used, the first run includes espeak/face-model start-up); the default corpus
(36 + 8 speakers × 40 sentences = 1760 utterances) time is extrapolated per utterance and, with
``--full``, measured. Everything is written under a temporary folder and removed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from stylespeaker.model.corpus.synth import SMALL, synth_corpus

DEFAULT_UTTERANCES = (36 + 8) * 40
BAR_S = 600.0


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also build the default corpus once")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    small_n = (SMALL["speakers"] + SMALL["unseen"]) * SMALL["sentences"]
    out: dict[str, object] = {"cpu_count": os.cpu_count(),
                              "load_avg_1min": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="bench_corpus_") as tmp:
        times = []
        for i in range(args.repeats):
            d = Path(tmp) / f"small{i}"
            t0 = time.perf_counter()
            synth_corpus(d, small=True)
            times.append(time.perf_counter() - t0)
            size = _size_mb(d)
            shutil.rmtree(d)
        med = statistics.median(times)
        per = med / small_n
        out["small"] = {"utterances": small_n, "runs_s": [round(t, 3) for t in times],
                        "median_s": round(med, 3), "ms_per_utterance": round(1000 * per, 2),
                        "size_mb": round(size, 1)}
        out["default_extrapolated_s"] = round(per * DEFAULT_UTTERANCES, 1)
        if args.full:
            d = Path(tmp) / "default"
            t0 = time.perf_counter()
            synth_corpus(d)
            full = time.perf_counter() - t0
            out["default"] = {"utterances": DEFAULT_UTTERANCES, "seconds": round(full, 1),
                              "ms_per_utterance": round(1000 * full / DEFAULT_UTTERANCES, 2),
                              "size_mb": round(_size_mb(d), 1), "bar_s": BAR_S,
                              "within_bar": full <= BAR_S}
        out["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
