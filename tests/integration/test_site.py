"""Site frames end to end: three protocols' robots map one building in their own frames, the site service
registers them, the gateway gives site poses and turns site commands into each robot's own frame.

Real parts throughout: the REST example robot in a subprocess, the Modbus example AGV (a pymodbus server),
the built-in sim connector, a gateway with the site service, a consumer on another Zenoh session. The
scenario and the measurements are bench/site.py's (the benchmark reports the timings; this test asserts
behaviour only).
"""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType

import pytest

from fleetmesh.gateway.testing import import_script, wait_until
from fleetmesh.schemas import CommandStatus, MoveTo, Pose, RegistrationSource, RegistrationStatus

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return import_script(REPO / "bench" / "site.py", "fleetmesh_bench_site")


@pytest.mark.timeout(300)
async def test_three_protocols_registered_placed_and_commanded_in_the_site_frame(bench, tmp_path):
    async with bench.site_run(tmp_path) as run:
        await wait_until(lambda: all(n in run.states for n in bench.NAMES), message="every state")
        # before any map: nobody is placed, and a site command is refused with the reason
        assert all(s.site_pose is None for s in run.states.values())
        refused = await run.client.send(
            "mir", "mir-1", MoveTo(pose=Pose(x=1.0, y=2.0, frame_id=bench.SITE)), timeout=15
        )
        assert refused.status == CommandStatus.REJECTED
        assert "not registered in site 'plant'" in refused.message

        await run.explore(poses_per_tick=12, max_ticks=40)
        for name in bench.NAMES:
            reg = run.regs[name]
            assert reg.status == RegistrationStatus.REGISTERED and reg.site == bench.SITE
            assert reg.map_id == name.replace("/", "-") + "-map"
            assert reg.source in (RegistrationSource.MERGED, RegistrationSource.REFERENCE)
        assert run.results.wrong == {}, "a robot was placed with a wrong transform"
        # the robot that never published a map is reported, not placed
        await wait_until(lambda: "sim/sim-1" in run.regs, message="sim-1's registration")
        assert run.regs["sim/sim-1"].status == RegistrationStatus.UNREGISTERED
        assert run.regs["sim/sim-1"].reason == "no map yet"

        await run.poses(per_robot=8)
        assert run.results.within() >= 0.95, run.results.pose_errors
        assert {n for n, _, _ in run.results.pose_errors} == set(bench.NAMES)

        # the site map is in site coordinates: its walls are the building's walls
        assert await run.site_map_agreement() >= 0.9

        await run.site_move_to()
        for name in ("mir/mir-1", "modbus/agv-1"):
            got = run.results.move_to[name]
            assert got["reply"] in ("accepted", "succeeded"), got
            assert got["error_m"] <= 0.10 and got["error_deg"] <= 2.0, got
        assert run.results.refused.startswith("rejected: sim/sim-1 is not registered in site 'plant' (no map yet)")

        # a move_to in the robot's own frame (no site named) passes through untouched
        agv = run.agvs[1]
        plain = await run.client.send("modbus", "agv-1", MoveTo(pose=Pose(x=0.5, y=-0.25, theta=0.0)), timeout=15)
        assert plain.status == CommandStatus.SUCCEEDED, plain.message
        await wait_until(
            lambda: (
                (agv.target is not None and abs(agv.target[0] - 500.0) < 1) or (agv.arrived and abs(agv.x - 500.0) < 1)
            ),
            timeout=60,
            message="the AGV's own-frame target",
        )


@pytest.mark.timeout(300)
async def test_a_restart_starts_from_the_persisted_frames_until_merging_confirms_them(bench, tmp_path):
    async with bench.site_run(tmp_path, floor_plan=True) as run:
        await wait_until(lambda: all(n in run.states for n in bench.NAMES), message="every state")
        await run.explore(poses_per_tick=12, max_ticks=40)
        first = {n: run.regs[n].transform for n in bench.NAMES}
        for name in bench.NAMES:  # with a floor plan the site frame is the building's: the truth is known
            truth = run.true_transform(run.site.robot(name))
            assert first[name] is not None
            assert math.hypot(first[name].x - truth.x, first[name].y - truth.y) < 0.1
    assert (tmp_path / "site-state.json").exists()

    async with bench.site_run(tmp_path, floor_plan=True) as run:
        # no map published yet: the last known frames are back, marked persisted, and states are placed
        await wait_until(lambda: all(n in run.regs for n in bench.NAMES), message="registrations")
        for name in bench.NAMES:
            reg = run.regs[name]
            assert reg.status == RegistrationStatus.REGISTERED and reg.source == RegistrationSource.PERSISTED
            assert reg.transform == first[name]
        await wait_until(
            lambda: all((s := run.states.get(n)) is not None and s.site_pose is not None for n in bench.NAMES),
            timeout=60,
            message="site poses from persisted frames",
        )
        # merging the same maps again confirms them: same transforms, source merged
        confirmed = lambda: all(run.regs[n].source == RegistrationSource.MERGED for n in bench.NAMES)  # noqa: E731
        await run.explore(poses_per_tick=12, max_ticks=40, until=confirmed)
        await wait_until(confirmed, message="confirmed by merging")
        for name in bench.NAMES:
            t = run.regs[name].transform
            assert t is not None and math.hypot(t.x - first[name].x, t.y - first[name].y) < 0.15
