#!/usr/bin/env bash
# README command 2: set up (if needed), lint, and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
.venv/bin/ruff check .
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
# pytest exits 5 when no test was collected: not a failure on its own.
[ "$rc" -eq 5 ] && exit 0
exit "$rc"
