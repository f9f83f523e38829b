#!/usr/bin/env bash
# Runs the README's commands as a user would (CI calls this after the test suite), so it cannot rot:
# the first fresh-machine command (serve the default), the index commands, and the curl calls.
set -euo pipefail
cd "$(dirname "$0")/.."
ASSETS=${SIMPLACE_ASSETS_DIR:-$(cd .. && pwd)/shared/assets}
fail() { echo "README CHECK FAILED: $*" >&2; exit 1; }
W=$(mktemp -d)
PORT=$(python3 -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
cleanup() { [ -n "${PID:-}" ] && kill -- -"$PID" 2>/dev/null; rm -rf "$W"; }
trap cleanup EXIT

# 1. bash scripts/serve-default.sh (its own session, so that it and its children stop together)
SIMPLACE_PORT=$PORT setsid bash scripts/serve-default.sh >"$W/serve.log" 2>&1 &
PID=$!
for _ in $(seq 1 600); do
  curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null 2>&1 && break
  kill -0 "$PID" 2>/dev/null || { tail -30 "$W/serve.log"; fail "serve-default.sh exited"; }
  sleep 1
done
curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null || { tail -30 "$W/serve.log"; fail "the default service is not ready"; }
KEY=$(cat .cache/api-key)
# globs, not `ls | head`: under pipefail a reader that stops early kills the script with SIGPIPE (141)
FRAMES=("$ASSETS"/camvid/test/Seq05VD_*.png); FRAME=${FRAMES[0]}
# 2. the README's curl calls
curl -fsS -H "Authorization: Bearer $KEY" -H "Content-Type: image/png" --data-binary @"$FRAME" \
  "http://127.0.0.1:$PORT/segment?place=Seq05VD" > "$W/answer.json" || fail "POST /segment"
RID=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['request_id'])" "$W/answer.json")
curl -fsS -H "Authorization: Bearer $KEY" -H "Content-Type: image/png" --data-binary @"$FRAME" \
  "http://127.0.0.1:$PORT/segment?format=png" -o "$W/road.png" || fail "POST /segment?format=png"
curl -fsS -H "Authorization: Bearer $KEY" "http://127.0.0.1:$PORT/neighbours?request_id=$RID" >/dev/null \
  || fail "GET /neighbours"
.venv/bin/python - "$W/answer.json" "$W/road.png" <<'PY'
import json, sys
from PIL import Image
from app.api import rle
a = json.load(open(sys.argv[1]))
road = rle.decode(a["mask"])
assert road.shape == (360, 480) and Image.open(sys.argv[2]).size == (480, 360)
print("README /segment:", a["omega"]["road"], a["gain"]["road"], a["timings_ms"]["total"])
PY
# the README's Python example, as written (only the port is this check's)
sed -n '/^```python$/,/^```$/p' README.md | sed '1d;$d' | sed "s/127.0.0.1:8000/127.0.0.1:$PORT/" > "$W/example.py"
REPO=$(pwd)
(cd "$W" && ln -s "$REPO/.cache" .cache && ln -s "$FRAME" frame.png && PYTHONPATH="$REPO" "$REPO/.venv/bin/python" example.py) \
  || fail "the README's Python example"
# 3. the index commands on a few of your own images
mkdir -p "$W/refs"
A=("$ASSETS"/camvid/train/0006R0_*.png); B=("$ASSETS"/camvid/train/0016E5_*.png)
for f in "${A[@]:0:4}" "${B[@]:0:4}"; do
  ln -s "$f" "$W/refs/"
done
.venv/bin/simplace index build --images "$W/refs" --segmenter espnetv2-s0.5-cityscapes \
  --out "$W/my-index" --weights-dir "$ASSETS/weights" || fail "simplace index build"
.venv/bin/simplace index info "$W/my-index" >/dev/null || fail "simplace index info"
.venv/bin/simplace index verify "$W/my-index" || fail "simplace index verify"
.venv/bin/simplace index verify "$W/my-index" --deep --sample 3 --weights-dir "$ASSETS/weights" \
  || fail "simplace index verify --deep"
.venv/bin/simplace segment "${A[@]:5:2}" --index "$W/my-index" -o "$W/out" --overlay --k 3 --l 6 \
  --weights-dir "$ASSETS/weights" || fail "simplace segment --index"
[ "$(wc -l < "$W/out/answers.jsonl")" = 2 ] || fail "segment --index wrote $(wc -l < "$W/out/answers.jsonl") answers, not 2"
# your own camera: 20 of its ordinary frames calibrate the index's tests
mkdir -p "$W/fleet-frames"
for f in "${FRAMES[@]:0:20}"; do ln -s "$f" "$W/fleet-frames/"; done
.venv/bin/simplace index calibrate --index "$W/my-index" --images "$W/fleet-frames" --weights-dir "$ASSETS/weights" \
  || fail "simplace index calibrate"
.venv/bin/simplace index verify "$W/my-index" || fail "simplace index verify after calibrate"
# grow, shrink and roll back the index: each a version
mkdir -p "$W/new-drive"
C=("$ASSETS"/camvid/train/0001TP_*.png)
for f in "${C[@]:0:2}"; do ln -s "$f" "$W/new-drive/"; done
.venv/bin/simplace index add --index "$W/my-index" --images "$W/new-drive" --prefix drive7/ \
  --weights-dir "$ASSETS/weights" || fail "simplace index add"
.venv/bin/simplace index remove --index "$W/my-index" --places 0016E5 || fail "simplace index remove"
.venv/bin/simplace index versions "$W/my-index" | grep -q '^\*   4 .* remove .* 6 references' || fail "simplace index versions"
# the camera calibration went through the add and the remove, measured again on 6 references
.venv/bin/simplace index info "$W/my-index" --json | .venv/bin/python -c '
import json, sys; cam = json.load(sys.stdin)["camera_calibration"]
assert (cam["name"], cam["measured_against"]) == ("fleet-frames", 6), cam' || fail "the calibration after add and remove"
.venv/bin/simplace index rollback --index "$W/my-index" --to 1 || fail "simplace index rollback"
.venv/bin/simplace index verify "$W/my-index" || fail "simplace index verify after rollback"
.venv/bin/simplace models >/dev/null || fail "simplace models"
echo "README CHECK PASSED"
