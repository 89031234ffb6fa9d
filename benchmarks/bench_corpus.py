"""Time the synthetic corpus generator (``docs/benchmarks/corpus.md`` and ``corpus.json``).

    .venv/bin/python benchmarks/bench_corpus.py            # small corpus ×3, extrapolate
    .venv/bin/python benchmarks/bench_corpus.py --full     # also build the default corpus once

The small corpus (4 + 2 speakers × 6 sentences = 36 utterances) is built three times (the
median is used, the first run includes espeak/face-model start-up); the default corpus
(36 + 8 speakers × 40 sentences = 1760 utterances) time is extrapolated per utterance and, with
``--full``, measured. Everything is written under a temporary folder and removed; the results
go to ``--out`` (``corpus.md``, whose notes below ``<!-- notes -->`` are kept, and
``corpus.json``) and are printed as JSON.
"""

from __future__ import annotations

import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.model.corpus.synth import SMALL, synth_corpus

DEFAULT = {"speakers": 36, "unseen": 8, "sentences": 40}
"""synth_corpus's default corpus."""
DEFAULT_UTTERANCES = (DEFAULT["speakers"] + DEFAULT["unseen"]) * DEFAULT["sentences"]
BAR_S = 600.0
"""The generator's bar: the default corpus in at most 10 minutes on 2 cores."""
NOTES = "<!-- notes -->"


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def espeak_versions() -> dict[str, str]:
    """espeak-ng's version (``espeak_Info``) and espeakng-loader's.

    Called after the timings: the TTS engine unloads and reloads the library before every
    synthesis to reset its C state, which a second handle held here would prevent.
    """
    import _ctypes
    import ctypes
    from importlib.metadata import version

    import espeakng_loader

    lib = ctypes.CDLL(espeakng_loader.get_library_path())
    try:
        lib.espeak_Info.restype = ctypes.c_char_p
        espeak = lib.espeak_Info(None).decode()
    finally:
        _ctypes.dlclose(lib._handle)
    return {"espeak_ng": espeak, "espeakng_loader": version("espeakng-loader")}


def measure(repeats: int, full: bool) -> dict[str, Any]:
    """Build the small corpus ``repeats`` times (and the default one once if ``full``) in a
    temporary folder; wall times, sizes and the load average around them."""
    small_n = (SMALL["speakers"] + SMALL["unseen"]) * SMALL["sentences"]
    out: dict[str, Any] = {**_bench.machine_info("date", "cpu_count"),
                           "load_avg_1min": _bench.load_average()[0]}
    with tempfile.TemporaryDirectory(prefix="bench_corpus_") as tmp:
        times = []
        for i in range(repeats):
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
        if full:
            d = Path(tmp) / "default"
            t0 = time.perf_counter()
            synth_corpus(d)
            took = time.perf_counter() - t0
            out["default"] = {"utterances": DEFAULT_UTTERANCES, "seconds": round(took, 1),
                              "ms_per_utterance": round(1000 * took / DEFAULT_UTTERANCES, 2),
                              "size_mb": round(_size_mb(d), 1), "bar_s": BAR_S,
                              "within_bar": took <= BAR_S}
        out["load_avg_1min_end"] = _bench.load_average()[0]
    out["versions"] = {**espeak_versions(), **_bench.machine_info("numpy", "torch")}
    return out


def markdown(r: dict[str, Any], command: str) -> str:
    """The page (without the notes below the marker)."""
    s, v = r["small"], r["versions"]
    runs = ", ".join(f"{t:.2f}" for t in s["runs_s"])
    small = f"`--small` ({SMALL['speakers']} + {SMALL['unseen']} speakers × {SMALL['sentences']})"
    lines = [
        "# Synthetic corpus generation time", "",
        _bench.generated_by(command, r["date"], f"{r['cpu_count']} CPU cores, load average "
                            f"{r['load_avg_1min']:.1f} at the start and "
                            f"{r['load_avg_1min_end']:.1f} at the end; espeak-ng "
                            f"{v['espeak_ng']} via espeakng-loader {v['espeakng_loader']}, "
                            f"numpy {v['numpy']}, torch {v['torch']}")
        + ". Single process, no pool; every corpus is built in a temporary folder.", "",
        "| corpus | utterances | time | per utterance | size on disk |",
        "|---|---|---|---|---|",
        f"| {small} | {s['utterances']} | {s['median_s']:.2f} s (median of {len(s['runs_s'])};"
        f" runs {runs} s) | {s['ms_per_utterance']:.0f} ms | {s['size_mb']:.1f} MB |",
        f"| default, extrapolated from small | {DEFAULT_UTTERANCES} | "
        f"{r['default_extrapolated_s']:.1f} s | {s['ms_per_utterance']:.0f} ms | – |",
    ]
    seconds, how = r["default_extrapolated_s"], "extrapolated"
    if "default" in r:
        d = r["default"]
        seconds, how = d["seconds"], "measured"
        lines.append(f"| **default ({DEFAULT['speakers']} + {DEFAULT['unseen']} speakers × "
                     f"{DEFAULT['sentences']}), measured once** | {d['utterances']} | "
                     f"**{d['seconds']:.1f} s** | {d['ms_per_utterance']:.0f} ms | "
                     f"{d['size_mb']:.0f} MB |")
    met = (f"met with a factor ~{BAR_S / seconds:.0f} to spare" if seconds <= BAR_S
           else "**not met**")
    lines += ["", f"Bar: the default corpus in ≤ {BAR_S:g} s on 2 cores — {how} "
              f"{seconds:.1f} s: {met}.", "",
              "Reproduce: `.venv/bin/python benchmarks/bench_corpus.py [--full]` (writes this "
              "page and `corpus.json`, prints the JSON; the notes below are kept).", "", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS)
    ap.add_argument("--full", action="store_true", help="also build the default corpus once")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    res = measure(args.repeats, args.full)
    command = _bench.command_line(__file__, sys.argv[1:] if argv is None else argv)
    _bench.write_json(args.out / "corpus.json", res)
    md = args.out / "corpus.md"
    _bench.write_text(md, _bench.with_notes(markdown(res, command), md, NOTES, new="\n"))
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
