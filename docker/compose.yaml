# Build an index from a folder of reference images, then serve it.
#   REFERENCES_DIR=/path/to/day/images WEIGHTS_DIR=/path/to/weights docker compose -f docker/compose.yaml up
# API keys: one per line in docker/api_keys.txt (not committed).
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
    command: ["serve", "--index", "/index/current"]
    environment:
      SIMPLACE_API_KEYS_FILE: /run/secrets/api_keys
      SIMPLACE_WEIGHTS_DIR: /weights
      SIMPLACE_MAX_CONCURRENCY: "2"
    ports:
      - "${SIMPLACE_PORT:-8000}:8000"
    volumes:
      - "${WEIGHTS_DIR:-./weights}:/weights:ro"
      - index:/index:ro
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
volumes:
  index: {}
secrets:
  api_keys:
    file: ./api_keys.txt
