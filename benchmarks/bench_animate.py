"""Speed and memory of ``animate`` (issue 5's goals), on the CPU.

Usage: ``python benchmarks/bench_animate.py [--checkpoint CKPT] [--style STYLE.json]
[--threads 2] [--repeats 3] [--long-s 600] [--out docs/benchmarks]``

Speech: the real LibriVox recordings ``../shared/data/real/speech/*.wav`` (sorted, concatenated
and looped to the length needed; written to a temporary folder, never into the repository).
Style: extracted once from ``../shared/data/real/video/talk_1.mp4`` (front end + style
extractor; timed separately) unless ``--style`` is given. Measured:

1. **Marginal real-time factor** of the whole API call ``animate(wav, [style], checkpoint)``
   (audio loading, model loading, windowed generation) plus ``MeshSequence.save`` of the
   ``.npz``: (wall time for 60 s of speech − wall time for 3 s) / 57 s, medians of
   ``--repeats`` runs each (goal ≤ 0.02). The same for the CLI subprocess
   ``stylespeaker animate ... -o out.npz`` (includes Python start-up and imports; for
   information).
2. **KV-cache speed-up**: ``model.generate(audio, speaker_style=S_r, num_frames=1800,
   use_cache=True)`` vs ``use_cache=False`` (FaceFormer's full recomputation of the prefix at
   every frame) on 60 s of speech, one process, the same input (goal ≥ 10×); cached = median
   of ``--repeats``, full = one run (slow); both with ``parallel=False`` (frame by frame).
   Also at one animate window (20 s, 600 frames), and the one-pass parallel decoding that
   ``generate`` uses by default when ``decoder.feedback = "none"``. The outputs' largest
   difference is reported as a check.
3. **Peak memory**: ``animate`` + save of 10 minutes of speech in a fresh subprocess (the API
   in ``python -c``, and the CLI), peak RSS = the child's ``ru_maxrss`` from ``os.wait4``
   (goal < 1.5 GB); the same for 60 s and for a child that only imports and loads the model.

Writes ``animate.md`` and ``animate.json``. The machine may be shared (e.g. with a training
run): the load average at the start is recorded with the numbers.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

GOALS = {"marginal_rtf": 0.02, "kv_speedup": 10.0, "peak_rss_10min_gb": 1.5}
SHORT_S, MID_S = 3.0, 60.0


def speech(seconds: float, sample_rate: int) -> np.ndarray:
    """``seconds`` of the real recordings, concatenated in name order and looped (float32)."""
    from stylespeaker.reconstruction.audio import load_audio

    wavs = sorted(_bench.REAL_SPEECH.glob("*.wav"))
    if not wavs:
        raise SystemExit(f"no speech recordings in {_bench.REAL_SPEECH}")
    x = np.concatenate([load_audio(w, sample_rate).samples for w in wavs]).astype(np.float32)
    n = int(round(seconds * sample_rate))
    return np.resize(x, n)   # repeats x cyclically


def write_wav(path: Path, seconds: float, sample_rate: int) -> Path:
    sf.write(path, speech(seconds, sample_rate), sample_rate, subtype="PCM_16")
    return path


LAUNCHER = r"""
import json, os, sys, time
t0 = time.perf_counter()
pid = os.posix_spawn(sys.argv[2], sys.argv[2:], dict(os.environ))
_, status, usage = os.wait4(pid, 0)
with open(sys.argv[1], "w") as f:
    json.dump({"wall_s": time.perf_counter() - t0, "maxrss_kb": usage.ru_maxrss,
               "rc": os.waitstatus_to_exitcode(status)}, f)
"""


def run_child(cmd: list[str], threads: int) -> dict[str, Any]:
    """Run ``cmd``; wall time and its peak RSS (``ru_maxrss`` from ``os.wait4``).

    Linux keeps the ``ru_maxrss`` of the process image before ``exec`` (a fork or vfork of
    the parent), so a child spawned straight from this large process reports at least this
    process's RSS. The child is therefore started by a small launcher (``python -S``, a few
    MB), whose own RSS is the floor of the number instead."""
    exe = cmd[0] if os.path.isabs(cmd[0]) else shutil.which(cmd[0])
    if exe is None:
        raise RuntimeError(f"{cmd[0]}: not found")
    with tempfile.TemporaryDirectory() as tmp:
        res_p, out_p, err_p = (os.path.join(tmp, n) for n in ("res", "out", "err"))
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
        pid = os.posix_spawn(sys.executable, [sys.executable, "-S", "-c", LAUNCHER, res_p,
                                              exe, *cmd[1:]], _bench.thread_env(threads),
                             file_actions=[(os.POSIX_SPAWN_OPEN, 1, out_p, flags, 0o600),
                                           (os.POSIX_SPAWN_OPEN, 2, err_p, flags, 0o600)])
        _, status, _ = os.wait4(pid, 0)
        stdout, stderr = Path(out_p).read_text(), Path(err_p).read_text()
        res = json.loads(Path(res_p).read_text()) if os.path.exists(res_p) else {"rc": -1}
    if os.waitstatus_to_exitcode(status) != 0 or res["rc"] != 0:
        raise RuntimeError(f"{shlex.join(cmd)} failed ({res['rc']}):\n{stderr[-2000:]}")
    # Linux reports ru_maxrss in KiB
    return {"wall_s": res["wall_s"], "peak_rss_mb": res["maxrss_kb"] * 1024 / 1e6,
            "stdout": stdout.strip()}


API_CHILD = r"""
import json, sys, time
import torch
torch.set_num_threads(int(sys.argv[5]))
t0 = time.perf_counter()
from stylespeaker.adapt.animate import animate
from stylespeaker.adapt.extract import load_model
lm = load_model(sys.argv[3], "cpu")
t1 = time.perf_counter()
if sys.argv[1] != "-":
    seq = animate(sys.argv[1], [sys.argv[2]], lm, device="cpu")
    seq.save(sys.argv[4], force=True)
t2 = time.perf_counter()
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
print(json.dumps({"import_load_s": t1 - t0, "animate_save_s": t2 - t1,
                  "vmhwm_kb": int(hwm[0].split()[1]) if hwm else None}))
"""


def cli_command() -> list[str]:
    exe = Path(sys.executable).parent / "stylespeaker"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "stylespeaker.cli.main"]


def median(xs: list[float]) -> float:
    return float(np.median(xs))


def time_api(wav: Path, style: Path, ckpt: str, out: Path, repeats: int) -> dict[str, Any]:
    """animate(path, [style path], checkpoint path) + save: all of the API a user calls."""
    from stylespeaker.adapt.animate import animate

    times, frames = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        seq = animate(wav, [style], ckpt, device="cpu")
        seq.save(out, force=True)
        times.append(time.perf_counter() - t0)
        frames = seq.num_frames
    return {"runs_s": times, "median_s": median(times), "frames": frames}


def time_cli(wav: Path, style: Path, ckpt: str, out: Path, repeats: int,
             threads: int) -> dict[str, Any]:
    cmd = cli_command() + ["animate", str(wav), "--style", str(style), "-o", str(out),
                           "--checkpoint", ckpt, "--device", "cpu", "--quiet", "--force"]
    runs = [run_child(cmd, threads) for _ in range(repeats)]
    times = [r["wall_s"] for r in runs]
    return {"runs_s": times, "median_s": median(times),
            "peak_rss_mb": max(r["peak_rss_mb"] for r in runs), "command": shlex.join(cmd)}


@torch.no_grad()
def kv_speedup(lm, s_r: np.ndarray, seconds: float, repeats: int) -> dict[str, Any]:
    """Cached vs full-recomputation ``generate`` on ``seconds`` of speech, T = ceil(s · fps)."""
    cfg = lm.checkpoint.config
    sr, fps = cfg.audio.sample_rate, float(cfg.mesh.fps)
    T = int(math.ceil(seconds * fps - 1e-9))
    x = torch.as_tensor(speech(seconds, sr))[None]
    V = lm.checkpoint.num_vertices
    zero = torch.zeros(V, 3)
    style = torch.as_tensor(np.asarray(s_r), dtype=torch.float32)[None]

    def gen(use_cache: bool, parallel: bool = False) -> tuple[float, np.ndarray]:
        kw = {"parallel": True} if parallel else {"parallel": False, "use_cache": use_cache}
        t0 = time.perf_counter()
        out = lm.network.generate(x, zero, speaker_style=style, num_frames=T,
                                frame_lengths=torch.tensor([T]), alpha=lm.settings.alpha, **kw)
        return time.perf_counter() - t0, out.displacement[0].numpy()

    cached = [gen(True) for _ in range(repeats)]
    full_s, full_d = gen(False)
    c_s = median([c[0] for c in cached])
    scale = 1000.0 if lm.checkpoint.units == "m" else 1.0
    row = {"seconds": seconds, "frames": T, "cached_runs_s": [c[0] for c in cached],
           "cached_median_s": c_s, "full_s": full_s, "speedup": full_s / c_s,
           "max_abs_diff": float(np.abs(cached[0][1] - full_d).max()) * scale,
           "diff_units": "mm" if scale == 1000.0 else lm.checkpoint.units}
    if lm.network.motion_proj is None:   # feedback "none": animate decodes in one causal pass
        par = [gen(True, parallel=True) for _ in range(repeats)]
        p_s = median([p[0] for p in par])
        row.update(parallel_runs_s=[p[0] for p in par], parallel_median_s=p_s,
                   parallel_speedup=full_s / p_s,
                   parallel_max_abs_diff=float(np.abs(par[0][1] - full_d).max()) * scale)
    return row


def markdown(r: dict[str, Any]) -> str:
    s, g = r["settings"], GOALS
    yes = {True: "**yes**", False: "**no**"}
    api, cli = r["marginal_rtf"]["api"], r["marginal_rtf"]["cli"]
    kv, kvw = r["kv_cache"]["60s"], r["kv_cache"]["window"]
    mem = r["peak_memory"]
    lines = [
        "# Benchmark: animate speed and memory", "",
        _bench.generated_by(
            s["command"], s["date"], f"{s['machine']}, {s['cpu']}; torch {s['torch']}, "
            f"{s['torch_threads']} torch thread(s); load average at the start "
            f"{s['loadavg_start'][0]:.2f} / {s['loadavg_start'][1]:.2f} / "
            f"{s['loadavg_start'][2]:.2f}, at the end {s['loadavg_end'][0]:.2f}; the machine "
            "may be shared with other work, which slows every number here")
        + ". Checkpoint "
        f"`{s['checkpoint']}` ({s['checkpoint_sha256'][:12]}…, audio encoder "
        f"`{s['audio_encoder']}`, decoder d_model {s['d_model']} × {s['decoder_layers']} "
        f"layers, {s['parameters']:,} parameters). Style: {s['style']}.", "",
        "Speech: the real recordings `../shared/data/real/speech/*.wav` concatenated and "
        "looped to each length. Output: `.npz` MeshSequence. Windows: 20 s with 2 s linear "
        "cross-fades (`adapt/animate.py`).", "",
        "## Marginal real-time factor (goal ≤ 0.02)", "",
        "(wall time for 60 s of speech − wall time for 3 s) / 57 s; medians of "
        f"{s['repeats']} runs. API = `animate(wav, [style.json], checkpoint_dir)` + "
        "`seq.save(out.npz)` (loads the audio and the model every call); CLI = the "
        "`stylespeaker animate` subprocess (adds Python start-up and imports).", "",
        "| path | 3 s | 60 s | marginal RTF | RTF at 60 s | goal met |",
        "|---|---|---|---|---|---|",
        f"| API | {api['short']['median_s']:.2f} s | {api['mid']['median_s']:.2f} s | "
        f"**{api['marginal_rtf']:.4f}** | {api['mid']['median_s'] / MID_S:.4f} | "
        f"{yes[api['marginal_rtf'] <= g['marginal_rtf']]} |",
        f"| CLI | {cli['short']['median_s']:.2f} s | {cli['mid']['median_s']:.2f} s | "
        f"{cli['marginal_rtf']:.4f} | {cli['mid']['median_s'] / MID_S:.4f} | "
        f"({yes[cli['marginal_rtf'] <= g['marginal_rtf']]}) |", "",
        f"Style extraction from `talk_1.mp4` (front end + style extractor, once): "
        f"{r['extract_style_s']:.2f} s." if r.get("extract_style_s") is not None else
        "Style given with `--style` (no extraction timed).", "",
        "## KV-cached decoding vs full recomputation (goal ≥ 10×)", "",
        "`model.generate(audio, zero template, speaker_style=S_r, num_frames=T, "
        "alpha=the checkpoint's α, parallel=False, use_cache=…)` in one process on the same "
        "input: frame-by-frame "
        "autoregressive decoding with the KV cache vs FaceFormer's full recomputation (the "
        "decoder rerun on the whole prefix at every frame). Cached = median of "
        f"{s['repeats']} runs, full recomputation = one run. With `decoder.feedback = "
        "\"none\"` no frame's input depends on an earlier output, so `generate` (and "
        "`animate`) by default decode all frames in **one parallel causal pass** "
        "(`parallel=None`); its time is listed too.", "",
        "| speech | frames | KV-cached steps | full recomputation | speed-up | max abs diff "
        "| parallel pass | its speed-up | goal met |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, k, goal in (("60 s", kv, True), ("20 s (one window)", kvw, False)):
        met = yes[k["speedup"] >= g["kv_speedup"]]
        par = (f"{k['parallel_median_s']:.3f} s | {k['parallel_speedup']:.0f}×"
               if "parallel_median_s" in k else "– | –")
        lines.append(f"| {label} | {k['frames']} | {k['cached_median_s']:.2f} s | "
                     f"{k['full_s']:.2f} s | **{k['speedup']:.1f}×** | "
                     f"{k['max_abs_diff']:.1e} {k['diff_units']} | {par} | "
                     f"{met if goal else '(' + met + ')'} |")
    lines += [
        "", "## Peak memory (goal < 1.5 GB for 10 minutes)", "",
        "A fresh child process per row (started by a small launcher, so the number is not "
        "inflated by the benchmark's own RSS); peak RSS = the child's `ru_maxrss` "
        "(`os.wait4`). "
        "`load only` imports the package and loads the model (the floor of every row).", "",
        "| child | speech | wall | peak RSS | VmHWM (read by the child at its end) | goal met |",
        "|---|---|---|---|---|---|",
    ]
    for row in mem:
        goal = row["seconds"] >= 600 - 1e-9
        met = yes[row["peak_rss_mb"] / 1000 < g["peak_rss_10min_gb"]]
        hwm = f"{row['vmhwm_kb'] * 1024 / 1e6:.0f} MB" if row.get("vmhwm_kb") else "–"
        lines.append(f"| {row['child']} | {row['seconds']:g} s | {row['wall_s']:.1f} s | "
                     f"{row['peak_rss_mb']:.0f} MB | {hwm} | {met if goal else ''} |")
    lines += ["", "Goals: " + "; ".join(f"{k} {'met' if v else 'NOT met'}"
                                      for k, v in r["goals_met"].items()) + ".", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True, threads=True)
    ap.add_argument("--style", default=None, help="STYLE.json (default: extract from talk_1)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--long-s", type=float, default=600.0, help="seconds for the peak memory")
    a = ap.parse_args(argv)
    a.checkpoint = _bench.checkpoint_or_default(a.checkpoint)
    from stylespeaker.adapt.extract import extract_style, load_model
    from stylespeaker.model.network import count_parameters

    load_start = _bench.load_average()
    _bench.set_threads(a.threads)
    lm = load_model(a.checkpoint, "cpu")
    ckpt = lm.checkpoint
    sr = ckpt.config.audio.sample_rate
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        if a.style:
            style_path, style_desc = Path(a.style), f"`{a.style}`"
            results["extract_style_s"] = None
        else:
            t0 = time.perf_counter()
            st = extract_style([_bench.REAL_VIDEO / "talk_1.mp4"], lm, name="talk_1")
            results["extract_style_s"] = time.perf_counter() - t0
            style_path = st.save(tmp / "talk_1.json")
            style_desc = ("extracted from `../shared/data/real/video/talk_1.mp4` with this "
                          "checkpoint")
        from stylespeaker.adapt.style_file import load_style

        s_r = load_style(style_path).speaker_style
        wavs = {s: write_wav(tmp / f"speech_{s:g}s.wav", s, sr)
                for s in (SHORT_S, MID_S, a.long_s)}
        out = tmp / "out.npz"
        print("timing animate (API and CLI)", file=sys.stderr)
        rtf: dict[str, Any] = {}
        api = {"short": time_api(wavs[SHORT_S], style_path, a.checkpoint, out, a.repeats),
               "mid": time_api(wavs[MID_S], style_path, a.checkpoint, out, a.repeats)}
        cli = {"short": time_cli(wavs[SHORT_S], style_path, a.checkpoint, out, a.repeats,
                                 a.threads),
               "mid": time_cli(wavs[MID_S], style_path, a.checkpoint, out, a.repeats,
                               a.threads)}
        for k, d in (("api", api), ("cli", cli)):
            d["marginal_rtf"] = (d["mid"]["median_s"] - d["short"]["median_s"]) / (MID_S
                                                                                  - SHORT_S)
            rtf[k] = d
        results["marginal_rtf"] = rtf
        print(f"marginal RTF: API {api['marginal_rtf']:.4f}, CLI {cli['marginal_rtf']:.4f}",
              file=sys.stderr)
        print("timing generate, cached vs full recomputation (slow)", file=sys.stderr)
        results["kv_cache"] = {"60s": kv_speedup(lm, s_r, MID_S, a.repeats),
                               "window": kv_speedup(lm, s_r, 20.0, a.repeats)}
        print(f"KV speed-up at 60 s: {results['kv_cache']['60s']['speedup']:.1f}x",
              file=sys.stderr)
        print("peak memory (fresh subprocesses)", file=sys.stderr)
        mem = []
        api_cmd = [sys.executable, "-c", API_CHILD]
        r = run_child(api_cmd + ["-", str(style_path), a.checkpoint, str(out), str(a.threads)],
                      a.threads)
        mem.append({"child": "load only", "seconds": 0.0, "wall_s": r["wall_s"],
                    "peak_rss_mb": r["peak_rss_mb"], **json.loads(r["stdout"])})
        for s in (MID_S, a.long_s):
            r = run_child(api_cmd + [str(wavs[s]), str(style_path), a.checkpoint, str(out),
                                     str(a.threads)], a.threads)
            mem.append({"child": "API (python -c)", "seconds": s, "wall_s": r["wall_s"],
                        "peak_rss_mb": r["peak_rss_mb"], **json.loads(r["stdout"])})
            c = time_cli(wavs[s], style_path, a.checkpoint, out, 1, a.threads)
            mem.append({"child": "CLI", "seconds": s, "wall_s": c["median_s"],
                        "peak_rss_mb": c["peak_rss_mb"]})
        results["peak_memory"] = mem
    long_rows = [m for m in mem if m["seconds"] == a.long_s]
    results["goals_met"] = {
        "marginal_rtf": bool(rtf["api"]["marginal_rtf"] <= GOALS["marginal_rtf"]),
        "kv_speedup": bool(results["kv_cache"]["60s"]["speedup"] >= GOALS["kv_speedup"]),
        "peak_rss_10min": bool(a.long_s >= 600 and max(m["peak_rss_mb"] for m in long_rows)
                               / 1000 < GOALS["peak_rss_10min_gb"]),
    }
    dcfg = ckpt.config.decoder
    results["settings"] = {
        "command": _bench.command_line(__file__, sys.argv[1:] if argv is None else argv),
        **_bench.machine_info("date", "machine", "cpu", "torch", "torch_threads"),
        "loadavg_start": list(load_start), "loadavg_end": list(_bench.load_average()),
        "shared_machine_note": "the machine may be shared with other work (e.g. training)",
        "checkpoint": a.checkpoint, "checkpoint_sha256": ckpt.sha256,
        "audio_encoder": ckpt.config.audio.kind, "d_model": dcfg.d_model,
        "decoder_layers": dcfg.layers, "parameters": count_parameters(lm.network),
        "style": style_desc, "repeats": a.repeats, "long_s": a.long_s, "goals": GOALS,
    }
    _bench.write_report(a.out, "animate", markdown(results), results)
    print(json.dumps({"goals_met": results["goals_met"],
                      "marginal_rtf_api": rtf["api"]["marginal_rtf"],
                      "kv_speedup_60s": results["kv_cache"]["60s"]["speedup"],
                      "peak_rss_mb": {f"{m['child']} {m['seconds']:g}s": round(m["peak_rss_mb"])
                                      for m in mem}}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
