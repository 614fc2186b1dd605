"""A real MQTT broker on loopback for tests and demos: Mosquitto when installed, else amqtt.

::

    with start_broker() as broker:          # or start_broker(1883, prefer="amqtt")
        print(broker.url)                   # mqtt://127.0.0.1:<port>
        broker.restart()                    # same port, state forgotten (no persistence)

Mosquitto gets a config in a temporary directory: ``listener PORT 127.0.0.1``,
``allow_anonymous true``, ``max_queued_messages 0`` (mosquitto otherwise drops
QoS 1 messages silently past 1000 queued) and ``persistence false``. The
fallback runs amqtt (a pip-installable Python broker, MQTT 3.1.1 only) as
``python -m fleetmesh.connectors.mqtt._amqtt_broker --port N``, bound to
127.0.0.1. ``$FLEETMESH_BROKER`` (``mosquitto`` or ``amqtt``) overrides the
default preference.
"""

from __future__ import annotations

import argparse
import contextlib
import getpass
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Literal

from fleetmesh.connectors.mqtt.errors import BrokerStartError

__all__ = ["Broker", "BrokerKind", "check_port_free", "main", "mosquitto_path", "start_broker"]

BrokerKind = Literal["mosquitto", "amqtt"]

HOST = "127.0.0.1"


def mosquitto_path() -> str | None:
    """The mosquitto binary, if installed (PATH, then /usr/sbin)."""
    return shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/usr/local/sbin")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def check_port_free(host: str, port: int) -> None:
    """Raise BrokerStartError when something listens on the port already (one merely in TIME_WAIT, as
    after a restart, is free)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            raise BrokerStartError(f"port {port} on {host} is in use: another program listens there") from None


def _amqtt_available() -> bool:
    try:
        import amqtt  # noqa: F401
    except ImportError:
        return False
    return True


class Broker:
    """A broker process on 127.0.0.1; a context manager that stops it on exit."""

    def __init__(self, kind: BrokerKind, port: int, startup_timeout: float = 15.0):
        self.kind: BrokerKind = kind
        self.port = port
        self.host = HOST
        self.startup_timeout = startup_timeout
        self.process: subprocess.Popen[bytes] | None = None
        self._dir = Path(tempfile.mkdtemp(prefix=f"fleetmesh-{kind}-"))
        self.log_path = self._dir / "broker.log"

    @property
    def url(self) -> str:
        """``mqtt://127.0.0.1:<port>``."""
        return f"mqtt://{self.host}:{self.port}"

    @property
    def supports_mqtt5(self) -> bool:
        """Whether the broker speaks MQTT 5 (mosquitto does, amqtt does not)."""
        return self.kind == "mosquitto"

    def _command(self) -> list[str]:
        if self.kind == "mosquitto":
            conf = self._dir / "mosquitto.conf"
            conf.write_text(
                f"listener {self.port} {self.host}\n"
                "allow_anonymous true\n"
                "max_queued_messages 0\n"
                "max_inflight_messages 100\n"
                "persistence false\n"
                f"user {getpass.getuser()}\n"  # as root it would switch to a 'mosquitto' user otherwise
                "log_dest stderr\n"
                "log_type error\nlog_type warning\nlog_type notice\n"
            )
            binary = mosquitto_path()
            if binary is None:
                raise BrokerStartError("mosquitto is not installed")
            return [binary, "-c", str(conf)]
        return [sys.executable, "-m", "fleetmesh.connectors.mqtt._amqtt_broker", "--port", str(self.port)]

    def start(self) -> Broker:
        """Start the process and wait until the port accepts connections."""
        if self.process is not None and self.process.poll() is None:
            return self
        # else the wait below would take whoever listens there for our broker, which exits at once
        check_port_free(self.host, self.port)
        log = open(self.log_path, "ab")  # noqa: SIM115 (kept open for the process's lifetime)
        try:
            self.process = subprocess.Popen(
                self._command(), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
            )
        finally:
            log.close()
        deadline = time.monotonic() + self.startup_timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise BrokerStartError(f"{self.kind} exited with {self.process.returncode}: {self._tail()}")
            with contextlib.suppress(OSError), socket.create_connection((self.host, self.port), timeout=0.5):
                return self
            time.sleep(0.05)
        self.stop()
        raise BrokerStartError(
            f"{self.kind} did not listen on {self.port} within {self.startup_timeout} s: {self._tail()}"
        )

    def _tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-2000:].strip()
        except OSError:
            return ""

    def stop(self) -> None:
        """Stop the process (SIGTERM, then SIGKILL after 5 s)."""
        proc, self.process = self.process, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)

    def restart(self) -> None:
        """Stop and start again on the same port; retained messages and sessions are gone."""
        self.stop()
        self.start()

    def close(self) -> None:
        """Stop and remove the temporary directory."""
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> Broker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "running" if self.process is not None and self.process.poll() is None else "stopped"
        return f"<Broker {self.kind} {self.url} {state}>"


def start_broker(port: int | None = None, *, prefer: BrokerKind | None = None) -> Broker:
    """Start a broker on 127.0.0.1 (a free port by default) and return it, running.

    ``prefer`` (default ``$FLEETMESH_BROKER`` or ``mosquitto``) picks Mosquitto or
    amqtt; the other is used when the preferred one is not installed.
    """
    wanted = prefer or os.environ.get("FLEETMESH_BROKER") or "mosquitto"
    if wanted not in ("mosquitto", "amqtt"):
        raise BrokerStartError(f"unknown broker {wanted!r}: use mosquitto or amqtt")
    have = {"mosquitto": mosquitto_path() is not None, "amqtt": _amqtt_available()}
    kind: BrokerKind
    if have[wanted]:
        kind = wanted  # type: ignore[assignment]
    elif have["mosquitto"]:
        kind = "mosquitto"
    elif have["amqtt"]:
        kind = "amqtt"
    else:
        raise BrokerStartError("no broker: install mosquitto (apt-get install mosquitto) or amqtt (pip install amqtt)")
    broker = Broker(kind, port or _free_port())
    try:
        return broker.start()
    except BaseException:
        broker.close()
        raise


def main(argv: list[str] | None = None) -> int:
    """``python -m fleetmesh.connectors.mqtt.broker [--port N] [--broker mosquitto|amqtt]``: a broker on
    127.0.0.1 until interrupted; one line on stderr and exit status 1 when it cannot start."""
    parser = argparse.ArgumentParser(description="A local MQTT broker on 127.0.0.1 for demos and tests.")
    parser.add_argument("--port", type=int, default=None, help="port (default: a free one)")
    parser.add_argument("--broker", choices=["mosquitto", "amqtt"], default=None, help="which broker")
    args = parser.parse_args(argv)
    try:
        broker = start_broker(args.port, prefer=args.broker)
    except BrokerStartError as exc:
        print(f"broker: {exc}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    with broker:
        print(broker.url, flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            while broker.process is not None and broker.process.poll() is None:
                time.sleep(0.5)
    return 0


if __name__ == "__main__":
    sys.exit(main())
