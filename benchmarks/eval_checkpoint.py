"""Evaluate a checkpoint and the trivial baselines on Test-A and Test-B of a corpus.

    .venv/bin/python benchmarks/eval_checkpoint.py DATA_DIR CKPT_DIR [--out docs/results]

Writes ``<out>/<name>.json`` (every result, contract JSON) and ``<out>/<name>.md`` (tables).
The baselines give the scale: *zero motion* (the speaker's template in every frame) and *mean
motion* (template + the mean training motion); a model that does not beat both has learnt
nothing about speech.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.model.checkpoint import load_checkpoint
from stylespeaker.model.datasets import open_dataset
from stylespeaker.model.evaluate import (
    MeanMotionPredictor,
    ZeroMotionPredictor,
    evaluate,
    metrics_table_markdown,
)


def main() -> None:
    ap = _bench.parser(__doc__, out="docs/results")
    ap.add_argument("data")
    ap.add_argument("checkpoint")
    ap.add_argument("--name", default=None)
    args = ap.parse_args()
    _bench.set_threads(1)  # sequential decoding: one thread is faster on 2 shared cores
    ckpt = load_checkpoint(args.checkpoint)
    model = ckpt.build_model("cpu")
    index = open_dataset(args.data)
    predictors = [("StyleSpeaker", model), ("zero motion", ZeroMotionPredictor()),
                  ("mean motion", MeanMotionPredictor.fit(index))]
    results, lines = [], []
    t0 = time.time()
    for split in ("test-a", "test-b"):
        split_results = []
        for label, pred in predictors:
            r = evaluate(pred, index, split, speakers=list(ckpt.speakers),
                         checkpoint=str(ckpt.path) if pred is model else f"baseline: {label}")
            split_results.append(r)
        results += split_results
        lines += [f"### {split}", "", metrics_table_markdown(split_results), ""]
    name = _bench.run_name(args.name, args.checkpoint)
    _bench.write_json(args.out / f"{name}.json", results, indent=1, newline=False)
    header = [f"# Evaluation: `{name}`", "",
              _bench.generated_by(f"benchmarks/eval_checkpoint.py {args.data} {args.checkpoint}",
                                  _bench.timestamp(), _bench.machine_torch())
              + f"; {time.time() - t0:.0f} s. Metrics per "
              "docs/metrics.md, reference protocol per ARCHITECTURE.md (Test-A: a training "
              "sentence of the speaker; Test-B: one fixed sentence per unseen speaker, not "
              "scored).", ""]
    md = args.out / f"{name}.md"
    # hand-written discussion below the marker survives a rerun
    _bench.write_text(md, _bench.with_notes("\n".join(header + lines) + "\n", md,
                                            "<!-- notes -->"))
    print("\n".join(header + lines))


if __name__ == "__main__":
    main()
