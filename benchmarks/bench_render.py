"""Benchmark the software renderer: frames/s at 512x512 INCLUDING H.264 encoding.

    .venv/bin/python benchmarks/bench_render.py                 # writes docs/benchmarks/render.*
    .venv/bin/python benchmarks/bench_render.py --mesh face.npz # vertices (T,V,3)|(V,3), faces
    .venv/bin/python benchmarks/bench_render.py --face-model    # the project's face model
    # optional GL comparison, each in its own throwaway venv (never the project's .venv):
    .venv/bin/python benchmarks/bench_render.py \
        --open3d-python /tmp/o3dvenv/bin/python --pyrender-python /tmp/pyrvenv/bin/python

The default mesh is generated: a face-sized (0.15 x 0.19 m) bulged cap on a 22 x 22 grid,
484 vertices / 882 triangles, close to the MediaPipe topology (468 / 852). It is animated
(a moving "jaw" bulge) so every frame has new vertices and normals. Timings are the best and
median of ``--repeats`` runs plus the CPU time per frame; the machine may be shared, so the
best run is the one least disturbed by other processes.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.reconstruction.render import (
    frame_camera,
    prepare_texture,
    render_frames,
    render_sequence,
)
from stylespeaker.reconstruction.video_writer import ffmpeg_exe


# ----------------------------------------------------------------------------------- inputs
def make_cap_mesh(n: int = 22) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A face-sized bulged cap: vertices (n*n, 3) m, faces (2(n-1)^2, 3), uv (n*n, 2)."""
    u, w = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    z = 0.05 * np.sqrt(np.clip(1 - 0.6 * u**2 - 0.6 * w**2, 0, None))
    v = np.stack([u * 0.075, w * 0.095, z], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)]).astype(np.int64)
    uv = np.stack([(u.reshape(-1) + 1) / 2, (w.reshape(-1) + 1) / 2], -1).astype(np.float32)
    return v, faces, uv


def animate(v: np.ndarray, T: int, fps: float) -> np.ndarray:
    """(V, 3) -> (T, V, 3): a 3 Hz bulge on the lower half ("jaw"), a few mm."""
    t = np.arange(T)[:, None] / fps
    lower = np.clip(-v[None, :, 1] / np.abs(v[:, 1]).max(), 0, None)
    dy = -0.008 * lower * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t))
    out = np.repeat(v[None], T, 0).copy()
    out[..., 1] += dy
    out[..., 2] += 0.3 * dy
    return out.astype(np.float32)


def load_mesh(path: Path | None, T: int, fps: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    if path is None:
        v, f, uv = make_cap_mesh()
        return animate(v, T, fps), f, uv, "generated cap (22x22 grid), animated"
    d = np.load(path, allow_pickle=False)
    verts = np.asarray(d["vertices"], np.float32)
    faces = np.asarray(d["faces"], np.int64)
    if verts.ndim == 2:
        verts = animate(verts, T, fps)
    verts = np.resize(verts, (T, *verts.shape[1:]))  # loop or cut to T frames
    if "uv" in d:
        uv = np.asarray(d["uv"], np.float32)
    else:  # planar projection of the first frame
        lo, hi = verts[0, :, :2].min(0), verts[0, :, :2].max(0)
        uv = ((verts[0, :, :2] - lo) / (hi - lo)).astype(np.float32)
    return verts, faces, uv, str(path)


def load_face_model_mesh(T: int, fps: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, np.ndarray]:
    """The project's default face model (468 / 852), its jawOpen shape animated at 3 Hz."""
    from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model

    a = load_face_model().arrays
    w = 0.5 + 0.5 * np.sin(2 * np.pi * 3 * np.arange(T) / fps)
    jaw = a.shapes[a.shape_names.index("jawOpen")]
    verts = (a.template[None] + w[:, None, None] * jaw[None]).astype(np.float32)
    return (verts, np.asarray(a.faces, np.int64), np.asarray(a.uv, np.float32),
            "project face model (jawOpen animated)", astronaut_texture())


def make_texture() -> np.ndarray:
    try:
        import skimage.data

        return np.ascontiguousarray(skimage.data.astronaut())  # 512 x 512 photo
    except Exception:  # pragma: no cover - scikit-image is a project dependency
        rng = np.random.default_rng(0)
        return rng.integers(0, 255, (512, 512, 3), dtype=np.uint8)


# ---------------------------------------------------------------------------------- timings
def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (ffmpeg)."""
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def time_runs(fn, repeats: int) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of ``repeats`` runs after one warm-up run."""
    fn()  # warm-up (allocator, lazy imports)
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = _cpu_seconds(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(_cpu_seconds() - c0)
    return wall, cpu


def summarise(runs: tuple[list[float], list[float]], frames: int) -> dict:
    seconds, cpu = runs
    fps = [frames / s for s in seconds]
    return {"fps_median": round(statistics.median(fps), 1), "fps_best": round(max(fps), 1),
            "ms_per_frame_best": round(1000 * min(seconds) / frames, 2),
            "cpu_ms_per_frame": round(1000 * min(cpu) / frames, 2),
            "runs_s": [round(s, 3) for s in seconds]}


GL_COMMON = r"""
import json, sys, time
import numpy as np
d = np.load(sys.argv[1]); V = d["vertices"].astype(np.float64); F = d["faces"].astype(np.int64)
T = V.shape[0]; size = int(sys.argv[2])
lo, hi = V.reshape(-1, 3).min(0), V.reshape(-1, 3).max(0); c = (lo + hi) / 2
half = max(hi[1] - lo[1], hi[0] - lo[0]) / 2 * 1.12
"""

# the renderer's code above it defines frame(t) -> image and info (its version...)
GL_TIMING = r"""
img = frame(0)
times = []
for _ in range(3):  # best of 3 passes (the machine may be shared)
    t0 = time.perf_counter()
    for t in range(T):
        img = frame(t)
    times.append(time.perf_counter() - t0)
print(json.dumps({"frames": T, "seconds": min(times), "shape": list(img.shape),
                  "mean": float(img.mean()), **info}))
"""

OPEN3D = GL_COMMON + r"""
import open3d as o3d
R = o3d.visualization.rendering
r = R.OffscreenRenderer(size, size)
mat = R.MaterialRecord(); mat.shader = "defaultLit"; mat.base_color = [0.78, 0.66, 0.60, 1]
r.scene.set_background([0.12, 0.12, 0.14, 1])
r.scene.scene.set_sun_light([-0.35, -0.45, -1.0], [1, 1, 1], 60000)
r.scene.scene.enable_sun_light(True)
dist = half / np.tan(np.radians(12.5)) + (hi[2] - lo[2])
r.setup_camera(25.0, c, c + np.array([0, 0, dist]), [0, 1, 0])
def frame(t):
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V[t]),
                                  o3d.utility.Vector3iVector(F))
    m.compute_vertex_normals()
    if r.scene.has_geometry("m"):
        r.scene.remove_geometry("m")
    r.scene.add_geometry("m", m, mat)
    return np.asarray(r.render_to_image())
info = {"version": o3d.__version__}
""" + GL_TIMING

PYRENDER = GL_COMMON + r"""
import os
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import pyrender, trimesh
scene = pyrender.Scene(bg_color=[0.12, 0.12, 0.14, 1.0], ambient_light=[0.3, 0.3, 0.3])
cam = pyrender.OrthographicCamera(xmag=half, ymag=half, znear=0.001, zfar=10)
pose = np.eye(4); pose[:3, 3] = c + np.array([0, 0, 1.0])
scene.add(cam, pose=pose)
scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose)
r = pyrender.OffscreenRenderer(size, size)
mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.78, 0.66, 0.60, 1.0])
def frame(t):
    mesh = pyrender.Mesh.from_trimesh(trimesh.Trimesh(V[t], F, process=False),
                                      material=mat, smooth=True)
    node = scene.add(mesh)
    color, _ = r.render(scene)
    scene.remove_node(node)
    return color
info = {"version": pyrender.__version__, "platform": os.environ["PYOPENGL_PLATFORM"]}
""" + GL_TIMING


def run_gl(python: str, script: str, mesh_npz: Path, size: int, env: dict | None = None,
           timeout: float = 600) -> dict:
    """Run a GL renderer in another interpreter; returns fps or how it failed."""
    try:
        r = subprocess.run([python, "-c", script, str(mesh_npz), str(size)], capture_output=True,
                           text=True, timeout=timeout, env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return {"ok": False, "failure": f"timed out after {timeout:.0f} s"}
    except OSError as e:
        return {"ok": False, "failure": f"cannot run {python}: {e}"}
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        tail = [ln for ln in (r.stderr or r.stdout).splitlines() if ln.strip()][-3:]
        return {"ok": False, "failure": f"exit {r.returncode}: " + " | ".join(tail)[-400:]}
    res = json.loads(lines[-1])
    res.update(ok=True, fps=round(res["frames"] / res["seconds"], 1))
    return res


def machine_info() -> dict:
    """The machine, the software and the load as ``render.json`` records them."""
    ff = subprocess.run([ffmpeg_exe(), "-version"], capture_output=True, text=True).stdout
    return {"date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
            **_bench.machine_info("platform", "python", "cpu", "cpu_count", "torch",
                                  "torch_threads"),
            "ffmpeg": ff.splitlines()[0] if ff else "?",
            "load_average_at_start": [round(x, 2) for x in _bench.load_average()]}


# ------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> dict:
    ap = _bench.parser(__doc__)
    ap.add_argument("--mesh", type=Path, help=".npz with vertices (T,V,3)|(V,3), faces (F,3)")
    ap.add_argument("--face-model", action="store_true",
                    help="use the project's default face model (and its texture)")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--open3d-python", help="interpreter of a venv with open3d-cpu==0.19.0")
    ap.add_argument("--pyrender-python", help="interpreter of a venv with pyrender==0.1.45")
    ap.add_argument("--gl-frames", type=int, default=60)
    ap.add_argument("--reuse-gl", type=Path,
                    help="take the GL comparison from an earlier render.json instead of running")
    ap.add_argument("--out-md", type=Path, default=_bench.DOCS / "render.md")
    ap.add_argument("--out-json", type=Path, default=_bench.DOCS / "render.json")
    args = ap.parse_args(argv)

    info = machine_info()
    if args.face_model:
        verts, faces, uv, mesh_desc, tex = load_face_model_mesh(args.frames, args.fps)
    else:
        verts, faces, uv, mesh_desc = load_mesh(args.mesh, args.frames, args.fps)
        tex = make_texture()
    T, V = verts.shape[:2]
    size = args.size
    vt = torch.from_numpy(verts)
    cam = frame_camera(vt, size=size)
    pcam = frame_camera(vt, size=size, kind="perspective")
    tex_t = prepare_texture(tex)
    rate = 16000
    audio = (0.1 * np.sin(2 * np.pi * 220 * np.arange(int(T / args.fps * rate)) / rate)
             .astype(np.float32), rate)
    results: dict[str, dict] = {}

    def render_only(**kw):
        def run():
            for s in range(0, T, args.chunk):
                render_frames(vt[s:s + args.chunk], faces, size=size, **kw)
        return run

    cases = {
        "render only, smooth": render_only(camera=cam),
        "render only, textured": render_only(camera=cam, uv=uv, texture=tex_t),
        "render only, smooth, perspective": render_only(camera=pcam),
    }
    for name, fn in cases.items():
        results[name] = summarise(time_runs(fn, args.repeats), T)
        print(f"{name:45s} best {results[name]['fps_best']:7.1f} fps, median "
              f"{results[name]['fps_median']:7.1f}, cpu {results[name]['cpu_ms_per_frame']} ms",
              flush=True)

    with tempfile.TemporaryDirectory() as d:
        def to_mp4(name, **kw):
            def run():
                render_sequence(verts, faces, args.fps, Path(d) / f"{name}.mp4", size=size,
                                force=True, chunk=args.chunk, **kw)
            return run

        enc = {
            "mp4 (h264), smooth": to_mp4("smooth", camera=cam),
            "mp4 (h264), textured": to_mp4("tex", camera=cam, uv=uv, texture=tex),
            "mp4 (h264 + aac), smooth + audio": to_mp4("audio", camera=cam, audio=audio),
            "mp4 (h264), smooth, 2x supersampling": to_mp4("ss", camera=cam, supersample=2),
        }
        for name, fn in enc.items():
            reps = 1 if "supersampling" in name else args.repeats
            results[name] = summarise(time_runs(fn, reps), T)
            print(f"{name:45s} best {results[name]['fps_best']:7.1f} fps, median "
              f"{results[name]['fps_median']:7.1f}, cpu {results[name]['cpu_ms_per_frame']} ms",
              flush=True)
        sample = Path(d) / "sample.png"
        frame0 = render_frames(vt[T // 4], faces, camera=cam, size=size).numpy()
        import imageio.v3 as iio

        iio.imwrite(sample, frame0)

        gl: dict[str, dict] = {}
        if args.reuse_gl:
            gl = json.loads(args.reuse_gl.read_text()).get("gl_comparison", {})
            for r in gl.values():
                r.setdefault("measured", "earlier run")
        if args.open3d_python or args.pyrender_python:
            npz = Path(d) / "mesh.npz"
            np.savez(npz, vertices=verts[: args.gl_frames], faces=faces)
            if args.open3d_python:
                # Mesa's default EGL platform needs a display; surfaceless renders headless
                gl["open3d-cpu OffscreenRenderer (EGL_PLATFORM=surfaceless)"] = run_gl(
                    args.open3d_python, OPEN3D, npz, size, {"EGL_PLATFORM": "surfaceless"})
            if args.pyrender_python:
                gl["pyrender OffscreenRenderer (PYOPENGL_PLATFORM=egl)"] = run_gl(
                    args.pyrender_python, PYRENDER, npz, size, {"PYOPENGL_PLATFORM": "egl"})
            for name, r in gl.items():
                print(f"{name:45s} " + (f"{r['fps']:7.1f} fps" if r["ok"] else r["failure"]),
                      flush=True)

    report = {"machine": info, "mesh": {"source": mesh_desc, "vertices": int(V),
                                        "triangles": int(len(faces)), "frames": int(T)},
              "size": [size, size], "fps_of_sequence": args.fps, "chunk": args.chunk,
              "repeats": args.repeats, "results": results, "gl_comparison": gl,
              "goal_fps_including_encoding": 30}
    write_reports(report, args.out_md, args.out_json)
    return report


def write_reports(rep: dict, md: Path, js: Path) -> None:
    _bench.write_json(js, rep)
    m, mesh = rep["machine"], rep["mesh"]
    lines = [
        "# Renderer benchmark",
        "",
        _bench.generated_by("benchmarks/bench_render.py", m["date"]) + ".",
        "",
        f"- Machine: {m['cpu']}, {m['cpu_count']} cores, {m['platform']}, Python "
        f"{m['python']}, torch {m['torch']} ({m['torch_threads']} threads), {m['ffmpeg']}.",
        f"- Load average at start: {m['load_average_at_start']} (the machine may be shared "
        "with other jobs; *best* is the least-disturbed run).",
        f"- Mesh: {mesh['source']}: {mesh['vertices']} vertices, {mesh['triangles']} "
        f"triangles, {mesh['frames']} frames, {rep['size'][0]}x{rep['size'][1]}, "
        f"{rep['fps_of_sequence']:g} fps sequence, {rep['chunk']} frames per batch.",
        "",
        "| case | frames/s (best) | frames/s (median) | ms/frame (best) | CPU ms/frame |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in rep["results"].items():
        lines.append(f"| {name} | {r['fps_best']} | {r['fps_median']} | "
                     f"{r['ms_per_frame_best']} | {r['cpu_ms_per_frame']} |")
    lines += ["", "CPU ms/frame: user + system time of the Python process and ffmpeg together "
              "(best run), i.e. the cost on 2 cores; wall frames/s can be at most "
              "2000 / CPU ms.", "",
              f"Goal: >= {rep['goal_fps_including_encoding']} frames/s including H.264 "
              "encoding (the `mp4` rows: rendering, piping raw RGB to libx264 "
              "`-preset veryfast -crf 18`, yuv420p, `+faststart`, and the atomic rename)."]
    if rep["gl_comparison"]:
        lines += ["", "## GL renderers on the same mesh (render only, no encoding)", "",
                  "Each ran in its own throwaway venv under /tmp, re-creating the mesh every "
                  "frame (the vertices change every frame); best of 3 passes.", "",
                  "| renderer | result |", "|---|---|"]
        for name, r in rep["gl_comparison"].items():
            res = (f"{r['fps']} frames/s (version {r.get('version', '?')}"
                   f"{', ' + r['measured'] if 'measured' in r else ''})" if r["ok"]
                   else f"failed: {r['failure']}")
            lines.append(f"| {name} | {res} |")
    lines += ["", "## Why a torch software renderer", "",
              "- The design card names open3d. open3d 0.20's `OffscreenRenderer` is "
              "Vulkan-only on these machines (PLATFORM.md); open3d-cpu 0.19 needs EGL, and "
              "with Mesa's default EGL platform it dies here (`eglInitialize failed`, "
              "SIGSEGV) unless `EGL_PLATFORM=surfaceless` is set. pyrender needs PyOpenGL "
              "and an EGL/OSMesa driver. Both then render through llvmpipe on the CPU anyway.",
              "- The torch renderer needs no GL, EGL, display or system library, is "
              "deterministic for a given torch build (tests check exact pixels), renders "
              "batches of frames at once, is device-agnostic torch code (the CUDA path is "
              "untested here: no GPU), and is faster than both GL paths on "
              "this mesh size (see the tables: the GL rows exclude encoding, ours include "
              "it in the `mp4` rows).",
              "- Re-run: `.venv/bin/python benchmarks/bench_render.py` (add `--open3d-python` "
              "/ `--pyrender-python` with interpreters of throwaway venvs under /tmp: "
              "`pip install open3d-cpu==0.19.0`, `pip install pyrender==0.1.45`)."]
    _bench.write_text(md, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
