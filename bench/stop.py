"""How long a gateway with many robots takes to stop, against raw Zenoh closing a session that holds as much.

    uv run python bench/stop.py            # 2,000, 5,000 and 10,000 robots
    uv run python bench/stop.py --quick    # 1,000 and 4,000

Ours: a gateway in this process with the built-in ``sim`` connector of N robots (``start s``: until every
robot is online; Zenoh's declarations cost more the more a session holds, too), stopped once every robot is
online (the stop publishes each robot offline, withdraws its liveliness token and closes the session).
Raw: a Zenoh session with what those robots declare (an advanced publisher for each robot's state and
presence, a liveliness token each), closed; and the same undeclared one by one first, the way the gateway
stopped before (Zenoh's undeclare of one entity takes longer the more the session holds). systemd waits
``TimeoutStopSec`` (90 s by default, 30 s in docs/deployment.md's unit) before it kills a service.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from typing import Any

import zenoh

from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.infra.bus import zenoh_config
from fleetmesh.gateway.testing import free_port, running_gateway, wait_until


async def ours(n: int) -> tuple[float, float]:
    config = f"""
        gateway: {{id: stop-bench, log_level: error}}
        connectors:
          - {{type: sim, fleet: a, robots: {n}, rate: 0.5, max_robots: {n}}}
    """
    gateway = running_gateway(config)
    t0 = time.perf_counter()
    gw = await gateway.__aenter__()
    await wait_until(lambda: len(gw.contexts["sim"].robots) == n, timeout=600, message="every robot online")
    t1 = time.perf_counter()
    await gateway.__aexit__(None, None, None)
    return t1 - t0, time.perf_counter() - t1


def raw(n: int, one_by_one: bool) -> float:
    conf = zenoh_config(BusConfig(mode="peer", listen=[f"tcp/127.0.0.1:{free_port()}"]))
    conf.insert_json5("timestamping/enabled", "true")
    session = zenoh.open(conf)
    held: list[Any] = []
    for i in range(n):
        for kind in ("state", "presence"):
            held.append(
                zenoh.ext.declare_advanced_publisher(
                    session,
                    f"fleetmesh/robot/a/sim-{i}/{kind}",
                    cache=zenoh.ext.CacheConfig(1),
                    sample_miss_detection=zenoh.ext.MissDetectionConfig(),  # type: ignore[call-arg]
                    publisher_detection=True,
                )
            )
        held.append(session.liveliness().declare_token(f"fleetmesh/robot/a/sim-{i}"))
    t0 = time.perf_counter()
    if one_by_one:
        for entity in held:
            entity.undeclare()
    session.close()
    took = time.perf_counter() - t0
    del held
    return took


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="1,000 and 4,000 robots")
    args = p.parse_args()
    sizes = (1000, 4000) if args.quick else (2000, 5000, 10000)
    print(f"{'robots':>7} {'start s':>8} {'stop s':>8} {'raw close s':>12} {'raw one by one s':>17} {'stop / raw':>11}")
    for n in sizes:
        up, a = asyncio.run(ours(n))
        b, c = raw(n, False), raw(n, True)
        print(f"{n:>7} {up:>8.2f} {a:>8.2f} {b:>12.2f} {c:>17.2f} {a / max(b, 1e-3):>10.1f}x")


if __name__ == "__main__":
    main()
