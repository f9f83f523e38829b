# syntax=docker/dockerfile:1
# simplace service image: CPU PyTorch, the product installed as a wheel, non-root, index mounted read-only.
#   docker build -f docker/Dockerfile -t simplace .
# Build arguments:
#   PYTHON_IMAGE      base image (the official slim Python)
#   TORCH_INDEX_URL   where pip finds the CPU torch wheel (PyTorch's CPU index by default)
#   TORCH_FIND_LINKS  a folder of wheels mounted into the build instead (e.g. -v /opt/wheels:/wheels:ro)
ARG PYTHON_IMAGE=python:3.11-slim

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY app ./app
COPY index_builder ./index_builder
RUN python -m venv /opt/simplace \
 && /opt/simplace/bin/pip install --upgrade pip wheel setuptools \
 && if [ -n "$TORCH_FIND_LINKS" ]; then \
      /opt/simplace/bin/pip install --no-index --find-links "$TORCH_FIND_LINKS" torch==2.13.0 \
      || /opt/simplace/bin/pip install --find-links "$TORCH_FIND_LINKS" torch==2.13.0; \
    else \
      /opt/simplace/bin/pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; \
    fi \
 && /opt/simplace/bin/pip wheel --no-deps -w /tmp/dist . \
 && /opt/simplace/bin/pip install /tmp/dist/simplace-*.whl \
 && /opt/simplace/bin/pip uninstall -y pip wheel setuptools \
 && find /opt/simplace -name '__pycache__' -prune -exec rm -rf {} +

FROM ${PYTHON_IMAGE}
RUN useradd --system --uid 10001 --create-home --home-dir /home/simplace simplace \
 && mkdir -p /index /weights && chown simplace /index
COPY --from=build /opt/simplace /opt/simplace
ENV PATH=/opt/simplace/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    SIMPLACE_HOST=0.0.0.0 \
    SIMPLACE_PORT=8000 \
    SIMPLACE_INDEX=/index \
    SIMPLACE_WEIGHTS_DIR=/weights \
    SIMPLACE_CACHE_DIR=/home/simplace/.cache/simplace \
    SIMPLACE_EXPORT_DIR=/home/simplace/.cache/simplace/exports \
    NUMBA_CACHE_DIR=/home/simplace/.cache/numba
USER simplace
WORKDIR /home/simplace
EXPOSE 8000
VOLUME ["/index"]
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=15s --timeout=3s --start-period=120s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('SIMPLACE_PORT', '8000'), timeout=2)"]
ENTRYPOINT ["simplace"]
CMD ["serve"]
