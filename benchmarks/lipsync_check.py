"""Lip sync over every real voice we have (issue 12 item 4): closure, opening and gap r.

Usage: ``python benchmarks/lipsync_check.py [--checkpoint CKPT] [--quick] [--out DIR]``
→ ``lipsync.md`` and ``lipsync.json`` (default ``docs/benchmarks``).

Voice groups and how each clip is animated (one fixed style per clip):

- ``librivox``: the five LibriVox clips of ``../shared/data/real/speech`` (one reader, no
  video), animated with the style extracted from ``talk_1.mp4`` as real_speech_check does;
  phones from ``*.phone.json``.
- ``grid_s1_heldout``: the held-out split of ``../shared/data/grid_s1``
  (:func:`grid_s1_validation_ids`: every 9th id in sorted order, 50 clips). Style: extracted
  from the reconstruction of the first id that is *not* held out (a seen speaker); the whole
  3 s clip is animated and scored against the front end's reconstruction of the same clip.
- ``grid_video``, ``mead``, ``web``: the clips of ``../shared/data/real/video`` with speech
  (GRID; MEAD; talk_1/talk_2, PC-AVS and SadTalker samples): style from the first half's
  reconstruction (as real_media_check), the whole clip's audio animated and scored against
  the whole clip's reconstruction (real_media_check scores the second half only; on the 3 s
  GRID clips that would leave out most bilabials).

Phone timings: LibriVox ``*.phone.json``; MEAD / PC-AVS / SadTalker ``../real/align/*.json``;
GRID clips from the corpus word alignments (``*.align``, 1/25000 s) through
:data:`GRID_WORDS` (ARPAbet of the 51 GRID words) and :func:`grid_word_phones` (a word's
phones share its time equally). GRID clips of ``real/video`` without an ``.align`` (and
talk_1/talk_2, which have none) get gap r only.

Measures, all on the inner-lip opening o(t) = [(y13 − y14)(t) − (y13 − y14)(template)] · 1000
(mm, vertex 13 / 14 = upper / lower inner-lip centre, 0 = the rest pose):

- closure (a), the project's: a /p b m/ is closed when min o over its frames ± one frame is
  ≤ ``CLOSED_MM`` = 0.5 mm (real_speech_check's definition);
- closure (b), relative: closed when that minimum is < ``REL_CLOSED`` = 35 % of the clip's
  open-vowel opening (mean o over the open-vowel frames);
- open / closed ratio (real_speech_check's): mean o over open vowels ÷ max(mean o over
  bilabials, 0.5 mm);
- open vowels closed (false closures): open vowels whose middle third never opens above
  ``CLOSED_MM`` (max o over those frames ≤ 0.5 mm), of all open vowels;
- gap r: Pearson r of the animation's inner-lip gap with the reconstruction's, and of the
  loudness envelope (RMS dB in 40 ms windows) with the reconstruction's (real_media_check);
- lip error (held-out GRID s1): mean over frames of the max over the face model's lip
  vertices of the L2 distance between the animation's and the reconstruction's motion, each
  relative to its own template (``metrics.lve``, mm).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench
from real_speech_check import BILABIALS, CLOSED_MM, OPEN_VOWELS, phone_frames

from stylespeaker.model.corpus import grid

REL_CLOSED = 0.35
"""Closure (b): closed when the opening is below this fraction of the open-vowel opening."""
BAR_CLOSURE = 0.85
BAR_GAP_MARGIN = 0.15
BAR_HELDOUT_GAP_R = 0.7
MEL_HELDOUT_LIP_ERROR_MM = 4.57
"""Held-out GRID s1 lip error of the mel checkpoint shipped before the Whisper model
(e881735c…, measured by this script on 2026-12-16): the issue's "today", fixed here so that
every later checkpoint is held to the same bar (25 % lower: ≤ 3.43 mm)."""
BAR_LIP_ERROR_CUT = 0.25

@dataclass(frozen=True)
class Phone:
    """One timed phone: ARPAbet ``symbol`` over [``start_s``, ``end_s``) seconds."""

    symbol: str
    start_s: float
    end_s: float


# ──────────────────────────────────────── timings ────────────────────────────────────────


def grid_s1_validation_ids(ids: Sequence[str] | None = None) -> list[str]:
    """The held-out grid_s1 clips (:func:`stylespeaker.model.corpus.grid.validation_ids`:
    every 9th id in sorted order). ``ids`` default: the stems of
    ``../shared/data/grid_s1/align/*.align`` (450 → 50 ids). Training must exclude these."""
    if ids is None:
        ids = [p.stem for p in (_bench.GRID_S1 / "align").glob("*.align")]
    return grid.validation_ids(ids)


read_grid_align = grid.read_align
grid_word_phones = grid.word_phones
decode_grid_name = grid.decode_name
GRID_WORDS = grid.WORDS
HOLDOUT_EVERY = grid.HOLDOUT_EVERY


def read_align_json(path: str | Path) -> list[Phone]:
    """The ``phones`` [[ARPAbet, start_s, end_s], ...] of a ``../real/align/<clip>.json``."""
    import json

    return [Phone(str(s), float(b), float(e))
            for s, b, e in json.loads(Path(path).read_text())["phones"]]


# ──────────────────────────────────────── scores ────────────────────────────────────────


def closure_scores(o: np.ndarray, phones: Sequence[Any], fps: float) -> dict[str, Any]:
    """Both closure definitions and the open / closed ratio of an opening curve.

    Args:
        o: (T,) inner-lip opening, mm, 0 = rest.
        phones: objects with ``symbol`` (ARPAbet, stress digits allowed), ``start_s``, ``end_s``.
        fps: frames/s of ``o``.

    Returns:
        bilabials, closed_abs, closed_rel (counts), closure_abs, closure_rel (rates; NaN
        without bilabials), mean_open_mm, mean_bilabial_mm, open_closed_ratio, o_p5_mm and
        o_p95_mm (percentiles of o over the clip), and bilabial_min_mm (min o over each
        bilabial's ± 1 frame window, in order), open_vowels and open_vowels_closed (open vowels
        whose middle third never opens above the closure threshold: false closures).
    """
    n = len(o)
    mins, bil, opn, vowel_mid = [], [], [], []
    for p in phones:
        sym = p.symbol.upper().rstrip("012")
        if sym in BILABIALS:
            mins.append(float(o[phone_frames(p.start_s, p.end_s, fps, n, pad=True)].min()))
            bil.append(phone_frames(p.start_s, p.end_s, fps, n))
        elif sym in OPEN_VOWELS:
            opn.append(phone_frames(p.start_s, p.end_s, fps, n))
            # the vowel's middle third: its edges may legitimately touch a closure
            third = (p.end_s - p.start_s) / 3
            vowel_mid.append(float(o[phone_frames(p.start_s + third, p.end_s - third, fps,
                                                  n)].max()))
    m_bil = float(o[np.concatenate(bil)].mean()) if bil else float("nan")
    m_open = float(o[np.concatenate(opn)].mean()) if opn else float("nan")
    closed_abs = [m <= CLOSED_MM for m in mins]
    # NaN comparisons are False: without open vowels no bilabial counts as closed by (b)
    closed_rel = [m < REL_CLOSED * m_open for m in mins]
    nan = float("nan")
    return {"bilabials": len(mins), "closed_abs": int(sum(closed_abs)),
            "closed_rel": int(sum(closed_rel)),
            "closure_abs": float(np.mean(closed_abs)) if mins else nan,
            "closure_rel": float(np.mean(closed_rel)) if mins and opn else nan,
            "mean_open_mm": m_open, "mean_bilabial_mm": m_bil,
            "open_closed_ratio": m_open / max(m_bil, CLOSED_MM),
            "o_p5_mm": float(np.percentile(o, 5)), "o_p95_mm": float(np.percentile(o, 95)),
            "bilabial_min_mm": mins, "open_vowels": len(vowel_mid),
            "open_vowels_closed": int(sum(m <= CLOSED_MM for m in vowel_mid))}


def opening_mm(vertices: np.ndarray, template: np.ndarray, scale: float) -> np.ndarray:
    """(T,) inner-lip opening in mm of (T, V, 3) ``vertices`` against their (V, 3)
    ``template`` (``scale`` = mm per vertex unit)."""
    rest = template[13, 1] - template[14, 1]
    return ((vertices[:, 13, 1] - vertices[:, 14, 1]) - rest).astype(np.float64) * scale


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson r of two equal-length curves (NaN when either is constant)."""
    if np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


# ──────────────────────────────────────── clips ────────────────────────────────────────


@dataclass
class Context:
    """What every clip's measurement needs: the model, its scale and the lip vertices."""

    lm: Any
    scale: float
    lips: np.ndarray
    fps: float

    def animate(self, audio: Any, style: Any) -> Any:
        from stylespeaker.adapt.animate import animate

        return animate(audio, [style], self.lm, on_warning=lambda _m: None)


def score_against(ctx: Context, pred: Any, gt: Any, speech: Any,
                  phones: Sequence[Any] | None) -> dict[str, Any]:
    """The row of one animated clip ``pred`` scored against a reconstruction ``gt``
    (MeshSequences at the same fps, frame 0 = time 0 of ``speech``)."""
    from real_media_check import loudness_r

    from stylespeaker.model import metrics as M

    t = min(pred.num_frames, gt.num_frames)
    o_pred = opening_mm(pred.vertices[:t], pred.template, ctx.scale)
    o_gt = opening_mm(gt.vertices[:t], gt.template, ctx.scale)
    pm = (pred.vertices[:t] - pred.template) * ctx.scale
    gm = (gt.vertices[:t] - gt.template) * ctx.scale
    row: dict[str, Any] = {
        "frames": t, "seconds": t / ctx.fps, "gap_r": pearson(o_pred, o_gt),
        "loudness_r": loudness_r(speech, o_gt, ctx.fps),
        "lip_error_mm": M.lve(gm, pm, ctx.lips),
    }
    if phones:
        row["model"] = closure_scores(o_pred, phones, ctx.fps)
        row["reconstruction"] = closure_scores(o_gt, phones, ctx.fps)
    return row


def video_phones(clip: Path) -> tuple[list[Phone] | None, str]:
    """The phones of a ``real/video`` clip (whole-clip times) and where they come from."""
    align = _bench.REAL / "align" / f"{clip.stem}.json"
    if align.is_file():
        return read_align_json(align), "real/align (pocketsphinx)"
    if clip.stem.startswith("grid_"):
        for a in (clip.with_suffix(".align"),
                  _bench.GRID_S1 / "align" / f"{clip.stem[5:]}.align"):
            if a.is_file():
                return grid_word_phones(read_grid_align(a)), f"GRID word alignment ({a.name})"
        return None, "none (GRID name decoded, no times)"
    return None, "none"


def video_row(ctx: Context, clip: Path) -> dict[str, Any]:
    """One ``real/video`` clip: style from the first half's reconstruction (as
    real_media_check), the whole clip's audio animated against the whole reconstruction (so
    that the 3 s GRID clips keep their bilabials, most of which lie in the first half)."""
    from stylespeaker.adapt.extract import extract_style
    from stylespeaker.reconstruction.audio import Audio
    from stylespeaker.reconstruction.video import extract_audio

    seq = _bench.reconstruct(clip, ctx.fps)
    samples, sr = extract_audio(clip, sr=ctx.lm.checkpoint.config.audio.sample_rate)
    # as real_media_check: the audio's time 0 is taken as the first video frame's
    speech = Audio(samples=samples[:int(round(seq.duration * sr))], sample_rate=sr,
                   source=str(clip))
    style = extract_style([seq.slice(0, seq.num_frames // 2)], ctx.lm, name=clip.stem)
    phones, source = video_phones(clip)
    pred = ctx.animate(speech, style)
    row = score_against(ctx, pred, seq, speech, phones)
    row.update(clip=clip.name, phones=source)
    # the same gap r with the file's audio–video offset removed (model.sync; mean style)
    from stylespeaker.model.sync import estimate_av_offset, lagged

    k = estimate_av_offset(seq, samples, sr, ctx.lm).frames
    o_gt, o_pred = lagged(opening_mm(seq.vertices, seq.template, ctx.scale),
                          opening_mm(pred.vertices, pred.template, ctx.scale), k)
    row.update(av_offset_frames=k, gap_r_synced=pearson(o_pred, o_gt))
    if clip.stem.startswith("grid_"):
        row["sentence"] = " ".join(decode_grid_name(clip.stem))
    return row


def heldout_rows(ctx: Context, ids: Sequence[str], style_id: str,
                 log: Callable[[str], None]) -> list[dict[str, Any]]:
    """The held-out grid_s1 clips, whole, each with the style of the s1 clip ``style_id``."""
    from stylespeaker.adapt.extract import extract_style
    from stylespeaker.reconstruction.audio import Audio
    from stylespeaker.reconstruction.video import extract_audio

    ref = _bench.reconstruct(_bench.GRID_S1 / "video" / f"{style_id}.mpg", ctx.fps)
    style = extract_style([ref], ctx.lm, name=f"grid_s1_{style_id}")
    rows = []
    for cid in ids:
        video = _bench.GRID_S1 / "video" / f"{cid}.mpg"
        gt = _bench.reconstruct(video, ctx.fps)
        samples, sr = extract_audio(video, sr=ctx.lm.checkpoint.config.audio.sample_rate)
        speech = Audio(samples=samples, sample_rate=sr, source=str(video))
        words = read_grid_align(_bench.GRID_S1 / "align" / f"{cid}.align")
        row = score_against(ctx, ctx.animate(speech, style), gt, speech, grid_word_phones(words))
        row.update(clip=cid, sentence=" ".join(w for w, _, _ in words),
                   phones="GRID word alignment")
        rows.append(row)
        log(f"grid_s1 {cid}: gap r {row['gap_r']:.3f} (loudness {row['loudness_r']:.3f}), "
            f"closure {row['model']['closed_abs']}/{row['model']['bilabials']}")
    return rows


def librivox_rows(ctx: Context, style: Any, wavs: Sequence[Path]) -> list[dict[str, Any]]:
    """The LibriVox clips (audio only): closure and ratio of the animation."""
    from stylespeaker.model.corpus.articulation import load_phone_json
    from stylespeaker.reconstruction.audio import load_audio

    rows = []
    for wav in wavs:
        phones = load_phone_json(wav.with_suffix(".phone.json"))
        au = load_audio(wav, ctx.lm.checkpoint.config.audio.sample_rate)
        seq = ctx.animate(au, style)
        o = opening_mm(seq.vertices, style.template, ctx.scale)
        rows.append({"clip": wav.stem, "frames": seq.num_frames, "seconds": au.duration,
                     "phones": "phone.json (pocketsphinx)",
                     "model": closure_scores(o, phones, ctx.fps)})
    return rows


# ──────────────────────────────────────── summary ────────────────────────────────────────


def group_summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pooled closure (bilabial counts summed over clips), mean ratio, gap r, loudness r and
    lip error of one voice group (NaN where no clip has the measure)."""
    def mean(key: str, sub: str | None = None) -> float:
        vals = [(r[sub][key] if sub else r[key]) for r in rows
                if (sub in r if sub else key in r)]
        vals = [v for v in vals if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

    out: dict[str, Any] = {"clips": len(rows)}
    for who in ("model", "reconstruction"):
        scored = [r[who] for r in rows if who in r]
        n = sum(s["bilabials"] for s in scored)
        ca, cr = sum(s["closed_abs"] for s in scored), sum(s["closed_rel"] for s in scored)
        nv = sum(s.get("open_vowels", 0) for s in scored)
        out[who] = {"clips_with_phones": len(scored), "bilabials": n,
                    "closed_abs": ca, "closed_rel": cr, "open_vowels": nv,
                    "open_vowels_closed": sum(s.get("open_vowels_closed", 0) for s in scored),
                    "closure_abs": ca / n if n else float("nan"),
                    "closure_rel": cr / n if n else float("nan"),
                    "open_closed_ratio": mean("open_closed_ratio", who)}
    for key in ("gap_r", "gap_r_synced", "loudness_r", "lip_error_mm"):
        out[key] = mean(key)
    return out


def bars(groups: dict[str, dict[str, Any]], rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The issue's bars that this benchmark measures, on today's numbers."""
    # the issue's "real clips" (today 0.660 vs 0.667 in real_media.md): those of real/video;
    # the held-out GRID s1 clips have their own bars
    video = [r for r in rows if r["group"] in VIDEO_GROUPS]
    gap_r = float(np.nanmean([r["gap_r"] for r in video]))
    loud_r = float(np.nanmean([r["loudness_r"] for r in video]))
    synced = [r["gap_r_synced"] for r in video if "gap_r_synced" in r]
    held = groups.get("grid_s1_heldout", {})
    return {
        "closure_abs_per_group": {g: {"value": s["model"]["closure_abs"],
                                      "met": bool(s["model"]["closure_abs"] >= BAR_CLOSURE)}
                                  for g, s in groups.items() if s["model"]["bilabials"]},
        "gap_r_over_video_clips": {"clips": len(video), "gap_r": gap_r, "loudness_r": loud_r,
                                   "needed": loud_r + BAR_GAP_MARGIN,
                                   "gap_r_synced": float(np.nanmean(synced)) if synced
                                   else float("nan"),
                                   "av_offsets": {r["clip"]: r.get("av_offset_frames")
                                                  for r in video},
                                   "met": bool(gap_r >= loud_r + BAR_GAP_MARGIN)},
        "heldout_gap_r": {"value": held.get("gap_r", float("nan")),
                          "met": bool(held.get("gap_r", 0.0) >= BAR_HELDOUT_GAP_R)},
        "heldout_lip_error_mm": {
            "value": held.get("lip_error_mm", float("nan")),
            "mel_baseline": MEL_HELDOUT_LIP_ERROR_MM,
            "target_at_most": (1 - BAR_LIP_ERROR_CUT) * MEL_HELDOUT_LIP_ERROR_MM,
            "met": bool(held.get("lip_error_mm", np.inf)
                        <= (1 - BAR_LIP_ERROR_CUT) * MEL_HELDOUT_LIP_ERROR_MM)},
    }


VIDEO_GROUPS = ("grid_video", "mead", "web")
"""The voice groups of ``../shared/data/real/video``."""


def video_group(clip: str) -> str:
    """The voice group of a ``real/video`` clip: grid_video, mead or web."""
    return "grid_video" if clip.startswith("grid_") else \
        "mead" if clip.startswith("mead_") else "web"


# ──────────────────────────────────────── the page ────────────────────────────────────────

GROUP_TEXT = {
    "librivox": "LibriVox, one reader, audio only (style of talk_1)",
    "grid_s1_heldout": "GRID s1 held-out split, whole clip (style of another s1 clip)",
    "grid_video": "GRID clips of real/video, 5 speakers",
    "mead": "MEAD actors",
    "web": "talk_1/talk_2, PC-AVS, SadTalker samples",
}


def _f(x: Any, fmt: str = ".2f") -> str:
    return "–" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, fmt)


def _closure_cells(s: dict[str, Any] | None) -> str:
    if not s or not s["bilabials"]:
        return "– | – | – | – | –"
    nv = s.get("open_vowels", 0)
    false = f"{s.get('open_vowels_closed', 0)} / {nv}" if nv else "–"
    return (f"{s['bilabials']} | {s['closed_abs']} ({_f(s['closure_abs'])}) | "
            f"{s['closed_rel']} ({_f(s['closure_rel'])}) | {false} | "
            f"{_f(s['open_closed_ratio'])}")


def _rec_cell(s: dict[str, Any] | None) -> str:
    if not s or not s["bilabials"]:
        return "–"
    return f"{s['closed_abs']} / {s['closed_rel']}"


def markdown(res: dict[str, Any]) -> str:
    """The page of a run's JSON ``res``."""
    s, b = res["settings"], res["bars"]
    lines = [
        "# Lip sync over every real voice (issue 12 item 4)", "",
        _bench.generated_by(s["command"], s["date"], f"{s['machine']}, torch {s['torch']}")
        + f"; checkpoint `{s['checkpoint']}` ({s['checkpoint_sha256'][:12]}…), "
        f"{s['fps']:g} fps, {s['threads']} threads, wall time {s['elapsed_s']:.0f} s.", "",
        "Definitions: `benchmarks/lipsync_check.py` (module docstring). o = inner-lip opening "
        "(vertex 13 − 14, minus the template's), mm. **closure (a)**: min o over the phone ± 1 "
        f"frame ≤ {CLOSED_MM} mm; **closure (b)**: that min < {REL_CLOSED:.0%} of the clip's "
        "mean open-vowel o; **open vowels closed**: open vowels whose middle third never opens "
        f"above {CLOSED_MM} mm (false closures), of all; "
        "**ratio**: mean open-vowel o ÷ max(mean bilabial o, 0.5 mm); "
        "**gap r**: r of the animation's o with the front end's reconstruction of the real "
        "mouth; **loudness r**: r of the RMS dB envelope (40 ms) with the same reconstruction; "
        "**lip error**: mean over frames of the max over the face model's lip vertices of the "
        "L2 distance between the animation's and the reconstruction's motion (each minus its "
        "own template), mm (`metrics.lve`).", "",
        f"Held-out GRID s1 split (`grid_s1_validation_ids()`): the ids of "
        f"`../shared/data/grid_s1/align/` in sorted order, every {HOLDOUT_EVERY}th from the "
        f"first (index 0, 9, 18, …): {s['heldout_count']} clips; training must exclude them. "
        f"Their style: the reconstruction of `{s['heldout_style_id']}` (the first id not held "
        "out). GRID phone times: the corpus word alignment, each word's ARPAbet "
        "(`GRID_WORDS`) sharing its span equally (a word-initial /b p/ = its first 1/n, the "
        "letter m's /m/ = its second half); bilabial words: bin, blue, by, place, please, "
        "the letters b, p, m.", "",
        "Voice groups and styles: `librivox` = the 5 LibriVox clips (audio only; style "
        "extracted from talk_1.mp4, as real_speech_check); `grid_s1_heldout` = the held-out "
        "split, whole 3 s clips; `grid_video`, `mead`, `web` = the clips of "
        "`../shared/data/real/video` (all have speech): style from the first half of the "
        "clip's own reconstruction, the whole clip animated and scored against the whole "
        "reconstruction (at the checkpoint's fps). Phones: `real/align/*.json` for MEAD, "
        "PC-AVS, SadTalker; GRID word alignments for grid_swwp2s and grid_bbaf2n (= grid_s1 "
        "bbaf2n); the other GRID clips (name decoded below, no times; pocketsphinx is not "
        "installed) and talk_1/talk_2 have no timings: gap r only.", "",
        "## Per voice group", "",
        "Closure pooled over the group's bilabials (count closed, rate); ratio, gap r, "
        "loudness r and lip error are means over the group's clips. *gap r in sync*: the "
        "real videos' gap r with the file's audio–video offset removed (`model.sync`, the "
        "mean training style as lip reader; the MEAD samples' audio is 5 frames late).", "",
        "| group | clips | p/b/m | closed (a) | closed (b) | open vowels closed | ratio | "
        "gap r | gap r in sync | loudness r | lip error mm | front end: closed (a) / (b) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for g, gs in res["groups"].items():
        lines.append(f"| {g}: {GROUP_TEXT[g]} | {gs['clips']} | "
                     f"{_closure_cells(gs['model'])} | "
                     f"{_f(gs['gap_r'], '.3f')} | {_f(gs.get('gap_r_synced'), '.3f')} | "
                     f"{_f(gs['loudness_r'], '.3f')} | "
                     f"{_f(gs['lip_error_mm'])} | {_rec_cell(gs['reconstruction'])} |")
    cg = b["closure_abs_per_group"]
    gr = b["gap_r_over_video_clips"]
    lines += [
        "", "## Bars of issue 12 (measured here)", "",
        f"- closure (a) ≥ {BAR_CLOSURE} on every voice group: " + "; ".join(
            f"{g} {_f(v['value'])} {'met' if v['met'] else '**missed**'}" for g, v in cg.items())
        + ".",
        f"- gap r ≥ loudness r + {BAR_GAP_MARGIN} on average over the {gr['clips']} clips "
        f"of real/video: {gr['gap_r']:.3f} vs {gr['loudness_r']:.3f} + {BAR_GAP_MARGIN} = "
        f"{gr['needed']:.3f}: {'met' if gr['met'] else '**missed**'} (per group: " + "; ".join(
            f"{g} {gs['gap_r']:.3f} vs {gs['loudness_r']:.3f}"
            for g, gs in res["groups"].items() if not np.isnan(gs["gap_r"])) + "). With each "
        "clip's audio–video offset removed (`model.sync`; offsets in frames: " + ", ".join(
            f"{c} {k:+d}" for c, k in gr.get("av_offsets", {}).items() if k)
        + f"; the others 0): gap r {_f(gr.get('gap_r_synced'), '.3f')}.",
        f"- held-out GRID s1 gap r ≥ {BAR_HELDOUT_GAP_R}: "
        f"{_f(b['heldout_gap_r']['value'], '.3f')}: "
        f"{'met' if b['heldout_gap_r']['met'] else '**missed**'}.",
        f"- held-out GRID s1 lip error ≤ {_f(b['heldout_lip_error_mm']['target_at_most'])} mm "
        f"(25 % below the mel checkpoint's {_f(b['heldout_lip_error_mm']['mel_baseline'])} "
        f"mm): {_f(b['heldout_lip_error_mm']['value'])} mm: "
        f"{'met' if b['heldout_lip_error_mm']['met'] else '**missed**'}.",
        "", "## Per clip", "",
        "| group | clip | s | phones | p/b/m | closed (a) | closed (b) | open vowels closed | "
        "ratio | gap r | AV offset, gap r in sync | loudness r | lip error mm | front end "
        "closed (a) / (b) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["clips"]:
        name = r["clip"] + (f" ({r['sentence']})" if "sentence" in r else "")
        sync = (f"{r['av_offset_frames']:+d}, {_f(r['gap_r_synced'], '.3f')}"
                if "gap_r_synced" in r else "–")
        lines.append(f"| {r['group']} | {name} | {r['seconds']:.2f} | {r['phones']} | "
                     f"{_closure_cells(r.get('model'))} | {_f(r.get('gap_r'), '.3f')} | {sync} | "
                     f"{_f(r.get('loudness_r'), '.3f')} | {_f(r.get('lip_error_mm'))} | "
                     f"{_rec_cell(r.get('reconstruction'))} |")
    return "\n".join(lines) + "\n\n"


# ──────────────────────────────────────── main ────────────────────────────────────────


def run(a: Any, log: Callable[[str], None]) -> dict[str, Any]:
    """Measure every group (``a.quick``: a few clips each) and return the JSON of the page."""
    from stylespeaker.adapt.extract import extract_style, load_model
    from stylespeaker.reconstruction.face_model import load_face_model

    lm = load_model(a.checkpoint, "cpu")
    ck = lm.checkpoint
    ctx = Context(lm=lm, scale=1000.0 if ck.units == "m" else 1.0,
                  lips=np.asarray(load_face_model().regions["lips"]), fps=float(ck.fps))
    t0 = time.perf_counter()
    wavs = sorted(p for p in _bench.REAL_SPEECH.glob("*.wav")
                  if p.with_suffix(".phone.json").is_file())
    talk_1 = extract_style([_bench.REAL_VIDEO / "talk_1.mp4"], lm, name="talk_1")
    all_ids = sorted(p.stem for p in (_bench.GRID_S1 / "align").glob("*.align"))
    held = grid_s1_validation_ids(all_ids)
    style_id = next(i for i in all_ids if i not in set(held))
    videos = [c for c in _bench.real_clips() if c.suffix != ".align"]
    if a.quick:
        wavs, held, videos = wavs[:1], held[:2], [v for v in videos
                                                 if v.stem in ("grid_swwp2s", "mead_m003")]
    rows = [{"group": "librivox", **r} for r in librivox_rows(ctx, talk_1, wavs)]
    log(f"librivox done ({time.perf_counter() - t0:.0f} s)")
    rows += [{"group": "grid_s1_heldout", **r} for r in heldout_rows(ctx, held, style_id, log)]
    for clip in videos:
        rows.append({"group": video_group(clip.stem), **video_row(ctx, clip)})
        log(f"{clip.name}: gap r {rows[-1]['gap_r']:.3f} (loudness "
            f"{rows[-1]['loudness_r']:.3f})")
    groups = {g: group_summary([r for r in rows if r["group"] == g]) for g in GROUP_TEXT
              if any(r["group"] == g for r in rows)}
    settings = {
        "command": _bench.command_line(__file__, a.argv),
        **_bench.machine_info("date", "machine", "torch"), "threads": a.threads,
        "checkpoint": a.checkpoint, "checkpoint_sha256": ck.sha256, "fps": ctx.fps,
        "closed_mm": CLOSED_MM, "rel_closed": REL_CLOSED, "heldout_every": HOLDOUT_EVERY,
        "heldout_count": len(held), "heldout_style_id": style_id,
        "video_clips": sum("gap_r" in r for r in rows), "quick": bool(a.quick),
        "elapsed_s": time.perf_counter() - t0,
    }
    return {"settings": settings, "groups": groups, "bars": bars(groups, rows),
            "heldout_ids": list(held), "clips": rows}


def json_safe(x: Any) -> Any:
    """``x`` with every NaN float replaced by None (strict JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return None if isinstance(x, float) and np.isnan(x) else x


def main(argv: list[str] | None = None) -> int:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True, threads=True)
    ap.add_argument("--quick", action="store_true", help="a few clips per group (for a test)")
    a = ap.parse_args(argv)
    a.argv = sys.argv[1:] if argv is None else argv
    a.checkpoint = _bench.checkpoint_or_default(a.checkpoint)
    a.threads = _bench.set_threads(a.threads)
    res = run(a, lambda m: print(m, file=sys.stderr, flush=True))
    page = a.out / "lipsync.md"
    _bench.write_report(a.out, "lipsync", _bench.with_notes(
        markdown(res), page, "<!-- notes -->", new="\n## Discussion\n\n(to be written)\n"),
        json_safe(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
