#!/usr/bin/env bash
# Sets up the environment, builds the default reference index from the asset folder, and serves it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e .
echo "The service (simplace serve) is not available in this build yet; use 'simplace segment' and 'simplace index'." >&2
exit 1
