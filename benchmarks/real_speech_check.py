"""Lip closure and opening on real speech (issue 5 item 11).

Usage: ``python benchmarks/real_speech_check.py [--checkpoint CKPT] [--style STYLE.json]
[--out docs/benchmarks]``  → ``real_speech.md`` and ``real_speech.json``.

For each real recording ``../shared/data/real/speech/*.wav`` with its automatic phone
alignment (``*.phone.json``, ARPAbet, read with
:func:`stylespeaker.model.corpus.articulation.load_phone_json`), the model animates the audio
with one fixed style (default: extracted from ``../shared/data/real/video/talk_1.mp4`` with the
same checkpoint; ``--style`` overrides) and the output is scored on its **inner-lip opening**

    o(t) = [(y13 − y14)(t) − (y13 − y14)(template)] · 1000   (mm; vertices 13 / 14 = upper /
                                                              lower inner-lip centre)

i.e. the vertical inner-lip gap relative to the speaker's rest pose (0 = rest). Frame t is at
t / fps s; a phone [b, b + d) covers the frames whose time lies in it (the frame nearest its
centre when none does).

- **Closure rate** on /p b m/ (P, B, M): a bilabial counts as *closed* when the smallest o over
  its frames widened by one frame on each side ([b − 1/fps, b + d + 1/fps]) is
  ≤ ``CLOSED_MM`` = 0.5 mm, i.e. the lips come back to within 0.5 mm of the rest pose (or
  press past it). Why an absolute threshold on o rather than a fraction of each clip's range:
  a relative threshold calls the quietest part of any curve "closed", however small or large
  its motion, while the rest pose of the default face model has the lips together (template
  gap 0.3 mm) and the synthetic corpus the model learns from presses them 0.3–0.8 mm past
  contact on every p/b/m (``docs/articulation.md``); 0.5 mm is about the smallest parting one
  sees. The ± one frame allows a 33 ms timing error of the automatic alignment.
- **Open / closed ratio** = mean o over the frames of the open vowels ÷ max(mean o over the
  frames of the bilabials, ``CLOSED_MM``). The floor keeps the ratio finite and positive when
  the bilabials are closed (mean o ≤ 0.5 mm, possibly negative: pressed lips), so the ratio
  then reads "open-vowel opening in units of the closure threshold". Open vowels
  (ARPAbet, the set these files use: AA AE AH AO AW AY EH ER EY IH IY OW UH UW): ``OPEN_VOWELS``
  = AA AE AH AO AW AY EH (open and open-mid; AW/AY start open; AH includes the unstressed schwa
  because the files carry no stress digits).

Goals: closure ≥ 0.7 and ratio ≥ 2 (mean over clips). The same two numbers, computed the same
way, for references that give them a scale:

- ``template``: zero motion (o ≡ 0): closes every bilabial trivially, ratio 0 — closure alone
  is not enough, which is why the ratio is paired with it;
- ``energy``: a loudness-driven jaw: the audio's RMS in 40 ms windows centred on each frame,
  in dB, mapped linearly from its 10th…95th percentile over the clip to 0…``ENERGY_MM`` = 10 mm
  (clipped) — what a model that only follows loudness would do;
- ``articulation``: the synthetic corpus generator
  (:func:`~stylespeaker.model.corpus.articulation.articulate`, default ``SpeakerStyle()``,
  template identity, 20 ms visual lead) run on the clip's *true* phone alignment, gap measured
  on the face model — the kind of motion the default model is trained on (an upper reference:
  it is given the phones, the model only hears the audio).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

BILABIALS = ("P", "B", "M")
OPEN_VOWELS = ("AA", "AE", "AH", "AO", "AW", "AY", "EH")
CLOSED_MM = 0.5
ENERGY_MM = 10.0
GOALS = {"closure_rate": 0.7, "open_closed_ratio": 2.0}
METHODS = ("model", "articulation", "energy", "template")


def phone_frames(start: float, end: float, fps: float, n: int, pad: bool = False) -> np.ndarray:
    """Frames i (0…n−1) whose time i / fps lies in [start, end), or with ``pad`` in
    [start − 1/fps, end + 1/fps]; the frame nearest the centre when none does."""
    eps = 1e-9
    if pad:
        idx = np.arange(max(int(np.ceil(start * fps - 1 - eps)), 0),
                        min(int(np.floor(end * fps + 1 + eps)) + 1, n))
    else:
        idx = np.arange(max(int(np.ceil(start * fps - eps)), 0),
                        min(int(np.ceil(end * fps - eps)), n))
    if idx.size == 0:
        idx = np.array([int(np.clip(np.rint(0.5 * (start + end) * fps), 0, n - 1))])
    return idx


def score(o: np.ndarray, phones: list[Any], fps: float) -> dict[str, Any]:
    """Closure rate and open / closed ratio of an opening curve ``o`` (T,) in mm."""
    n = len(o)
    closed, bil_frames, open_frames = [], [], []
    for p in phones:
        sym = p.symbol.upper().rstrip("012")
        if sym in BILABIALS:
            w = phone_frames(p.start_s, p.end_s, fps, n, pad=True)
            closed.append(bool(o[w].min() <= CLOSED_MM))
            bil_frames.append(phone_frames(p.start_s, p.end_s, fps, n))
        elif sym in OPEN_VOWELS:
            open_frames.append(phone_frames(p.start_s, p.end_s, fps, n))
    bil = o[np.concatenate(bil_frames)] if bil_frames else np.zeros(0)
    opn = o[np.concatenate(open_frames)] if open_frames else np.zeros(0)
    m_bil = float(bil.mean()) if bil.size else float("nan")
    m_open = float(opn.mean()) if opn.size else float("nan")
    return {"bilabials": len(closed), "closed": int(sum(closed)),
            "closure_rate": float(np.mean(closed)) if closed else float("nan"),
            "mean_open_mm": m_open, "mean_bilabial_mm": m_bil,
            "open_closed_ratio": m_open / max(m_bil, CLOSED_MM),
            "o_p5_mm": float(np.percentile(o, 5)), "o_p95_mm": float(np.percentile(o, 95))}


def energy_opening(samples: np.ndarray, sr: int, fps: float, n: int) -> np.ndarray:
    """Loudness-driven opening (mm): RMS dB in 40 ms windows at the frame times, p10…p95 of
    the clip → 0…ENERGY_MM."""
    half = int(0.02 * sr)
    db = np.empty(n)
    for i in range(n):
        c = int(round(i / fps * sr))
        seg = samples[max(c - half, 0): c + half]
        db[i] = 10 * np.log10(float(np.mean(seg.astype(np.float64) ** 2)) + 1e-10) \
            if seg.size else -100.0
    lo, hi = np.percentile(db, 10), np.percentile(db, 95)
    return ENERGY_MM * np.clip((db - lo) / max(hi - lo, 1e-6), 0.0, 1.0)


def articulation_opening(phones: list[Any], fps: float, n: int, duration: float) -> np.ndarray:
    from stylespeaker.model.corpus.articulation import articulate, inner_lip_gap_mm
    from stylespeaker.model.corpus.styles import SpeakerStyle
    from stylespeaker.reconstruction.face_model import load_face_model

    fm = load_face_model()
    names = list(fm.shape_names)
    c = articulate(phones, SpeakerStyle(), fps=fps, duration_s=duration, rng=0,
                   face_model_shape_names=names, alphabet="arpabet")
    gap = inner_lip_gap_mm(c, names, face_model=fm)
    rest = inner_lip_gap_mm(np.zeros((1, len(names)), np.float32), names, face_model=fm)[0]
    o = gap - rest
    return np.pad(o, (0, max(n - len(o), 0)), mode="edge")[:n]


def mean_of(rows: list[dict[str, Any]], method: str, key: str) -> float:
    return float(np.nanmean([r[method][key] for r in rows]))


def markdown(rows: list[dict[str, Any]], summary: dict[str, Any], s: dict[str, Any]) -> str:
    yes = {True: "**yes**", False: "**no**"}
    lines = [
        "# Check: lip closure and opening on real speech", "",
        _bench.generated_by(s["command"], s["date"], f"{s['machine']}, torch {s['torch']}")
        + f". Checkpoint `{s['checkpoint']}` ({s['checkpoint_sha256'][:12]}…); style: "
        f"{s['style']}; α = 0.1.", "",
        "Speech: the five LibriVox clips of `../shared/data/real/speech/` (one adult reader, "
        "16 kHz) with their automatic ARPAbet phone alignments (`*.phone.json`; not checked "
        "by hand). Definitions (`benchmarks/real_speech_check.py`): opening "
        "o = (y13 − y14) − (y13 − y14)(template) in mm; a /p b m/ is **closed** when "
        f"min o over the phone ± one frame ≤ {CLOSED_MM} mm (within 0.5 mm of the rest pose, "
        "whose lips touch in the default face model); **ratio** = mean o over open-vowel "
        f"frames ({' '.join(OPEN_VOWELS)}) ÷ max(mean o over bilabial frames, {CLOSED_MM} mm). "
        "References, scored the same way: `articulation` = the synthetic corpus generator on "
        "the true phones (the kind of motion the model is trained on; it sees the phones, the "
        "model only the audio), `energy` = RMS loudness (dB, 10th…95th percentile) mapped to "
        f"0…{ENERGY_MM:g} mm, `template` = no motion.", "",
        "| clip | s | p/b/m | " + " | ".join(f"{m} closure / ratio" for m in METHODS)
        + " | model o p5…p95 mm |",
        "|---|---|---|" + "---|" * len(METHODS) + "---|",
    ]
    for r in rows:
        cells = [f"{r[m]['closure_rate']:.2f} / {r[m]['open_closed_ratio']:.2f}"
                 for m in METHODS]
        lines.append(f"| {r['clip']} | {r['seconds']:.2f} | {r['model']['bilabials']} | "
                     + " | ".join(cells) + f" | {r['model']['o_p5_mm']:.2f} … "
                     f"{r['model']['o_p95_mm']:.2f} |")
    cells = [f"**{summary[m]['closure_rate']:.2f} / {summary[m]['open_closed_ratio']:.2f}**"
             for m in METHODS]
    lines += [f"| **mean** | | {sum(r['model']['bilabials'] for r in rows)} | "
              + " | ".join(cells) + " | |", "",
              "Mean openings (mm, over clips) — open vowels / bilabials: " + "; ".join(
                  f"{m} {summary[m]['mean_open_mm']:.2f} / {summary[m]['mean_bilabial_mm']:.2f}"
                  for m in METHODS) + ".", "",
              f"Goals (model, mean over clips): closure ≥ {GOALS['closure_rate']}: "
              f"{yes[summary['goals_met']['closure_rate']]}; ratio ≥ "
              f"{GOALS['open_closed_ratio']:g}: "
              f"{yes[summary['goals_met']['open_closed_ratio']]}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True, threads=True)
    ap.add_argument("--style", default=None, help="STYLE.json (default: extract from talk_1)")
    a = ap.parse_args(argv)
    a.checkpoint = _bench.checkpoint_or_default(a.checkpoint)
    _bench.set_threads(a.threads)
    from stylespeaker.adapt.animate import animate
    from stylespeaker.adapt.extract import extract_style, load_model
    from stylespeaker.adapt.style_file import load_style
    from stylespeaker.model.corpus.articulation import load_phone_json
    from stylespeaker.reconstruction.audio import load_audio

    lm = load_model(a.checkpoint, "cpu")
    ckpt = lm.checkpoint
    scale = 1000.0 if ckpt.units == "m" else 1.0
    if a.style:
        style, style_desc = load_style(a.style), f"`{a.style}`"
    else:
        style = extract_style([_bench.REAL_VIDEO / "talk_1.mp4"], lm, name="talk_1")
        style_desc = ("extracted from `../shared/data/real/video/talk_1.mp4` (the front end, "
                      "then this checkpoint's style extractor)")
    tpl = style.template
    rows = []
    t0 = time.perf_counter()
    for wav in sorted(_bench.REAL_SPEECH.glob("*.wav")):
        pj = wav.with_suffix(".phone.json")
        if not pj.exists():
            continue
        phones = load_phone_json(pj)
        au = load_audio(wav, ckpt.config.audio.sample_rate)
        seq = animate(au, [style], lm, on_warning=lambda _m: None)
        fps, n = float(seq.fps), seq.num_frames
        v = seq.vertices
        o_model = ((v[:, 13, 1] - v[:, 14, 1]) - (tpl[13, 1] - tpl[14, 1])) * scale
        curves = {
            "model": o_model.astype(np.float64),
            "articulation": articulation_opening(phones, fps, n, au.duration),
            "energy": energy_opening(au.samples, au.sample_rate, fps, n),
            "template": np.zeros(n),
        }
        row = {"clip": wav.stem, "seconds": au.duration, "frames": n,
               **{m: score(c, phones, fps) for m, c in curves.items()}}
        rows.append(row)
        print(f"{wav.stem}: " + ", ".join(
            f"{m} {row[m]['closure_rate']:.2f}/{row[m]['open_closed_ratio']:.2f}"
            for m in METHODS), file=sys.stderr)
    if not rows:
        raise SystemExit(f"no .wav with a .phone.json in {_bench.REAL_SPEECH}")
    summary: dict[str, Any] = {m: {k: mean_of(rows, m, k) for k in (
        "closure_rate", "open_closed_ratio", "mean_open_mm", "mean_bilabial_mm")}
        for m in METHODS}
    summary["goals_met"] = {
        "closure_rate": bool(summary["model"]["closure_rate"] >= GOALS["closure_rate"]),
        "open_closed_ratio": bool(summary["model"]["open_closed_ratio"]
                                  >= GOALS["open_closed_ratio"])}
    settings = {
        "command": _bench.command_line(__file__, sys.argv[1:] if argv is None else argv),
        **_bench.machine_info("date", "machine", "torch"),
        "checkpoint": a.checkpoint, "checkpoint_sha256": ckpt.sha256, "style": style_desc,
        "style_template_gap_mm": float((tpl[13, 1] - tpl[14, 1]) * scale),
        "closed_mm": CLOSED_MM, "energy_mm": ENERGY_MM, "bilabials": list(BILABIALS),
        "open_vowels": list(OPEN_VOWELS), "goals": GOALS,
        "elapsed_s": time.perf_counter() - t0,
    }
    _bench.write_report(a.out, "real_speech", markdown(rows, summary, settings),
                        {"settings": settings, "summary": summary, "clips": rows})
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
