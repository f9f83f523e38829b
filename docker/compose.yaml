# Build an index from a folder of reference images, then serve it: three replicas (SIMPLACE_REPLICAS) behind
# HAProxy (docker/haproxy.cfg, health-checked on /readyz) sharing their request records in Redis.
#   REFERENCES_DIR=/path/to/day/images WEIGHTS_DIR=/path/to/weights docker compose -f docker/compose.yaml up
# API keys: one per line in docker/api_keys.txt (not committed). The service answers on SIMPLACE_PORT (8000).
name: simplace
services:
  index:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: simplace:latest
    # the product's default network and descriptor (app/defaults.py), as the README's default index; add
    # "--segmenter", "NAME" and "--descriptor", "NAME" here for others
    command: ["index", "build", "--images", "/references", "--out", "/index/current", "--if-missing"]
    environment:
      SIMPLACE_WEIGHTS_DIR: /weights
    volumes:
      - "${REFERENCES_DIR:?set REFERENCES_DIR to a folder of daytime reference images}:/references:ro"
      - "${WEIGHTS_DIR:-./weights}:/weights:ro"
      - index:/index
    restart: "no"
  api:
    image: simplace:latest
    depends_on:
      index:
        condition: service_completed_successfully
      redis:
        condition: service_started
    command: ["serve", "--index", "/index/current"]
    deploy:
      replicas: ${SIMPLACE_REPLICAS:-3}
    environment:
      SIMPLACE_API_KEYS_FILE: /run/secrets/api_keys
      SIMPLACE_WEIGHTS_DIR: /weights
      SIMPLACE_MAX_CONCURRENCY: "2"
      # the multi-replica settings: records every replica reads, and each replica follows a new index version
      SIMPLACE_RECORDS: redis://redis:6379/0
      SIMPLACE_INDEX_WATCH_S: "5"
      # POST /references keeps proposed frames here; the ingest worker below judges and adds them
      SIMPLACE_INGEST_DIR: /spool
    volumes:
      - "${WEIGHTS_DIR:-./weights}:/weights:ro"
      - index:/index:ro
      - spool:/spool
    secrets:
      - api_keys
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
      interval: 15s
      timeout: 3s
      start_period: 120s
      retries: 3
    stop_grace_period: 35s
    restart: unless-stopped
  ingest:
    image: simplace:latest
    depends_on:
      index:
        condition: service_completed_successfully
    # the batch writer: every 5 minutes, the proposals through the quality gate and the accepted ones into a
    # new index version (under its writer lock; the replicas follow it). Retention: at most 50 ingested frames
    # per place, the oldest out first
    command: ["index", "ingest", "--index", "/index/current", "--spool", "/spool", "--every", "300",
              "--keep-per-place", "50", "--wait", "600"]
    environment:
      SIMPLACE_WEIGHTS_DIR: /weights
    volumes:
      - "${WEIGHTS_DIR:-./weights}:/weights:ro"
      - index:/index
      - spool:/spool
    restart: unless-stopped
  redis:
    image: redis:7-alpine
    # nothing on disk (records are a debugging aid that lives RECORD_TTL_S), memory bounded, oldest first out
    command: ["redis-server", "--save", "", "--appendonly", "no", "--maxmemory", "256mb",
              "--maxmemory-policy", "volatile-ttl"]
    restart: unless-stopped
  lb:
    image: haproxy:2.8
    depends_on: [api]
    ports:
      - "${SIMPLACE_PORT:-8000}:8000"
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    restart: unless-stopped
volumes:
  index: {}
  spool: {}
secrets:
  api_keys:
    file: ./api_keys.txt
