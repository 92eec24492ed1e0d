"""The dashboard's HTTP face: the page, its assets and a small JSON API (standard library only).

==============================  ==============================================================
``GET /``                        the page (``static/index.html``)
``GET /static/<file>``           the page's scripts and style, shipped with the package
``GET /api/config``              the dashboard's settings (poll period, staleness, zid)
``GET /api/poll``                ``?robot=R&since=I&events_since=J``: the link, every robot's
                                 summary and, with ``robot``, what is new for it
``GET /api/history``             ``?robot=R&window_s=W&max_points=N``: the last W s, downsampled
``GET /api/image``               ``?robot=R``: the newest thumbnail (JPEG)
``POST /api/command``            ``{"robot": R, "command": "stop"}``: 202 sent, 409 refused
``POST /api/watch``              ``{"robot": R}``: subscribe to a robot discovery cannot see
==============================  ==============================================================

The page polls ``/api/poll`` every ``poll_period_s`` (25 Hz by default). Requests
whose ``Host`` is not this machine are refused (DNS rebinding). A POST must be JSON,
carry this origin's ``Origin`` and the token of a page this server served
(``X-Vscbf-Token``, from the page's ``<meta name="vscbf-token">``): a page elsewhere can
neither post through the browser nor read a token. Every reply forbids framing
(``X-Frame-Options: DENY``, CSP ``frame-ancestors 'none'``): no clickjacking of STOP.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import math
import secrets
import threading
from collections import OrderedDict
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from vscbf_service.dashboard.config import DashboardConfig
from vscbf_service.dashboard.errors import CommandRefusedError, DashboardError, UnknownRobotError
from vscbf_service.dashboard.fleet import Fleet
from vscbf_service.dashboard.link import ZenohLink

log = logging.getLogger(__name__)

__all__ = ["DashboardServer", "static_files"]

_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".txt": "text/plain; charset=utf-8",
}
_LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}
_MAX_BODY_BYTES = 4096
#: how many page tokens are honoured (the newest; a page loaded long ago must reload)
_MAX_TOKENS = 256
TOKEN_HEADER = "X-Vscbf-Token"
_TOKEN_PLACEHOLDER = b'<meta name="vscbf-token" content="">'


def static_files() -> dict[str, tuple[bytes, str]]:
    """The page's files shipped in ``vscbf_service/dashboard/static``: name -> (bytes, content type)."""
    out = {}
    for entry in resources.files("vscbf_service.dashboard").joinpath("static").iterdir():
        suffix = "." + entry.name.rsplit(".", 1)[-1] if "." in entry.name else ""
        if entry.is_file() and suffix in _CONTENT_TYPES:
            out[entry.name] = (entry.read_bytes(), _CONTENT_TYPES[suffix])
    return out


class _ReplyError(Exception):
    """An HTTP error reply, raised inside a handler."""

    def __init__(self, status: HTTPStatus, message: str):
        self.status = status
        super().__init__(message)


def _arg(query: dict[str, list[str]], name: str, cast: Callable[[str], Any], default: Any) -> Any:
    values = query.get(name)
    if not values:
        return default
    try:
        return cast(values[0])
    except ValueError:
        raise _ReplyError(HTTPStatus.BAD_REQUEST, f"{name}: cannot read {values[0]!r}") from None


class DashboardServer:
    """A threading HTTP server on ``config.host:config.port`` serving ``fleet`` and ``link``."""

    def __init__(self, config: DashboardConfig, fleet: Fleet, link: ZenohLink):
        self.config = config
        self.fleet = fleet
        self.link = link
        self._files = static_files()
        if "index.html" not in self._files:
            raise DashboardError("the dashboard's static/index.html is not installed")
        try:
            self._httpd = ThreadingHTTPServer((config.host, config.port), self._handler_class())
        except OSError as error:
            raise DashboardError(f"cannot serve the dashboard on {config.host}:{config.port}: {error}") \
                from error
        self._httpd.daemon_threads = True
        self._thread: threading.Thread | None = None
        self._allowed_hosts = _LOCAL_HOSTS | {config.host}
        self._tokens: OrderedDict[str, None] = OrderedDict()
        self._tokens_lock = threading.Lock()

    @property
    def port(self) -> int:
        """The port served (the one picked when ``config.port`` is 0)."""
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        """The page's address."""
        host = self.config.host if ":" not in self.config.host else f"[{self.config.host}]"
        return f"http://{host}:{self.port}/"

    def start(self) -> DashboardServer:
        """Serve in a thread of its own (returns at once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                            name="vscbf-dashboard-http", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop serving and release the port (waits up to ``timeout_s`` [s])."""
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join(timeout_s)
        self._httpd.server_close()

    # -- request handling -----------------------------------------------------------------

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            server_version = "vscbf-dashboard"

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("%s " + format, self.address_string(), *args)

            def do_GET(self) -> None:
                server._dispatch(self, "GET")

            def do_POST(self) -> None:
                server._dispatch(self, "POST")

        return Handler

    def _dispatch(self, request: BaseHTTPRequestHandler, method: str) -> None:
        try:
            self._check_host(request)
            url = urlsplit(request.path)
            query = parse_qs(url.query)
            if method == "POST":
                if url.path == "/api/command":
                    self._send_json(request, HTTPStatus.ACCEPTED, self._command(self._body(request)))
                elif url.path == "/api/watch":
                    robot = self._body_robot(self._body(request))
                    self.link.watch(robot)
                    self._send_json(request, HTTPStatus.ACCEPTED, {"robot": robot, "watched": True})
                else:
                    raise _ReplyError(HTTPStatus.NOT_FOUND, f"no such resource: POST {url.path}")
            elif url.path == "/favicon.ico":
                self._send(request, HTTPStatus.NO_CONTENT, b"", "image/x-icon")
            elif url.path in ("/", "/index.html"):
                page, content_type = self._files["index.html"]
                self._send(request, HTTPStatus.OK, self._page_with_token(page), content_type)
            elif url.path.startswith("/static/"):
                entry = self._files.get(url.path.removeprefix("/static/"))
                if entry is None:
                    raise _ReplyError(HTTPStatus.NOT_FOUND, f"no such file: {url.path}")
                self._send(request, HTTPStatus.OK, *entry)
            elif url.path == "/api/config":
                self._send_json(request, HTTPStatus.OK, self._config())
            elif url.path == "/api/poll":
                self._send_json(request, HTTPStatus.OK, self._poll(query))
            elif url.path == "/api/history":
                robot = self._robot_arg(query)
                window_s = _arg(query, "window_s", float, 60.0)
                if not (math.isfinite(window_s) and 0 < window_s <= 86_400):
                    raise _ReplyError(HTTPStatus.BAD_REQUEST, "window_s must be in (0, 86400] s")
                self._send_json(request, HTTPStatus.OK,
                                self.fleet.history(robot, window_s, _arg(query, "max_points", int, 1500)))
            elif url.path == "/api/image":
                image = self.fleet.image(self._robot_arg(query))
                if image is None:
                    raise _ReplyError(HTTPStatus.NOT_FOUND, "no image yet")
                self._send(request, HTTPStatus.OK, image[0], "image/jpeg",
                           {"X-Image-Index": str(image[2])})
            else:
                raise _ReplyError(HTTPStatus.NOT_FOUND, f"no such resource: {url.path}")
        except _ReplyError as reply:
            self._send_json(request, reply.status, {"error": str(reply)})
        except UnknownRobotError as error:
            self._send_json(request, HTTPStatus.NOT_FOUND, {"error": str(error), "known": error.known})
        except CommandRefusedError as error:
            self._send_json(request, HTTPStatus.CONFLICT, {"error": str(error), "reason": error.reason})
        except DashboardError as error:
            self._send_json(request, HTTPStatus.SERVICE_UNAVAILABLE, {"error": str(error)})
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page went away mid-reply
        except Exception as error:  # pragma: no cover - keep serving; the page shows the 500
            log.exception("dashboard request %s %s failed", method, request.path)
            with contextlib.suppress(OSError):
                self._send_json(request, HTTPStatus.INTERNAL_SERVER_ERROR, {"error": str(error)})

    def _check_host(self, request: BaseHTTPRequestHandler) -> None:
        host = request.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if name not in self._allowed_hosts:
            raise _ReplyError(HTTPStatus.FORBIDDEN, f"host {host!r} is not served here")

    def _robot_arg(self, query: dict[str, list[str]]) -> str:
        robot = _arg(query, "robot", str, None)
        if robot is None or not self.fleet.valid_name(robot):
            raise _ReplyError(HTTPStatus.BAD_REQUEST, "robot: a robot name is required")
        return str(robot)

    def _config(self) -> dict[str, Any]:
        return {"poll_period_s": self.config.poll_period_s,
                "stale_after_s": self.fleet.limits.stale_after_s,
                "read_only": self.config.read_only, "zid": self.link.zid,
                "endpoints": list(self.config.endpoints), "mode": self.config.mode}

    def _poll(self, query: dict[str, list[str]]) -> dict[str, Any]:
        zid = self.link.zid
        out: dict[str, Any] = {
            "link": self.link.status()._asdict(),
            "robots": self.fleet.summaries(zid, self.config.read_only),
        }
        if query.get("robot"):
            out["robot"] = self.fleet.poll(self._robot_arg(query), since=_arg(query, "since", int, -1),
                                           events_since=_arg(query, "events_since", int, -1),
                                           own_zid=zid, read_only=self.config.read_only)
        return out

    def _page_with_token(self, page: bytes) -> bytes:
        """The page with a fresh token of its own in ``<meta name="vscbf-token">``."""
        token = secrets.token_urlsafe(24)
        with self._tokens_lock:
            self._tokens[token] = None
            while len(self._tokens) > _MAX_TOKENS:
                self._tokens.popitem(last=False)
        return page.replace(_TOKEN_PLACEHOLDER, f'<meta name="vscbf-token" content="{token}">'.encode(), 1)

    def _token_known(self, token: str) -> bool:
        with self._tokens_lock:
            return any(hmac.compare_digest(token, known) for known in self._tokens)

    def _body(self, request: BaseHTTPRequestHandler) -> dict[str, Any]:
        """The JSON object posted by this page (415, 403 or 400 otherwise)."""
        if request.headers.get("Content-Type", "").split(";")[0].strip() != "application/json":
            raise _ReplyError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "the body must be JSON (application/json)")
        origin = request.headers.get("Origin")
        if origin is None:
            raise _ReplyError(HTTPStatus.FORBIDDEN, "taken only from this page: no Origin header")
        if origin != f"http://{request.headers.get('Host', '')}":
            raise _ReplyError(HTTPStatus.FORBIDDEN, f"taken only from this page, not from {origin}")
        token = request.headers.get(TOKEN_HEADER, "")
        if not token or not self._token_known(token):
            raise _ReplyError(HTTPStatus.FORBIDDEN, f"taken only from a page served here: "
                              f"no valid {TOKEN_HEADER} (reload the page)")
        try:
            length = int(request.headers.get("Content-Length", "0"))
        except ValueError:
            raise _ReplyError(HTTPStatus.BAD_REQUEST, "bad Content-Length") from None
        if not 0 < length <= _MAX_BODY_BYTES:
            raise _ReplyError(HTTPStatus.BAD_REQUEST, f"body must be 1 to {_MAX_BODY_BYTES} bytes")
        try:
            body = json.loads(request.rfile.read(length))
        except ValueError:
            raise _ReplyError(HTTPStatus.BAD_REQUEST, "body is not JSON") from None
        if not isinstance(body, dict):
            raise _ReplyError(HTTPStatus.BAD_REQUEST, "body must be a JSON object")
        return body

    def _body_robot(self, body: dict[str, Any]) -> str:
        robot = body.get("robot")
        if not isinstance(robot, str) or not self.fleet.valid_name(robot):
            raise _ReplyError(HTTPStatus.BAD_REQUEST, f"robot: not a robot name: {robot!r}")
        return robot

    def _command(self, body: dict[str, Any]) -> dict[str, Any]:
        robot = self._body_robot(body)
        if not isinstance(body.get("command"), str):
            raise _ReplyError(HTTPStatus.BAD_REQUEST,
                              'expected {"robot": NAME, "command": pause|resume|stop|start|clear_memory}')
        command = self.fleet.check_command(robot, body["command"], self.link.zid, self.config.read_only)
        try:
            self.link.send_command(robot, command)
        except DashboardError as error:
            self.fleet.note(robot, "command_failed", str(error), level="error")
            raise
        self.fleet.note(robot, "command_sent", f"sent {command.value} to {robot}")
        log.info("dashboard sent %s to %s", command.value, robot)
        return {"robot": robot, "command": command.value, "sent": True}

    # -- replies --------------------------------------------------------------------------

    @staticmethod
    def _send(request: BaseHTTPRequestHandler, status: HTTPStatus, body: bytes, content_type: str,
              headers: dict[str, str] | None = None) -> None:
        request.send_response(status)
        request.send_header("Content-Type", content_type)
        request.send_header("Content-Length", str(len(body)))
        request.send_header("Cache-Control", "no-store")
        request.send_header("X-Content-Type-Options", "nosniff")
        request.send_header("X-Frame-Options", "DENY")
        request.send_header("Content-Security-Policy", "frame-ancestors 'none'")
        for key, value in (headers or {}).items():
            request.send_header(key, value)
        request.end_headers()
        request.wfile.write(body)

    def _send_json(self, request: BaseHTTPRequestHandler, status: HTTPStatus, obj: Any) -> None:
        body = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self._send(request, status, body, "application/json")
