"""Inspect styles against a checkpoint: primitive weights, nearest training speakers, plots.

    rows = inspect_styles(["alice.json", "bob.json"], "ckpt/")
    plot_styles(["alice.json", "bob.json"], "ckpt/", "styles.png")

Per style (:func:`inspect_styles`): π for Ŝ_g = S_r computed by *this* checkpoint's primitive
attention (equal to the file's π when the style was extracted with the same checkpoint; the
file's own π is reported as ``primitive_weights_file``), the top primitives, and the training
speakers whose style centres μ (the checkpoint's one-hot order) are nearest to S_r in
Euclidean distance.

:func:`plot_styles` writes one PNG with two panels: a π heatmap (styles × primitives) and a
style map — the first two principal components of the training speakers' centres μ, with
the given styles' S_r projected into the same plane and labelled.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stylespeaker.adapt.animate import StyleLike, resolve_styles
from stylespeaker.adapt.extract import load_model
from stylespeaker.adapt.style_file import StyleFile, check_compatible
from stylespeaker.common.errors import InputError
from stylespeaker.common.fileio import atomic_path, check_output
from stylespeaker.model.inference import CheckpointLike, InferenceModel


def _checked(styles: StyleLike | Sequence[StyleLike],
             im: InferenceModel) -> list[tuple[StyleFile, str, list[str]]]:
    ckpt = im.checkpoint
    out = []
    for style, where in resolve_styles(styles):
        w = check_compatible(style, where, sha256=ckpt.sha256, style_dim=ckpt.config.style.d_s,
                             primitives=ckpt.config.style.primitives,
                             num_vertices=ckpt.num_vertices)
        out.append((style, where, w))
    return out


def inspect_styles(styles: StyleLike | Sequence[StyleLike],
                   checkpoint: CheckpointLike | InferenceModel, top: int = 3,
                   device: str | torch.device = "cpu") -> list[dict[str, Any]]:
    """One JSON-ready dict per style.

    Keys: ``name``, ``source`` (file or name), ``checkpoint`` (the style's CheckpointRef as a
    dict), ``same_checkpoint`` (sha256 equal), ``warnings``, ``primitive_weights`` (π from this
    checkpoint), ``primitive_weights_file``, ``top_primitives`` ([{"index", "weight"}], the
    ``top`` largest, descending), ``nearest_speakers`` ([{"speaker", "distance"}], the ``top``
    nearest centres μ, ascending), ``style_norm``, ``frames`` (reference frames behind it).

    Raises:
        InputError: an unreadable or incompatible style, a bad checkpoint.
    """
    im = load_model(checkpoint, device)
    ckpt = im.checkpoint
    mu = ckpt.centres.double().cpu().numpy()
    rows = []
    for style, where, warnings in _checked(styles, im):
        pi = im.primitive_weights(style.speaker_style)
        order = np.argsort(-pi, kind="stable")[:top]
        dist = np.linalg.norm(mu - style.speaker_style[None], axis=1) if len(mu) else np.zeros(0)
        near = np.argsort(dist, kind="stable")[:top]
        c = style.checkpoint
        rows.append({
            "name": style.name, "source": where,
            "checkpoint": {"name": c.name, "sha256": c.sha256, "style_dim": c.style_dim,
                           "primitives": c.primitives},
            "same_checkpoint": c.sha256 == ckpt.sha256, "warnings": warnings,
            "primitive_weights": [float(x) for x in pi],
            "primitive_weights_file": [float(x) for x in style.primitive_weights],
            "top_primitives": [{"index": int(i), "weight": float(pi[i])} for i in order],
            "nearest_speakers": [{"speaker": ckpt.speakers[i], "distance": float(dist[i])}
                                 for i in near],
            "style_norm": float(np.linalg.norm(style.speaker_style)),
            "frames": style.frames,
        })
    return rows


def _pca_2d(fit: np.ndarray, *others: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Project ``fit`` and ``others`` onto the first two principal axes of ``fit``.

    Returns the projections and the explained variance ratio of the two axes. Fewer than two
    fitting points (or a rank-deficient set) leave the missing axes at 0.
    """
    mean = fit.mean(axis=0) if len(fit) else np.zeros(fit.shape[1])
    X = fit - mean
    axes = np.zeros((2, fit.shape[1]))
    ratio = np.zeros(2)
    if len(fit) >= 2:
        _, s, vt = np.linalg.svd(X, full_matrices=False)
        k = min(2, len(s))
        axes[:k] = vt[:k]
        total = float((s ** 2).sum())
        if total > 0:
            ratio[:k] = s[:k] ** 2 / total
    return [(a - mean) @ axes.T for a in (fit, *others)], ratio


def plot_styles(styles: StyleLike | Sequence[StyleLike],
                checkpoint: CheckpointLike | InferenceModel,
                out_png: str | os.PathLike[str], force: bool = False,
                device: str | torch.device = "cpu") -> Path:
    """Write a PNG with a π heatmap and a PCA style map (see the module docstring), atomically.

    Raises:
        InputError: existing output without ``force`` (checked first), an unwritable output,
            an unreadable or incompatible style, a bad checkpoint.
    """
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise InputError(out, "the plot is a PNG: use a .png output name")
    check_output(out, force)
    im = load_model(checkpoint, device)
    ckpt = im.checkpoint
    checked = _checked(styles, im)
    names = [s.name for s, _, _ in checked]
    pis = np.stack([im.primitive_weights(s.speaker_style) for s, _, _ in checked])
    S = np.stack([s.speaker_style for s, _, _ in checked])
    mu = ckpt.centres.double().cpu().numpy()
    if len(mu) >= 2:
        (pm, ps), ratio = _pca_2d(mu, S)
    else:   # no usable training centres: the map is the PCA of the given styles alone
        (ps, pm), ratio = _pca_2d(S, mu)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, e = pis.shape
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, max(4.0, 0.45 * n + 2.5)))
    img = ax1.imshow(pis, aspect="auto", cmap="viridis", vmin=0.0, vmax=max(float(pis.max()),
                                                                            1e-6))
    ax1.set_xticks(range(e))
    ax1.set_yticks(range(n), labels=names)
    ax1.set_xlabel("primitive")
    ax1.set_title("primitive weights π (Ŝ = S_r)")
    if n * e <= 200:
        for i in range(n):
            for j in range(e):
                ax1.text(j, i, f"{pis[i, j]:.2f}", ha="center", va="center", fontsize=7,
                         color="w" if pis[i, j] < 0.6 * pis.max() else "k")
    fig.colorbar(img, ax=ax1, fraction=0.046, pad=0.04)
    if len(pm):
        ax2.scatter(pm[:, 0], pm[:, 1], c="0.6", s=22, label="training speakers (μ)")
        if len(pm) <= 60:
            for (x, y), spk in zip(pm, ckpt.speakers, strict=True):
                ax2.annotate(spk, (x, y), fontsize=6, color="0.4", xytext=(2, 2),
                             textcoords="offset points")
    ax2.scatter(ps[:, 0], ps[:, 1], c="tab:red", s=45, marker="*", label="given styles (S_r)")
    for (x, y), name in zip(ps, names, strict=True):
        ax2.annotate(name, (x, y), fontsize=8, color="tab:red", xytext=(3, 3),
                     textcoords="offset points")
    ax2.set_xlabel(f"PC 1 ({100 * ratio[0]:.0f} %)")
    ax2.set_ylabel(f"PC 2 ({100 * ratio[1]:.0f} %)")
    ax2.set_title("style map (PCA of training centres)")
    ax2.legend(fontsize=7, loc="best")
    fig.suptitle(f"checkpoint {im.name} ({ckpt.sha256[:12]})", fontsize=9)
    fig.tight_layout()
    try:
        with atomic_path(out, force) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    """Plain-text tables of :func:`inspect_styles` rows (what ``inspect`` prints without
    ``--json``)."""
    lines = []
    for r in rows:
        lines.append(f"{r['name']}  ({r['source']}, {r['frames']} reference frames)")
        for w in r["warnings"]:
            lines.append(f"  warning: {w}")
        lines.append("  π: " + " ".join(f"{i}:{p:.3f}" for i, p in
                                         enumerate(r["primitive_weights"])))
        lines.append("  top primitives: " + ", ".join(f"#{t['index']} ({t['weight']:.3f})"
                                                       for t in r["top_primitives"]))
        lines.append("  nearest training speakers: " + ", ".join(
            f"{n['speaker']} ({n['distance']:.3f})" for n in r["nearest_speakers"]))
    return "\n".join(lines)


__all__ = ["format_table", "inspect_styles", "plot_styles"]
