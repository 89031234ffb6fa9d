#!/usr/bin/env bash
# README command 1: set up (if needed) and run the offline demo into demo_out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
.venv/bin/stylespeaker demo -o "${1:-demo_out}" --force
