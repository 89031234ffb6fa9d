"""Retargeting speed (issue 14's bar): 60 s of animation onto a 50k-vertex head on 2 cores.

    .venv/bin/python benchmarks/bench_retarget.py            # → docs/benchmarks/retarget.md/.json

The head is made from the face model itself (no third-party mesh): its template subdivided
three times (29 k vertices) plus a neck/scalp skirt extruded backwards from the face's outer
boundary (to ≈ 50 k vertices), with the landmarks picked as a user would (the head vertex
nearest each documented point). The animation is 1800 frames (60 s at 30 fps) of random rig
weights. Timed: ``plan_retarget`` (registration + embedding, once per head) and
``RetargetPlan.apply`` (the per-frame transfer), best of ``--repeats``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

BAR_S = 10.0
"""The bar: 60 s onto a 50k-vertex head in at most 10 s (registration included)."""
FRAMES = 1800


def head_mesh(template: np.ndarray, faces: np.ndarray, rings: int = 80,
              per_edge: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The face model subdivided three times plus a skirt of ``rings`` rings extruded
    backwards (and outwards) from its outer boundary: (vertices, faces), metres."""
    import trimesh

    v, f = template.astype(np.float64), faces.astype(np.int64)
    for _ in range(3):
        v, f = trimesh.remesh.subdivide(v, f)
    from stylespeaker.reconstruction.face_geometry import boundary_loops

    loop = v[max(boundary_loops(f), key=len)]   # the face's outer boundary
    pts = np.concatenate([loop[i] + (loop[(i + 1) % len(loop)] - loop[i]) * (j / per_edge)
                          for i in range(len(loop)) for j in range(per_edge)]).reshape(-1, 3)
    centre, L, n0 = loop.mean(0), len(pts), len(v)
    skirt = np.concatenate([pts + [0, 0, -0.003 * k] + (pts - centre) * [1, 1, 0] * 0.006 * k
                            for k in range(1, rings)])
    tri = []
    for k in range(rings - 2):
        a = n0 + k * L + np.arange(L)
        b = n0 + k * L + (np.arange(L) + 1) % L
        tri += [np.c_[a, a + L, b], np.c_[b, a + L, b + L]]
    return np.concatenate([v, skirt]), np.concatenate([f, *tri])


def measure(repeats: int) -> dict[str, Any]:
    from scipy.spatial import cKDTree

    from stylespeaker.adapt import retarget as RT
    from stylespeaker.reconstruction.face_model import build_face_model_arrays
    from stylespeaker.reconstruction.mesh_sequence import MeshSequence

    fm = build_face_model_arrays()
    rng = np.random.default_rng(0)
    c = np.clip(rng.random((FRAMES, len(fm.shape_names))) * 0.3, 0, 1).astype(np.float32)
    seq = MeshSequence(fm.template[None] + np.einsum("tk,kvc->tvc", c, fm.shapes), fm.faces,
                       30.0, fm.template)
    hv, hf = head_mesh(fm.template, fm.faces)
    target = RT.TargetMesh(hv, hf)
    _, idx = cKDTree(hv).query(fm.template[list(RT.LANDMARK_POINTS.values())])
    lm = dict(zip(RT.LANDMARK_POINTS, (int(i) for i in idx), strict=True))
    plan_s, apply_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan = RT.plan_retarget(seq.template, target, lm)
        t1 = time.perf_counter()
        out = plan.apply(seq)
        apply_s.append(time.perf_counter() - t1)
        plan_s.append(t1 - t0)
        del out
    rep = plan.report.to_dict()
    best = min(p + a for p, a in zip(plan_s, apply_s, strict=True))
    return {**_bench.machine_info("date", "machine", "numpy"), "threads": "numpy default",
            "load_avg_1min": _bench.load_average()[0], "frames": FRAMES,
            "target_vertices": int(len(hv)), "target_faces": int(len(hf)),
            "moving_vertices": int(len(plan.active)), "plan_s": plan_s, "apply_s": apply_s,
            "best_total_s": best, "bar_s": BAR_S, "meets_bar": best <= BAR_S,
            "quality": {k: rep[k] for k in ("landmark_rms_rel", "closest_rms_rel",
                                            "target_coverage", "face_coverage")}}


def markdown(r: dict[str, Any], command: str) -> str:
    ok = "**meets**" if r["meets_bar"] else "**misses**"
    runs = "; ".join(f"{p:.2f} + {a:.2f} s" for p, a in zip(r["plan_s"], r["apply_s"],
                                                            strict=True))
    q = r["quality"]
    return "\n".join([
        "# Retargeting speed: 60 s onto a 50k-vertex head", "",
        _bench.generated_by(command, r["date"], f"{r['machine']}, numpy {r['numpy']}, load "
                            f"average {r['load_avg_1min']:.1f}") + ".", "",
        f"Head: the face model subdivided three times plus an extruded neck/scalp skirt, "
        f"{r['target_vertices']} vertices, {r['target_faces']} faces; "
        f"{r['moving_vertices']} of them move. Animation: {r['frames']} frames (60 s at 30 "
        "fps) of random rig weights. Landmarks: the head vertex nearest each documented "
        "point (docs/retarget.md).", "",
        "| step | time |", "|---|---|",
        f"| registration + embedding (`plan_retarget`, once per head) | "
        f"{min(r['plan_s']):.2f} s |",
        f"| transfer of 1800 frames (`RetargetPlan.apply`) | {min(r['apply_s']):.2f} s |",
        f"| best total (runs: {runs}) | **{r['best_total_s']:.2f} s** |", "",
        f"Bar: ≤ {r['bar_s']:.0f} s on 2 cores: {ok}. Registration quality: landmark RMS "
        f"{100 * q['landmark_rms_rel']:.2f} % and closest-point RMS "
        f"{100 * q['closest_rms_rel']:.2f} % of the face height; coverage: "
        f"{100 * q['target_coverage']:.0f} % of the head moves, "
        f"{100 * q['face_coverage']:.0f} % of the face model found the head's surface.", ""])


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    r = measure(a.repeats)
    cmd = _bench.command_line("benchmarks/bench_retarget.py", sys.argv[1:])
    _bench.write_report(a.out, "retarget", markdown(r, cmd), r)
    print(markdown(r, cmd))


if __name__ == "__main__":
    main()
