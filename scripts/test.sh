#!/usr/bin/env bash
# Sets up a virtual environment with the dev extras and runs lint, types and the test suite.
# Extra arguments go to pytest (e.g. `bash scripts/test.sh tests/test_api.py -x`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[dev]'
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
