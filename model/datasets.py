"""Datasets for training and evaluation: our corpora and FaceFormer-layout datasets.

    index = open_dataset("corpus/")                          # metadata.json → ours
    index = open_dataset("vocaset/", dataset="vocaset")      # FaceFormer layout, 60 → 30 fps
    train = TalkingFaceDataset(index, "train")
    sample = train[0]            # Sample: vertices (T, V, 3) float32, audio (N,) 16 kHz, template

Kinds (``docs/corpus.md``):
- ``synthetic`` (also what ``auto`` picks when ``metadata.json`` exists): our corpora, from
  ``corpus synth`` or ``corpus from-videos``; fps, units, splits from ``metadata.json``.
- ``vocaset``: 12 subjects, files ``<subject>_sentenceNN`` (split on the last ``_sentence``),
  60 fps scans of which every 2nd frame is kept (30 fps, as FaceFormer), metres. Splits from
  VOCA's subject split: train subjects' sentences 1-40 → train; val subjects' 21-40 → val;
  test subjects' 21-40 → test-b (they are unseen); other sentences belong to no split.
- ``biwi``: files ``<subject>_eNN`` (``F2_e01``), 25 fps, units ``"biwi"``. F2 F3 F4 M3 M4 M5:
  e01-e32 train, e33-e36 val, e37-e40 test-a; F1 F5 F6 F7 F8 M1 M2 M6: e37-e40 test-b.
- ``generic``: ``<subject>_<sentence>`` (split on the last ``_``), fps required, every
  sequence train unless a split file (JSON ``{"train": [ids], "val": [...], ...}``) is given.

Every problem is an :class:`InputError` naming the file (one line for the CLI).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import read_json

from .corpus import layout as L

KINDS = ("auto", "synthetic", "vocaset", "biwi", "generic")

VOCASET_TRAIN = tuple(f"FaceTalk_{s}_TA" for s in (
    "170728_03272", "170904_00128", "170725_00137", "170915_00223", "170811_03274",
    "170913_03279", "170904_03276", "170912_03278"))
"""VOCASET training subjects in VOCA's (and FaceFormer's one-hot) order."""
VOCASET_VAL = ("FaceTalk_170811_03275_TA", "FaceTalk_170908_03277_TA")
VOCASET_TEST = ("FaceTalk_170809_00138_TA", "FaceTalk_170731_00024_TA")
VOCASET_FPS = 60.0
"""Frame rate of VOCASET's vertex files; every 2nd frame is kept (30 fps)."""

BIWI_SEEN = ("F2", "F3", "F4", "M3", "M4", "M5")
"""BIWI train/val/Test-A subjects (FaceFormer's one-hot order)."""
BIWI_UNSEEN = ("F1", "F5", "F6", "F7", "F8", "M1", "M2", "M6")
"""BIWI Test-B subjects."""
BIWI_FPS = 25.0


@dataclass(frozen=True)
class SequenceInfo:
    """One sequence of a dataset (nothing loaded).

    Attributes:
        id: ``<subject>_<sentence>`` (the file stem).
        subject, sentence: parts of the id.
        wav: the audio file. vertices: the ``(T_src, V*3)`` ``.npy``.
        fps: frame rate of the loaded vertices (after ``frame_step``).
        units: ``"m"`` or the dataset's own (``"biwi"``).
        split: ``train``, ``val``, ``test-a``, ``test-b`` or None (in no split).
        frame_step: keep every n-th frame of the file (VOCASET: 2).
        frames: frames after ``frame_step`` (from the file's header).
    """

    id: str
    subject: str
    sentence: str
    wav: Path
    vertices: Path
    fps: float
    units: str
    split: str | None
    frame_step: int = 1
    frames: int = 0


@dataclass
class Sample:
    """A loaded sequence.

    Attributes:
        info: its :class:`SequenceInfo`.
        vertices: float32 (T, V, 3) in ``info.units``, T frames at ``info.fps``.
        template: float32 (V, 3) the subject's neutral face; motion = vertices − template.
        audio: float32 (N,) mono at ``sample_rate`` Hz (16000), starting at frame 0's time.
        sample_rate: Hz.
    """

    info: SequenceInfo
    vertices: np.ndarray
    template: np.ndarray
    audio: np.ndarray
    sample_rate: int

    @property
    def motion(self) -> np.ndarray:
        """(T, V, 3) vertices − template."""
        return self.vertices - self.template[None]


@dataclass
class DatasetIndex:
    """What :func:`open_dataset` found: sequences, templates, splits; load on demand.

    Attributes:
        root: the dataset folder. kind: ``synthetic`` or ``from-videos`` (our corpora, from
            ``metadata.json``), ``vocaset``, ``biwi`` or ``generic``.
        fps: frames/s of loaded vertices. units: vertex units.
        sequences: every sequence, sorted by id (including those in no split).
        templates: subject → float32 (V, 3).
        train_subjects: subjects in one-hot (style-centre) order.
        faces: int32 (F, 3) if the folder has a faces file, else None.
        metadata: ``metadata.json`` of our corpora, else None.
    """

    root: Path
    kind: str
    fps: float
    units: str
    sequences: list[SequenceInfo]
    templates: dict[str, np.ndarray]
    train_subjects: list[str]
    faces: np.ndarray | None = None
    metadata: dict[str, Any] | None = None
    sample_rate: int = L.SAMPLE_RATE
    _by_id: dict[str, SequenceInfo] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._by_id = {s.id: s for s in self.sequences}

    def __len__(self) -> int:
        return len(self.sequences)

    def __iter__(self) -> Iterator[SequenceInfo]:
        return iter(self.sequences)

    @property
    def num_vertices(self) -> int:
        return int(next(iter(self.templates.values())).shape[0])

    def split(self, name: str) -> list[SequenceInfo]:
        """Sequences of one split (``train``, ``val``, ``test-a``, ``test-b``)."""
        if name not in L.SPLITS:
            raise ValueError(f"unknown split {name!r}; one of {', '.join(L.SPLITS)}")
        return [s for s in self.sequences if s.split == name]

    def subjects(self, split: str | None = None) -> list[str]:
        """Sorted subjects (of one split, or all)."""
        seqs = self.sequences if split is None else self.split(split)
        return sorted({s.subject for s in seqs})

    def get(self, seq_id: str) -> SequenceInfo:
        try:
            return self._by_id[seq_id]
        except KeyError:
            raise InputError(self.root, f"no sequence {seq_id!r}") from None

    def load(self, seq: SequenceInfo | str, sample_rate: int | None = None) -> Sample:
        """Read one sequence's vertices (frame step applied), audio and template.

        Raises:
            InputError: unreadable or mismatched files.
        """
        info = self.get(seq) if isinstance(seq, str) else seq
        template = self.templates[info.subject]
        verts = L.read_vertices(info.vertices, template.shape[0])[::info.frame_step]
        rate = sample_rate or self.sample_rate
        audio, sr = L.read_wav(info.wav, rate)
        return Sample(info=info, vertices=np.ascontiguousarray(verts), template=template,
                      audio=audio, sample_rate=sr)


class TalkingFaceDataset:
    """Map-style dataset of one split (works with ``torch.utils.data.DataLoader``).

    Args:
        index: a :class:`DatasetIndex`.
        split: split name, or None for every sequence.
        sample_rate: audio rate returned (default 16000).

    ``dataset[i]`` is a :class:`Sample`; ``subject_index(s)`` the one-hot position of a
    training subject (``index.train_subjects``).
    """

    def __init__(self, index: DatasetIndex, split: str | None = "train",
                 sample_rate: int = L.SAMPLE_RATE) -> None:
        self.index = index
        self.items = list(index.sequences) if split is None else index.split(split)
        self.sample_rate = sample_rate
        self._onehot = {s: i for i, s in enumerate(index.train_subjects)}

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> Sample:
        return self.index.load(self.items[i], self.sample_rate)

    def subject_index(self, subject: str) -> int:
        """One-hot index of a training subject (KeyError for others)."""
        return self._onehot[subject]


# ------------------------------------------------------------------------------- scanning

def _need_dir(p: Path, what: str) -> None:
    if not p.exists():
        raise InputError(p, f"missing {what}")
    if not p.is_dir():
        raise InputError(p, f"{what} is not a folder")


def _scan_pairs(root: Path) -> dict[str, tuple[Path, Path]]:
    """stem → (wav, npy); every npy needs its wav and vice versa."""
    wav_dir, npy_dir = root / L.WAV_DIR, root / L.VERTICES_DIR
    _need_dir(wav_dir, "wav/ folder (FaceFormer layout: wav/ and vertices_npy/)")
    _need_dir(npy_dir, "vertices_npy/ folder (FaceFormer layout: wav/ and vertices_npy/)")
    wavs = {p.stem: p for p in wav_dir.iterdir()
            if p.suffix.lower() == ".wav" and not p.name.startswith(".")}
    npys = {p.stem: p for p in npy_dir.iterdir()
            if p.suffix == ".npy" and not p.name.startswith(".")}
    for stem in sorted(set(npys) - set(wavs)):
        raise InputError(npys[stem], f"vertices without audio: {L.WAV_DIR}/{stem}.wav is missing")
    for stem in sorted(set(wavs) - set(npys)):
        raise InputError(wavs[stem],
                         f"audio without vertices: {L.VERTICES_DIR}/{stem}.npy is missing")
    if not wavs:
        raise InputError(npy_dir, "no sequences (no .npy files with matching wav/ files)")
    return {s: (wavs[s], npys[s]) for s in sorted(wavs)}


def _templates(root: Path, subjects: Sequence[str],
               used_by: dict[str, Path]) -> dict[str, np.ndarray]:
    p = root / L.TEMPLATES
    if not p.is_file():
        raise InputError(p, "missing templates.pkl (dict subject -> (V, 3) neutral face)")
    t = L.read_templates(p)
    for s in subjects:
        if s not in t:
            raise InputError(p, f"no template for subject {s!r} (needed by {used_by[s]})")
    return {s: t[s] for s in sorted(set(subjects))}


def _frames(npy: Path, template: np.ndarray, subject: str, step: int) -> int:
    shape = L.vertices_shape(npy)
    V = template.shape[0]
    if len(shape) == 3 and shape[2] == 3:
        shape = (shape[0], shape[1] * 3)
    if len(shape) != 2 or shape[0] < 1:
        raise InputError(npy, f"expected shape (T, V*3), got {shape}")
    if shape[1] != 3 * V:
        raise InputError(npy, f"rows have {shape[1]} values but the template of {subject!r} "
                              f"has {V} vertices (needs {3 * V})")
    return (shape[0] + step - 1) // step


def _split_name(stem: str, kind: str, path: Path) -> tuple[str, str]:
    if kind == "vocaset":
        i = stem.rfind("_sentence")
        if i <= 0:
            raise InputError(path, "VOCASET file names are <subject>_sentenceNN")
        return stem[:i], stem[i + 1:]
    if kind == "biwi":
        m = re.fullmatch(r"(.+)_(e\d+)", stem)
        if not m:
            raise InputError(path, "BIWI file names are <subject>_eNN (e.g. F2_e01)")
        return m.group(1), m.group(2)
    i = stem.rfind("_")
    if i <= 0 or i == len(stem) - 1:
        raise InputError(path, "file names must be <subject>_<sentence>")
    return stem[:i], stem[i + 1:]


def _number(sentence: str) -> int:
    m = re.search(r"(\d+)$", sentence)
    return int(m.group(1)) if m else -1


def _vocaset_split(subject: str, sentence: str, path: Path) -> str | None:
    n = _number(sentence)
    if subject in VOCASET_TRAIN:
        return "train" if 1 <= n <= 40 else None
    if subject in VOCASET_VAL:
        return "val" if 21 <= n <= 40 else None
    if subject in VOCASET_TEST:
        return "test-b" if 21 <= n <= 40 else None
    raise InputError(path, f"{subject!r} is not one of VOCASET's 12 subjects "
                           "(use --dataset generic for other data)")


def _biwi_split(subject: str, sentence: str, path: Path) -> str | None:
    n = _number(sentence)
    if subject in BIWI_SEEN:
        return ("train" if 1 <= n <= 32 else "val" if 33 <= n <= 36
                else "test-a" if 37 <= n <= 40 else None)
    if subject in BIWI_UNSEEN:
        return "test-b" if 37 <= n <= 40 else None
    raise InputError(path, f"{subject!r} is not one of BIWI's 14 subjects "
                           "(use --dataset generic for other data)")


def _read_split_file(path: Path) -> dict[str, str]:
    """id → split from a JSON ``{"train": [...], "val": [...], "test-a": [...], ...}``."""
    obj = read_json(path, "split file")
    if not isinstance(obj, dict):
        raise InputError(path, "expected an object split -> list of sequence ids")
    out: dict[str, str] = {}
    for split, ids in obj.items():
        if split not in L.SPLITS:
            raise InputError(path, f"unknown split {split!r}; one of {', '.join(L.SPLITS)}")
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise InputError(path, f"split {split!r} must be a list of sequence ids")
        for i in ids:
            if i in out:
                raise InputError(path, f"{i!r} is in two splits ({out[i]}, {split})")
            out[i] = split
    return out


def _check_num(root: Path, what: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
        raise InputError(root, f"{what} must be a positive number, got {v!r}")
    return float(v)


def open_dataset(path: str | os.PathLike[str], dataset: str = "auto", *,
                 fps: float | None = None, units: str | None = None,
                 split_file: str | os.PathLike[str] | None = None) -> DatasetIndex:
    """Index a dataset folder and validate it (headers only; nothing big is read).

    Args:
        path: the folder (FaceFormer layout, plus ``metadata.json`` for our corpora).
        dataset: ``auto`` (``metadata.json`` → ``synthetic``, otherwise an error asking for the
            kind), ``synthetic``, ``vocaset``, ``biwi`` or ``generic``.
        fps: frames/s of the vertex files; required for ``generic``, overrides the VOCASET
            (60) / BIWI (25) rates of the files (VOCASET still keeps every 2nd frame).
        units: vertex units for ``generic`` (default ``"m"``).
        split_file: JSON split file (``generic``; default ``<path>/splits.json`` if present).

    Returns:
        A :class:`DatasetIndex`.

    Raises:
        InputError: missing folder, ``wav/`` or ``vertices_npy/``; a vertex file without its
            wav or the reverse; a file name the kind cannot parse; a subject missing from
            ``templates.pkl``; a vertex file whose V*3 differs from its template; a pickle
            holding anything but arrays; a bad ``metadata.json``.
        ValueError: an unknown ``dataset`` kind.
    """
    if dataset not in KINDS:
        raise ValueError(f"unknown dataset kind {dataset!r}; one of {', '.join(KINDS)}")
    root = Path(path)
    if not root.exists():
        raise InputError(root, "dataset folder not found")
    if not root.is_dir():
        raise InputError(root, "not a folder")
    if dataset == "auto":
        if not (root / L.METADATA).is_file():
            raise InputError(root, "no metadata.json; give the dataset kind "
                                   "(--dataset vocaset|biwi|generic)")
        dataset = "synthetic"
    if dataset == "synthetic":
        return _open_ours(root)
    return _open_faceformer(root, dataset, fps, units, split_file)


def _kind_rates(root: Path, kind: str, fps: float | None,
                units: str | None) -> tuple[float, int, str, list[str]]:
    """(file fps, frame step, units, one-hot subject order) of a FaceFormer-layout kind
    (the generic kind's order comes from its train split later)."""
    if kind == "vocaset":
        src_fps = _check_num(root, "fps", fps) if fps is not None else VOCASET_FPS
        return src_fps, 2, "m", list(VOCASET_TRAIN)
    if kind == "biwi":
        src_fps = _check_num(root, "fps", fps) if fps is not None else BIWI_FPS
        return src_fps, 1, "biwi", list(BIWI_SEEN)
    if fps is None:
        raise InputError(root, "generic datasets need their frame rate (--fps)")
    return _check_num(root, "fps", fps), 1, units or "m", []


def _kind_splits(root: Path, kind: str, pairs: dict[str, tuple[Path, Path]],
                 names: dict[str, tuple[str, str]],
                 split_file: str | os.PathLike[str] | None) -> dict[str, str | None]:
    """stem → split: VOCA's / BIWI's subject rules, or (generic) a split file, else train."""
    if kind != "generic":
        rule = _vocaset_split if kind == "vocaset" else _biwi_split
        return {stem: rule(*names[stem], pairs[stem][1]) for stem in pairs}
    sf = Path(split_file) if split_file is not None else root / "splits.json"
    if split_file is None and not sf.is_file():
        return dict.fromkeys(pairs, "train")
    given = _read_split_file(sf)
    for i in sorted(set(given) - set(pairs)):
        raise InputError(sf, f"lists {i!r}, which has no files")
    return {stem: given.get(stem) for stem in pairs}


def _open_faceformer(root: Path, kind: str, fps: float | None, units: str | None,
                     split_file: str | os.PathLike[str] | None) -> DatasetIndex:
    """VOCASET, BIWI or generic: subjects, sentences and splits from the file names."""
    pairs = _scan_pairs(root)
    src_fps, step, unit, order = _kind_rates(root, kind, fps, units)
    names = {stem: _split_name(stem, kind, npy) for stem, (_, npy) in pairs.items()}
    splits = _kind_splits(root, kind, pairs, names, split_file)
    used_by = {}
    for stem, (subject, _) in names.items():
        used_by.setdefault(subject, pairs[stem][1])
    templates = _templates(root, list(used_by), used_by)
    seqs = []
    for stem, (wav, npy) in pairs.items():
        subject, sentence = names[stem]
        frames = _frames(npy, templates[subject], subject, step)
        seqs.append(SequenceInfo(id=stem, subject=subject, sentence=sentence, wav=wav,
                                 vertices=npy, fps=src_fps / step, units=unit,
                                 split=splits[stem], frame_step=step, frames=frames))
    if kind == "generic":
        order = sorted({s.subject for s in seqs if s.split == "train"})
    else:
        present = {s.subject for s in seqs}
        order = [s for s in order if s in present]
    return DatasetIndex(root=root, kind=kind, fps=src_fps / step, units=unit,
                        sequences=seqs, templates=templates, train_subjects=order,
                        faces=L.read_faces(root))


def _open_ours(root: Path) -> DatasetIndex:
    """Our corpora: ``metadata.json`` gives fps, units, subjects, splits per utterance."""
    mpath = root / L.METADATA
    meta = L.read_metadata(mpath)
    pairs = _scan_pairs(root)
    fps, unit = float(meta["fps"]), str(meta["units"])
    utts: dict[str, Any] = meta["utterances"]
    for stem in pairs:
        if stem not in utts:
            raise InputError(pairs[stem][1], f"not listed in {L.METADATA}")
    for uid in utts:
        if uid not in pairs:
            raise InputError(mpath, f"lists {uid!r} but {L.VERTICES_DIR}/{uid}.npy and "
                                    f"{L.WAV_DIR}/{uid}.wav are missing")
    split_of: dict[str, str] = {}
    for split, ids in meta["splits"].items():
        if split not in L.SPLITS or not isinstance(ids, list):
            raise InputError(mpath, f"bad split {split!r}")
        for i in ids:
            if i not in utts:
                raise InputError(mpath, f"split {split!r} lists unknown sequence {i!r}")
            split_of[i] = split
    used_by: dict[str, Path] = {}
    for uid, u in utts.items():
        if not isinstance(u, dict) or not isinstance(u.get("subject"), str):
            raise InputError(mpath, f"utterance {uid!r} has no subject")
        used_by.setdefault(u["subject"], pairs[uid][1])
    templates = _templates(root, list(used_by), used_by)
    seqs = []
    for uid in sorted(utts):
        u = utts[uid]
        wav, npy = pairs[uid]
        frames = _frames(npy, templates[u["subject"]], u["subject"], 1)
        seqs.append(SequenceInfo(id=uid, subject=u["subject"],
                                 sentence=str(u.get("sentence", uid)), wav=wav, vertices=npy,
                                 fps=fps, units=unit, split=split_of.get(uid), frames=frames))
    subjects = meta.get("subjects", {})
    order = list(subjects.get("train", [])) if isinstance(subjects, dict) else []
    if not order:
        order = sorted({s.subject for s in seqs if s.split == "train"})
    fm = meta.get("face_model", {})
    nv = fm.get("num_vertices") if isinstance(fm, dict) else None
    if nv is not None:
        for s, t in templates.items():
            if t.shape[0] != nv:
                raise InputError(root / L.TEMPLATES, f"template of {s!r} has {t.shape[0]} "
                                 f"vertices, metadata.json says {nv}")
    kind = meta.get("kind") if meta.get("kind") in ("synthetic", "from-videos") else "synthetic"
    return DatasetIndex(root=root, kind=kind, fps=fps, units=unit, sequences=seqs,
                        templates=templates, train_subjects=order, faces=L.read_faces(root),
                        metadata=meta)


def concat_datasets(indexes: Sequence[DatasetIndex]) -> DatasetIndex:
    """One index over several corpora, trained on together (``train A B``).

    The corpora must share the fps, units, vertex count and (where both have one) the faces;
    subjects and sequence ids must be distinct. Splits are kept; the one-hot speaker order is
    the first corpus's training speakers, then the second's, ...; ``root`` and ``metadata``
    (face model id) are the first corpus's; ``kind`` is ``mixed`` unless all agree.

    Raises:
        InputError: naming the corpus that differs, or a subject / sequence id found twice.
    """
    if not indexes:
        raise ValueError("no datasets to concatenate")
    first = indexes[0]
    subjects: dict[str, Path] = {}
    seqs: list[SequenceInfo] = []
    for ix in indexes:
        for what, a, b in (("fps", ix.fps, first.fps), ("units", ix.units, first.units),
                           ("vertex count", ix.num_vertices, first.num_vertices)):
            if a != b:
                raise InputError(ix.root, f"{what} {a} differs from {first.root}'s ({b})")
        if ix.faces is not None and first.faces is not None and not np.array_equal(
                ix.faces, first.faces):
            raise InputError(ix.root, f"its triangles differ from {first.root}'s")
        for s in ix.templates:
            if s in subjects:
                raise InputError(ix.root, f"subject {s!r} is also in {subjects[s]}")
            subjects[s] = ix.root
        seqs.extend(ix.sequences)
    kinds = {ix.kind for ix in indexes}
    return DatasetIndex(
        root=first.root, kind=kinds.pop() if len(kinds) == 1 else "mixed", fps=first.fps,
        units=first.units, sequences=sorted(seqs, key=lambda s: s.id),
        templates={k: v for ix in indexes for k, v in ix.templates.items()},
        train_subjects=[s for ix in indexes for s in ix.train_subjects],
        faces=first.faces, metadata=first.metadata, sample_rate=first.sample_rate)


__all__ = ["BIWI_SEEN", "BIWI_UNSEEN", "KINDS", "VOCASET_TEST", "VOCASET_TRAIN", "VOCASET_VAL",
           "DatasetIndex", "Sample", "SequenceInfo", "TalkingFaceDataset", "concat_datasets",
           "open_dataset"]
