"""Push mode: robots POST their state to the gateway's HTTP endpoint."""

from __future__ import annotations

import asyncio
import copy
import math
import time

import requests
import yaml

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, free_port, running_gateway, wait_until
from fleetmesh.schemas import OperationalState

TOKEN = "push-token-for-tests"


def push_yaml(example, port: int, block_overrides: dict | None = None, **push_overrides) -> str:
    base = example["connectors"][0]
    push = {
        "host": "127.0.0.1",
        "port": port,
        "path": "/push",
        "state": copy.deepcopy(base["endpoints"][0]["state"]),
        "auth": {"type": "bearer", "token": "${PUSH_TOKEN}"},
        "stale_after": 0.3,
        **push_overrides,
    }
    block = {
        "type": "rest",
        "name": "mir-push",
        "fleet": "mir",
        "vendor": "MiR",
        "offline_after": 2,
        "robots": ["mir-1", "mir-2"],
        "push": push,
        **(block_overrides or {}),
    }
    return yaml.safe_dump({"gateway": {"id": "push-gw", "log_interval": 0.5}, "connectors": [block]})


async def _call(fn, *args, **kwargs):
    """A blocking requests call off the event loop (the loop serves the push endpoint)."""
    return await asyncio.to_thread(fn, *args, timeout=5, **kwargs)


async def _listening(gw) -> None:
    await wait_until(lambda: gw.connectors[0].push_port, message="push endpoint listening")


async def _opstate(client, robot):
    s = (await client.states()).get(f"fleetmesh/robot/mir/{robot}/state")
    return s.operational_state if s else None


async def test_pushed_states_from_the_simulator(example, sim_factory, monkeypatch):
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    async with running_gateway(push_yaml(example, port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _listening(gw)
        pusher = sim_factory(
            robots=2,
            extra=("--push", f"http://127.0.0.1:{port}/push/mir-{{n}}", "--push-period", "0.1", "--push-token", TOKEN),
        )
        pusher.admin(2, position={"x": 1.0, "y": 2.0, "orientation": -90}, state_id=10)

        async def estopped():
            s = (await client.states()).get("fleetmesh/robot/mir/mir-2/state")
            return s if s and s.operational_state == OperationalState.EMERGENCY_STOP else None

        state = await wait_until(estopped, message="pushed mir-2")
        assert (state.pose.x, state.pose.y) == (1.0, 2.0) and math.isclose(state.pose.theta, -math.pi / 2)
        assert state.vendor == "MiR"
        await wait_until(lambda: _is(client, "mir-1", OperationalState.IDLE), message="pushed mir-1")
        pusher.kill()
        await wait_until(lambda: _is(client, "mir-1", OperationalState.OFFLINE), message="stale -> offline")
        assert "no push for" in gw.stats.robots["mir/mir-1"].last_error
        pusher.start()
        await wait_until(lambda: _is(client, "mir-1", OperationalState.IDLE), message="pushing again")


async def _is(client, robot, expected):
    return await _opstate(client, robot) == expected


async def test_bad_pushes_get_clear_answers(example, monkeypatch):
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    url = f"http://127.0.0.1:{port}/push"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    good = {"position": {"x": 1, "y": 2, "orientation": 0}, "battery_percentage": 50, "state_id": 3, "errors": []}
    async with running_gateway(push_yaml(example, port)) as gw, consumer_bus(gw):
        await _listening(gw)
        with requests.Session() as s:
            r = await _call(s.post, f"{url}/mir-1", json=good)
            assert r.status_code == 401
            r = await _call(s.post, f"{url}/mir-1", json=good, headers={"Authorization": "Bearer nope"})
            assert r.status_code == 401
            r = await _call(s.post, f"{url}/mir-1", data=b"<xml/>", headers=auth)
            assert r.status_code == 400 and "not JSON" in r.json()["error"]
            r = await _call(s.post, f"{url}/mir-9", json=good, headers=auth)
            assert r.status_code == 404 and "unknown robot 'mir-9'" in r.json()["error"]
            r = await _call(s.get, f"{url}/mir-1", headers=auth)
            assert r.status_code == 405
            r = await _call(s.post, f"{url}/mir-1", json={"battery_percentage": 50}, headers=auth)
            assert r.status_code == 422 and "missing 'position." in r.json()["error"]
            r = await _call(s.post, f"{url}/mir-1", data=b"x" * (2 << 20), headers=auth)
            assert r.status_code == 413
        with requests.Session() as s:
            r = await _call(s.post, f"{url}/mir-1", json=good, headers=auth)
            assert r.status_code == 204
            # chunked upload on the same keep-alive connection
            r = await _call(
                s.post,
                f"{url}/mir-2",
                data=iter(
                    [b'{"position": {"x": 3, "y": 4, "orientation": 0},', b' "battery_percentage": 20, "state_id": 5}']
                ),
                headers=auth,
            )
            assert r.status_code == 204
        robot = gw.stats.robots["mir/mir-1"]
        assert robot.rejected["bad_json"] == 1 and robot.rejected["mapping"] == 1 and robot.normalized == 1
        connector = gw.stats.connectors["mir-push"]
        assert connector.rejected["push_401"] == 2 and connector.rejected["push_404"] == 1
        assert gw.stats.robots["mir/mir-2"].normalized == 1


async def test_robot_id_in_the_body_and_batches(example, monkeypatch):
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    commands = {"base_url": "http://127.0.0.1:9/robots/${n}", "commands": example["connectors"][0]["commands"]}
    text = push_yaml(example, port, commands, robot_id={"path": "robot_name"}, accept_unknown=True)
    doc = {"position": {"x": 1, "y": 2, "orientation": 0}, "battery_percentage": 50, "state_id": 4}
    async with running_gateway(text) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _listening(gw)
        headers = {"Authorization": f"Bearer {TOKEN}"}
        batch = [{**doc, "robot_name": f"amr-{i}"} for i in range(3)]
        r = await _call(requests.post, f"http://127.0.0.1:{port}/push", json=batch, headers=headers)
        assert r.status_code == 204, r.text
        r = await _call(
            requests.post, f"http://127.0.0.1:{port}/push", json={**doc, "robot_name": "bad id!"}, headers=headers
        )
        assert r.status_code == 400 and "not a valid key segment" in r.json()["error"]

        async def three():
            states = await client.states()
            return all(states.get(f"fleetmesh/robot/mir/amr-{i}/state") for i in range(3))

        await wait_until(three, message="three pushed robots")
        assert await _opstate(client, "amr-1") == OperationalState.PAUSED
        # a pushed robot without a base_url takes no commands, and says so
        from fleetmesh.schemas import Pause

        reply = await client.send("mir", "amr-1", Pause())
        assert reply.status.value == "rejected" and "no base_url" in reply.message


async def test_push_over_https_with_robot_certificates(example, monkeypatch, pki):
    """With push.tls and a client_ca, only robots presenting a certificate the CA signed get to push."""
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    tls = {"cert": str(pki / "server.pem"), "key": str(pki / "server.key"), "client_ca": str(pki / "ca.pem")}
    good = {"position": {"x": 1, "y": 2, "orientation": 0}, "battery_percentage": 50, "state_id": 3}
    url = f"https://127.0.0.1:{port}/push/mir-1"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    async with running_gateway(push_yaml(example, port, tls=tls)) as gw, consumer_bus(gw):
        await _listening(gw)
        r = await _call(
            requests.post,
            url,
            json=good,
            headers=auth,
            verify=str(pki / "ca.pem"),
            cert=(str(pki / "client.pem"), str(pki / "client.key")),
        )
        assert r.status_code == 204
        try:
            await _call(requests.post, url, json=good, headers=auth, verify=str(pki / "ca.pem"))
            refused = False
        except requests.RequestException:  # no certificate: no TLS session, no push
            refused = True
        assert refused
        assert gw.stats.robots["mir/mir-1"].normalized >= 1
        assert gw.connectors[0].push_server.stats()["malformed"] >= 1


async def test_a_large_batch_does_not_stop_the_other_pushes_meanwhile(example, monkeypatch):
    """A batch of 8,000 states (under 1 MiB) of mir-1, and once it is being taken in, one push of mir-2 on another
    connection: mir-2's is answered before the batch is through. Before, the batch held the event loop
    from its first document to its last (every robot, poll and command waited)."""
    monkeypatch.setenv("PUSH_TOKEN", TOKEN)
    port = free_port()
    text = push_yaml(example, port, robot_id={"path": "robot_name"}, accept_unknown=True)
    doc = {"position": {"x": 1, "y": 2, "orientation": 0}, "battery_percentage": 50, "state_id": 4}
    batch = [{**doc, "position": {**doc["position"], "x": i}, "robot_name": "mir-1"} for i in range(8_000)]
    headers = {"Authorization": f"Bearer {TOKEN}"}
    async with running_gateway(text) as gw:
        await _listening(gw)
        url = f"http://127.0.0.1:{port}/push"

        def other_push_when_the_batch_began() -> tuple[int, int]:
            """(status of mir-2's push, mir-1's states taken in by then), from a thread of its own."""
            deadline = time.monotonic() + 30
            while "mir/mir-1" not in gw.stats.robots or not gw.stats.robots["mir/mir-1"].received:
                assert time.monotonic() < deadline, "the batch never began"
                time.sleep(0.001)
            r = requests.post(f"{url}/mir-2", json=doc, headers=headers, timeout=30)
            return r.status_code, gw.stats.robots["mir/mir-1"].received

        other = asyncio.create_task(asyncio.to_thread(other_push_when_the_batch_began))
        big = await _call(requests.post, url, json=batch, headers=headers)
        status, taken = await other
        assert big.status_code == 204 and status == 204
        assert taken < len(batch), "mir-2's push waited for the whole batch"
        assert gw.stats.robots["mir/mir-1"].normalized == len(batch)
