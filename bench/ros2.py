"""ROS 2 benchmark: 50 robots' odometry through the ros2 connector, against raw zenoh + rosbags, in one run.

A publisher process speaks rmw_zenoh (keys with type and RIHS01 hash, the 33-byte
attachment) for ``--robots`` namespaced robots, each publishing nav_msgs/Odometry:

* paced: ``--rate`` Hz per robot (50 x 20 Hz = 1,000 msg/s) for ``--seconds``;
* burst: ``--burst`` messages as fast as the publisher can put them.

Each load runs twice, through a real Zenoh router:

* raw: a subscriber process on the odometry keys deserializes every sample with
  rosbags (``Typestore.deserialize_cdr``), nothing else;
* connector: a gateway process runs the ros2 connector (decode to a dict,
  the mapping into pose and velocity, validation, a RobotState put on the
  fleet bus), and a subscriber process on the bus validates each RobotState.

It prints the messages delivered per second of both and their ratio (target
for the paced load: >= 0.8x; the burst shows the headroom).

    uv run python bench/ros2.py [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import threading
import time
from typing import Any

import zenoh

from fleetmesh.gateway.testing import free_port

ODOM = "nav_msgs/msg/Odometry"


def _conf(mode: str, listen: list[str], connect: list[str]) -> zenoh.Config:
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": mode,
                "listen": {"endpoints": listen},
                "connect": {"endpoints": connect},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )


def publisher(router: str, robots: int, rate: float, seconds: float, burst: int, go: Any, done: Any) -> None:
    """Runs in its own process: rmw_zenoh puts of odometry for every robot."""
    from fleetmesh.connectors.ros2.types import TypeRegistry, dds_type_name
    from fleetmesh.connectors.ros2.wire import Attachment, topic_key

    types = TypeRegistry("jazzy")
    session = zenoh.open(_conf("client", [], [router]))
    pubs = []
    for i in range(robots):
        key = topic_key(0, f"/robot{i + 1}/odom", dds_type_name(ODOM), types.type_hash(ODOM))
        payload = types.encode(
            {
                "header": {"frame_id": "odom"},
                "pose": {"pose": {"position": {"x": float(i), "y": 1.0}, "orientation": {"yaw": 0.5}}},
                "twist": {"twist": {"linear": {"x": 0.3}, "angular": {"z": 0.1}}},
            },
            ODOM,
        )
        pubs.append(
            (session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK), payload, bytes([i]) * 16)
        )
    go.wait()
    time.sleep(0.5)
    seq = 0
    began = time.monotonic()
    if burst:
        for n in range(burst):
            pub, payload, gid = pubs[n % robots]
            seq += 1
            pub.put(payload, attachment=Attachment(seq, time.time_ns(), gid).encode())
    else:
        period = 1.0 / rate
        start = next_tick = time.monotonic()
        while time.monotonic() - start < seconds:
            for pub, payload, gid in pubs:
                seq += 1
                pub.put(payload, attachment=Attachment(seq, time.time_ns(), gid).encode())
            next_tick += period
            time.sleep(max(0.0, next_tick - time.monotonic()))
    done.put((seq, time.monotonic() - began))
    time.sleep(1.0)
    session.close()


def counter(endpoint: str, keyexpr: str, kind: str, ready: Any, result: Any, idle: float) -> None:
    """Runs in its own process: decode every sample (rosbags CDR, or the bus's RobotState) and count."""
    from rosbags.typesys import Stores, get_typestore

    from fleetmesh.schemas import RobotState

    store = get_typestore(Stores.ROS2_JAZZY)
    session = zenoh.open(_conf("client", [], [endpoint]))
    state = {"n": 0, "first": 0.0, "last": 0.0}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if kind == "raw":
            store.deserialize_cdr(payload, ODOM)
        else:
            RobotState.model_validate_json(payload)
        now = time.monotonic()
        with lock:
            if not state["n"]:
                state["first"] = now
            state["n"] += 1
            state["last"] = now

    sub = session.declare_subscriber(keyexpr, on_sample)
    ready.set()
    while True:
        time.sleep(0.2)
        with lock:
            n, last = state["n"], state["last"]
        if n and time.monotonic() - last > idle:
            break
    sub.undeclare()
    result.put((state["n"], state["first"], state["last"]))
    session.close()


def gateway(router: str, bus: str, robots: int, ready: Any, stop: Any) -> None:
    """Runs in its own process: a gateway with the ros2 connector serving ``robots`` robots."""
    import logging

    from fleetmesh.gateway.testing import running_gateway, wait_until

    logging.getLogger("fleetmesh").setLevel(logging.ERROR)  # not the 50 "offline: gateway stopping" at the end
    entries = "\n".join(f"      - {{id: robot{i + 1}, namespace: /robot{i + 1}}}" for i in range(robots))
    yaml = f"""
gateway: {{id: bench-ros2}}
bus: {{mode: peer, listen: [{bus}]}}
connectors:
  - type: ros2
    name: ros2
    fleet: bench
    zenoh: {{mode: client, connect: [{router}], listen: []}}
    presence: messages
    stale_after: 600
    topics:
      - topic: odom
        type: nav_msgs/msg/Odometry
        state:
          pose.x: pose.pose.position.x
          pose.y: pose.pose.position.y
          pose.theta: pose.pose.orientation.yaw
          pose.frame_id: header.frame_id
          velocity.linear: twist.twist.linear.x
          velocity.angular: twist.twist.angular.z
    robots:
{entries}
"""

    async def run() -> None:
        async with running_gateway(yaml) as gw:
            await wait_until(lambda: gw.connectors[0].robots, timeout=30)  # type: ignore[attr-defined]
            ready.set()
            while not stop.is_set():
                await asyncio.sleep(0.1)

    asyncio.run(run())


def one_run(kind: str, args: argparse.Namespace, burst: int) -> tuple[int, float, int]:
    """(messages delivered, their rate, messages published) for ``raw`` or ``connector``."""
    ctx = mp.get_context("spawn")
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(_conf("router", [router_ep], []))
    procs = []
    try:
        go, done, ready, result = ctx.Event(), ctx.Queue(), ctx.Event(), ctx.Queue()
        stop = ctx.Event()
        if kind == "raw":
            key = "0/*/odom/nav_msgs::msg::dds_::Odometry_/*"
            procs.append(ctx.Process(target=counter, args=(router_ep, key, "raw", ready, result, 2.0)))
        else:
            bus_ep = f"tcp/127.0.0.1:{free_port()}"
            gw_ready = ctx.Event()
            procs.append(ctx.Process(target=gateway, args=(router_ep, bus_ep, args.robots, gw_ready, stop)))
            procs[-1].start()
            if not gw_ready.wait(60):
                raise RuntimeError("the gateway did not start")
            procs.append(
                ctx.Process(target=counter, args=(bus_ep, "fleetmesh/robot/bench/*/state", "bus", ready, result, 2.0))
            )
        procs[-1].start()
        if not ready.wait(60):
            raise RuntimeError("the counter did not start")
        pub = ctx.Process(target=publisher, args=(router_ep, args.robots, args.rate, args.seconds, burst, go, done))
        procs.append(pub)
        pub.start()
        time.sleep(1.0)  # the publisher's keys are declared and routed
        go.set()
        published, elapsed = done.get(timeout=600)
        n, first, last = result.get(timeout=600)
        stop.set()
        # paced: delivered over the publishing time (the offered rate caps both); burst: as fast as it went
        span = (last - first) if burst else elapsed
        rate = n / span if span > 0 else 0.0
        return n, rate, published
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
        router.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--rate", type=float, default=20.0, help="odometry Hz per robot (paced load)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the paced load")
    parser.add_argument("--burst", type=int, default=30_000, help="messages of the burst load")
    parser.add_argument("--quick", action="store_true", help="short runs")
    args = parser.parse_args()
    if args.quick:
        args.seconds, args.burst = 4.0, 8_000
    print(f"{args.robots} robots, nav_msgs/Odometry over rmw_zenoh keys through a Zenoh router")
    for label, burst in (
        (f"paced {args.robots} x {args.rate:g} Hz for {args.seconds:g} s", 0),
        (f"burst of {args.burst}", args.burst),
    ):
        raw_n, raw_rate, raw_pub = one_run("raw", args, burst)
        con_n, con_rate, con_pub = one_run("connector", args, burst)
        print(f"{label}:")
        print(f"  raw zenoh + rosbags : {raw_n}/{raw_pub} delivered, {raw_rate:,.0f} msg/s")
        print(f"  through the connector: {con_n}/{con_pub} delivered, {con_rate:,.0f} msg/s")
        delivered = (con_n / con_pub) / (raw_n / raw_pub) if raw_n and raw_pub and con_pub else 0.0
        speed = con_rate / raw_rate if raw_rate else 0.0
        print(
            f"  ratio: {speed:.2f}x the rate, {delivered:.2f}x the messages delivered"
            + ("  (target >= 0.8x)" if not burst else "")
        )


if __name__ == "__main__":
    main()
