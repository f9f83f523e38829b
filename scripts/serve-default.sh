#!/usr/bin/env bash
# Fresh machine -> a running service on the default model and index.
#   1. a virtual environment with the product installed
#   2. the default index (ESPNetv2 s2.0 Cityscapes, encoder-grid descriptor, 406 CamVid day references),
#      built once into .cache/ from the asset folder ($SIMPLACE_ASSETS_DIR, default ../shared/assets)
#   3. an API key in .cache/api-key unless SIMPLACE_API_KEYS(_FILE) is set, then `simplace serve`
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
ASSETS=${SIMPLACE_ASSETS_DIR:-../shared/assets}
INDEX=${SIMPLACE_INDEX:-.cache/default-index}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e .
mkdir -p .cache
# the default index, built by this script, is rebuilt when this version reads another index format (or it
# predates versioned indexes: a manifest at its top)
if [ "$INDEX" = .cache/default-index ] && { [ -f "$INDEX/manifest.json" ] || { [ -f "$INDEX/CURRENT" ] &&
  ! .venv/bin/python -c "import sys; from app.store.format import read_manifest; read_manifest(sys.argv[1])" "$INDEX" 2>/dev/null; }; }; then
  echo "Rebuilding $INDEX: it was written in an older index format." >&2
  rm -rf "$INDEX"
fi
if [ ! -f "$INDEX/CURRENT" ] && [ ! -f "$INDEX/manifest.json" ]; then
  if [ ! -d "$ASSETS/camvid" ]; then
    echo "No reference images: set SIMPLACE_ASSETS_DIR to a folder with camvid/ and weights/ (see README)." >&2
    exit 2
  fi
  .venv/bin/python -m benchmarks.accuracy.prepare "$ASSETS" .cache/data
  # the product's default network and descriptor (app/defaults.py), as the container's index
  .venv/bin/simplace index build --images .cache/data/refs --weights-dir "$ASSETS/weights" --out "$INDEX"
fi
export SIMPLACE_WEIGHTS_DIR=${SIMPLACE_WEIGHTS_DIR:-$ASSETS/weights}
if [ -z "${SIMPLACE_API_KEYS:-}${SIMPLACE_API_KEYS_FILE:-}" ] && [ "${SIMPLACE_AUTH:-on}" != "off" ]; then
  [ -s .cache/api-key ] || .venv/bin/python -c "import secrets; print(secrets.token_urlsafe(24))" > .cache/api-key
  export SIMPLACE_API_KEYS_FILE=.cache/api-key
  echo "API key (in .cache/api-key): $(cat .cache/api-key)" >&2
fi
exec .venv/bin/simplace serve --index "$INDEX" --host "${SIMPLACE_HOST:-127.0.0.1}" --port "${SIMPLACE_PORT:-8000}"
