#!/usr/bin/env bash
# Mutation testing of the core, the RLE, the key check and admission, and the engine's wiring (the files
# and tests listed under [tool.mutmut] in pyproject.toml), then benchmarks/mutation/REPORT.md from the
# results and the verdicts kept in benchmarks/mutation/verdicts.json. Not part of the default suite:
# about 20 minutes on 2 cores. Extra arguments go to `mutmut run` (e.g. a mutant name to rerun).
set -euo pipefail
cd "$(dirname "$0")/../.."
[ -x .venv/bin/mutmut ] || bash scripts/test.sh --co -q >/dev/null
.venv/bin/mutmut run "$@" || true   # mutmut exits non-zero when mutants survive; the report says which
.venv/bin/python benchmarks/mutation/summary.py
