"""Figures for the README and docs from real outputs of the shipped model.

    .venv/bin/python benchmarks/demo_figures.py DEMO_OUT [--data CORPUS] [--checkpoint CKPT]

- ``docs/images/demo_frames.png``: shaded frames of the demo's animation (``DEMO_OUT`` is the
  folder ``stylespeaker demo`` wrote), every 0.4 s, with the time and inner-lip gap under each.
- ``docs/images/style_curves.png`` (with ``--data``, a corpus from ``corpus synth``): one
  Test-B sentence of an unseen speaker animated with that speaker's own style reference and
  with three other unseen speakers' references, inner-lip gap over time, against the ground
  truth — what the style does to the same speech.
- ``docs/images/inspect.png``: a copy of the demo's π heatmap and style map.

Shaded renders only (no photo texture), so the images contain nothing but our own meshes.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.mesh_sequence import MeshSequence
from stylespeaker.reconstruction.render import frame_camera, render_frames

IMAGES = _bench.IMAGES


def gap_mm(v: np.ndarray) -> np.ndarray:
    """Inner-lip gap (vertex 13 y − vertex 14 y) in mm for vertices (T, V, 3) in metres."""
    return (v[:, 13, 1] - v[:, 14, 1]) * 1000.0


def demo_frames(demo: Path, every_s: float = 0.4, count: int = 8, tile: int = 220) -> Path:
    seq = MeshSequence.load(demo / "animation.npz")
    step = max(1, int(round(every_s * seq.fps)))
    idx = list(range(0, seq.num_frames, step))[:count]
    v = seq.vertices[idx]
    cam = frame_camera(seq.vertices, margin=0.08, size=tile)
    imgs = render_frames(v, seq.faces, camera=cam, size=tile, supersample=2)
    imgs = imgs.cpu().numpy() if isinstance(imgs, torch.Tensor) else np.asarray(imgs)
    if imgs.dtype != np.uint8:
        imgs = np.clip(imgs * 255.0 if imgs.max() <= 1.0 else imgs, 0, 255).astype(np.uint8)
    g = gap_mm(seq.vertices)
    tiles = []
    for k, i in enumerate(idx):
        im = np.ascontiguousarray(imgs[k][..., :3])
        band = np.full((28, im.shape[1], 3), 255, np.uint8)
        cv2.putText(band, f"t={i / seq.fps:.1f}s gap {g[i]:.1f}mm", (6, 19),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA)
        tiles.append(np.vstack([im, band]))
    sheet = np.hstack(tiles)
    IMAGES.mkdir(parents=True, exist_ok=True)
    out = IMAGES / "demo_frames.png"
    cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return out


def style_curves(data: str, checkpoint: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stylespeaker.model.checkpoint import load_checkpoint
    from stylespeaker.model.datasets import open_dataset

    _bench.set_threads(1)
    ckpt = load_checkpoint(checkpoint)
    model = ckpt.build_model("cpu").eval()
    index = open_dataset(data)
    seqs = index.split("test-b")
    subjects = sorted({s.subject for s in seqs})
    first = {s: min((q for q in seqs if q.subject == s), key=lambda q: q.id) for s in subjects}
    target = sorted(q.id for q in seqs if q.subject == subjects[0]
                    and q.id != first[subjects[0]].id)[0]
    sample = index.load(target)
    audio = torch.as_tensor(sample.audio[None], dtype=torch.float32)
    tpl = torch.as_tensor(sample.template, dtype=torch.float32)
    t = np.arange(sample.vertices.shape[0]) / sample.info.fps
    fig, ax = plt.subplots(figsize=(9, 3.4), dpi=120)
    ax.plot(t, gap_mm(sample.vertices) - gap_mm(sample.template[None])[0], color="black",
            lw=2.2, label=f"ground truth ({subjects[0]})")
    for k, s in enumerate(subjects[:4]):
        ref = torch.as_tensor(index.load(first[s]).motion[None], dtype=torch.float32)
        with torch.no_grad():
            out = model.generate(audio, tpl, ref, num_frames=len(t))
        pred = out.vertices[0].numpy()
        label = f"own style ({s})" if k == 0 else f"style of {s}"
        ax.plot(t, gap_mm(pred) - gap_mm(sample.template[None])[0], lw=1.4 if k else 1.8,
                ls="-" if k == 0 else "--", label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("inner-lip opening (mm)")
    ax.set_title(f"{target}: the same speech in four unseen speakers' styles")
    ax.legend(fontsize=7, ncol=3, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = IMAGES / "style_curves.png"
    fig.savefig(out)
    return out


def main() -> None:
    ap = _bench.parser(__doc__, checkpoint=True)
    ap.add_argument("demo", type=Path)
    ap.add_argument("--data")
    args = ap.parse_args()
    print(demo_frames(args.demo))
    if (args.demo / "inspect.png").is_file():
        shutil.copyfile(args.demo / "inspect.png", IMAGES / "inspect.png")
        print(IMAGES / "inspect.png")
    if args.data:
        print(style_curves(args.data, _bench.checkpoint_or_default(args.checkpoint)))


if __name__ == "__main__":
    main()
