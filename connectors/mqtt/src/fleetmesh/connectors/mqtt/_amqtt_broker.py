"""Run amqtt bound to 127.0.0.1 (its default is 0.0.0.0): ``python -m fleetmesh.connectors.mqtt._amqtt_broker --port N``.

The fallback of :func:`fleetmesh.connectors.mqtt.broker.start_broker` when
Mosquitto is not installed. Anonymous access, no $SYS topics, no packet logging.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal


async def _serve(host: str, port: int) -> None:
    from amqtt.broker import Broker

    from fleetmesh.connectors.mqtt.broker import check_port_free
    from fleetmesh.connectors.mqtt.errors import BrokerStartError

    config = {
        "listeners": {"default": {"type": "tcp", "bind": f"{host}:{port}", "max_connections": 0}},
        "plugins": {"amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}},
    }
    try:  # a busy port in one line, not amqtt's traceback
        check_port_free(host, port)
    except BrokerStartError as exc:
        raise SystemExit(f"amqtt: {exc}") from None
    broker = Broker(config)
    await broker.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await broker.shutdown()


def main() -> None:
    """Parse ``--host``/``--port`` and serve until SIGTERM."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s amqtt %(levelname)s %(message)s")
    asyncio.run(_serve(args.host, args.port))


if __name__ == "__main__":
    main()
