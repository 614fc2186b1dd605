"""Site registration: groups from real merges, the site frame, stability rules, pins, map changes, persistence."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import math
import os
import zlib
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from fleetmesh.gateway import keys
from fleetmesh.gateway.infra.site import apply, compose, invert
from fleetmesh.gateway.testing import consumer_bus, running_gateway, wait_until
from fleetmesh.mapmerge.generate import explore, warehouse
from fleetmesh.mapmerge.grid import GridMap, save_map, to_occupancy_grid
from fleetmesh.mapmerge.site import PinConfig, SiteConfig, SiteService
from fleetmesh.mapmerge.site_registry import SITE_MAP, Pin, SiteRegistry, disagreement
from fleetmesh.mapmerge.site_scenario import site_with_robots
from fleetmesh.mapmerge.site_solve import Group, GroupsResult, Link, merge_groups, solve_anchors
from fleetmesh.schemas import OccupancyGrid, RegistrationSource, RegistrationStatus, SiteRegistration, Transform2D

NAMES = ["a/r1", "b/r2", "c/r3"]
T0 = datetime(2026, 1, 1, tzinfo=UTC)


@pytest.fixture(scope="module")
def explored():
    site = site_with_robots(NAMES, seed=7)
    for robot in site.robots:
        robot.advance(10**6)
    return site


def test_a_real_merge_registers_every_robot_within_centimetres_of_the_truth(explored):
    result = merge_groups({r.name: r.grid() for r in explored.robots})
    reg = SiteRegistry("plant")
    for r in explored.robots:
        reg.saw_map(r.name, f"{r.name}-map")
    reg.apply(result)
    assert reg.anchor is not None
    anchor = explored.robot(reg.anchor[0]).truth
    sources = []
    for r in explored.robots:
        e = reg.entries[r.name]
        assert e.transform is not None, e.reason
        truth = compose(invert(anchor), r.truth)  # the site frame is the anchor robot's map frame
        assert disagreement(e.transform, truth, e.extent) < 0.10
        assert e.score is not None and 0.8 <= e.score <= 1.0
        sources.append(e.source)
    assert sorted(sources) == sorted(
        [RegistrationSource.REFERENCE, RegistrationSource.MERGED, RegistrationSource.MERGED]
    )


def test_a_map_of_another_building_is_never_placed(explored):
    other = explore(warehouse(seed=99, size_m=(20.0, 20.0)), seed=3, name="x/stranger").grid
    maps = {r.name: r.grid() for r in explored.robots[:2]}
    maps["x/stranger"] = other
    result = merge_groups(maps)
    reg = SiteRegistry("plant")
    for name in maps:
        reg.saw_map(name, "m")
    reg.apply(result)
    e = reg.entries["x/stranger"]
    assert e.transform is None
    assert e.reason.startswith(("not linked", "ambiguous"))
    r = reg.registration("x/stranger")
    assert r.status == RegistrationStatus.UNREGISTERED and r.transform is None and r.score is None


def test_a_lone_map_waits_for_another_and_is_not_placed(explored):
    reg = SiteRegistry("plant")
    reg.saw_robot("z/no-map")
    reg.saw_map("a/r1", "m1")
    reg.apply(merge_groups({"a/r1": explored.robots[0].grid()}))
    assert reg.entries["a/r1"].transform is None and reg.anchor is None
    assert reg.entries["a/r1"].reason == "not linked: no other map to match yet"
    assert reg.registration("z/no-map").reason == "no map yet"


@pytest.mark.parametrize("fill", [-1, 0])
def test_a_floor_plan_with_nothing_to_align_on_leaves_every_map_a_reason(fill):
    # a floor plan all unknown (or all free) and two maps that do not link: the merge's reference map was in
    # no group and had no problem, so its robot said "waiting for a merge" for ever
    site = site_with_robots(["a/r1", "b/r2"], seed=7)
    for robot in site.robots:
        robot.advance(10**6)
    b = site.building
    plan = GridMap(cells=np.full(b.cells.shape, fill, np.int8), resolution=b.resolution, origin=b.origin)
    result = merge_groups({**{r.name: r.grid() for r in site.robots}, SITE_MAP: plan})
    assert result.groups == []
    assert sorted(result.problems) == [SITE_MAP, "a/r1", "b/r2"], result.problems
    assert all(why.startswith(("not linked", "ambiguous")) for why in result.problems.values())


def test_a_floor_plan_is_the_site_frame(explored):
    maps = {r.name: r.grid() for r in explored.robots}
    maps[SITE_MAP] = explored.building
    reg = SiteRegistry("plant", floor_plan=True)
    for r in explored.robots:
        reg.saw_map(r.name, "m")
    reg.apply(merge_groups(maps))
    assert reg.anchor is None
    for r in explored.robots:
        e = reg.entries[r.name]
        assert e.source == RegistrationSource.MERGED
        assert e.transform is not None and disagreement(e.transform, r.truth, e.extent) < 0.10


# ------------------------------------------------------------------------------------ stability (hand-made groups)


def one_group(**links: tuple[Transform2D, float]) -> GroupsResult:
    """A merge outcome: the named maps placed together (the group's frame is the first one's)."""
    names = list(links)
    return GroupsResult(
        groups=[
            Group(
                reference=names[0].replace("_", "/"),
                links={n.replace("_", "/"): Link(n.replace("_", "/"), t, s) for n, (t, s) in links.items()},
            )
        ]
    )


def shifted(t: Transform2D, dx: float = 0.0, dtheta: float = 0.0) -> Transform2D:
    return Transform2D(x=t.x + dx, y=t.y, theta=t.theta + dtheta)


T_R2 = Transform2D(x=4.0, y=1.0, theta=0.3)


@pytest.fixture
def reg() -> SiteRegistry:
    r = SiteRegistry("plant")
    r.saw_map("a/r1", "m1")
    r.saw_map("b/r2", "m2")
    r.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(T_R2, 0.96)), now=T0)
    assert r.entries["a/r1"].source == RegistrationSource.REFERENCE
    assert r.entries["b/r2"].transform == T_R2 and r.entries["b/r2"].since == T0
    return r


def test_noise_and_equal_evidence_never_move_a_registration(reg):
    for k, (dx, score) in enumerate([(0.05, 0.95), (-0.04, 0.97), (1.5, 0.965), (2.0, 0.96), (1.5, 0.97)]):
        reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(shifted(T_R2, dx), score)), now=T0 + timedelta(k + 1))
        e = reg.entries["b/r2"]
        assert e.transform == T_R2 and e.since == T0 and e.source == RegistrationSource.MERGED


def test_a_clearly_better_transform_wins_only_when_confirmed(reg):
    better = shifted(T_R2, 1.5, 0.05)
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(better, 0.995)), now=T0 + timedelta(1))
    assert reg.entries["b/r2"].transform == T_R2  # once is not enough
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(T_R2, 0.96)), now=T0 + timedelta(2))
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(better, 0.995)), now=T0 + timedelta(3))
    assert reg.entries["b/r2"].transform == T_R2  # not in a row
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(better, 0.995)), now=T0 + timedelta(4))
    e = reg.entries["b/r2"]
    assert e.transform == better and e.since == T0 + timedelta(4) and e.score == 0.995


def test_a_group_without_the_site_frame_stays_unplaced(reg):
    reg.saw_map("c/r3", "m3")
    reg.saw_map("d/r4", "m4")
    reg.apply(one_group(c_r3=(Transform2D(), 0.99), d_r4=(T_R2, 0.99)))
    for name in ("c/r3", "d/r4"):
        assert reg.entries[name].transform is None
        assert reg.entries[name].reason == "not linked to the site frame (its group: c/r3, d/r4)"
    # linked later through a registered robot: placed via its transform
    reg.apply(one_group(b_r2=(Transform2D(), 0.99), c_r3=(Transform2D(x=1.0), 0.98)))
    e = reg.entries["c/r3"]
    assert e.transform is not None
    x, y, _ = apply(e.transform, 0.0, 0.0)
    ex, ey, _ = apply(T_R2, 1.0, 0.0)
    assert math.isclose(x, ex) and math.isclose(y, ey)


def test_a_new_map_id_replaces_the_old_map(reg):
    reg.saw_map("b/r2", "m2-rebuilt")
    e = reg.entries["b/r2"]
    assert e.transform is None and e.map_id == "m2-rebuilt"
    assert e.reason == "its map changed from m2 to m2-rebuilt; waiting for a merge that links the new map"
    other = Transform2D(x=-3.0, y=2.0, theta=-1.0)
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(other, 0.9)))
    assert reg.entries["b/r2"].transform == other  # the new map registers on its own evidence
    assert reg.registration("b/r2").map_id == "m2-rebuilt"


def test_a_pinned_transform_wins_and_a_disagreeing_merge_is_a_warning():
    pin = Transform2D(x=4.0, y=1.0, theta=0.3)
    reg = SiteRegistry("plant", pins={"b/r2": Pin(pin)})
    assert reg.registration("b/r2").status == RegistrationStatus.REGISTERED  # before any map
    assert reg.registration("b/r2").source == RegistrationSource.PINNED
    reg.saw_map("a/r1", "m1")
    reg.saw_map("b/r2", "m2")
    # the pinned robot is the group's established member: the other robot is placed through it
    reg.apply(one_group(b_r2=(Transform2D(), 1.0), a_r1=(Transform2D(x=1.0), 0.97)))
    e1 = reg.entries["a/r1"]
    assert e1.transform is not None and math.isclose(apply(e1.transform, 0, 0)[0], apply(pin, 1.0, 0.0)[0])
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(Transform2D(x=-1.0 + 0.8), 0.99)))
    e2 = reg.entries["b/r2"]
    assert e2.transform == pin and e2.source == RegistrationSource.PINNED
    assert e2.reason.startswith("warning: the maps place it at")
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(Transform2D(x=-1.0), 0.99)))
    assert reg.entries["b/r2"].reason == ""  # agrees again (the robot frame's origin lands where the pin says)


def test_a_pin_for_another_map_does_not_apply():
    reg = SiteRegistry("plant", pins={"b/r2": Pin(Transform2D(x=1.0), map_id="m2")})
    reg.saw_map("b/r2", "m9")
    e = reg.entries["b/r2"]
    assert e.transform is None and e.reason == "pinned for map m2, but the robot's map is m9"


def test_the_reference_robot_is_the_site_frame_from_its_first_map():
    reg = SiteRegistry("plant", reference_robot="a/r1")
    reg.saw_map("b/r2", "m2")
    reg.saw_map("c/r3", "m3")
    reg.apply(one_group(b_r2=(Transform2D(), 1.0), c_r3=(T_R2, 0.99)))
    assert reg.entries["b/r2"].transform is None  # the reference has no map yet: nothing to place them in
    reg.saw_map("a/r1", "m1")
    assert reg.entries["a/r1"].transform == Transform2D() and reg.anchor == ("a/r1", "m1")
    reg.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(T_R2, 0.99)))
    assert reg.entries["b/r2"].transform == T_R2


def test_persisted_frames_come_back_and_are_confirmed_or_replaced(reg):
    doc = json.loads(json.dumps(reg.dump()))
    back = SiteRegistry("plant")
    assert back.load(doc) == 2
    assert back.anchor == ("a/r1", "m1")
    assert back.entries["a/r1"].source == RegistrationSource.REFERENCE
    e = back.entries["b/r2"]
    assert e.source == RegistrationSource.PERSISTED and e.transform == T_R2 and e.since == T0
    back.saw_map("b/r2", "m2")  # the same map: still persisted
    assert back.entries["b/r2"].source == RegistrationSource.PERSISTED
    back.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(shifted(T_R2, 0.03), 0.95)), now=T0 + timedelta(9))
    e = back.entries["b/r2"]
    assert e.source == RegistrationSource.MERGED and e.transform == T_R2 and e.since == T0
    with pytest.raises(ValueError):
        SiteRegistry("other-site").load(doc)

    # a persisted transform that merging contradicts, twice, is replaced (without the score margin)
    again = SiteRegistry("plant")
    again.load(doc)
    far = shifted(T_R2, 3.0)
    for _ in range(2):
        again.apply(one_group(a_r1=(Transform2D(), 1.0), b_r2=(far, 0.9)))
    assert again.entries["b/r2"].transform == far and again.entries["b/r2"].source == RegistrationSource.MERGED


# ------------------------------------------------------------------------------------ anchors and config


@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.1, 3.1))
def test_anchor_points_recover_the_transform(x, y, theta):
    t = Transform2D(x=x, y=y, theta=theta)
    pts = [(0.0, 0.0), (10.0, 0.0), (3.0, 7.0)]
    pairs = [(p, apply(t, *p)[:2]) for p in pts]
    got, residual = solve_anchors(pairs)
    assert residual < 1e-6
    assert disagreement(got, t, pts) < 1e-6


def test_bad_anchors_and_pins_are_config_errors(tmp_path):
    with pytest.raises(ValueError, match="at least two"):
        solve_anchors([((0.0, 0.0), (1.0, 1.0))])
    with pytest.raises(ValueError, match="must not all be the same"):
        solve_anchors([((1.0, 1.0), (0.0, 0.0)), ((1.0, 1.0), (5.0, 5.0))])
    # the site points all at one place: any rotation fits as badly (it was taken as 0, residual 0.5 m)
    with pytest.raises(ValueError, match="site points must not all be the same"):
        solve_anchors([((0.0, 0.0), (5.0, 5.0)), ((1.0, 0.0), (5.0, 5.0))])
    # anchors no rigid transform fits (a pair 100 m off, coordinates whose squares overflow) pinned the robot
    # with a residual of 49.5 m, or of infinity at a transform 1e283 m away
    for anchors in (
        [{"robot": [0, 0], "site": [0, 0]}, {"robot": [1, 0], "site": [100, 0]}],
        [{"robot": [0, 0], "site": [0, 0]}, {"robot": [1e300, 0], "site": [-1e300, 0]}],
    ):
        with pytest.raises(ValidationError, match="fit no rigid transform within"):
            SiteConfig.model_validate({"type": "site", "pins": {"a/r1": {"anchors": anchors}}})
    with pytest.raises(ValidationError, match="at most 1000"):  # 10^6 of them took 7 s, three times
        PinConfig.model_validate({"anchors": [{"robot": [i, 0], "site": [0, i]} for i in range(1001)]})
    for bad in (
        {},
        {"x": float("nan")},
        {"theta": float("inf")},
        {"x": 1.0, "anchors": [{"robot": [0, 0], "site": [1, 1]}, {"robot": [1, 0], "site": [2, 1]}]},
        {"anchors": [{"robot": [0, 0], "site": [1, 1]}]},
        {"anchors": [{"robot": [float("nan"), 0], "site": [1, 1]}, {"robot": [1, 0], "site": [2, 1]}]},
    ):
        with pytest.raises(ValidationError):
            PinConfig.model_validate(bad)
    save_map(GridMap(cells=np.zeros((20, 30), np.int8), resolution=0.05), tmp_path / "x.yaml")
    with pytest.raises(ValidationError, match="floor_plan or reference_robot"):
        SiteConfig.model_validate(
            {"type": "site", "floor_plan": "x.yaml", "reference_robot": "a/r1"}, context={"config_dir": tmp_path}
        )
    # the floor plan is a file of the config's folder, checked when the config is loaded
    assert SiteConfig.model_validate(
        {"type": "site", "floor_plan": "x.yaml"}, context={"config_dir": tmp_path}
    ).floor_plan == (tmp_path / "x.yaml")
    with pytest.raises(ValidationError, match="no such file"):
        SiteConfig.model_validate({"type": "site", "floor_plan": "missing.yaml"}, context={"config_dir": tmp_path})
    # and it loads: a plan whose image is gone (or that is no map) made the service fail at every start
    (tmp_path / "x.pgm").unlink()
    (tmp_path / "bad.yaml").write_text("image: x.pgm\n")
    for name, words in (("x.yaml", "x.pgm"), ("bad.yaml", "resolution")):
        with pytest.raises(ValidationError, match=words):
            SiteConfig.model_validate({"type": "site", "floor_plan": name}, context={"config_dir": tmp_path})
    with pytest.raises(ValidationError, match="fleet>/<robot"):
        SiteConfig.model_validate({"type": "site", "pins": {"no-slash": {"x": 1.0}}})
    t, residual = PinConfig.model_validate(
        {"anchors": [{"robot": [0, 0], "site": [5, 5]}, {"robot": [2, 0], "site": [5, 7.02]}]}
    ).transform()
    assert math.isclose(t.theta, math.pi / 2, abs_tol=0.02) and residual > 0  # least squares, not exact


# ------------------------------------------------------------------------------------ the service on a bus


def _state(robots: object) -> str:
    """A state file of site plant whose ``robots`` is what a corrupt (or hand-edited) file holds."""
    return json.dumps({"version": 1, "site": "plant", "anchor": None, "robots": robots})


_KEPT = {"transform": {"x": 1.0, "y": 0.0, "theta": 0.0}}
BAD_STATES = {
    "corrupt": "{ not json",
    "a list": "[1, 2]",
    "not a robot entry": _state({"a/r2": 5}),
    "score beyond 1": _state({"a/r2": {**_KEPT, "score": 7}}),
    "no fleet/robot name": _state({"noslash": _KEPT}),
    "map id a number": _state({"a/r2": {**_KEPT, "map_id": 5}}),
    "nan transform": _state({"a/r2": {"transform": {"x": float("nan"), "y": 0, "theta": 0}}}),
    "half good": _state({"a/r0": _KEPT, "a/r2": {**_KEPT, "since": "yesterday"}}),
}


def test_a_bad_state_file_is_refused_whole_in_one_line():
    # each used to crash the service at its start (or on its first publish) and again on every restart,
    # pins included, or to restore the robots before the bad one
    for name, text in BAD_STATES.items():
        reg = SiteRegistry("plant")
        with pytest.raises(ValueError) as err:
            reg.load(json.loads(text)) if name != "corrupt" else json.loads(text)
        assert "\n" not in str(err.value), (name, str(err.value))
        assert reg.entries == {} and reg.anchor is None, name


def test_a_full_disk_keeps_the_last_good_state_and_leaves_no_partial_file(tmp_path, caplog):
    # the temporary file of a save that failed half-written stayed, holding the full disk's last bytes
    state = tmp_path / "state.json"
    svc = SiteService(SiteConfig.model_validate({"type": "site", "site": "plant", "state_file": str(state)}))
    svc._log = logging.getLogger("fleetmesh.service.site")
    kept = {"version": 1, "site": "plant", "anchor": None, "robots": {"a/r1": _KEPT}}
    svc.registry.load(kept)
    svc._save_state()
    good = state.read_text()
    tmp = tmp_path / "state.json.tmp"
    tmp.symlink_to("/dev/full")  # every write there fails: no space left on device
    svc.registry.load({**kept, "robots": {f"a/r{i}": _KEPT for i in range(100)}})
    svc._save_state()
    assert state.read_text() == good
    assert not tmp.exists() and not tmp.is_symlink()
    [error] = [r.getMessage() for r in caplog.records if "cannot write the state file" in r.getMessage()]
    assert "No space left on device" in error and "\n" not in error
    svc._save_state()  # and the next save, with room again, writes it
    assert len(json.loads(state.read_text())["robots"]) == 100


@pytest.mark.timeout(60)
@pytest.mark.parametrize("bad_state", [*BAD_STATES, "fifo", "huge"])
async def test_the_service_answers_gets_publishes_pins_and_survives_a_bad_state_file(tmp_path, bad_state, caplog):
    # a FIFO as the state file used to block the event loop at the service's start (reading it)
    state = tmp_path / "state.json"
    if bad_state in BAD_STATES:
        state.write_text(BAD_STATES[bad_state])
    elif bad_state == "huge":  # a state_file naming some big file: it was read whole (4 GB here) and parsed
        with state.open("wb") as f:
            f.truncate(4 << 30)
    else:
        os.mkfifo(state)
    yaml_text = f"""
    gateway: {{id: gw-site-svc}}
    services:
      - type: site
        site: plant
        state_file: {state}
        pins:
          a/r1: {{anchors: [{{robot: [0, 0], site: [10, 0]}}, {{robot: [1, 0], site: [10, 1]}}]}}
    """
    async with running_gateway(yaml_text) as gw, consumer_bus(gw) as bus:

        async def fetched() -> list[SiteRegistration]:
            return [m.model(SiteRegistration) for m in await bus.get(keys.ALL_REGISTRATIONS, timeout=2)]

        regs = await wait_until(fetched, message="the pinned registration")
        assert len(regs) == 1
        r = regs[0]
        assert (r.site, r.fleet, r.robot_id, r.status, r.source) == (
            "plant",
            "a",
            "r1",
            RegistrationStatus.REGISTERED,
            RegistrationSource.PINNED,
        )
        assert r.transform is not None and math.isclose(r.transform.theta, math.pi / 2, abs_tol=1e-9)
        assert math.isclose(r.transform.x, 10.0, abs_tol=1e-9)
        # the gateway's own site frames picked it up: nothing to configure on the gateway side
        await wait_until(lambda: gw.sites.registration("plant", "a", "r1") is not None, message="gateway frames")
    assert not [r for r in caplog.records if "crashed" in r.getMessage()]
    [ignored] = [r.getMessage() for r in caplog.records if "ignoring the state file" in r.getMessage()]
    assert "\n" not in ignored
    assert bad_state != "huge" or "over the 33554432-byte limit" in ignored


@pytest.mark.timeout(60)
async def test_the_service_ignores_bad_maps_counts_them_and_logs_once(explored, caplog):
    caplog.set_level(logging.WARNING, "fleetmesh.service.site")
    bomb = base64.b64encode(zlib.compress(bytes(40_000_000), 9)).decode()  # 40 MB of cells in 40 kB
    yaml_text = """
    services:
      - {type: site, site: plant, debounce: 0.2}
    """
    async with running_gateway(yaml_text) as gw, consumer_bus(gw) as bus:
        site = next(s for s in gw.services if s.type_name == "site")
        await asyncio.sleep(0.3)
        for k in range(20):
            bus.publish(
                keys.map_("a", "bad"),
                OccupancyGrid(map_id=f"m{k}", resolution=0.05, width=10, height=10, data=bomb),
            )
        bus.publish(keys.map_("a", "r1"), to_occupancy_grid(explored.robots[0].grid(), robot_id="r1", fleet="a"))
        await wait_until(lambda: "a/r1" in site.maps, message="the good map")
        assert "a/bad" not in site.maps
        rejected = gw.stats.connectors["service:site"].rejected
        assert rejected["bad_map"] >= 1 and rejected["bad_map"] + rejected["map_superseded"] == 20
        ignored = [r for r in caplog.records if "ignoring the map at fleetmesh/robot/a/bad/map" in r.getMessage()]
        assert len(ignored) == 1 and "more than 100 cells" in ignored[0].getMessage()
        # the same under 30 robot ids a sender makes up: it was a log line per id (the log was keyed by it)
        before = rejected["bad_map"]
        for k in range(30):
            bus.put(keys.map_("x", f"fake{k}"), b"\xff not a map")
        await wait_until(lambda: rejected["bad_map"] == before + 30, message="the made-up robots' maps")
        lines = [r for r in caplog.records if "ignoring the map at" in r.getMessage()]
        assert len(lines) == 1, [r.getMessage()[:80] for r in lines[:3]]
        site._ratelog.interval = 0.0  # and once the interval has passed, a line each time, as one line
        for k in range(3):
            bus.put(keys.map_("x", f"late{k}"), b"\xff not a map")
        await wait_until(lambda: rejected["bad_map"] == before + 33, message="more made-up maps")
        late = [r.getMessage() for r in caplog.records if "ignoring the map at" in r.getMessage()][1:]
        assert late and all("\n" not in line for line in late), late
