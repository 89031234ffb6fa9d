"""Real pseudo-speakers: style transformations of one real speaker's reconstructed motion
(``corpus pseudo-speakers``, issue 13; ``docs/corpus.md``).

    corpus_pseudo_speakers("grid_corpus/", "pseudo/", speakers=24)

A corpus built from real talking videos (``corpus grid``, ``corpus from-videos``) has real,
front-end-reconstructed motion but few speakers (GRID s1: one), so the style path never has to
tell real people apart. This writes ``speakers`` new subjects whose motion is the source
speaker's, transformed by a per-speaker :class:`PseudoStyle`:

- ``lower`` / ``upper``: amplitude of the lower face (lips, mouth, jaw) and of the upper face
  (brows, lids, forehead), as smooth per-vertex masks (no seam at a region's edge);
- ``width``: an extra factor on the lower face's x (left-right) motion: wide vs narrow
  articulation (spread and rounding);
- ``asymmetry``: one side of the lower face moves ``1 + a`` times, the other ``1 - a``;
- ``smoothing``: temporal Gaussian σ in frames (slurred vs crisp articulation).

motion' = S ⊙ G_σ * motion, with S (V, 3) the per-vertex factors. Scaling by positive factors
keeps the front end's convention that the motion sits at its rest bound somewhere, so each
pseudo-speaker looks like what the front end would give for a person with that manner. Every
pseudo-speaker gets its own random subset of the source's train and val sentences (test-a,
the held-out sentences, is never used), with the same audio (hard links when possible) and
phone timings, so the same sentence appears with several manners and only the reference
(another sentence of the same pseudo-speaker) tells the network which one to produce.
Not modelled: tempo (the audio would have to be stretched too) and held expression offsets,
which the front end puts into the neutral face (the style file's template), not the motion.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_dir, check_output
from stylespeaker.common.progress import Progress

from . import layout as L

GENERATOR = "stylespeaker.model.corpus.pseudo_speakers"
GENERATOR_VERSION = 1

LOWER_REGIONS = ("lips", "mouth", "jaw")
UPPER_REGIONS = ("eyebrows", "eyelids", "forehead", "eyes")


@dataclass(frozen=True)
class PseudoStyle:
    """One pseudo-speaker's transformation (factors are multiplicative, 1 = the source)."""

    lower: float
    upper: float
    width: float
    asymmetry: float
    smoothing: float
    rest: float = 0.0
    """Share ρ of the source's held expression r (:func:`source_rest`) left unscaled: the
    factors act on motion − ρr. 0 = the manner scales the held expression with the motion,
    1 = it is kept (``keep_rest``)."""


@dataclass(frozen=True)
class PseudoRanges:
    """Where :func:`draw_styles` draws from: log-uniform factors, uniform asymmetry/σ.

    The ranges cover the motion amplitude of the real clips of ``../shared/data/real/video``
    relative to GRID s1's median sentence (lower face 0.93–2.38×, its x motion 0.82–3.45×,
    i.e. width = x / lower 0.8–1.75×, upper face 0.5–2.35×; within s1's own sentences the
    lower face varies 0.89–1.22×, p10–p90), widened a little: docs/corpus.md."""

    lower: tuple[float, float] = (0.7, 2.4)
    upper: tuple[float, float] = (0.5, 2.4)
    width: tuple[float, float] = (0.75, 1.8)
    asymmetry: float = 0.25
    smoothing: tuple[float, float] = (0.0, 1.5)
    rest: tuple[float, float] = (0.0, 0.0)
    """ρ of :class:`PseudoStyle`, uniform; drawn only when the range is not a point, and after
    (or apart from) every other factor, so that the manners are those of the default ranges."""


def draw_styles(n: int, rng: np.random.Generator,
                ranges: PseudoRanges = PseudoRanges(),
                rest_rng: np.random.Generator | None = None) -> list[PseudoStyle]:
    """``n`` pseudo-styles drawn from ``ranges``.

    ρ (``ranges.rest``, when not a point) comes from ``rest_rng`` (default: ``rng`` after the
    other factors), so that with its own generator the manners, and every later draw from
    ``rng``, are those of the corpus without ρ: a rest range changes only the rests."""

    def logu(lo_hi: tuple[float, float]) -> float:
        return float(math.exp(rng.uniform(math.log(lo_hi[0]), math.log(lo_hi[1]))))

    styles = [PseudoStyle(lower=logu(ranges.lower), upper=logu(ranges.upper),
                          width=logu(ranges.width),
                          asymmetry=float(rng.uniform(-ranges.asymmetry, ranges.asymmetry)),
                          smoothing=float(rng.uniform(*ranges.smoothing))) for _ in range(n)]
    lo, hi = ranges.rest
    if hi > lo:
        g = rng if rest_rng is None else rest_rng
        return [replace(st, rest=float(g.uniform(lo, hi))) for st in styles]
    return [replace(st, rest=float(lo)) for st in styles]


def smooth_mask(indices: np.ndarray, faces: np.ndarray, num_vertices: int,
                iterations: int = 3) -> np.ndarray:
    """A region's indicator diffused over the mesh: (V,) in [0, 1], 1 inside the region and
    falling to 0 over ``iterations`` rings outside it."""
    m = np.zeros(num_vertices)
    m[indices] = 1.0
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    deg = np.bincount(edges[:, 0], minlength=num_vertices).astype(np.float64) + 1.0
    for _ in range(iterations):
        s = m.copy()
        np.add.at(s, edges[:, 0], m[edges[:, 1]])
        m = np.maximum(m, s / deg)
        m[indices] = 1.0
    return m


def region_masks(face_model: Any) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper): :func:`smooth_mask` of :data:`LOWER_REGIONS` and :data:`UPPER_REGIONS`
    of ``face_model``, (V,) each."""
    return tuple(smooth_mask(np.unique(np.concatenate([face_model.regions[r] for r in regs])),
                             face_model.faces, face_model.num_vertices)
                 for regs in (LOWER_REGIONS, UPPER_REGIONS))


def scale_field(style: PseudoStyle, template: np.ndarray, lower: np.ndarray,
                upper: np.ndarray) -> np.ndarray:
    """Per-vertex, per-axis factors S (V, 3) of ``style``.

    Args:
        template: (V, 3) the speaker's neutral face (for left/right: x relative to its
            median x, the face's midline). lower, upper: (V,) masks from :func:`smooth_mask`.
    """
    base = 1.0 + lower * (style.lower - 1.0) + upper * (style.upper - 1.0)
    x = template[:, 0] - np.median(template[:, 0])
    span = max(float(np.abs(x).max()), 1e-9)
    side = np.tanh(x / (0.15 * span))                          # −1 … 1 across the midline
    base = base * (1.0 + style.asymmetry * lower * side)
    S = np.repeat(base[:, None], 3, axis=1)
    S[:, 0] *= 1.0 + lower * (style.width - 1.0)
    return S


def gaussian_smooth(motion: np.ndarray, sigma: float) -> np.ndarray:
    """Temporal Gaussian blur of (T, V, 3) motion (σ in frames, edges reflected)."""
    if sigma < 0.05 or motion.shape[0] < 2:
        return motion.copy()
    r = int(math.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(motion, ((r, r), (0, 0), (0, 0)), mode="reflect" if motion.shape[0] > r
                 else "edge")
    out = np.zeros_like(motion, dtype=np.float64)
    for i, w in enumerate(k):
        out += w * pad[i: i + motion.shape[0]]
    return out


def transform_motion(motion: np.ndarray, style: PseudoStyle, field: np.ndarray,
                     about: np.ndarray | None = None) -> np.ndarray:
    """(T, V, 3) motion → the pseudo-speaker's: S ⊙ (G_σ * motion), or with ``about`` (V, 3)
    ``about + S ⊙ (G_σ * (motion − about))``: the manner then changes how the face moves
    around that rest, not the rest itself."""
    m = np.asarray(motion, np.float64)
    if about is None:
        return gaussian_smooth(m, style.smoothing) * field[None]
    return about[None] + gaussian_smooth(m - about[None], style.smoothing) * field[None]


def source_rest(src: Path, meta: dict[str, Any], template: np.ndarray) -> np.ndarray:
    """(V, 3) the source speaker's mean displacement from its template over its train
    sentences (every frame counts once): the rest that ``keep_rest`` leaves unscaled."""
    total, n = np.zeros_like(template), 0
    for uid in sorted(meta["splits"].get("train", [])):
        d = L.read_vertices(src / L.VERTICES_DIR / f"{uid}.npy", len(template)) - template
        total += d.sum(0)
        n += d.shape[0]
    return total / max(n, 1)


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def corpus_pseudo_speakers(source: str | os.PathLike[str], outdir: str | os.PathLike[str], *,
                           speakers: int = 24, train_per_speaker: int = 90,
                           val_per_speaker: int = 10, seed: int = 0,
                           ranges: PseudoRanges = PseudoRanges(), keep_rest: bool = False,
                           force: bool = False, progress: Progress | None = None) -> Path:
    """Write a corpus of ``speakers`` pseudo-speakers made from a one-speaker real corpus.

    Args:
        source: a corpus of ours with exactly one subject (``corpus grid`` output) and the
            project's face model (its regions give the masks).
        outdir: the new corpus (built in a temporary sibling, renamed at the end).
        speakers: number of pseudo-speakers (subjects ``<subject>_p00`` …).
        train_per_speaker, val_per_speaker: sentences each draws from the source's train and
            val splits (without replacement; capped at what the split has).
        seed: the styles' and subsets' generator seed (same seed → same corpus).
        keep_rest: scale the motion about the source's mean displacement
            (:func:`source_rest`) instead of about its template, so that the pseudo-speakers
            share the source's held expression and differ only in how they move. Without it
            a manner scales the held expression too, a cue that tells the pseudo-speakers
            apart but that real people hardly differ in (docs/corpus.md). Sets every
            speaker's ρ to 1; ``ranges.rest`` (ρ drawn per speaker) is the partial form.

    Returns:
        ``outdir``; its ``metadata.json`` lists each pseudo-speaker's :class:`PseudoStyle`.

    Raises:
        InputError: a source that is not one of our corpora, has several subjects or
            another face model; ``speakers < 1``; an existing output without ``force``.
    """
    from stylespeaker.reconstruction.face_model import load_face_model

    src = Path(source)
    meta = L.read_metadata(src / L.METADATA)
    if speakers < 1 or train_per_speaker < 1 or val_per_speaker < 0:
        raise InputError(src, "speakers and train_per_speaker must be >= 1")
    subjects = sorted({u["subject"] for u in meta["utterances"].values()})
    if len(subjects) != 1:
        raise InputError(src / L.METADATA, f"needs a one-speaker corpus, has {len(subjects)} "
                                           "subjects")
    subject = subjects[0]
    fm = load_face_model()
    fmeta = meta.get("face_model", {})
    if not isinstance(fmeta, dict) or fmeta.get("fingerprint") != fm.arrays.fingerprint():
        raise InputError(src / L.METADATA, "not made with this project's face model (its "
                                           "regions are needed)")
    template = L.read_templates(src / L.TEMPLATES)[subject].astype(np.float64)
    lower, upper = region_masks(fm)
    rng = np.random.default_rng(seed)
    styles = _corpus_styles(src, speakers, rng, seed, ranges, keep_rest)
    r = source_rest(src, meta, template) if any(st.rest > 0 for st in styles) else None
    pools = {s: sorted(meta["splits"].get(s, [])) for s in ("train", "val")}
    want = {"train": train_per_speaker, "val": val_per_speaker}
    out = check_output(outdir, force)
    has_phones = (src / L.PHONEMES_DIR).is_dir()
    utterances: dict[str, Any] = {}
    splits: dict[str, list[str]] = {s: [] for s in L.SPLITS}
    names = [f"{subject}_p{k:02d}" for k in range(speakers)]
    with atomic_dir(out, force) as tmp:
        for d in (L.WAV_DIR, L.VERTICES_DIR) + ((L.PHONEMES_DIR,) if has_phones else ()):
            (tmp / d).mkdir()
        for k, (name, style) in enumerate(zip(names, styles, strict=True)):
            field = scale_field(style, template, lower, upper)
            about = style.rest * r if r is not None and style.rest > 0 else None
            for split in ("train", "val"):
                pool = pools[split]
                n = min(want[split], len(pool))
                for uid in sorted(rng.choice(pool, size=n, replace=False).tolist()):
                    sid, info = _write_utterance(src, tmp, meta, uid, name, split, template,
                                                 style, field, has_phones, about)
                    utterances[sid] = info
                    splits[split].append(sid)
            if progress is not None:
                progress("speakers", k + 1, speakers)
        L.write_templates(tmp / L.TEMPLATES, {n: template.astype(np.float32) for n in names})
        L.write_faces(tmp, fm.faces, fm.arrays.template)
        L.write_json(tmp / L.METADATA, _metadata(
            src, meta, seed, ranges, has_phones, dict(zip(names, styles, strict=True)), subject,
            splits, utterances, keep_rest,
            partial=not keep_rest and any(st.rest > 0 for st in styles)))
    return out


def _corpus_styles(src: Path, speakers: int, rng: np.random.Generator, seed: int,
                   ranges: PseudoRanges, keep_rest: bool) -> list[PseudoStyle]:
    """The corpus's styles: ``ranges`` checked, ρ from a generator of its own (so the manners
    and sentence subsets stay the default's), ρ 1 for all with ``keep_rest``."""
    lo, hi = ranges.rest
    if not 0.0 <= lo <= hi <= 1.0:
        raise InputError(src, f"rest range ({lo:g}, {hi:g}) must satisfy 0 <= lo <= hi <= 1")
    if keep_rest and (lo, hi) != (0.0, 0.0):
        raise InputError(src, "keep_rest and a rest range exclude each other (keep_rest = "
                              "a rest of 1 for every speaker)")
    styles = draw_styles(speakers, rng, ranges, rest_rng=np.random.default_rng([seed, 1]))
    return [replace(st, rest=1.0) for st in styles] if keep_rest else styles


def _write_utterance(src: Path, tmp: Path, meta: dict[str, Any], uid: str, name: str,
                     split: str, template: np.ndarray, style: PseudoStyle, field: np.ndarray,
                     has_phones: bool, about: np.ndarray | None = None
                     ) -> tuple[str, dict[str, Any]]:
    """Write source utterance ``uid`` as pseudo-speaker ``name``'s: transformed vertices,
    linked audio and phones. Returns (sequence id, its ``utterances`` entry)."""
    sentence = str(meta["utterances"][uid].get("sentence", uid))
    sid = L.sequence_id(name, sentence)
    v = L.read_vertices(src / L.VERTICES_DIR / f"{uid}.npy", len(template))
    L.write_vertices(tmp / L.VERTICES_DIR / f"{sid}.npy",
                     template + transform_motion(v - template, style, field, about))
    _link(src / L.WAV_DIR / f"{uid}.wav", tmp / L.WAV_DIR / f"{sid}.wav")
    if has_phones and (src / L.PHONEMES_DIR / f"{uid}.json").is_file():
        _link(src / L.PHONEMES_DIR / f"{uid}.json", tmp / L.PHONEMES_DIR / f"{sid}.json")
    return sid, {"subject": name, "sentence": sentence, "split": split,
                 "source_utterance": uid,
                 "frames": int(meta["utterances"][uid].get("frames", 0)) or int(v.shape[0])}


def _metadata(src: Path, meta: dict[str, Any], seed: int, ranges: PseudoRanges,
              has_phones: bool, styles: dict[str, PseudoStyle], subject: str,
              splits: dict[str, list[str]], utterances: dict[str, Any],
              keep_rest: bool = False, partial: bool = False) -> dict[str, Any]:
    """``metadata.json`` of a pseudo-speaker corpus (docs/corpus.md)."""
    from ...reconstruction.reconstruct import tool_version

    files = {"wav": L.WAV_DIR, "vertices": L.VERTICES_DIR, "templates": L.TEMPLATES,
             "faces": L.FACES, "template_mesh": L.TEMPLATE_OBJ}
    if has_phones:
        files["phonemes"] = L.PHONEMES_DIR
    return {
        "format": L.FORMAT, "version": L.FORMAT_VERSION, "kind": "pseudo-speakers",
        "generator": {"name": GENERATOR, "version": GENERATOR_VERSION,
                      "tool_version": tool_version(), "seed": seed},
        "source": os.fspath(src), "dataset": meta.get("dataset", "pseudo-speakers"),
        "fps": float(meta["fps"]), "units": meta["units"],
        "sample_rate": meta["sample_rate"], "face_model": meta.get("face_model", {}),
        "files": files, "subjects": {"train": list(styles), "unseen": []},
        "transform": ("motion' = r + S ⊙ (G_σ * (motion − r)), r = the source's mean "
                      "displacement" if keep_rest else
                      "motion' = ρr + S ⊙ (G_σ * (motion − ρr)), r = the source's mean "
                      "displacement, ρ = the speaker's rest" if partial
                      else "motion' = S ⊙ (G_σ * motion)")
                     + "; S from lower/upper amplitude, lower-face width and left/right "
                       "asymmetry on smooth region masks",
        "keep_rest": keep_rest,
        "ranges": asdict(ranges),
        "speakers": {n: {"seen": True, "source_subject": subject, "style": asdict(s)}
                     for n, s in styles.items()},
        "splits": splits, "utterances": utterances,
    }


__all__ = ["PseudoRanges", "PseudoStyle", "corpus_pseudo_speakers", "draw_styles",
           "gaussian_smooth", "region_masks", "scale_field", "smooth_mask", "source_rest",
           "transform_motion"]
