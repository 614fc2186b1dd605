"""Helpers for testing connectors and services against a real gateway on loopback.

For fleetmesh's own suite and for third-party plugin authors::

    async with running_gateway(CONFIG_YAML) as gw:
        async with consumer_bus(gw) as bus:
            states = await FleetClient(bus).states()

Everything binds 127.0.0.1 and turns multicast scouting off.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import signal
import socket
import ssl
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from fleetmesh.gateway.config import load_config
from fleetmesh.gateway.configmodels import BusConfig
from fleetmesh.gateway.contracts.connector import Connector
from fleetmesh.gateway.contracts.hookspecs import hookimpl
from fleetmesh.gateway.contracts.plugins import Registry, get_plugin_manager, registry
from fleetmesh.gateway.engine.runtime import Gateway
from fleetmesh.gateway.infra.bus import Bus

if TYPE_CHECKING:
    from hypothesis.strategies import SearchStrategy

__all__ = [
    "FAULTS",
    "Cert",
    "GatewayThread",
    "LoopThread",
    "PeerProcess",
    "Published",
    "Relay",
    "WebhookPlatform",
    "client_context",
    "consumer_bus",
    "fault",
    "free_port",
    "hostile_json",
    "hostile_scalars",
    "import_script",
    "make_pki",
    "registry_with",
    "running_gateway",
    "wait_until",
]

T = TypeVar("T")


def import_script(path: Path, name: str) -> ModuleType:
    """Import a script that is not in a package (a simulated robot in examples/) as module ``name``, once."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def registry_with(*connectors: type[Connector], name: str = "test-connectors") -> Registry:
    """The installed plugins plus ``connectors`` (test-only connector classes), for ``running_gateway(plugins=)``."""

    class _Plugin:
        @staticmethod
        @hookimpl
        def fleetmesh_connectors() -> list[type[Connector]]:
            return list(connectors)

    pm = get_plugin_manager()
    pm.register(_Plugin(), name=name)
    return Registry(pm)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def wait_until(
    predicate: Callable[[], Any | Awaitable[Any]],
    timeout: float = 60.0,
    interval: float = 0.05,
    message: str | Callable[[], str] = "condition",
) -> Any:
    """Poll ``predicate`` until it returns something truthy; raise AssertionError after ``timeout``, saying
    ``message`` (a callable is asked then: what the state was when the wait gave up)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(
                f"timed out after {timeout} s waiting for {message() if callable(message) else message}"
            )
        await asyncio.sleep(interval)


@contextlib.asynccontextmanager
async def running_gateway(
    yaml_text: str, path: str | Path = "<test>.yaml", port: int | None = None, plugins: Registry | None = None
) -> AsyncIterator[Gateway]:
    """Run a gateway in this process from a YAML text, listening on 127.0.0.1 (``gw.endpoint``)."""
    plugins = plugins or registry()
    config = load_config(path, plugins, text=textwrap.dedent(yaml_text))
    port = port or free_port()
    if config.bus.listen == ["tcp/127.0.0.1:0"]:
        config.bus.listen = [f"tcp/127.0.0.1:{port}"]
    gateway = Gateway(config, plugins)
    gateway.endpoint = config.bus.listen[0]  # type: ignore[attr-defined]
    await gateway.start()
    try:
        yield gateway
    finally:
        await gateway.stop()


class GatewayThread:
    """A gateway (:func:`running_gateway`) on an event loop of its own thread, for synchronous tests
    such as hypothesis properties: :meth:`call` runs a coroutine there, :meth:`run` a plain function."""

    def __init__(self, yaml_text: str, plugins: Registry | None = None):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="gateway-loop", daemon=True)
        self._thread.start()
        self._running = running_gateway(yaml_text, plugins=plugins)
        self.gateway: Gateway = self.call(self._running.__aenter__())
        self.endpoint: str = self.gateway.endpoint  # type: ignore[attr-defined]

    def call(self, coro: Awaitable[T], timeout: float = 30.0) -> T:
        """Run ``coro`` on the gateway's loop and return its result."""

        async def wrapped() -> T:
            return await coro

        return asyncio.run_coroutine_threadsafe(wrapped(), self.loop).result(timeout)

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Call ``fn(*args)`` on the gateway's loop (where connectors and robot handles live)."""

        async def call() -> T:
            return fn(*args)

        return self.call(call())

    def close(self) -> None:
        """Stop the gateway and its loop."""
        try:
            self.call(self._running.__aexit__(None, None, None), timeout=120)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(30)
            if not self._thread.is_alive():
                self.loop.close()


def consumer_bus(target: Gateway | str, mode: str = "client") -> Bus:
    """A Bus that connects to a gateway (or an endpoint) from this process."""
    endpoint = target if isinstance(target, str) else target.endpoint  # type: ignore[attr-defined]
    return Bus(BusConfig(mode=mode, listen=[], connect=[endpoint]))  # type: ignore[arg-type]


class LoopThread:
    """An event loop in a thread of its own, with no gateway on it (a robot or broker played by a test that
    hypothesis drives synchronously; :class:`GatewayThread` is the gateway's)::

        with LoopThread() as loop:
            value = loop.run(some_coroutine())   # runs on that loop, returns its result
    """

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="test loop", daemon=True)

    def __enter__(self) -> LoopThread:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        self.loop.close()

    def run(self, coro: Awaitable[Any], timeout: float = 30.0) -> Any:
        """Run ``coro`` on the thread's loop and wait for its result (exceptions are raised here)."""

        async def wrapped() -> Any:
            return await coro

        return asyncio.run_coroutine_threadsafe(wrapped(), self.loop).result(timeout)


class Published:
    """What a connector publishes, exactly as it goes on the bus, hooked on its context's ``on_publish``
    (called as it publishes: a test knows what one input produced, no waiting on the bus)."""

    def __init__(self, gateway: Gateway, connector: str):
        self._lock = threading.Lock()
        self._items: list[tuple[str, bytes]] = []
        gateway.contexts[connector].on_publish.append(self._hook)

    def _hook(self, key: str, model: Any, data: bytes) -> None:
        with self._lock:
            self._items.append((key, data))

    def drain(self) -> list[tuple[str, bytes]]:
        """``(key, payload)`` published since the last drain."""
        with self._lock:
            out, self._items = self._items, []
        return out

    def assert_valid(self) -> int:
        """Every state, presence and telemetry payload published since the last drain validates against its
        schema (raises pydantic's ValidationError otherwise); returns how many there were."""
        from fleetmesh.gateway import keys
        from fleetmesh.schemas import Presence, RobotState, Telemetry

        models: dict[str, Any] = {"state": RobotState, "presence": Presence, "telemetry": Telemetry}
        items = self.drain()
        for key, data in items:
            parsed = keys.parse_robot_key(key)
            model = models.get(parsed.kind) if parsed else None
            if model is not None:
                model.model_validate_json(data)
        return len(items)


# ---------------------------------------------------------------------- hostile JSON (hypothesis)


def hostile_scalars() -> SearchStrategy[Any]:
    """Hypothesis: the JSON leaves a hostile peer sends: null, booleans, integers (some far past 64 bits), floats
    with NaN and ±Infinity, short text (any code point, lone surrogates included)."""
    from hypothesis import strategies as st

    return (
        st.none()
        | st.booleans()
        | st.integers()
        | st.integers(10**30, 10**400)
        | st.floats(allow_nan=True, allow_infinity=True)
        | st.text(max_size=20)
    )


def hostile_json(scalars: SearchStrategy[Any] | None = None, max_leaves: int = 20) -> SearchStrategy[Any]:
    """Hypothesis: ``scalars`` (default :func:`hostile_scalars`) alone or in lists and objects nested a few deep,
    up to ``max_leaves`` leaves; dump them with ``json.dumps(value, allow_nan=True)`` for the wire."""
    from hypothesis import strategies as st

    return st.recursive(
        hostile_scalars() if scalars is None else scalars,
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
        max_leaves=max_leaves,
    )


class WebhookPlatform:
    """A platform's webhook endpoint (what a ``webhook`` egress posts to): a real HTTP server on 127.0.0.1 at
    ``url``, answering every POST with ``status`` (503: a platform that is away) and keeping the bodies it
    took with a 2xx (``batches``; ``messages`` are their messages, decoded). A context manager."""

    def __init__(self, status: int = 204):
        self.status = status
        self._lock = threading.Lock()
        self._batches: list[bytes] = []
        platform = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                status = platform.status
                if status < 300:
                    with platform._lock:
                        platform._batches.append(body)
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.port: int = self.server.server_port
        self.url = f"http://127.0.0.1:{self.port}/hook"
        threading.Thread(target=self.server.serve_forever, name="webhook-platform", daemon=True).start()

    @property
    def batches(self) -> list[bytes]:
        """The bodies taken, in arrival order."""
        with self._lock:
            return list(self._batches)

    @property
    def messages(self) -> list[dict[str, Any]]:
        """Every message of the batches taken, in order."""
        return [m for body in self.batches for m in json.loads(body)["messages"]]

    def close(self) -> None:
        """Stop the server."""
        self.server.shutdown()
        self.server.server_close()

    def __enter__(self) -> WebhookPlatform:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- faults

FAULTS = ("killed", "frozen", "slow", "garbage")
"""The fault matrix: the peer SIGKILLed (then restarted), frozen (SIGSTOP, then SIGCONT), slow (every
chunk delayed on the way), or sending garbage (bytes injected into what the connector reads)."""


class PeerProcess:
    """A peer (robot, broker) as a real process listening on ``port``: killed, frozen, thawed, restarted."""

    def __init__(self, argv: list[str], port: int):
        self.argv = argv
        self.port = port
        self.process: subprocess.Popen[bytes] | None = None

    async def start(self) -> PeerProcess:
        """Start it and wait until its port accepts connections."""
        self.process = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )

        def listening() -> bool:
            with socket.socket() as s:
                s.settimeout(0.2)
                return s.connect_ex(("127.0.0.1", self.port)) == 0

        await wait_until(listening, message=f"{self.argv[0]} listening on {self.port}")
        return self

    def kill(self) -> None:
        """SIGKILL, and reap it."""
        if self.process is not None:
            self.process.kill()
            self.process.wait(10)

    def freeze(self) -> None:
        """SIGSTOP: the process answers nothing, its sockets stay open."""
        assert self.process is not None
        self.process.send_signal(signal.SIGSTOP)

    def thaw(self) -> None:
        """SIGCONT."""
        assert self.process is not None
        self.process.send_signal(signal.SIGCONT)

    def close(self) -> None:
        """Thaw and kill it if it still runs."""
        if self.process is not None and self.process.poll() is None:
            self.thaw()
            self.kill()


class Relay:
    """A TCP relay on 127.0.0.1 (``port``) to ``target_port``: the slow link and the garbage of the fault matrix.

    ``delay`` seconds pass before each chunk is forwarded (both ways); :meth:`inject` writes bytes to every
    open connection's connector side, as if the peer had sent them. A side that closes closes the other.
    """

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.delay = 0.0
        self.port = 0
        self.connections = 0
        self._server: asyncio.Server | None = None
        self._downstream: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> Relay:
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.close()
            return
        self.connections += 1
        self._downstream.add(writer)
        pumps = [asyncio.create_task(self._pump(reader, up_writer)), asyncio.create_task(self._pump(up_reader, writer))]
        self._tasks.update(pumps)
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in pumps:
                task.cancel()
                self._tasks.discard(task)
            self._downstream.discard(writer)
            for w in (writer, up_writer):
                w.close()

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        with contextlib.suppress(OSError):
            while data := await reader.read(65536):
                if self.delay:
                    await asyncio.sleep(self.delay)
                writer.write(data)
                await writer.drain()

    def inject(self, data: bytes) -> None:
        """Send ``data`` to every connected connector, as from the peer."""
        for writer in list(self._downstream):
            writer.write(data)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for writer in list(self._downstream):
            writer.close()
        for task in list(self._tasks):
            task.cancel()


@contextlib.asynccontextmanager
async def fault(
    kind: str, peer: Any, relay: Relay, garbage: bytes = b"\xff" * 64, slow: float = 0.3
) -> AsyncIterator[None]:
    """Apply one fault of :data:`FAULTS` for the ``async with`` body, and clear it on exit: a killed peer
    is started again (``await peer.start()``), a frozen one thawed, the relay sped up. ``peer`` has
    ``kill``, ``freeze``, ``thaw`` and ``start`` (a :class:`PeerProcess`, or an adapter)."""
    if kind == "killed":
        peer.kill()
        yield
        await peer.start()
    elif kind == "frozen":
        peer.freeze()
        try:
            yield
        finally:
            peer.thaw()
    elif kind == "slow":
        relay.delay = slow
        try:
            yield
        finally:
            relay.delay = 0.0
    elif kind == "garbage":
        relay.inject(garbage)
        yield
    else:
        raise ValueError(f"unknown fault {kind!r} (one of {', '.join(FAULTS)})")


# ---------------------------------------------------------------------- a test PKI

_VALIDITY = {"now": (-1 / 24, 2), "expired": (-3, -1), "future": (1, 3)}
"""(first, last) day of each validity of a :class:`Cert`, relative to now."""


@dataclass(frozen=True)
class Cert:
    """One end-entity certificate of :func:`make_pki`: ``<name>.pem`` and its key ``<name>.key``, subject
    ``CN=<name>``, no CA, good for servers and clients alike."""

    name: str
    issuer: str = "ca"
    """``ca`` (the PKI's CA, ``ca.pem``), ``rogue-ca`` (a second CA nobody is told to trust, ``rogue-ca.pem``,
    made when a certificate names it) or ``self`` (self-signed)."""
    san: str = "IP:127.0.0.1,DNS:localhost"
    """Its subjectAltName (openssl syntax); empty for none, so that no host name matches it."""
    valid: Literal["now", "expired", "future"] = "now"
    """``now`` (from an hour ago for two days), ``expired`` (until yesterday) or ``future`` (from tomorrow on):
    TLS peers refuse the last two."""


_CA_CONFIG = """\
[ca]
default_ca = test
[test]
database = {state}/index.txt
serial = {state}/serial
new_certs_dir = {state}
default_md = sha256
policy = anything
unique_subject = no
[anything]
commonName = supplied
"""


def _openssl(folder: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=60)


def _dates(valid: str) -> list[str]:
    """``-startdate``, ``-enddate`` and their values for ``openssl ca``, for a certificate valid ``valid``."""
    if valid not in _VALIDITY:
        raise ValueError(f"unknown validity {valid!r} (one of {', '.join(_VALIDITY)})")
    first, last = _VALIDITY[valid]
    stamp = [time.strftime("%Y%m%d%H%M%SZ", time.gmtime(time.time() + d * 86_400)) for d in (first, last)]
    return ["-startdate", stamp[0], "-enddate", stamp[1]]


def make_pki(folder: Path, *certs: str | Cert) -> Path:
    """A test PKI made by the real openssl in ``folder`` (returned): a CA (``ca.pem``, ``ca.key``) and the
    ``certs`` (a name stands for a default :class:`Cert`: signed by the CA, for 127.0.0.1 and localhost,
    valid now), by default ``server`` and ``client``. ECDSA P-256 keys (quick to make).

    ``make_pki(d, "server", "client", Cert("rogue", issuer="rogue-ca"), Cert("old", valid="expired"))``
    """
    wanted = [c if isinstance(c, Cert) else Cert(c) for c in certs or ("server", "client")]
    for cert in wanted:
        if cert.issuer not in ("ca", "rogue-ca", "self"):
            raise ValueError(f"unknown issuer {cert.issuer!r} of {cert.name!r} (ca, rogue-ca or self)")
    state = folder / ".openssl-ca"  # openssl ca's database, serial and requests
    state.mkdir(parents=True, exist_ok=True)
    (state / "index.txt").write_text("")
    (state / "serial").write_text("1000\n")
    (state / "ca.cnf").write_text(_CA_CONFIG.format(state=state))
    key = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    for ca in ["ca", *(["rogue-ca"] if any(c.issuer == "rogue-ca" for c in wanted) else [])]:
        subject = f"/CN=fleetmesh test {ca}"
        _openssl(
            folder, "req", "-x509", *key, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", subject
        )
    for cert in wanted:
        ext, csr = state / f"{cert.name}.ext", state / f"{cert.name}.csr"
        ext.write_text("basicConstraints=CA:FALSE\n" + (f"subjectAltName={cert.san}\n" if cert.san else ""))
        _openssl(folder, "req", *key, "-keyout", f"{cert.name}.key", "-out", str(csr), "-subj", f"/CN={cert.name}")
        signer = ["-selfsign", "-keyfile", f"{cert.name}.key"]
        if cert.issuer != "self":
            signer = ["-cert", f"{cert.issuer}.pem", "-keyfile", f"{cert.issuer}.key"]
        config = ["-batch", "-notext", "-config", str(state / "ca.cnf"), "-extfile", str(ext)]
        _openssl(folder, "ca", *config, *signer, *_dates(cert.valid), "-in", str(csr), "-out", f"{cert.name}.pem")
    return folder


def client_context(pki: Path, with_cert: bool = True) -> ssl.SSLContext:
    """A TLS client context trusting :func:`make_pki`'s CA, presenting its client certificate when asked."""
    ctx = ssl.create_default_context(cafile=str(pki / "ca.pem"))
    if with_cert:
        ctx.load_cert_chain(pki / "client.pem", pki / "client.key")
    return ctx
