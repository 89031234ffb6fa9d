#!/usr/bin/env bash
# Fresh-machine set-up: a virtual environment in .venv with every package pinned by
# constraints.txt. Safe to re-run (it only installs what is missing).
#
# mediapipe 0.10.21 declares jax, jaxlib, sounddevice, sentencepiece and the non-headless
# opencv-contrib-python. Its face-mesh solution needs none of them at run time, and the
# non-headless OpenCV would shadow opencv-contrib-python-headless (both install `cv2`).
# So mediapipe is installed with --no-deps; the modules it really imports are ordinary
# dependencies of this project. `pip check` therefore lists exactly those skipped requirements.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${VENV:-.venv}
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)
start=$(date +%s)
"${PIP[@]}" install -c constraints.txt -e ".[dev,tts,wavlm,whisper]"
"${PIP[@]}" install -c constraints.txt --no-deps mediapipe==0.10.21
echo "stylespeaker: environment ready in $VENV ($(( $(date +%s) - start )) s)"
