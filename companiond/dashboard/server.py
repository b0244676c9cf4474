"""`companiond dashboard`: serve the shore page's static files and its `config.json`.

The page itself talks to the broker over MQTT on WebSockets; this server only hands out
files from `static/` (the same files work from mosquitto's `http_dir` or any web server,
where the page falls back to `ws://<its host>:9001`). Nothing here touches MQTT.
"""

from __future__ import annotations

import json
import logging
import threading
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
DEFAULT_PORT = 8080


class DashboardError(ValueError):
    """A dashboard option that cannot be served, said for a person."""


def check_broker_url(url: str) -> str:
    """The broker URL if it is a ws:// or wss:// URL with a host; DashboardError otherwise."""
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss") or not parts.hostname:
        raise DashboardError(
            f"--broker {url!r}: expected a WebSocket URL such as ws://127.0.0.1:9001 "
            "(mosquitto's `protocol websockets` listener)"
        )
    try:
        parts.port  # noqa: B018 (a port out of range raises here)
    except ValueError as exc:
        raise DashboardError(f"--broker {url!r}: {exc}") from None
    return url


def page_config(
    broker: str | None, topic_root: str = "companiond", forcemap: bool = False
) -> dict[str, Any]:
    """What the page reads from `config.json`: the broker, the topic root, a force map."""
    return {"broker": broker, "topic_root": topic_root, "forcemap": forcemap}


class _Handler(SimpleHTTPRequestHandler):
    config_body: bytes = b"{}"
    forcemap_body: bytes | None = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, directory=str(STATIC), **kwargs)

    def end_headers(self) -> None:
        # The page loads nothing from anywhere but here and the broker (see index.html's
        # own policy, which also holds when mosquitto serves the files).
        self.send_header("Cache-Control", "no-cache")
        self.send_header("X-Content-Type-Options", "nosniff")
        super().end_headers()

    def do_GET(self) -> None:
        """`config.json` from the options; everything else from `static/`."""
        path = urlsplit(self.path).path
        if path == "/config.json":
            self._json(self.config_body)
            return
        if path == "/forcemap.json":
            if self.forcemap_body is None:
                self.send_error(HTTPStatus.NOT_FOUND, "no force map (--forcemap FILE)")
            else:
                self._json(self.forcemap_body)
            return
        super().do_GET()

    def _json(self, body: bytes) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)


class DashboardServer:
    """The static page on `host:port` in a thread of its own; `close()` stops it."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        broker: str | None = None,
        topic_root: str = "companiond",
        forcemap: Path | None = None,
    ) -> None:
        if broker is not None:
            check_broker_url(broker)
        layer: bytes | None = None
        if forcemap is not None:
            from companiond.dashboard.forcemap import load_layer
            from companiond.maps.forcemap import ForceMapError

            try:
                layer = json.dumps(load_layer(forcemap), allow_nan=False).encode()
            except (ForceMapError, OSError) as exc:
                raise DashboardError(f"--forcemap {forcemap}: {exc}") from None
        body = json.dumps(page_config(broker, topic_root, layer is not None)).encode()
        handler = type("Handler", (_Handler,), {"config_body": body, "forcemap_body": layer})
        try:
            self._httpd = ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            raise DashboardError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The page's address."""
        host, port = self._httpd.server_address[:2]
        return f"http://{host!s}:{port}/"

    def start(self) -> DashboardServer:
        """Serve in a background thread."""
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, name="dashboard-http", daemon=True
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted."""
        self._httpd.serve_forever()

    def close(self) -> None:
        """Stop serving and release the port."""
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join(5)
        self._httpd.server_close()

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
