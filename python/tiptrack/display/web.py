"""The page server: the page, the viewer's bundle, the volume, and the live stream as
server-sent events (stdlib ``http.server``, one thread per page; nothing here is on the
estimator's path).

Endpoints: ``/`` the page; ``/static/*`` its script and style; ``/vendor/niivue.js`` NiiVue,
installed by ``make build`` from the npm registry (pinned in ``web/package-lock.json``);
``/volume/NAME`` the volume (and a .mhd's data file); ``/api/scene`` what is shown;
``/api/track`` a replay's whole track; ``/events?page=ID`` the live stream (tips on credit: ``POST
/api/ack?page=ID`` after each tip drawn); ``POST /api/log`` the page's own problems (a volume
NiiVue could not read, a target outside it), said in the log too.
"""

from __future__ import annotations

import ipaddress
import json
import socket
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable

from tiptrack.display.feed import Hub
from tiptrack.display.scene import Scene

STATIC = Path(__file__).parent / "static"
VENDOR = STATIC / "vendor"
TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css",
         ".png": "image/png"}


def niivue_bundle() -> Path:
    """The NiiVue bundle `make build` put beside the page; a clear error if it is missing."""
    p = VENDOR / "niivue.js"
    if not p.is_file():
        raise FileNotFoundError(f"{p} is missing: `make build` installs NiiVue (npm ci in web/) and copies it there")
    return p


def parse_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"--web {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]") or "127.0.0.1", int(port)


class _Server(ThreadingHTTPServer):
    request_queue_size = 64  # a page opens several connections at once
    daemon_threads = True


class DisplayServer:
    """Serve the display on ``address`` until `close`; ``allow``: peer IPs accepted (empty = any)."""

    def __init__(self, address: str, scene: Scene, hub: Hub, allow: list[str] | None = None,
                 track: Callable[[], dict[str, Any]] | None = None, log: Callable[[str], None] | None = None) -> None:
        niivue_bundle()
        self.scene, self.hub, self.track = scene, hub, track
        self.allow = {ipaddress.ip_address(a) for a in (allow or [])}
        self.log = log or (lambda msg: print(f"[display] {msg}", file=sys.stderr, flush=True))
        self.page_reports: list[dict[str, Any]] = []
        self._closing = threading.Event()
        host, port = parse_address(address)
        self.httpd = _Server((host, port), self._handler())
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="tiptrack-display-http", daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def start(self) -> "DisplayServer":
        self.thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        self.httpd.shutdown()
        self.httpd.server_close()

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"  # one request per connection: no keep-alive races with the stream

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the stdlib's name
                pass  # one line per request would drown the service's log

            def _allowed(self) -> bool:
                if server.allow and ipaddress.ip_address(self.client_address[0]) not in server.allow:
                    # Logged before the answer: whoever reads the log after the 403 finds the line.
                    server.log(f"refused page request from {self.client_address[0]}: not on the allow-list")
                    self.send_error(403, "not on the allow-list")
                    return False
                return True

            def _send(self, body: bytes, ctype: str, status: int = 200) -> None:
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def _json(self, obj: Any) -> None:
                self._send(json.dumps(obj).encode(), "application/json")

            def _file(self, p: Path, ctype: str | None = None) -> None:
                try:
                    body = p.read_bytes()
                except OSError as e:
                    self.send_error(404, f"{p.name}: {e.strerror}")
                    return
                self._send(body, ctype or TYPES.get(p.suffix, "application/octet-stream"))

            def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
                if not self._allowed():
                    return
                path = self.path.split("?", 1)[0]
                if path in ("/", "/index.html"):
                    self._file(STATIC / "index.html")
                elif path.startswith("/static/") and (STATIC / path[8:]).resolve().parent == STATIC.resolve():
                    self._file(STATIC / path[8:])
                elif path == "/vendor/niivue.js":
                    self._file(niivue_bundle())
                elif path.startswith("/volume/"):
                    f = server.scene.files().get(path[8:])
                    if f is None:
                        self.send_error(404, "not the volume")
                    else:
                        self._file(f, "application/octet-stream")
                elif path == "/api/scene":
                    self._json({**server.scene.as_json(), "mode": "replay" if server.track else "live",
                                "page_reports": server.page_reports})
                elif path == "/api/track" and server.track:
                    self._json(server.track())
                elif path == "/events" and "page=" in self.path:
                    self._events(self.path.split("page=", 1)[1])
                elif path == "/favicon.ico":
                    self._send(b"", "image/x-icon", 204)
                else:
                    self.send_error(404)

            def do_POST(self) -> None:  # noqa: N802
                if not self._allowed():
                    return
                if self.path.startswith("/api/ack?page="):
                    ok = server.hub.ack(self.path.split("=", 1)[1])
                    self._send(b"", "text/plain", 204 if ok else 404)
                    return
                if self.path != "/api/log":
                    self.send_error(404)
                    return
                n = min(int(self.headers.get("Content-Length", 0)), 8192)
                try:
                    report = json.loads(self.rfile.read(n))
                    msg = str(report["message"])[:500]
                except (ValueError, KeyError, TypeError):
                    self.send_error(400, "expected JSON {\"message\": ...}")
                    return
                server.page_reports.append({"level": str(report.get("level", "error")), "message": msg})
                server.log(f"page: {msg}")
                self._json({"ok": True})

            def _events(self, page: str) -> None:
                self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.send_header("Connection", "close")  # the stream ends with the connection
                self.end_headers()
                sub = server.hub.subscribe(page)
                try:
                    while not server._closing.is_set():
                        events = sub.take(timeout=1.0)
                        # A comment line when idle: finds a closed page within a second.
                        chunk = "".join(f"data: {e}\n\n" for e in events) or ": idle\n\n"
                        self.wfile.write(chunk.encode())
                        self.wfile.flush()
                except OSError:
                    pass  # the page went away
                finally:
                    server.hub.unsubscribe(page, sub)
                    self.close_connection = True

        return Handler
