"""The dashboard's HTTP side: the static page, its config.json, the options it refuses."""

from __future__ import annotations

import asyncio
import json
import re
import urllib.error
import urllib.request
from pathlib import Path

import aiomqtt
import pytest

from companiond.cli import main
from companiond.dashboard.server import STATIC, DashboardError, DashboardServer, check_broker_url
from tests.daemon.broker import REPO, needs_mosquitto, running_broker
from tests.support.net import free_tcp_port


def _get(url: str) -> tuple[int, bytes, str]:
    with urllib.request.urlopen(url, timeout=5) as res:
        return res.status, res.read(), res.headers.get("Content-Type", "")


def test_serves_the_page_its_vendored_libraries_and_config() -> None:
    with DashboardServer(port=free_tcp_port(), broker="ws://127.0.0.1:9001") as srv:
        status, body, _ = _get(srv.url)
        assert status == 200
        assert b"app.js" in body
        for path in ("app.js", "app.css", "vendor/mqtt.min.js", "vendor/uPlot.iife.min.js"):
            assert _get(srv.url + path)[0] == 200
        status, body, ctype = _get(srv.url + "config.json")
        assert ctype == "application/json"
        assert json.loads(body) == {
            "broker": "ws://127.0.0.1:9001",
            "topic_root": "companiond",
            "forcemap": False,
        }
        with pytest.raises(urllib.error.HTTPError) as err:
            _get(srv.url + "../../etc/passwd")
        assert err.value.code == 404


def test_the_page_names_no_host_but_its_own() -> None:
    # Offline by construction: every script, style and image is a relative path, and the
    # page's policy allows nothing but its origin and WebSockets (the broker).
    html = (STATIC / "index.html").read_text(encoding="utf-8")
    assert "default-src 'self'" in html
    for ref in re.findall(r'(?:src|href)="([^"]+)"', html):
        assert "//" not in ref, ref
    for path in STATIC.rglob("*"):
        if path.suffix in (".html", ".css") or path.name == "app.js":
            text = path.read_text(encoding="utf-8")
            assert not re.search(r"https?://", text), path


@pytest.mark.parametrize(
    "url", ["http://127.0.0.1:9001", "127.0.0.1:9001", "ws://", "ws://host:99999", "mqtt://h:1"]
)
def test_a_broker_url_that_is_not_a_websocket_is_refused(url: str) -> None:
    with pytest.raises(DashboardError, match="--broker"):
        check_broker_url(url)


def test_the_command_says_what_is_wrong(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dashboard", "--broker", "tcp://x:1"]) == 2
    assert "expected a WebSocket URL" in capsys.readouterr().err
    port = free_tcp_port()
    with DashboardServer(port=port):
        assert main(["dashboard", "--port", str(port)]) == 2
    assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err


def test_vendored_files_are_listed_with_versions_and_licences() -> None:
    listing = (STATIC / "vendor" / "README.md").read_text(encoding="utf-8")
    for path in (STATIC / "vendor").iterdir():
        if path.name != "README.md" and not path.name.startswith("LICENSE"):
            assert path.name in listing, path
    assert Path(STATIC / "vendor").is_dir()


async def _listening(port: int) -> None:
    # running_broker waits for its TCP listener; the websockets one opens after it.
    async with asyncio.timeout(10):
        while True:
            try:
                _, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                await asyncio.sleep(0.05)
                continue
            writer.close()
            await writer.wait_closed()
            return


@needs_mosquitto
async def test_the_shipped_websockets_listener_serves_mqtt_and_the_page(tmp_path: Path) -> None:
    # systemd/mosquitto/companiond.websockets.conf as shipped, on a free loopback port and
    # with its http_dir pointed at the page: an MQTT 5 client on WebSockets goes through,
    # and mosquitto serves the same static files (the page's fallback is then its host).
    ws_port = free_tcp_port()
    shipped = (REPO / "systemd" / "mosquitto" / "companiond.websockets.conf").read_text()
    assert "\nlistener 9001\n" in shipped
    assert "\n# http_dir " in shipped
    # socket_domain: mosquitto 2.0's websockets listener binds every address otherwise.
    conf = shipped.replace(
        "\nlistener 9001\n", f"\nlistener {ws_port} 127.0.0.1\nsocket_domain ipv4\n"
    ).replace("\n# http_dir ", "\nhttp_dir ")
    conf = re.sub(r"\nhttp_dir .*", f"\nhttp_dir {STATIC}", conf)
    # The forced client id needs an account: mosquitto refuses a client without one there.
    users = {"viewer": "pw", "boat": "pw2"}
    async with running_broker(tmp_path, users=users, extra=conf.splitlines()) as broker:
        await _listening(ws_port)
        async with aiomqtt.Client(
            "127.0.0.1",
            ws_port,
            transport="websockets",
            protocol=aiomqtt.ProtocolVersion.V5,
            username="viewer",
            password="pw",
        ) as ws_client:
            await ws_client.subscribe("companiond/+/telemetry")
            async with aiomqtt.Client(
                "127.0.0.1", broker.port, username="boat", password="pw2"
            ) as tcp:
                await tcp.publish("companiond/x/telemetry", b'{"t": 1}')
            async with asyncio.timeout(5):
                msg = await anext(aiter(ws_client.messages))
            assert msg.payload == b'{"t": 1}'
        status, body, _ = await asyncio.to_thread(_get, f"http://127.0.0.1:{ws_port}/index.html")
        assert status == 200
        assert b"app.js" in body


async def test_companiond_dashboard_serves_until_stopped() -> None:
    import sys

    port = free_tcp_port()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "companiond", "dashboard", "--port", str(port),
        "--broker", "ws://127.0.0.1:9001",
        cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = await asyncio.wait_for(proc.stdout.readline(), 30)
        assert f"http://127.0.0.1:{port}/" in line.decode(), line
        _, body, _ = await asyncio.to_thread(_get, f"http://127.0.0.1:{port}/config.json")
        assert json.loads(body)["broker"] == "ws://127.0.0.1:9001"
    finally:
        proc.terminate()
        await proc.wait()


def test_the_force_map_layer_is_the_maps_own_answer_on_a_grid(forcemap_file: Path) -> None:
    import numpy as np

    from companiond import geo
    from companiond.dashboard.forcemap import MAX_CELLS, load_layer
    from tests.support.forcemap import MAP_ORIGIN, current_field

    layer = load_layer(forcemap_file)
    assert layer["origin"] == [MAP_ORIGIN.lat, MAP_ORIGIN.lon]
    assert layer["fields"] == ["current", "wind"]
    pts = layer["points"]
    assert 100 < len(pts) <= MAX_CELLS * MAX_CELLS
    # Near the middle of the samples, the map's current is the field it was fitted on.
    frame = geo.Origin(*layer["origin"])
    middle = [p for p in pts if np.hypot(*frame.to_ned(p["lat"], p["lon"])) < 60]
    assert middle
    for p in middle:
        cn, ce = current_field(*frame.to_ned(p["lat"], p["lon"]))
        assert abs(p["current"]["n"] - float(cn)) < 0.15
        assert abs(p["current"]["e"] - float(ce)) < 0.15
        assert 0 <= p["current"]["std"] < 0.3
    json.dumps(layer, allow_nan=False)  # what the server sends: no NaN


def test_the_server_serves_the_force_map_and_refuses_a_bad_file(
    forcemap_file: Path, tmp_path: Path
) -> None:
    with DashboardServer(port=free_tcp_port(), forcemap=forcemap_file) as srv:
        assert json.loads(_get(srv.url + "config.json")[1])["forcemap"] is True
        assert json.loads(_get(srv.url + "forcemap.json")[1])["points"]
    with DashboardServer(port=free_tcp_port()) as srv:
        assert json.loads(_get(srv.url + "config.json")[1])["forcemap"] is False
        with pytest.raises(urllib.error.HTTPError) as err:
            _get(srv.url + "forcemap.json")
        assert err.value.code == 404
    bad = tmp_path / "bad.skops"
    bad.write_bytes(b"not a map")
    with pytest.raises(DashboardError, match="--forcemap"):
        DashboardServer(port=free_tcp_port(), forcemap=bad)
    with pytest.raises(DashboardError, match="--forcemap"):
        DashboardServer(port=free_tcp_port(), forcemap=tmp_path / "missing.skops")
