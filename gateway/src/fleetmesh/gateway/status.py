"""``fleetmesh status``: every gateway's health and readiness, asked over the bus.

The gateways are found by their liveliness tokens (``fleetmesh/gateway/<id>``);
each is asked ``fleetmesh/gateway/<id>/health``, the exact key its queryable
answers.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import Bus, BusError, QueryError

__all__ = ["gateway_reports", "render", "status"]


async def gateway_reports(bus: Bus, gateway_id: str | None = None, timeout: float = 3.0) -> dict[str, Any]:
    """``{gateway id: its report}`` (a report is ``{"error": ...}`` when the gateway did not answer)."""
    if gateway_id is not None:
        ids = [gateway_id]
    else:
        tokens = await bus.alive(f"{keys.GATEWAY}/*", timeout=timeout)
        ids = sorted({t.split("/")[2] for t in tokens})
    out: dict[str, Any] = {}
    for gid in ids:
        try:
            replies = await bus.get(keys.health(gid), timeout=timeout)
        except QueryError as exc:
            out[gid] = {"error": str(exc)}
            continue
        out[gid] = replies[0].json() if replies else {"error": "no answer"}
    return out


def render(reports: dict[str, Any]) -> list[str]:
    """One line per gateway (``<id>  healthy  ready``), then its problems, indented."""
    lines = []
    width = max((len(g) for g in reports), default=0)
    for gid, report in reports.items():
        if "error" in report:
            lines.append(f"{gid.ljust(width)}  NO ANSWER: {report['error']}")
            continue
        health, ready = report["health"], report["readiness"]
        lines.append(
            f"{gid.ljust(width)}  {'healthy' if health['healthy'] else 'NOT HEALTHY'}  "
            f"{'ready' if ready['ready'] else 'NOT READY'}"
        )
        lines += [f"  - {p}" for p in [*health["problems"], *ready["problems"]]]
    return lines


async def status(bus_config: BusConfig, gateway_id: str | None, as_json: bool, timeout: float = 3.0) -> int:
    """Print the reports; 0 when every gateway is healthy and ready, 1 when one is not, 2 when none answered
    (or the bus cannot be reached)."""
    try:
        async with Bus(bus_config) as bus:
            reports = await gateway_reports(bus, gateway_id, timeout)
    except BusError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(json.dumps(reports, indent=2) if as_json else "\n".join(render(reports)) or "no gateway found")
    answered = [r for r in reports.values() if "error" not in r]
    if not answered:
        return 2
    ok = len(answered) == len(reports) and all(r["health"]["healthy"] and r["readiness"]["ready"] for r in answered)
    return 0 if ok else 1
