# agloc service image. Multi-stage: a builder makes a virtual environment with the same install
# steps as the README (pip with constraints-cpu.txt), the runtime stage copies it and runs as a
# non-root user. Build (see README "Container"):
#   buildah bud --format docker -f docker/Dockerfile -t agloc .      (or: docker build -f docker/Dockerfile .)
ARG BASE=python:3.11-slim

FROM ${BASE} AS builder
# Optional local wheel directory (e.g. a machine's CPU torch wheel); empty means the package index.
ARG PIP_FIND_LINKS=
ENV PIP_FIND_LINKS=${PIP_FIND_LINKS} PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml constraints-cpu.txt README.md ./
COPY model ./model
COPY indexer ./indexer
COPY service ./service
COPY synth ./synth
RUN pip install -q --upgrade pip && pip install -q -c constraints-cpu.txt '.[s3]' \
    && python -c "import model, indexer, synth, service.app, s3fs"

FROM ${BASE} AS runtime
COPY --from=builder /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 \
    AGLOC_HOST=0.0.0.0 AGLOC_PORT=8000 AGLOC_STORE=/data/store AGLOC_CACHE_DIR=/data/cache \
    OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 MALLOC_ARENA_MAX=2
RUN (getent passwd agloc >/dev/null || useradd --system --uid 10001 --home-dir /home/agloc --create-home agloc) \
    && mkdir -p /data && chown agloc /data
USER agloc
WORKDIR /home/agloc
EXPOSE 8000
VOLUME ["/data"]
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import os,urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('AGLOC_PORT','8000'), timeout=4)" || exit 1
ENTRYPOINT ["agloc"]
CMD ["serve"]
