"""``fleetmesh.gateway.testing.make_pki``, the one test PKI of the suite: each kind of certificate it makes is
what it says, shown by real TLS handshakes (Python's ssl, OpenSSL) on loopback."""

from __future__ import annotations

import socket
import ssl
import threading
from pathlib import Path
from typing import Any

import pytest

from fleetmesh.gateway.testing import Cert, make_pki


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_pki(
        tmp_path_factory.mktemp("pki"),
        "server",
        "client",
        Cert("rogue", issuer="rogue-ca"),
        Cert("self", issuer="self"),
        Cert("expired", valid="expired"),
        Cert("future", valid="future"),
        Cert("elsewhere", san="DNS:elsewhere.test"),
        Cert("nameless", san=""),
    )


def server_context(pki: Path, cert: str, require_client: bool = True) -> ssl.SSLContext:
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(pki / f"{cert}.pem", pki / f"{cert}.key")
    if require_client:
        ctx.load_verify_locations(pki / "ca.pem")
        ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx


def client_context(pki: Path, cert: str | None = "client") -> ssl.SSLContext:
    ctx = ssl.create_default_context(cafile=str(pki / "ca.pem"))
    if cert:
        ctx.load_cert_chain(pki / f"{cert}.pem", pki / f"{cert}.key")
    return ctx


def common_name(tls: ssl.SSLSocket) -> str:
    """The CN of the peer's certificate ("" without one)."""
    subject: Any = (tls.getpeercert() or {}).get("subject", ())
    return " ".join(v for rdn in subject for k, v in rdn if k == "commonName")


def handshake(server: ssl.SSLContext, client: ssl.SSLContext, host: str = "127.0.0.1") -> tuple[str, str]:
    """One TLS connection on loopback: (what the client got: ``ok <peer CN>`` or its error, what the server
    got: ``ok <client CN>`` or its error)."""
    results: dict[str, str] = {}
    with socket.create_server(("127.0.0.1", 0)) as listener:
        listener.settimeout(30)  # bounds for a stalled run, not timings

        def serve() -> None:
            conn, _ = listener.accept()
            try:
                with server.wrap_socket(conn, server_side=True) as tls:
                    results["server"] = f"ok {common_name(tls)}".strip()
                    tls.sendall(b"ok")
            except (ssl.SSLError, OSError) as exc:
                results["server"] = str(exc)
                conn.close()

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        try:
            with (
                socket.create_connection(listener.getsockname(), timeout=30) as raw,
                client.wrap_socket(raw, server_hostname=host) as tls,
            ):
                # TLS 1.3: the server judges the client's certificate after the client's handshake is done
                got = tls.recv(2)
                results["client"] = f"ok {common_name(tls)}" if got == b"ok" else "closed"
        except (ssl.SSLError, OSError) as exc:
            results["client"] = str(exc)
        thread.join(30)
    return results["client"], results["server"]


def test_the_server_and_client_certificates_authenticate_each_other(pki: Path) -> None:
    assert handshake(server_context(pki, "server"), client_context(pki)) == ("ok server", "ok client")
    assert handshake(server_context(pki, "server"), client_context(pki), host="localhost")[0] == "ok server"
    # any certificate of the CA serves either end
    assert handshake(server_context(pki, "client"), client_context(pki, "server")) == ("ok client", "ok server")


@pytest.mark.parametrize(
    ("cert", "host", "error"),
    [
        ("rogue", "127.0.0.1", "unable to get local issuer certificate"),
        ("self", "127.0.0.1", "self-signed certificate"),
        ("expired", "127.0.0.1", "certificate has expired"),
        ("future", "127.0.0.1", "certificate is not yet valid"),
        ("elsewhere", "127.0.0.1", "IP address mismatch"),
        ("elsewhere", "localhost", "Hostname mismatch"),
        ("nameless", "localhost", "Hostname mismatch"),
        ("server", "elsewhere.test", "Hostname mismatch"),
    ],
)
def test_a_client_refuses_each_bad_server_certificate(pki: Path, cert: str, host: str, error: str) -> None:
    client, _ = handshake(server_context(pki, cert), client_context(pki), host)
    assert "CERTIFICATE_VERIFY_FAILED" in client and error in client, client


@pytest.mark.parametrize(
    ("cert", "error"),
    [
        ("rogue", "CERTIFICATE_VERIFY_FAILED"),
        ("self", "CERTIFICATE_VERIFY_FAILED"),
        ("expired", "CERTIFICATE_VERIFY_FAILED"),
        ("future", "CERTIFICATE_VERIFY_FAILED"),
        (None, "PEER_DID_NOT_RETURN_A_CERTIFICATE"),
    ],
)
def test_a_server_refuses_each_bad_client_certificate(pki: Path, cert: str | None, error: str) -> None:
    client, server = handshake(server_context(pki, "server"), client_context(pki, cert))
    assert error in server, server
    assert not client.startswith("ok"), client


def test_a_server_without_client_authentication_takes_any_client(pki: Path) -> None:
    assert handshake(server_context(pki, "server", require_client=False), client_context(pki, "rogue")) == (
        "ok server",
        "ok",
    )


def test_unknown_issuers_and_validities_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown issuer"):
        make_pki(tmp_path, Cert("x", issuer="other-ca"))
    with pytest.raises(ValueError, match="unknown validity"):
        make_pki(tmp_path, Cert("x", valid="later"))  # type: ignore[arg-type]
