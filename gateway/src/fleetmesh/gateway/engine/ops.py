"""The operations endpoint: ``/metrics``, ``/healthz`` and ``/readyz`` on one listener (the ``metrics:`` section).

Served by the gateway's shared :class:`~fleetmesh.gateway.infra.http.HttpServer`,
HTTPS when ``metrics.tls`` is set. ``/healthz`` and ``/readyz`` answer 200 or
503 with the JSON report of :class:`~fleetmesh.gateway.engine.health.Health`;
``/metrics`` the Prometheus text format (OpenMetrics when the scraper asks), gzipped when it accepts gzip.
``GET`` and ``HEAD`` only.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from fleetmesh.gateway.configmodels import MetricsConfig
from fleetmesh.gateway.engine.metrics import Exposition, gateway_registry
from fleetmesh.gateway.infra.http import HttpLimits, HttpServer, Request, Response

if TYPE_CHECKING:
    from fleetmesh.gateway.engine.runtime import Gateway

__all__ = ["OpsEndpoint", "split_hostport"]

log = logging.getLogger(__name__)

_LIMITS = HttpLimits(max_connections=32, header_timeout=5.0, body_timeout=5.0, idle_timeout=60.0)
"""A scraper or two and an orchestrator's probes: few connections, no bodies."""


def split_hostport(listen: str) -> tuple[str, int]:
    """``host:port`` or ``[v6]:port`` into its parts."""
    host, _, port = listen.rpartition(":")
    return host.strip("[]"), int(port)


class OpsEndpoint:
    """The metrics/health listener of one gateway."""

    def __init__(self, gateway: Gateway, config: MetricsConfig):
        self.gateway = gateway
        self.config = config
        self.registry = gateway_registry(gateway, per_robot=config.per_robot)
        self.exposition = Exposition(self.registry)
        host, port = split_hostport(config.listen)
        self.server = HttpServer(
            self._handle,
            host=host,
            port=port,
            limits=_LIMITS,
            max_body=0,
            ssl=config.tls.context() if config.tls else None,
            name="metrics",
            log_interval=gateway.config.gateway.log_interval,
        )

    @property
    def url(self) -> str:
        """Where it listens, e.g. ``http://127.0.0.1:9464``."""
        scheme = "https" if self.config.tls else "http"
        host = self.server.host
        return f"{scheme}://{f'[{host}]' if ':' in host else host}:{self.server.port}"

    async def start(self) -> int:
        """Listen; returns the port. Raises OSError when the address is taken (the gateway's start
        names the metrics endpoint as the step that failed)."""
        port = await self.server.start()
        log.info("metrics and health on %s (/metrics, /healthz, /readyz)", self.url)
        return port

    async def close(self) -> None:
        """Stop listening."""
        await self.server.close()
        self.exposition.close()

    async def _handle(self, req: Request) -> Response:
        if req.method not in ("GET", "HEAD"):
            return Response(405, b'{"error": "GET or HEAD only"}', "application/json", (("allow", "GET, HEAD"),))
        path = req.path.rstrip("/") or "/"
        health = self.gateway.health
        if path == "/metrics":
            accept, encodings = req.header("accept"), req.header("accept-encoding")
            body, ctype, gzipped = await self.exposition.body(
                accept.decode("latin-1") if accept else None, encodings.decode("latin-1") if encodings else None
            )
            return Response(200, body, ctype, (("content-encoding", "gzip"),) if gzipped else ())
        if path == "/healthz":
            report = health.healthz()
            return Response.json(200 if report["healthy"] else 503, report)
        if path == "/readyz":
            report = health.readyz()
            return Response.json(200 if report["ready"] else 503, report)
        return Response.error(404, "not found: try /metrics, /healthz or /readyz")
