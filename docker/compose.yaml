# Index a city once, then serve it. ALS files go in ./als (LAS/LAZ/COPC, any CRS).
#   docker compose -f docker/compose.yaml run --rm indexer     # one-shot: ./als -> volume:/data/store
#   docker compose -f docker/compose.yaml up -d api            # serve it on http://127.0.0.1:8000
services:
  indexer:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: agloc:latest
    profiles: ["index"]
    command: ["index", "/als", "--out", "/data/store", "--city", "${AGLOC_CITY:-city}"]
    volumes:
      - ../als:/als:ro
      - agloc-data:/data
  api:
    image: agloc:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["serve", "/data/store", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      AGLOC_MAX_UPLOAD_MB: "200"
      AGLOC_API_KEYS: "${AGLOC_API_KEYS:-}"
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - agloc-data:/data:ro
volumes:
  agloc-data:
