# A Ray cluster for `irfix index --ray` (docs/INDEXING.md, "Distributed indexing on Ray"):
# one head, where the driver runs and writes the cache, and N workers that extract tiles.
# The image is docker/Dockerfile built with Ray (IRFIX_EXTRAS=ray); on real machines run the same
# image (or `pip install 'irfix[ray]'`) on every node.
#
#   export RAY_AUTH_TOKEN=$(openssl rand -hex 32)      # every node and driver shares it
#   export IRFIX_REFERENCE_DIR=/srv/references          # the GeoTIFF(s), mounted read-only everywhere
#   export IRFIX_CACHE_DIR=./cache                      # on the head only; writable by uid 10001
#   docker compose -f docker/ray-compose.yaml up --build -d --scale ray-worker=4
#   docker compose -f docker/ray-compose.yaml exec ray-head \
#       irfix index /references/ref.tif --cache /caches/reference --ray auto
#
# A COG over HTTP needs no reference volume: give its URL instead of /references/ref.tif.
x-irfix-ray: &irfix-ray
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      IRFIX_EXTRAS: ray
  image: irfix-ray:0.1.0
  environment:
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN (openssl rand -hex 32)}
    GDAL_DISABLE_READDIR_ON_OPEN: EMPTY_DIR   # COG over HTTP: no directory listing per open
    GDAL_HTTP_MAX_RETRY: "4"
  volumes:
    - ${IRFIX_REFERENCE_DIR:-./references}:/references:ro
  shm_size: 2gb                               # Ray's object store lives in /dev/shm
  security_opt:
    - no-new-privileges:true

services:
  ray-head:
    <<: *irfix-ray
    # no tile workers on the head by default: it runs the driver (SQLite writer) and Ray's GCS
    command: >-
      ray start --head --port=6379 --num-cpus=${RAY_HEAD_CPUS:-0} --include-dashboard=false
      --block
    volumes:
      - ${IRFIX_REFERENCE_DIR:-./references}:/references:ro
      - ${IRFIX_CACHE_DIR:-./cache}:/caches/reference
  ray-worker:
    <<: *irfix-ray
    command: ray start --address=ray-head:6379 --block
    depends_on:
      - ray-head
