# docker compose -f docker/compose.yaml up --build
# Build the reference cache first, on the host or in the image:
#   irfix index reference.tif --cache ./cache        (IRFIX_CACHE_DIR points at it)
services:
  irfix:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: irfix:0.1.0
    ports:
      - "8080:8080"
    environment:
      IRFIX_CACHES: '["/caches/reference"]'
      IRFIX_DB: /data/irfix-service.sqlite
      IRFIX_MODEL: llfe-fast-fr
      IRFIX_THREADS: "2"
      IRFIX_MAX_UPLOAD_BYTES: "33554432"
    volumes:
      - ${IRFIX_CACHE_DIR:-./cache}:/caches/reference:ro
      - irfix-data:/data
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    restart: unless-stopped

volumes:
  irfix-data: {}
