"""Periodic polling of one endpoint of one robot, into the robot's state and telemetry."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fleetmesh.connectors.rest.config import EndpointConfig
from fleetmesh.connectors.rest.errors import BadResponse
from fleetmesh.connectors.rest.link import RobotLink
from fleetmesh.gateway.sdk import PollTarget, StateNormalizer, TelemetryNormalizer

__all__ = ["CompiledEndpoint", "EndpointPoller"]


class CompiledEndpoint:
    """An endpoint's config with its normalizers compiled once, shared by every robot."""

    def __init__(self, config: EndpointConfig):
        self.config = config
        self.state = StateNormalizer(config.state) if config.state is not None else None
        self.telemetry = TelemetryNormalizer(config.telemetry) if config.telemetry else None


class EndpointPoller:
    """One endpoint of one robot as a :class:`PollTarget` of the gateway's :class:`Poller`, which keeps its
    period; while the robot is down only its first endpoint probes it (paced by the backoff), the others wait
    until it answers again."""

    def __init__(
        self,
        link: RobotLink,
        endpoint: CompiledEndpoint,
        observer: Callable[[Any], None] | None = None,
        offset: float = 0.0,
    ):
        self.link = link
        self.observer = observer
        """Also given every answer (the map watcher reads the current map id from the status)."""
        self.endpoint = endpoint
        cfg = endpoint.config
        self.method = cfg.method
        self.path = str(cfg.path.render(link.vars))
        self.body: Any = cfg.body.render(link.vars) if cfg.body is not None else None
        self.target = PollTarget(
            link.reach, self.fetch, cfg.period, offset, name=f"rest {link.handle.robot_id} {cfg.label}"
        )
        self._ok = False

    async def poll_once(self) -> bool:
        """One poll now (failures counted as the poller counts them): True when a document was mapped and
        published."""
        self._ok = False
        await self.target.poll_once()
        return self._ok

    async def fetch(self) -> None:
        """Fetch, map and publish the endpoint's answer; raises :class:`RequestError` when the robot gave
        none (the poller counts that failure), an answer that is no JSON is a counted rejection."""
        link = self.link
        stats = link.stats
        stats.attempts += 1
        try:
            doc = await link.call(self.method, self.path, self.body)
        except BadResponse as exc:  # the robot answered: reachable, but the answer is of no use
            link.handle.reject(exc.category, str(exc))
            stats.failed += 1
            return
        except BaseException:
            stats.failed += 1
            raise
        ep = self.endpoint
        try:
            ok = link.handle.ingest(doc, state=ep.state, telemetry=ep.telemetry, replace=ep.config.replace)
            if self.observer is not None:
                self.observer(doc)
        except Exception as exc:
            link.handle.reject("internal", f"cannot map the answer: {type(exc).__name__}: {exc}"[:300])
            ok = False
        if ok:
            stats.ok += 1
        else:
            stats.failed += 1
        self._ok = ok
