"""The webhook egress says truthfully whether the platform answers, and its POSTs never hold the loop's
default executor."""

from __future__ import annotations

import asyncio
import json
import socket
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import requests

from fleetmesh.gateway.testing import WebhookPlatform, free_port, running_gateway, wait_until


def webhook_yaml(
    tmp_path: Path, url: str, timeout: float = 1.0, listen: int | None = None, listen_tls: dict[str, str] | None = None
) -> str:
    """A sim robot fed to platform ``dash`` by webhook; with ``listen``, its commands taken on that port
    (token from DASH_TOKEN)."""
    commands = 'token_env: DASH_TOKEN\n            command: ["a/*"]' if listen else 'read: ["a/*"]'
    endpoint = f"\n              listen: 127.0.0.1:{listen}" if listen else ""
    if listen_tls:
        endpoint += f"\n              listen_tls: {json.dumps(listen_tls)}"
    return f"""
        connectors:
          - {{type: sim, fleet: a, robots: 1, rate: 20}}
        platforms:
          - id: dash
            {commands}
            egress:
              type: webhook
              url: {url}
              timeout: {timeout}{endpoint}
              backoff: {{initial: 0.1, maximum: 0.2}}
              buffer: {{path: {tmp_path}/dash.sqlite}}
    """


@pytest.fixture
def platform() -> Iterator[WebhookPlatform]:
    """A platform endpoint that is away (503) until the test brings it back (``status = 204``)."""
    with WebhookPlatform(status=503) as p:
        yield p


async def test_connected_follows_the_platform(tmp_path, platform):
    async with running_gateway(webhook_yaml(tmp_path, platform.url)) as gw:
        egress = gw.extensions[0]
        await wait_until(lambda: len(egress.buffer) > 20, message="states buffered while the platform fails")
        assert egress.stats()["connected"] is False
        platform.status = 204
        await wait_until(lambda: egress.stats()["connected"] and len(egress.buffer) == 0, message="delivered")
        assert any(b'"messages":[{' in b for b in platform.batches)
        platform.status = 503
        await wait_until(lambda: egress.stats()["connected"] is False, message="down again")
        platform.status = 204
        await wait_until(lambda: egress.stats()["connected"], message="up again")


async def test_nobody_listening_is_not_connected(tmp_path):
    async with running_gateway(webhook_yaml(tmp_path, f"http://127.0.0.1:{free_port()}/hook")) as gw:
        egress = gw.extensions[0]
        await wait_until(lambda: len(egress.buffer) > 20, message="states buffered")
        assert egress.stats()["connected"] is False


async def test_a_frozen_platform_does_not_hold_the_default_executor(tmp_path):
    """A platform that accepts and never answers: while a POST hangs (it cannot end before its 30 s timeout),
    the loop's default executor (one thread here) still runs other work."""
    asyncio.get_running_loop().set_default_executor(ThreadPoolExecutor(1))
    frozen = socket.socket()
    frozen.bind(("127.0.0.1", 0))
    frozen.listen(8)
    url = f"http://127.0.0.1:{frozen.getsockname()[1]}/hook"
    frozen.settimeout(15)
    try:
        async with running_gateway(webhook_yaml(tmp_path, url, timeout=30.0)) as gw:
            loop = asyncio.get_running_loop()
            with ThreadPoolExecutor(1) as own:  # not the default executor: that one is what is tested
                conn, _ = await loop.run_in_executor(own, frozen.accept)  # the first POST, never answered
            try:
                try:
                    async with asyncio.timeout(10):  # a third of the POST's timeout: the POST is still on
                        await loop.run_in_executor(None, lambda: None)
                except TimeoutError:
                    raise AssertionError("the default executor waits for the webhook's POST") from None
                assert gw.extensions[0].stats()["connected"] is False
            finally:
                conn.close()
    finally:
        frozen.close()


async def test_commands_over_https_with_a_platform_certificate(tmp_path, platform, pki, monkeypatch):
    monkeypatch.setenv("DASH_TOKEN", "tok")
    cmd_port = free_port()
    tls = {"cert": str(pki / "server.pem"), "key": str(pki / "server.key"), "client_ca": str(pki / "ca.pem")}
    command = json.dumps({"id": "c1", "fleet": "a", "robot_id": "sim-0", "action": {"type": "pause"}})
    url = f"https://127.0.0.1:{cmd_port}/commands"
    async with running_gateway(webhook_yaml(tmp_path, platform.url, listen=cmd_port, listen_tls=tls)):
        r = await asyncio.to_thread(
            requests.post,
            url,
            data=command,
            timeout=5,
            verify=str(pki / "ca.pem"),
            cert=(str(pki / "client.pem"), str(pki / "client.key")),
            headers={"Authorization": "Bearer tok"},
        )
        assert r.status_code == 200 and r.json()["status"] == "succeeded"
        with pytest.raises(requests.RequestException):  # no platform certificate: no session
            await asyncio.to_thread(
                requests.post,
                url,
                data=command,
                timeout=5,
                verify=str(pki / "ca.pem"),
                headers={"Authorization": "Bearer tok"},
            )


async def test_a_token_in_the_webhook_url_never_reaches_the_log(tmp_path, monkeypatch, caplog):
    """``url: https://host/hook?token=${HOOK_TOKEN}`` (or a user:password part): every failed POST logged the
    URL, and requests' own message repeated its query, so the secret was in the log at each retry."""
    monkeypatch.setenv("HOOK_TOKEN", "hk-6a1c9e")
    url = f"http://fm:pw-77d2@127.0.0.1:{free_port()}/hook?token=${{HOOK_TOKEN}}&site=a"
    async with running_gateway(webhook_yaml(tmp_path, url)) as gw:
        egress = gw.extensions[0]
        await wait_until(lambda: "unreachable" in caplog.text, message="a failed POST logged")
        assert egress.stats()["connected"] is False
    assert "127.0.0.1" in caplog.text and "/hook" in caplog.text  # still says where
    assert "hk-6a1c9e" not in caplog.text and "pw-77d2" not in caplog.text, caplog.text
