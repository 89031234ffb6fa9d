"""How far the front end moves a style, and whether distilling the extractor through it helps.

    .venv/bin/python benchmarks/style_domain_gap.py --work /tmp/gap [--clips 40] [--steps 1000]

1. Renders ``--clips`` seeded synthetic talking clips (``render_clip``: textured, head turns,
   varied light; speakers from the corpus generator but seeds the corpus never uses), runs
   the front end on each, and keeps (clean motion, reconstructed motion) pairs (cached in
   ``--work``).
2. The **domain gap**: ‖S_r(reconstruction) − S_r(clean)‖² of the shipped checkpoint's
   speaker style extractor, against the spacing of the training speakers' centres μ.
3. **Distillation** (an experiment, not shipped): fine-tunes a copy of the speaker style
   extractor so that S_r(reconstruction) ≈ the frozen S_r(clean) (plus a term keeping
   S_r(clean) in place), on 80 % of the clips; reports the gap on the held-out 20 % and writes
   the checkpoint to ``--work/distilled`` for ``benchmarks/real_media_check.py --checkpoint``.

Writes ``docs/benchmarks/style_domain_gap.md`` and ``.json``.
"""

from __future__ import annotations

import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _bench, also when loaded by path
import _bench

from stylespeaker.model.checkpoint import load_checkpoint, save_checkpoint
from stylespeaker.model.corpus.synthetic_video import render_clip
from stylespeaker.reconstruction.reconstruct import reconstruct_video

SEED0 = 900000


def make_pairs(work: Path, n: int) -> list[dict[str, np.ndarray]]:
    out = work / "pairs"
    out.mkdir(parents=True, exist_ok=True)
    pairs = []
    for seed in range(n):
        f = out / f"{seed}.npz"
        if not f.exists():
            clip = render_clip(out / f"{seed}.mp4", SEED0 + seed, duration_s=5.0, force=True)
            rec, _ = reconstruct_video(clip.video, fps=30.0)
            T = min(rec.num_frames, clip.vertices.shape[0])
            np.savez(f, clean=(clip.vertices - clip.template)[:T].astype(np.float32),
                     rec=(rec.vertices - rec.template)[:T].astype(np.float32))
            (out / f"{seed}.mp4").unlink()
        with np.load(f) as z:
            pairs.append({"clean": z["clean"], "rec": z["rec"]})
    return pairs


def main() -> None:
    ap = _bench.parser(__doc__, out=_bench.DOCS, checkpoint=True, work=True)
    ap.add_argument("--clips", type=int, default=40)
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args()
    _bench.set_threads(1)
    torch.manual_seed(0)
    t0 = time.time()
    ck = load_checkpoint(_bench.checkpoint_or_default(args.checkpoint))
    model = ck.build_model("cpu").eval()
    scale = model.config.mesh.motion_scale
    teacher = copy.deepcopy(model.speaker_extractor).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    pairs = make_pairs(args.work, args.clips)
    n_val = max(2, len(pairs) // 5)
    val, train = pairs[:n_val], pairs[n_val:]

    def style(net: torch.nn.Module, x: np.ndarray) -> torch.Tensor:
        t = torch.as_tensor(x, dtype=torch.float32).reshape(1, x.shape[0], -1) / scale
        return net(t, torch.tensor([x.shape[0]]))

    def gap(net: torch.nn.Module, items: list[dict[str, np.ndarray]]) -> tuple[float, float]:
        with torch.no_grad():
            g = [float((style(net, p["rec"]) - style(teacher, p["clean"])).square().sum())
                 for p in items]
            c = [float((style(net, p["clean"]) - style(teacher, p["clean"])).square().sum())
                 for p in items]
        return float(np.mean(g)), float(np.mean(c))

    mu = ck.centres.double()
    d = torch.cdist(mu, mu).square()
    spacing = float(d[~torch.eye(len(mu), dtype=torch.bool)].mean())
    nearest = float(d.masked_fill(torch.eye(len(mu), dtype=torch.bool), float("inf"))
                    .min(1).values.mean())
    before_all, _ = gap(teacher, pairs)
    before_val, _ = gap(teacher, val)
    student = model.speaker_extractor
    opt = torch.optim.Adam(student.parameters(), 3e-5)
    rng = np.random.default_rng(0)
    student.train()
    for _ in range(args.steps):
        p = train[int(rng.integers(len(train)))]
        T = p["rec"].shape[0]
        L = int(rng.integers(min(45, T), T + 1))
        a = int(rng.integers(0, T - L + 1))
        with torch.no_grad():
            tgt = style(teacher, p["clean"][a:a + L])
        loss = (style(student, p["rec"][a:a + L]) - tgt).square().sum() \
            + (style(student, p["clean"][a:a + L]) - tgt).square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    student.eval()
    after_val, drift_val = gap(student, val)
    save_checkpoint(args.work / "distilled", model, face_model_id=ck.face_model_id,
                    units=ck.units, speakers=ck.speakers, centres=ck.centres,
                    metrics={"distilled_from": ck.sha256, "train_clips": len(train)})
    result = {"date": _bench.timestamp(), "checkpoint": str(ck.path),
              "clips": len(pairs), "held_out": n_val, "steps": args.steps,
              "gap_all_before": before_all, "gap_val_before": before_val,
              "gap_val_after": after_val, "clean_drift_val_after": drift_val,
              "centre_spacing_sq": spacing, "nearest_centre_sq": nearest,
              "wall_s": round(time.time() - t0, 1)}
    lines = [
        "# The front end's domain gap in style space", "",
        _bench.generated_by(f"benchmarks/style_domain_gap.py --work WORK --clips {args.clips} "
                            f"--steps {args.steps}", result["date"],
                            f"{_bench.machine_torch()}, 1 thread")
        + f"; {result['wall_s']} s with cached clips. Checkpoint "
        f"`{ck.path.name}` ({ck.sha256[:12]}…).", "",
        f"{len(pairs)} rendered synthetic clips (5 s, ±30° head turns, varied light, "
        "speakers the corpus never contains): the speaker style S_r of the **front end's "
        "reconstruction** against S_r of the **clean** motion that was rendered.", "",
        "| quantity | squared distance in style space |", "|---|---:|",
        f"| ‖S_r(rec) − S_r(clean)‖², all clips | **{before_all:.2f}** |",
        f"| … held-out {n_val} clips, shipped extractor | {before_val:.2f} |",
        f"| … held-out clips, extractor distilled through the front end | {after_val:.2f} |",
        f"| ‖S_r(clean) drift‖² of the distilled extractor (held out) | {drift_val:.2f} |",
        f"| mean ‖μ_i − μ_j‖² between training speakers | {spacing:.2f} |",
        f"| mean ‖μ_i − nearest μ_j‖² | {nearest:.2f} |", "",
        "Reading: the front end moves a speaker's style by about as much as the distance "
        "between two training speakers, which is why styles extracted from real video "
        "land outside the training speakers' region (docs/benchmarks/real_media.md). "
        "Distillation shrinks the gap on held-out clips; whether that improves adaptation "
        "on the real clips is measured with `benchmarks/real_media_check.py --checkpoint "
        "WORK/distilled --out docs/benchmarks/distilled` → "
        "[distilled/real_media.md](distilled/real_media.md), to compare with "
        "[real_media.md](real_media.md) (the shipped extractor). Not shipped: it moves the "
        "real styles into the training region but does not improve own- vs other-style "
        "LVE there.", ""]
    _bench.write_report(args.out, "style_domain_gap", "\n".join(lines), result, indent=1,
                        newline=False)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
