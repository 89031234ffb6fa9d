"""Video → 3D face mesh, then a shaded render with the video's own audio.

    .venv/bin/python examples/video_to_mesh.py ../shared/data/real/video/talk_1.mp4 [OUT_DIR]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from stylespeaker.reconstruction.reconstruct import reconstruct_video, write_report
from stylespeaker.reconstruction.render import render_mesh_sequence


def main(video: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    seq, report = reconstruct_video(video, fps=30.0)
    seq.save(out / f"{video.stem}.npz", force=True)
    write_report(report, out / f"{video.stem}.json", force=True)
    render_mesh_sequence(seq, out / f"{video.stem}_3d.mp4", audio=video, force=True)
    summary = {k: report[k] for k in ("frames", "fps", "duration_s", "detection_rate")}
    summary["median_rmse_px"] = report["reprojection_rmse_px"]["median"]
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: video_to_mesh.py VIDEO [OUT_DIR]")
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path("out/video"))
