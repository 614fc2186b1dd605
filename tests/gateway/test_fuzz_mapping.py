"""Property: any vendor document through the mapping language and the normalizers gives schema-valid
messages on the bus, or one counted rejection; never an exception out of ``ingest``.

A real gateway on a real Zenoh bus; every sample that reaches the bus is checked as strict JSON and
against its schema model.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Iterator
from typing import Any, Literal

import orjson
import pytest
import zenoh
from hypothesis import event, given, settings
from hypothesis import strategies as st

from fleetmesh.gateway import keys
from fleetmesh.gateway.configmodels import BusConfig, ConnectorConfig
from fleetmesh.gateway.contracts.connector import Connector, ConnectorContext, RobotHandle
from fleetmesh.gateway.infra.bus import zenoh_config
from fleetmesh.gateway.lang.normalize import StateNormalizer, TelemetryNormalizer
from fleetmesh.gateway.testing import GatewayThread, hostile_json, registry_with
from fleetmesh.schemas import MESSAGES

FUZZ = settings.get_profile("fuzz-slow" if os.environ.get("FLEETMESH_FUZZ") == "slow" else "fuzz")

STATE: dict[str, Any] = {
    "pose.x": {"path": "pos.x", "unit": "mm"},
    "pose.y": {"path": "pos.y", "scale": 0.5, "offset": 1.0},
    "pose.theta": {"path": "pos.t", "unit": "deg", "default": 0.0},
    "velocity.linear": {"path": "v", "type": "float", "optional": True},
    "velocity.angular": {"path": "w", "type": "int", "unit": "deg/s", "optional": True},
    "battery.percent": {"path": "batt", "unit": "fraction", "optional": True},
    "battery.charging": {"path": "charging", "type": "bool", "optional": True},
    "operational_state": {
        "first": [
            {"when": {"path": "estop"}, "const": "emergency_stop"},
            {"when": {"path": "errs", "any": {"path": "level", "equals": "FATAL"}}, "const": "error"},
            {"when": {"path": "mode", "in": [3, "PAUSED"]}, "const": "paused"},
            {"path": "mode", "map": {1: "idle", 2: "moving", "x": "nonsense"}, "default": "unknown"},
        ]
    },
    "errors": {
        "path": "errs",
        "optional": True,
        "each": {"code": {"path": "code", "type": "str"}, "message": {"path": "msg", "default": ""}},
    },
    "task_id": {"path": "job", "type": "str", "optional": True},
    "extra.raw": {"path": "raw", "optional": True},
    "extra.second": {"path": "list[1]", "optional": True},
}
TELEMETRY: dict[str, Any] = {
    "env": {
        "temp": {"path": "temp", "symbol": "degC", "optional": True},
        "volts": {"path": "mv", "unit": "mV", "optional": True},
        "label": {"path": "label", "optional": True},
    },
}


class FeedConfig(ConnectorConfig):
    type: Literal["feed"] = "feed"


class FeedConnector(Connector):
    """Holds one robot; the test feeds it documents on the gateway's loop."""

    type_name = "feed"
    protocol = "test"
    Config = FeedConfig

    async def run(self, context: ConnectorContext) -> None:
        context.robot("r1")
        await asyncio.Event().wait()


class Feed:
    """The gateway, the robot's handle, and every sample the bus carried under the robot."""

    def __init__(self) -> None:
        self.thread = GatewayThread("connectors: [{type: feed, fleet: z}]", plugins=registry_with(FeedConnector))
        self.state = StateNormalizer(STATE)
        self.telemetry = TelemetryNormalizer(TELEMETRY)
        self.samples: list[tuple[str, str, bytes]] = []
        self._lock = threading.Lock()
        self.session = zenoh.open(zenoh_config(BusConfig(mode="client", listen=[], connect=[self.thread.endpoint])))
        self.sub = self.session.declare_subscriber(f"{keys.ROBOT}/z/r1/**", self._on)
        deadline = time.monotonic() + 60  # a bound for a stalled run, not a timing
        while ("z", "r1") not in self.thread.gateway.contexts["feed"].robots:
            assert time.monotonic() < deadline, "the feed connector did not start"
            time.sleep(0.02)
        self.robot: RobotHandle = self.thread.gateway.contexts["feed"].robots[("z", "r1")]

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))

    def data(self) -> list[tuple[str, str, bytes]]:
        """The states and telemetry received so far (presence aside)."""
        with self._lock:
            return [s for s in self.samples if not s[0].endswith("/presence")]

    def ingest(self, doc: Any) -> tuple[bool, int, int]:
        """Feed ``doc``; whether it was taken, and how many messages were published and rejected by it."""
        c = self.robot.counters

        def go() -> tuple[bool, int, int]:
            before = (c.normalized, sum(c.rejected.values()))
            taken = self.robot.ingest(doc, state=self.state, telemetry=self.telemetry)
            return taken, c.normalized - before[0], sum(c.rejected.values()) - before[1]

        return self.thread.run(go)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()
        self.thread.close()


@pytest.fixture(scope="module")
def feed() -> Iterator[Feed]:
    f = Feed()
    yield f
    f.close()


number = (
    st.floats()
    | st.integers()
    | st.sampled_from([1e308, -1e308, 2**63, 2**64, 10**400, -(10**400)])
    | st.sampled_from(["12", "-3.5", "1e999", "nan", "inf", "", "abc", " 7 "])
)
scalar = st.none() | st.booleans() | number | st.text(max_size=12)
anything = hostile_json(scalar, max_leaves=12)
field = number | anything
finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6) | st.integers(-9999, 9999)
plausible = st.fixed_dictionaries(
    {
        "pos": st.fixed_dictionaries({"x": finite | number, "y": finite}, optional={"t": finite | field}),
    },
    optional={
        "v": finite | field,
        "w": finite | field,
        "batt": st.floats(0, 1) | field,
        "charging": st.booleans() | field,
        "mode": st.sampled_from([1, 2, 3, "1", "PAUSED", "x", 9]) | field,
        "job": st.text(max_size=5) | field,
        "errs": st.lists(
            st.fixed_dictionaries(
                {"code": st.integers() | st.text(max_size=4)},
                optional={"level": st.sampled_from(["FATAL", "WARN"]), "msg": field},
            ),
            max_size=2,
        ),
        "estop": st.booleans(),
        "raw": anything,
        "list": anything,
        "temp": finite | field,
        "mv": finite | field,
        "label": st.text(max_size=6) | field,
    },
)
wild = (
    st.fixed_dictionaries(
        {},
        optional={
            "pos": st.fixed_dictionaries({}, optional={"x": field, "y": field, "t": field}) | anything,
            "v": field,
            "w": field,
            "batt": field,
            "charging": field,
            "estop": field,
            "mode": field,
            "job": field,
            "errs": st.lists(
                st.fixed_dictionaries(
                    {}, optional={"level": st.sampled_from(["FATAL", "WARN"]) | anything, "code": field, "msg": field}
                )
                | anything,
                max_size=3,
            )
            | anything,
            "raw": anything,
            "list": anything,
            "temp": field,
            "mv": field,
            "label": field,
        },
    )
    | anything
)
vendor_doc = st.integers(0, 3).flatmap(lambda i: wild if i == 0 else plausible)  # mostly near-valid


@FUZZ
@given(doc=vendor_doc)
def test_fuzz_vendor_documents_are_published_valid_or_rejected_counted(feed: Feed, doc: Any) -> None:
    seen = len(feed.data())
    taken, published, rejected = feed.ingest(doc)
    event("published" if taken else f"rejected {(feed.robot.counters.last_error or '').split(':')[0]}")
    if not taken:
        assert published == 0 and rejected == 1
        return
    assert published >= 1 and rejected == 0
    deadline = time.monotonic() + 60  # a bound for a stalled run, not a timing
    while len(feed.data()) < seen + published:
        assert time.monotonic() < deadline, "published, but not on the bus"
        time.sleep(0.001)
    for _, encoding, payload in feed.data()[seen:]:
        orjson.loads(payload)  # strict JSON: no NaN, no Infinity
        MESSAGES[encoding.rpartition("fleetmesh.")[2]].model_validate_json(payload)
