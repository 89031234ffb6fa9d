"""Contact sheet of the face model: the template and every blendshape at weight 1.0.

Rendered with the project's renderer, smooth shaded, slightly turned (yaw 20°) so that depth
changes (pucker, funnel, jawForward, cheekPuff) are visible, and tinted by displacement
magnitude (skin colour at rest, orange-red at 6 mm or more) so that small shapes show too.
Also reports, per shape, the
largest displacement and the worst triangle (normal cosine and area ratio vs the template).

    .venv/bin/python benchmarks/contact_sheet.py   # writes docs/images/blendshapes.png,
                                                   # docs/images/showcase_frames.png
                                                   # and docs/benchmarks/blendshapes.md
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model
from stylespeaker.reconstruction.render import frame_camera, render_frames
from stylespeaker.reconstruction.showcase import showcase_sequence

TILE = 200
COLS = 8


def main() -> None:
    _bench.parser(__doc__).parse_args()  # no options; --help says what the script writes
    fm = load_face_model()
    names = ["neutral", *fm.shape_names]
    verts = torch.cat([fm.template[None], fm.template + fm.shapes])  # (1 + K, V, 3)
    yaw = math.radians(20)
    R = torch.tensor([[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0],
                      [-math.sin(yaw), 0, math.cos(yaw)]], dtype=torch.float32)
    posed = verts @ R.T
    cam = frame_camera(posed, size=TILE, margin=0.08)
    # tint by displacement magnitude (skin → orange-red at ≥ 6 mm) so that small shapes show
    mag = torch.cat([torch.zeros(1, fm.num_vertices), fm.shapes.norm(dim=-1)])
    t = (mag / 0.006).clamp(0, 1)[..., None]
    skin = torch.tensor([0.78, 0.66, 0.60])
    hot = torch.tensor([0.95, 0.35, 0.15])
    colors = skin * (1 - t) + hot * t
    imgs = render_frames(posed, fm.faces, camera=cam, size=TILE, supersample=2,
                         vertex_colors=colors).numpy()
    rows = math.ceil(len(names) / COLS)
    sheet = np.full((rows * (TILE + 18), COLS * TILE, 3), 255, np.uint8)
    for i, (name, img) in enumerate(zip(names, imgs, strict=True)):
        r, c = divmod(i, COLS)
        y0 = r * (TILE + 18)
        sheet[y0:y0 + TILE, c * TILE:(c + 1) * TILE] = img
        cv2.putText(sheet, name, (c * TILE + 4, y0 + TILE + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (20, 20, 20), 1, cv2.LINE_AA)
    out = _bench.IMAGES / "blendshapes.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))

    cos, ratio = fm.triangle_check(fm.template + fm.shapes)
    lines = ["# Blendshapes at weight 1.0", "",
             _bench.generated_by("benchmarks/contact_sheet.py") + ". Worst triangle per shape "
             "compared with the template: cosine between normals (< 0 would be a flipped "
             "triangle) and area ratio (near 0 would be degenerate). Tests require cosine > "
             "0.05 and ratio > 0.05.",
             "", "![blendshapes](../images/blendshapes.png)", "",
             "| shape | max displacement mm | worst normal cosine | smallest area ratio |",
             "|---|---|---|---|"]
    for k, name in enumerate(fm.shape_names):
        peak = float(fm.shapes[k].norm(dim=-1).max()) * 1000
        lines.append(f"| {name} | {peak:.1f} | {float(cos[k].min()):.2f} | "
                     f"{float(ratio[k].min()):.2f} |")
    _bench.write_text(_bench.DOCS / "blendshapes.md", "\n".join(lines) + "\n")
    print(f"wrote {out} ({len(names)} tiles)")
    showcase_strip(fm)


def showcase_strip(fm) -> None:
    """Eight frames of the demo's showcase (textured, head turning), as rendered in the mp4."""
    seq, poses = showcase_sequence()
    idx = np.linspace(0, seq.num_frames - 1, 10).round().astype(int)[1:-1]
    cam = frame_camera(seq.vertices, poses=poses, size=256)
    imgs = render_frames(seq.vertices[idx], fm.faces, camera=cam, poses=poses[idx], size=256,
                         uv=fm.arrays.uv, texture=astronaut_texture()).numpy()
    strip = np.concatenate(list(imgs), axis=1)
    out = _bench.IMAGES / "showcase_frames.png"
    cv2.imwrite(str(out), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
