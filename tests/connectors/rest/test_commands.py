"""Commands over the bus to the simulated robots: moves, pause/resume, refusals, unsupported actions."""

from __future__ import annotations

import math

from fleetmesh.gateway.client import FleetClient
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.schemas import (
    Cancel,
    CommandStatus,
    MoveTo,
    MoveToGoal,
    OperationalState,
    Pause,
    Pose,
    Resume,
    Teleop,
)


async def _state(client: FleetClient, robot: str):
    return (await client.states()).get(f"fleetmesh/robot/mir/{robot}/state")


async def _online(client: FleetClient, robot: str) -> None:
    async def up():
        s = await _state(client, robot)
        return s is not None and s.operational_state != OperationalState.OFFLINE

    await wait_until(up, message=f"{robot} online")


async def test_move_to_pose_drives_the_robot(sim, gw_yaml):
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _online(client, "mir-1")
        r = await client.send("mir", "mir-1", MoveTo(pose=Pose(x=2.0, y=1.5, theta=-math.pi / 2)))
        assert r.status == CommandStatus.ACCEPTED, r.message

        async def moving():
            s = await _state(client, "mir-1")
            return s if s and s.operational_state == OperationalState.MOVING else None

        state = await wait_until(moving, message="mir-1 moving")
        assert state.task_id == "1"
        assert state.extra["mission_text"] == "Moving to move"

        async def arrived():
            s = await _state(client, "mir-1")
            return s if s and s.operational_state == OperationalState.IDLE and s.pose.x == 2.0 else None

        state = await wait_until(arrived, message="mir-1 at the goal")
        assert state.pose.y == 1.5
        assert math.isclose(state.pose.theta, -math.pi / 2)
        assert state.task_id is None
        assert sim.status(1)["position"] == {"x": 2.0, "y": 1.5, "orientation": -90.0}


async def test_move_to_goal_queues_a_mission(sim, gw_yaml):
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _online(client, "mir-2")
        r = await client.send("mir", "mir-2", MoveToGoal(goal="B"))
        assert r.status == CommandStatus.ACCEPTED and r.message == "1"

        async def at_b():
            s = await _state(client, "mir-2")
            return s if s and s.pose and (s.pose.x, s.pose.y) == (5.0, 5.0) else None

        state = await wait_until(at_b, message="mir-2 at B")
        assert math.isclose(state.pose.theta, math.pi / 2)
        bad = await client.send("mir", "mir-2", MoveToGoal(goal="nowhere"))
        assert bad.status == CommandStatus.REJECTED
        assert "no mission with guid 'nowhere'" in bad.message and "HTTP 400" in bad.message


async def test_pause_resume_and_cancel(sim, gw_yaml):
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _online(client, "mir-3")
        assert (await client.send("mir", "mir-3", MoveToGoal(goal="C"))).status == CommandStatus.ACCEPTED
        r = await client.send("mir", "mir-3", Pause())
        assert r.status == CommandStatus.SUCCEEDED, r.message
        assert sim.status(3)["state_id"] == 4

        async def in_state(expected):
            s = await _state(client, "mir-3")
            return s if s and s.operational_state == expected else None

        paused = await wait_until(lambda: in_state(OperationalState.PAUSED), message="paused on the bus")
        assert paused.velocity.linear == 0.0
        r = await client.send("mir", "mir-3", Resume())
        assert r.status == CommandStatus.SUCCEEDED, r.message
        await wait_until(lambda: in_state(OperationalState.MOVING), message="moving again")
        assert (await client.send("mir", "mir-3", Cancel())).status == CommandStatus.SUCCEEDED
        assert sim.status(3)["mission_queue_id"] is None
        await wait_until(lambda: in_state(OperationalState.IDLE), message="idle after cancel")


async def test_refusal_carries_the_robots_message(sim, gw_yaml):
    sim.admin(1, state_id=10)
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _online(client, "mir-1")
        r = await client.send("mir", "mir-1", Pause())
        assert r.status == CommandStatus.REJECTED
        assert "Cannot change state while the robot is in EmergencyStop" in r.message
        assert "HTTP 409" in r.message
        r = await client.send("mir", "mir-1", Teleop(linear=0.2))
        assert r.status == CommandStatus.REJECTED and "'velocity' is not supported" in r.message
        counters = gw.stats.robots["mir/mir-1"].commands
        assert counters["rejected"] == 2


async def test_command_to_a_dead_robot(sim, gw_yaml):
    async with running_gateway(gw_yaml(sim.port)) as gw, consumer_bus(gw) as bus:
        client = FleetClient(bus)
        await _online(client, "mir-1")
        sim.kill()
        r = await client.send("mir", "mir-1", Pause())
        assert r.status == CommandStatus.UNREACHABLE

        async def offline():
            s = await _state(client, "mir-1")
            return s is not None and s.operational_state == OperationalState.OFFLINE

        await wait_until(offline, message="mir-1 offline")
        r = await client.send("mir", "mir-1", Resume(), timeout=5)
        assert r.status == CommandStatus.UNREACHABLE and "offline" in r.message
