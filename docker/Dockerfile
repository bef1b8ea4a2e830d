# irfix localization service, CPU only, runs as a non-root user.
#   docker compose -f docker/compose.yaml up --build     (context: the repository root)
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY models models
COPY tiles tiles
COPY service service
# IRFIX_EXTRAS=ray adds Ray for `irfix index --ray` (docker/ray-compose.yaml)
ARG IRFIX_EXTRAS=""
RUN pip wheel --no-cache-dir --wheel-dir /wheels ".${IRFIX_EXTRAS:+[$IRFIX_EXTRAS]}"

FROM python:3.11-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 irfix \
    && mkdir -p /data /caches \
    && chown irfix:irfix /data
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
USER irfix
WORKDIR /home/irfix
ENV PYTHONUNBUFFERED=1 \
    IRFIX_DB=/data/irfix-service.sqlite \
    IRFIX_CACHES='["/caches/reference"]' \
    IRFIX_MODEL=llfe-fast-fr
VOLUME ["/data"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request as u; sys.exit(0 if u.urlopen('http://127.0.0.1:8080/ready', timeout=4).status == 200 else 1)"]
CMD ["irfix", "serve", "--host", "0.0.0.0", "--port", "8080"]
