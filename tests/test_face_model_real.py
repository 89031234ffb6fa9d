"""Gate: on the real talking clips, template + rig explain >= 90 % of lip landmark motion."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from stylespeaker.reconstruction.face_model import load_face_model

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location(
        "face_model_real_check", ROOT / "benchmarks" / "face_model_real_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.real
def test_rig_explains_real_lip_motion(real_dir):
    bench = _bench()
    fm = load_face_model()
    clips = sorted(p for p in (real_dir / "video").iterdir()
                   if p.suffix.lower() in {".mp4", ".mpg"})
    assert len(clips) >= 8
    for clip in clips:
        row = bench.check_clip(clip, fm)
        assert row["explained_variance_lips"] >= 0.90, row
        assert row["noise_floor_share"] < 0.1, row
