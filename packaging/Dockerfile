# syntax=docker/dockerfile:1
# The fleetmesh gateway as an OCI image. Build from the repository root:
#   docker build -f packaging/Dockerfile -t fleetmesh:0.1.0 .
#   docker build -f packaging/Dockerfile --build-arg PLUGINS="mqtt modbus" -t fleetmesh:mqtt-modbus .
# PLUGINS: any of rest mqtt tcp modbus mapmerge (space-separated; empty = the gateway and its sim connector only).

ARG PYTHON_VERSION=3.11

# ---- wheels: every distribution of the workspace, built once
FROM python:${PYTHON_VERSION}-slim AS wheels
RUN pip install --no-cache-dir "uv>=0.5"
WORKDIR /src
COPY . .
RUN uv build --all-packages --wheel --out-dir /wheels

# ---- install: a venv with the gateway and the plugins asked for
FROM python:${PYTHON_VERSION}-slim AS install
ARG PLUGINS="rest mqtt tcp modbus"
COPY --from=wheels /wheels /wheels
RUN set -eu; \
    pkgs="fleetmesh-gateway"; \
    for p in ${PLUGINS}; do \
      case "$p" in \
        rest|mqtt|tcp|modbus) pkgs="$pkgs fleetmesh-connector-$p" ;; \
        mapmerge) pkgs="$pkgs fleetmesh-mapmerge" ;; \
        *) echo "unknown plugin '$p' (rest mqtt tcp modbus mapmerge)" >&2; exit 1 ;; \
      esac; \
    done; \
    python -m venv /opt/fleetmesh; \
    /opt/fleetmesh/bin/pip install --no-cache-dir --find-links /wheels $pkgs; \
    /opt/fleetmesh/bin/fleetmesh plugins --strict

# ---- runtime: the venv, a non-root user, nothing else
FROM python:${PYTHON_VERSION}-slim AS runtime
ARG PLUGINS="rest mqtt tcp modbus"
LABEL org.opencontainers.image.title="fleetmesh gateway" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.fleetmesh.plugins="${PLUGINS}"
RUN groupadd --system --gid 10001 fleetmesh \
 && useradd --system --uid 10001 --gid fleetmesh --home-dir /var/lib/fleetmesh --create-home \
            --shell /usr/sbin/nologin fleetmesh
COPY --from=install /opt/fleetmesh /opt/fleetmesh
ENV PATH=/opt/fleetmesh/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
# The config is mounted here; the egress buffers go to the working directory (a volume).
VOLUME ["/var/lib/fleetmesh"]
WORKDIR /var/lib/fleetmesh
USER 10001:10001
# 7447: the Zenoh bus (when the gateway listens); 9464: metrics, /healthz, /readyz (the metrics: section)
EXPOSE 7447 9464
STOPSIGNAL SIGTERM
ENTRYPOINT ["fleetmesh"]
CMD ["run", "/etc/fleetmesh/gateway.yaml", "--log-format", "json"]
