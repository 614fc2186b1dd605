"""The template's own test: a real UDP socket, a real gateway, a real Zenoh consumer."""

from __future__ import annotations

import json
import socket

from fleetmesh.gateway.sdk import FleetClient
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until


async def test_datagrams_become_states() -> None:
    port = free_port()
    config = f"""
        connectors:
          - type: udpjson
            fleet: scanners
            port: {port}
            robot_id: {{path: id}}
            state:
              pose.x: {{path: x, unit: mm}}
    """
    async with running_gateway(config) as gw, consumer_bus(gw) as bus:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"not json", ("127.0.0.1", port))
            s.sendto(json.dumps({"id": "u1", "x": 1500}).encode(), ("127.0.0.1", port))
        states = await wait_until(lambda: FleetClient(bus).states(), message="a state")
        [state] = states.values()
        assert state.robot_id == "u1" and state.pose is not None and state.pose.x == 1.5
        assert gw.stats.connector("udpjson").rejected["bad_datagram"] == 1
