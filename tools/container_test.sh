#!/usr/bin/env bash
# make container-test: build docker/Dockerfile with buildah, start the service from the image on
# loopback over a small store, and localize a scan through it. Needs buildah (no Docker engine).
# Uses ../shared/tools/container-base.sh for a local base image when present (images cannot be
# pulled on the development machines); elsewhere the Dockerfile's default base is pulled.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV_AGLOC=.venv/bin/agloc
IMAGE=localhost/agloc:test
WORK=${AGLOC_CONTAINER_WORK:-.cache/container-test}
PORT=${AGLOC_CONTAINER_PORT:-18765}
S3_PORT=${AGLOC_CONTAINER_S3_PORT:-18766}

build_args=()
if [ -x ../shared/tools/container-base.sh ]; then
  ../shared/tools/container-base.sh >/dev/null
  build_args+=(--pull=never --build-arg BASE=localhost/agloc-base:bookworm)
fi
vols=()
if [ -n "${PIP_FIND_LINKS:-}" ] && [ -d "${PIP_FIND_LINKS}" ]; then
  vols+=(-v "$PIP_FIND_LINKS:$PIP_FIND_LINKS:ro")
  build_args+=(--build-arg PIP_FIND_LINKS="$PIP_FIND_LINKS")
fi
if [ -n "${PIP_CERT:-}" ] && [ -f "${PIP_CERT}" ]; then
  vols+=(-v "$PIP_CERT:$PIP_CERT:ro")
fi

echo "== build $IMAGE"
buildah bud --format docker --isolation chroot --layers "${vols[@]}" "${build_args[@]}" \
  -f docker/Dockerfile -t "$IMAGE" .

echo "== small store (host venv, shipped model)"
mkdir -p "$WORK"
if [ -f "$WORK/store/manifest.json" ] && ! "$(dirname "$VENV_AGLOC")/python" -c \
     'import sys; from indexer.store import indexed_with; sys.exit(0 if indexed_with(sys.argv[1], "polar_ensemble_oriented") else 1)' \
     "$WORK/store"; then
  echo "the cached store was indexed with other weights: indexing again"
  rm -rf "$WORK/store"
fi
if [ ! -f "$WORK/store/manifest.json" ]; then
  rm -rf "$WORK/store"
  [ -f "$WORK/city/ground/poses.csv" ] || { rm -rf "$WORK/city"; $VENV_AGLOC synth "$WORK/city" --seed 4242 --size 250 --trajectory-km 0.3 --no-progress; }
  $VENV_AGLOC index "$WORK/city/als" --out "$WORK/store" --city ctest --no-progress
fi
chmod -R a+rX "$WORK"

echo "== serve from the image on 127.0.0.1:$PORT"
ctr=$(buildah from --pull=never "$IMAGE")
cleanup() { kill "${srv:-0}" 2>/dev/null || true; wait "${srv:-0}" 2>/dev/null || true; buildah rm "$ctr" >/dev/null 2>&1 || true; }
trap cleanup EXIT
wait_ready() {  # the service in the background ($srv) answers /readyz, within 120 s
  for _ in $(seq 1 120); do
    if curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null 2>&1; then return 0; fi
    kill -0 "$srv" 2>/dev/null || { echo "service exited"; exit 1; }
    sleep 1
  done
  echo "service not ready after 120 s"; exit 1
}
buildah run --isolation chroot -v "$PWD/$WORK/store:/data/store:ro" "$ctr" -- \
  agloc serve /data/store --host 127.0.0.1 --port "$PORT" --log-level warning &
srv=$!
wait_ready
curl -fsS "http://127.0.0.1:$PORT/readyz"; echo
scans=("$WORK"/city/ground/*/*.ply)
scan=${scans[0]}
echo "== localize $scan through the container"
$VENV_AGLOC localize "$scan" --url "http://127.0.0.1:$PORT"
curl -fsS -o /dev/null -w "GET /coverage -> %{http_code}\n" "http://127.0.0.1:$PORT/coverage"
kill "$srv"; wait "$srv" 2>/dev/null || true; srv=

echo "== serve s3://agloc/ctest from the image (a local S3 server, moto, on 127.0.0.1:$S3_PORT)"
.venv/bin/moto_server -H 127.0.0.1 -p "$S3_PORT" >/dev/null 2>&1 &
s3=$!
trap 'kill "${s3:-0}" 2>/dev/null || true; cleanup' EXIT
s3env=(FSSPEC_S3_ENDPOINT_URL="http://127.0.0.1:$S3_PORT" AWS_ACCESS_KEY_ID=ctest AWS_SECRET_ACCESS_KEY=ctest
       AWS_DEFAULT_REGION=us-east-1)
for _ in $(seq 1 30); do curl -fsS -o /dev/null "http://127.0.0.1:$S3_PORT/" 2>/dev/null && break; sleep 0.5; done
curl -fsS -X PUT -o /dev/null "http://127.0.0.1:$S3_PORT/agloc"
env "${s3env[@]}" $VENV_AGLOC push "$WORK/store" s3://agloc/ctest --no-progress
buildah run --isolation chroot "${s3env[@]/#/--env=}" "$ctr" -- \
  agloc serve s3://agloc/ctest --host 127.0.0.1 --port "$PORT" --log-level warning &
srv=$!
wait_ready
$VENV_AGLOC localize "$scan" --url "http://127.0.0.1:$PORT"
echo "container-test: OK"
