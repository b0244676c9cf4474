"""TLS with client certificates, and passwords kept out of the logs."""

from __future__ import annotations

import asyncio
import logging
import subprocess
from pathlib import Path

import pytest

from companiond.config import TlsConfig
from tests.daemon.broker import ACL, collector, running_broker
from tests.daemon.conftest import BOAT, BOAT_USER, USERS, Served, serve
from tests.support.net import free_tcp_port

P = "companiond/t1"
EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


async def _until_failed(served: Served) -> None:
    async with asyncio.timeout(10):
        while served.link.stats.disconnects < 2:  # noqa: ASYNC110 (a counter, no event)
            await asyncio.sleep(0.05)
    assert not served.link.connected
    assert served.link.stats.connects == 0


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _make_pki(d: Path, name: str = "ca") -> None:
    """A CA, a server certificate for 127.0.0.1 and a client certificate, all signed by it."""
    _openssl("req", "-x509", *EC, "-keyout", f"{name}.key", "-out", f"{name}.crt",
             "-days", "2", "-subj", f"/CN=companiond test {name}", cwd=d)  # fmt: skip
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    for who in ("server", "client"):
        _openssl("req", *EC, "-keyout", f"{who}.key", "-out", f"{who}.csr",
                 "-subj", f"/CN={who}", cwd=d)  # fmt: skip
        _openssl("x509", "-req", "-in", f"{who}.csr", "-CA", f"{name}.crt", "-CAkey",
                 f"{name}.key", "-CAcreateserial", "-out", f"{who}.crt", "-days", "2",
                 "-extfile", "san.ext", cwd=d)  # fmt: skip


async def test_tls_with_client_certificate(tmp_path: Path) -> None:
    pki = tmp_path / "pki"
    pki.mkdir()
    _make_pki(pki)
    other = tmp_path / "other"
    other.mkdir()
    _make_pki(other, "rogue")
    tls_port = free_tcp_port()
    extra = [
        f"listener {tls_port} 127.0.0.1",
        f"cafile {pki / 'ca.crt'}",
        f"certfile {pki / 'server.crt'}",
        f"keyfile {pki / 'server.key'}",
        "require_certificate true",
    ]
    async with running_broker(tmp_path, extra=extra) as broker:
        async with collector(broker.port, [f"{P}/#"]) as sub:
            tls = TlsConfig(
                ca_certs=pki / "ca.crt", certfile=pki / "client.crt", keyfile=pki / "client.key"
            )
            async with serve(tls_port, tls=tls) as served:
                online = await sub.wait_for(f"{P}/status")
                assert online[-1].payload == b"online"
                await sub.wait_for(f"{P}/telemetry")
                assert served.link.stats.connects == 1

        # A broker whose certificate this CA did not sign is refused, and retried.
        rogue = TlsConfig(ca_certs=other / "rogue.crt")
        async with serve(tls_port, wait=False, tls=rogue) as refused:
            await _until_failed(refused)


async def test_password_never_reaches_the_logs(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    async with running_broker(tmp_path, users=USERS, acl=ACL) as broker:
        async with serve(broker.port, **BOAT):
            await asyncio.sleep(0.5)
        async with serve(
            broker.port, wait=False, **{**BOAT, "password": "wrong-password-xyz"}
        ) as refused:
            await _until_failed(refused)
    text = caplog.text
    assert "MQTT connected" in text
    assert BOAT_USER in text  # the user name is fine to log
    assert USERS[BOAT_USER] not in text
    assert "wrong-password-xyz" not in text


def test_refused_subscriptions_are_recognised() -> None:
    # mosquitto 2.0 grants a subscription its ACL denies (and filters delivery instead);
    # other brokers refuse in the SUBACK, which the link reports.
    from paho.mqtt.packettypes import PacketTypes
    from paho.mqtt.reasoncodes import ReasonCode

    from companiond.mqtt.transport import refused as _refused

    assert _refused((128,))
    assert not _refused((1,))
    assert _refused([ReasonCode(PacketTypes.SUBACK, identifier=0x87)])
    assert not _refused([ReasonCode(PacketTypes.SUBACK, identifier=1)])
