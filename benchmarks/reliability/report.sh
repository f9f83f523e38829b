#!/usr/bin/env bash
# Runs the reliability suite (bad images, hostile clients, load, faults, fuzzing, security) and the real-server
# tests, and writes what they tried and saw to benchmarks/reliability/REPORT.md. The ordinary test command
# runs the same tests but leaves the committed report alone.
set -euo pipefail
cd "$(dirname "$0")/../.."
[ -x .venv/bin/python ] || bash scripts/test.sh --co -q >/dev/null
SIMPLACE_RELIABILITY_REPORT=1 .venv/bin/python -m pytest -q tests/reliability tests/test_server.py "$@"
echo "wrote benchmarks/reliability/REPORT.md"
