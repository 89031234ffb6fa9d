"""The installed environment matches what the README promises."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata

import pytest

CV2_DISTRIBUTIONS = {
    "opencv-python", "opencv-contrib-python", "opencv-python-headless",
    "opencv-contrib-python-headless",
}
# mediapipe 0.10.21 is installed with --no-deps (see scripts/install.sh): these declared
# requirements are deliberately absent; its face-mesh solution never imports them.
SKIPPED_MEDIAPIPE_REQUIREMENTS = {"jax", "jaxlib", "opencv-contrib-python", "sentencepiece",
                                  "sounddevice"}


def _installed() -> set[str]:
    return {(d.metadata["Name"] or "").lower() for d in metadata.distributions()}


def test_exactly_one_cv2_distribution():
    found = sorted(_installed() & CV2_DISTRIBUTIONS)
    assert found == ["opencv-contrib-python-headless"], (
        f"several or unexpected OpenCV builds installed: {found}; both install `cv2` and the "
        "last one wins. Reinstall with scripts/install.sh.")


def test_cv2_is_the_headless_build():
    import cv2

    # the headless wheel has no highgui GUI backend
    info = cv2.getBuildInformation()
    gui = [ln for ln in info.splitlines() if ln.strip().startswith("GUI:")]
    assert gui and ("NONE" in gui[0] or gui[0].split(":", 1)[1].strip() in ("", "NONE")), gui


def test_pip_check_reports_only_the_skipped_mediapipe_requirements():
    out = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True,
                         check=False).stdout
    lines = [ln for ln in out.splitlines() if ln.strip()]
    missing = set()
    for ln in lines:
        # "mediapipe 0.10.21 requires jax, which is not installed."
        assert ln.startswith("mediapipe 0.10.21 requires "), f"unexpected pip check line: {ln}"
        missing.add(ln.split(" requires ", 1)[1].split(",", 1)[0].strip().lower())
    assert missing == SKIPPED_MEDIAPIPE_REQUIREMENTS


def test_pinned_versions():
    assert metadata.version("mediapipe") == "0.10.21"
    assert metadata.version("numpy").startswith("1.")
    assert metadata.version("protobuf").startswith("4.")
    assert metadata.version("torch").startswith("2.13.0")


def test_face_mesh_solution_works_without_jax():
    import numpy as np
    from skimage import data

    from stylespeaker.reconstruction.landmarks import FaceLandmarker

    assert "jax" not in sys.modules
    with FaceLandmarker() as lm:
        faces, _ = lm.process(data.astronaut())
    assert len(faces) == 1 and np.asarray(faces[0]).shape == (478, 3)
    assert "jax" not in sys.modules


def test_package_imports_do_not_pull_in_higher_layers():
    code = ("import sys, stylespeaker.reconstruction.face_model, "
            "stylespeaker.reconstruction.mesh_sequence, stylespeaker.reconstruction.render; "
            "bad=[m for m in sys.modules if m.startswith(('stylespeaker.model', "
            "'stylespeaker.adapt', 'stylespeaker.cli'))]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == ""


@pytest.mark.parametrize("layer,forbidden", [
    ("common", ("reconstruction", "model", "adapt", "cli")),
    ("reconstruction", ("model", "adapt", "cli")),
    ("model", ("adapt", "cli")),
    ("adapt", ("cli",)),
])
def test_layering_in_source(layer, forbidden):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / layer
    for f in root.rglob("*.py"):
        text = f.read_text()
        for up in forbidden:
            assert f"stylespeaker.{up}" not in text, f"{f} imports the higher layer {up}"
            assert f"from ..{up}" not in text and f"from ...{up}" not in text, f


def test_no_function_over_80_lines():
    """The structure rule (docs/architecture.md): split long functions by responsibility."""
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "long_functions.py"
    spec = importlib.util.spec_from_file_location("long_functions", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.long_functions(80) == []
    # the check itself sees long functions (it would fail on the code before the split)
    assert mod.long_functions(60), "the scan found no function at all over 60 lines"
