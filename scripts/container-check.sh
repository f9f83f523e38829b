#!/usr/bin/env bash
# Builds docker/Dockerfile with Podman, runs the container against a small index built here, checks
# /readyz and a real POST /segment from outside the container, then removes everything it made.
# Fails loudly where it cannot run (no Podman, no root): a container check never passes silently.
#   ASSETS=../shared/assets bash scripts/container-check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ASSETS=${SIMPLACE_ASSETS_DIR:-$(cd .. && pwd)/shared/assets}
fail() { echo "CONTAINER CHECK FAILED: $*" >&2; exit 1; }
[ -d "$ASSETS/weights" ] || fail "no weights at $ASSETS/weights (set SIMPLACE_ASSETS_DIR)"
[ "$(id -u)" = 0 ] || fail "needs root to install and run podman"

W=$(mktemp -d); export DEBIAN_FRONTEND=noninteractive
P=""
cleanup() {
  if [ -n "$P" ]; then $P rm -f simplace-check >/dev/null 2>&1 || true; $P rmi -a -f >/dev/null 2>&1 || true; fi
  rm -rf "$W"
}
trap cleanup EXIT
if ! command -v podman >/dev/null || ! command -v debootstrap >/dev/null; then
  apt-get update -qq && apt-get install -y -qq podman runc debootstrap >/dev/null || fail "could not install podman"
fi
# runc, not crun (this kernel mixes cgroup v1 and v2); ulimits within the hard limits
cat > "$W/containers.conf" <<CONF
[containers]
default_ulimits = ["nofile=$(ulimit -Hn):$(ulimit -Hn)", "nproc=32768:32768"]
[engine]
runtime = "runc"
CONF
export CONTAINERS_CONF=$W/containers.conf
P="podman --root $W/storage --runroot $W/run"
R=$W/rootfs
# A local stand-in for the official python:3.11-slim (no registry is reachable here)
MIRROR=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources)
debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,ca-certificates bookworm "$R" "$MIRROR" \
  >"$W/debootstrap.log" 2>&1 || { tail -20 "$W/debootstrap.log"; fail "debootstrap failed"; }
cp /usr/local/share/ca-certificates/*.crt "$R/usr/local/share/ca-certificates/" 2>/dev/null || true
chroot "$R" update-ca-certificates >/dev/null
rm -f "$R"/usr/lib/python3*/EXTERNALLY-MANAGED; ln -sf /usr/bin/python3 "$R/usr/local/bin/python"
tar -C "$R" -c . | $P import --change 'CMD ["python3"]' - docker.io/library/python:3.11-slim >/dev/null
rm -rf "$R"

# The CPU torch wheel lies in pip's find-links folder on these machines
WHEELS=$(pip config list 2>/dev/null | awk -F"'" '/find-links/ && !seen {print $2; seen=1}')
BUILD_ARGS=()
VOLS=()
if [ -n "$WHEELS" ] && ls "$WHEELS"/torch-2.13.0* >/dev/null 2>&1; then
  BUILD_ARGS+=(--build-arg TORCH_FIND_LINKS=/wheels); VOLS+=(-v "$WHEELS:/wheels:ro")
fi
t0=$(date +%s)
$P build --pull=never --network=host "${VOLS[@]}" "${BUILD_ARGS[@]}" -f docker/Dockerfile -t localhost/simplace:check . \
  >"$W/build.log" 2>&1 || { tail -40 "$W/build.log"; fail "image build failed"; }
echo "image built in $(( $(date +%s) - t0 )) s; size: $($P image inspect localhost/simplace:check --format '{{.Size}}') bytes"

# A small index built on the host, mounted read-only
.venv/bin/python - "$ASSETS" "$W" <<'PY'
import sys
from pathlib import Path
from index_builder.build import build_index
assets, w = Path(sys.argv[1]), Path(sys.argv[2])
refs = w / "refs"; refs.mkdir()
for pat in ("0006R0_*.png", "0016E5_*.png"):
    for f in sorted((assets / "camvid" / "train").glob(pat))[:6]:
        (refs / f.name).symlink_to(f.resolve())
build_index(refs, w / "index", "espnetv2-s0.5-cityscapes", weights_dir=assets / "weights", progress=False)
PY
chmod -R a+rX "$W/index"
PORT=$(.venv/bin/python -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
KEY=container-check-$RANDOM$RANDOM
$P run -d --name simplace-check --network=host -v "$W/index:/index:ro" -v "$ASSETS/weights:/weights:ro" \
  -e SIMPLACE_PORT="$PORT" -e SIMPLACE_API_KEYS="$KEY" -e SIMPLACE_K=3 -e SIMPLACE_L=6 \
  localhost/simplace:check >/dev/null
ok=""
for _ in $(seq 1 120); do
  if curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null 2>&1; then ok=1; break; fi
  sleep 1
done
[ -n "$ok" ] || { $P logs simplace-check | tail -40; fail "/readyz never answered 200"; }
echo "readyz: $(curl -fsS "http://127.0.0.1:$PORT/readyz")"
# a glob, not `ls | head`: under pipefail a reader that stops early kills the script with SIGPIPE (141)
QUERIES=("$ASSETS"/camvid/test/Seq05VD_*.png); QUERY=${QUERIES[0]}
code=$(curl -sS -o "$W/answer.json" -w '%{http_code}' -H "Authorization: Bearer $KEY" -H "Content-Type: image/png" \
  --data-binary @"$QUERY" "http://127.0.0.1:$PORT/segment?place=Seq05VD")
[ "$code" = 200 ] || { cat "$W/answer.json"; fail "POST /segment answered $code"; }
.venv/bin/python - "$W/answer.json" <<'PY'
import json, sys
from app.api import rle
a = json.load(open(sys.argv[1]))
m = rle.decode(a["mask"])
assert m.shape == (360, 480), m.shape
assert 0.1 < m.mean() < 0.7, m.mean()
assert all(n["place"] != "Seq05VD" for n in a["neighbours"])
print(f"segment: 200, mask {m.shape[1]}x{m.shape[0]}, road {100 * m.mean():.1f} %, {a['timings_ms']['total']:.0f} ms")
PY
code=$(curl -sS -o /dev/null -w '%{http_code}' -H "Content-Type: image/png" --data-binary @"$QUERY" \
  "http://127.0.0.1:$PORT/segment")
[ "$code" = 401 ] || fail "a request without a key answered $code, not 401"
[ "$($P inspect simplace-check --format '{{.Config.User}}')" = simplace ] || fail "the container does not run as simplace"
$P stop -t 30 simplace-check >/dev/null
echo "CONTAINER CHECK PASSED"

# Three replicas of the image behind a real HAProxy (health-checked on /readyz), sharing their request records in
# a real Redis: the links of every answer work through the balancer and on each replica, and a replica killed
# is taken out of the rotation. (compose.yaml's redis and haproxy images cannot be pulled here: the same
# servers run from Debian's packages on the host.)
if ! command -v haproxy >/dev/null || ! command -v redis-server >/dev/null; then
  apt-get install -y -qq haproxy redis-server >/dev/null || fail "could not install haproxy and redis-server"
fi
RPORT=$(.venv/bin/python -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
redis-server --port "$RPORT" --bind 127.0.0.1 --save "" --appendonly no --maxmemory 64mb \
  --maxmemory-policy volatile-ttl --daemonize yes --pidfile "$W/redis.pid" >/dev/null
PORTS=()
for i in 1 2 3; do
  p=$(.venv/bin/python -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
  PORTS+=("$p")
  $P run -d --name "simplace-replica-$i" --network=host -v "$W/index:/index:ro" -v "$ASSETS/weights:/weights:ro" \
    -e SIMPLACE_PORT="$p" -e SIMPLACE_API_KEYS="$KEY" -e SIMPLACE_K=3 -e SIMPLACE_L=6 \
    -e SIMPLACE_RECORDS="redis://127.0.0.1:$RPORT/0" -e SIMPLACE_INDEX_WATCH_S=2 localhost/simplace:check >/dev/null
done
cleanup_replicas() {
  for i in 1 2 3; do $P rm -f "simplace-replica-$i" >/dev/null 2>&1 || true; done
  [ -f "$W/redis.pid" ] && kill "$(cat "$W/redis.pid")" 2>/dev/null || true
  cleanup
}
trap cleanup_replicas EXIT
.venv/bin/python - "$W" "$KEY" "$QUERY" "$P" "${PORTS[@]}" <<'PY' || fail "the multi-replica check"
import shlex, subprocess, sys, time
from pathlib import Path
import httpx
sys.path.insert(0, "benchmarks/performance")
from local_server import Balancer
w, key, query, podman, ports = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4], [int(p) for p in sys.argv[5:]]
auth = {"Authorization": f"Bearer {key}"}
for p in ports:
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{p}/readyz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(1)
    else:
        sys.exit(f"replica on {p} never ready")
lb = Balancer(w, ports, inter_ms=1000, fall=2)
try:
    body = Path(query).read_bytes()
    links = 0
    for _ in range(3):
        a = httpx.post(f"{lb.url}/segment", content=body, headers={**auth, "Content-Type": "image/png"}, timeout=60)
        assert a.status_code == 200, a.text
        answer = a.json()
        rid = answer["request_id"]
        paths = [f"/requests/{rid}", f"/neighbours?request_id={rid}", answer["debug_url"],
                 f"/requests/{rid}/images/query.jpg"] + [n["thumbnail"] for n in answer["neighbours"]]
        for path in paths:
            for base in [lb.url] * 3 + [f"http://127.0.0.1:{p}" for p in ports]:
                r = httpx.get(base + path, headers=auth, timeout=60)
                assert r.status_code == 200, (base, path, r.status_code, r.text[:200])
                links += 1
    subprocess.run([*shlex.split(podman), "kill", "simplace-replica-3"], check=True, capture_output=True)
    t0 = time.monotonic()
    while lb.states().get("r2") != "DOWN" and time.monotonic() < t0 + 15:
        time.sleep(0.1)
    down_s = time.monotonic() - t0
    assert lb.states().get("r2") == "DOWN", lb.states()
    codes = [httpx.post(f"{lb.url}/segment", content=body, headers={**auth, "Content-Type": "image/png"},
                        timeout=60).status_code for _ in range(6)]
    assert codes == [200] * 6, codes
    print(f"replicas: {links} links followed across 3 replicas, all 200; a killed replica out of the rotation "
          f"after {down_s:.1f} s (checks every 1 s, 2 to fall); then 6 of 6 answered 200")
finally:
    lb.stop()
PY
echo "MULTI-REPLICA CHECK PASSED"
