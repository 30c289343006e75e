"""The dashboard's ASGI app (Starlette): the page, its static files, the JSON API, the WebSocket.

Routes::

    GET  /                 the page (static/index.html with the import map of three.js)
    GET  /static/...       the page's own JS and CSS (this package)
    GET  /vendor/three/... three.js from node_modules (npm ci; never a CDN)
    GET  /vendor/uplot/... uPlot (the charts) from node_modules, the same way
    GET  /api/session      {user, role, viewing} of this browser (no secret in it)
    POST /api/login        {user, password} -> session cookie (HttpOnly, SameSite=Strict,
                           Secure under TLS); 401 wrong, 429 this address is past its
                           failures (an account past its failures is delayed, never locked)
    POST /api/logout
    GET  /api/site         the scene: roadway, axis, anchors, machines, units, command targets
    GET  /api/history      ?machine=RH1&since_s=300 or &from_ns=..&to_ns=..: poses, PLC samples
    POST /api/command      {machine, target, value, reason} -> the CommandResult (operator only)
    GET  /api/alarms       the alarm summary, the shelved alarms and the event log
    POST /api/alarm        {machine, alarm, action: ack|shelve|unshelve, reason, shelve_s}
                           (operator only; audited as an alarm event with the operator's name)
    WS   /ws               live frames (roadtwin.dashboard.hub)

Viewing (site, history, WebSocket) needs a session when ``[dashboard] viewing = "login"``.
Every POST must carry ``X-Roadtwin: 1`` (a header no cross-site form can send, and that a
cross-origin script cannot send without a CORS preflight this app never grants) and, when the
browser sends one, an Origin equal to this server's; the WebSocket checks its Origin too. With
the SameSite=Strict cookie that makes the API CSRF-safe. Refusals are counted
(``http.rejected.csrf``, ``http.rejected.bad_input``, ``http.rejected.auth``, ``login.*``).
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import logging
import math
import re
import time
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection, Request
from starlette.responses import HTMLResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from roadtwin import keys
from roadtwin.config import SiteConfig
from roadtwin.constants import NS_PER_S
from roadtwin.dashboard.auth import (
    COOKIE,
    ROLE_OPERATOR,
    LoginLimiter,
    Session,
    Sessions,
    check_password,
)
from roadtwin.dashboard.gateway import Gateway
from roadtwin.dashboard.history import HistoryError, HistoryReader
from roadtwin.dashboard.hub import Hub
from roadtwin.dashboard.scene import scene
from roadtwin.security.passwords import SecurityError
from roadtwin.services import Counters

_log = logging.getLogger(__name__)

#: The header every POST must carry.
CSRF_HEADER = "x-roadtwin"
#: Longest accepted history range (s): a day.
MAX_RANGE_S = 86_400.0
#: Largest time the store holds (int64 ns): a larger from_ns / to_ns is a 400, not an overflow.
T_NS_MAX = 2**63 - 1
#: Longest command reason (characters).
MAX_REASON = 200
#: Longest login body (bytes).
MAX_BODY = 4096
_IMPORTMAP = {"imports": {"three": "/vendor/three/build/three.module.js",
                          "three/addons/": "/vendor/three/examples/jsm/",
                          "uplot": "/vendor/uplot/uPlot.esm.js"}}  # fmt: skip


def repo_node_modules() -> Path:
    """<repository>/node_modules (services/roadtwin/dashboard -> 3 levels up)."""
    return Path(__file__).resolve().parents[3] / "node_modules"


def packaged_vendor() -> Path:
    """roadtwin/dashboard/vendor: the npm files a wheel carries (copied there by setup.py)."""
    return Path(__file__).resolve().parent / "vendor"


def three_dir(site: SiteConfig) -> Path:
    """three.js: [dashboard] node_modules if set; else the source checkout's node_modules
    (npm ci); else the copy built into the wheel."""
    if site.dashboard.node_modules:
        return Path(site.dashboard.node_modules) / "three"
    repo = repo_node_modules() / "three"
    if (repo / "build" / "three.module.js").exists() or not packaged_vendor().is_dir():
        return repo
    return packaged_vendor() / "three"


class Dashboard:
    """The app's state: counters, sessions, hub, gateway, history."""

    def __init__(self, site: SiteConfig, counters: Counters, hub: Hub, gateway: Gateway,
                 history: HistoryReader, *, tls: bool,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:  # fmt: skip
        self.site = site
        self.cfg = site.dashboard
        self.counters = counters
        self.hub = hub
        self.gateway = gateway
        self.history = history
        self.tls = tls
        self.clock_ns = clock_ns
        self.sessions = Sessions(self.cfg.session_ttl_s)
        self.limiter = LoginLimiter(self.cfg.login_attempts, self.cfg.login_window_s)
        self.machine_ids = {m.id for m in site.machines}
        self.scene = scene(site, gateway.enabled)
        #: The alarm engine (roadtwin.dashboard.alarms.AlarmEngine; set by the service).
        self.alarms: Any = None
        #: The guidance (roadtwin.dashboard.guidance.Guidance; set by the service).
        self.guidance: Any = None
        importmap = json.dumps(_IMPORTMAP, separators=(",", ":"))
        digest = base64.b64encode(hashlib.sha256(importmap.encode()).digest()).decode()
        self.csp = ("default-src 'self'; script-src 'self' 'sha256-" + digest + "'; "
                    "style-src 'self'; img-src 'self' data:; connect-src 'self'; "
                    "frame-ancestors 'none'; base-uri 'none'; form-action 'self'")  # fmt: skip
        page = resources.files("roadtwin.dashboard").joinpath("static/index.html")
        self.index_html = page.read_text("utf-8").replace("__IMPORTMAP__", importmap)

    # ------------------------------------------------------------ helpers

    def session(self, conn: HTTPConnection) -> Session | None:
        return self.sessions.get(conn.cookies.get(COOKIE))

    def may_view(self, conn: HTTPConnection) -> bool:
        return self.cfg.viewing == "open" or self.session(conn) is not None

    def same_origin(self, conn: HTTPConnection) -> bool:
        origin = conn.headers.get("origin")
        if origin is None:
            return True  # not a browser's cross-site request (those carry an Origin)
        scheme = "https" if self.tls else "http"
        return origin == f"{scheme}://{conn.headers.get('host', '')}"

    def refuse(self, what: str, status: int, message: str) -> JSONResponse:
        self.counters.count(f"http.rejected.{what}")
        return JSONResponse({"error": message}, status_code=status)

    def post_guard(self, request: Request) -> JSONResponse | None:
        if request.headers.get(CSRF_HEADER) != "1" or not self.same_origin(request):
            return self.refuse("csrf", 403, "cross-site request refused")
        fetch_site = request.headers.get("sec-fetch-site")
        if fetch_site is not None and fetch_site not in ("same-origin", "none"):
            return self.refuse("csrf", 403, "cross-site request refused")
        return None

    async def json_body(self, request: Request) -> dict[str, Any] | None:
        """The JSON object of a POST (None: not one, or longer than MAX_BODY; a longer body
        is not read)."""
        try:
            declared = int(request.headers.get("content-length", "0"))
        except ValueError:
            return None
        if declared > MAX_BODY:
            return None
        body = b""
        async for chunk in request.stream():
            body += chunk
            if len(body) > MAX_BODY:
                return None
        try:
            data = json.loads(body)
        except (ValueError, UnicodeDecodeError):
            return None
        return data if isinstance(data, dict) else None

    # ------------------------------------------------------------ routes

    async def index(self, request: Request) -> Response:
        return HTMLResponse(self.index_html, headers={"Cache-Control": "no-store"})

    async def get_session(self, request: Request) -> Response:
        s = self.session(request)
        return JSONResponse({"user": s.user if s else None, "role": s.role if s else None,
                             "viewing": self.cfg.viewing, "site": self.site.name,
                             "commands_enabled": self.gateway.enabled})  # fmt: skip

    async def login(self, request: Request) -> Response:
        if (refused := self.post_guard(request)) is not None:
            return refused
        data = await self.json_body(request)
        user = data.get("user") if data else None
        password = data.get("password") if data else None
        if not isinstance(user, str) or not isinstance(password, str) or not user \
                or len(user) > 64 or len(password) > 1024:  # fmt: skip
            return self.refuse("bad_input", 400, "expected {user, password}")
        addr = request.client.host if request.client else "-"
        limit_keys = (f"addr:{addr}", f"user:{user}")
        if self.limiter.limited(*limit_keys):
            self.counters.count("login.limited")
            _log.warning("dashboard: login refused (source past its failures) user=%r addr=%s",
                         user, addr)  # fmt: skip
            return JSONResponse({"error": "too many failed logins; wait and retry"},
                                status_code=429)  # fmt: skip
        delay_s = self.limiter.delay_s(limit_keys[1])
        if delay_s > 0:  # the account is being guessed at: slow down, never lock out
            self.counters.count("login.delayed")
            _log.warning("dashboard: login for user=%r delayed %.2f s (failures on the account)"
                         " addr=%s", user, delay_s, addr)  # fmt: skip
            await asyncio.sleep(delay_s)
        try:
            role = await run_in_threadpool(check_password, self.cfg.users_file, user, password)
        except SecurityError as exc:
            _log.error("dashboard: users file: %s", exc)
            return JSONResponse({"error": "logins unavailable (users file)"}, status_code=503)
        if role is None:
            self.limiter.failed(*limit_keys)
            self.counters.count("login.failed")
            _log.warning("dashboard: failed login user=%r addr=%s", user, addr)
            return JSONResponse({"error": "wrong user or password"}, status_code=401)
        self.limiter.succeeded(*limit_keys)
        self.counters.count("login.ok")
        _log.info("dashboard: login user=%r role=%s addr=%s", user, role, addr)
        token = self.sessions.create(user, role)
        resp = JSONResponse({"user": user, "role": role})
        resp.set_cookie(COOKIE, token, max_age=int(self.cfg.session_ttl_s), httponly=True,
                        samesite="strict", secure=self.tls, path="/")  # fmt: skip
        return resp

    async def logout(self, request: Request) -> Response:
        if (refused := self.post_guard(request)) is not None:
            return refused
        self.sessions.drop(request.cookies.get(COOKIE))
        resp = JSONResponse({"user": None})
        resp.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict", secure=self.tls)
        return resp

    async def site_info(self, request: Request) -> Response:
        if not self.may_view(request):
            return self.refuse("auth", 401, "login required")
        return JSONResponse(self.scene)

    async def history_api(self, request: Request) -> Response:
        if not self.may_view(request):
            return self.refuse("auth", 401, "login required")
        q = request.query_params
        machine = q.get("machine", "")
        if machine not in self.machine_ids:
            return self.refuse("bad_input", 400, f"unknown machine {machine!r}")
        now = self.clock_ns()
        try:
            if "since_s" in q:
                since = float(q["since_s"])
                if not (math.isfinite(since) and 0 < since <= MAX_RANGE_S):
                    raise ValueError(since)
                from_ns, to_ns = now - int(since * NS_PER_S), now
            else:
                from_ns, to_ns = int(q["from_ns"]), int(q.get("to_ns", now))
            max_points = int(q.get("max_points", self.cfg.history_max_points))
        except (KeyError, ValueError, OverflowError):
            return self.refuse("bad_input", 400,
                               "expected since_s (0 < s <= 86400) or from_ns [to_ns] (integer ns)")  # fmt: skip
        if not (0 <= from_ns <= to_ns <= T_NS_MAX) or (to_ns - from_ns) > MAX_RANGE_S * NS_PER_S \
                or not 2 <= max_points <= self.cfg.history_max_points:  # fmt: skip
            return self.refuse("bad_input", 400, "range must be 0 <= from_ns <= to_ns, at most a "
                               f"day; 2 <= max_points <= {self.cfg.history_max_points}")  # fmt: skip
        self.counters.count("history.queries")
        try:
            hist = await run_in_threadpool(self.history.read, machine, from_ns, to_ns, max_points)
        except HistoryError as exc:
            self.counters.count("history.errors")
            _log.warning("dashboard: history: %s", exc)
            return JSONResponse({"error": "store unavailable"}, status_code=503)
        out = {"machine": machine, "from_ns": from_ns, "to_ns": to_ns, **hist.to_dict()}
        if self.guidance is not None:  # the guidance of each pose row, as the live frames carry
            out.update(self.guidance_of_history(machine, hist.pose))
        return JSONResponse(out)

    def guidance_of_history(self, machine: str, rows: list[list[Any]]) -> dict[str, Any]:
        import numpy as np

        ok = [r for r in rows if all(v is not None for v in r[1:7])]
        g = self.guidance.table(machine, np.array([r[1:4] for r in ok], dtype=float).reshape(-1, 3),
                                np.array([r[4] for r in ok], dtype=float),
                                np.array([r[5] for r in ok], dtype=float))  # fmt: skip
        return {"guidance_columns": ["t_ns", *self.guidance.TABLE_COLUMNS],
                "guidance": [[r[0], *map(float, row)] for r, row in zip(ok, g, strict=True)]}

    async def command(self, request: Request) -> Response:
        if (refused := self.post_guard(request)) is not None:
            return refused
        s = self.session(request)
        if s is None or s.role != ROLE_OPERATOR:
            return self.refuse("auth", 401 if s is None else 403, "operator login required")
        if not self.gateway.enabled:
            return JSONResponse({"error": "commands are not configured ([dashboard] "
                                 "gateway_key)"}, status_code=503)  # fmt: skip
        data = await self.json_body(request)
        if data is None:
            return self.refuse("bad_input", 400, "expected a JSON object")
        machine, target = data.get("machine"), data.get("target")
        value, reason = data.get("value"), data.get("reason", "")
        ok = (isinstance(machine, str) and machine in self.machine_ids
              and isinstance(target, str) and keys.is_valid_id(target)
              and (isinstance(value, bool) or (isinstance(value, int | float)
                                               and math.isfinite(value)))
              and isinstance(reason, str) and len(reason) <= MAX_REASON
              and re.fullmatch(r"[^\x00-\x1f]*", reason) is not None)  # fmt: skip
        if not ok:
            return self.refuse("bad_input", 400, "expected {machine, target, value: bool or "
                               f"number, reason: text <= {MAX_REASON}}}")  # fmt: skip
        reason_text = (reason or "dashboard").strip() + " (via dashboard)"
        cmd, result = await self.gateway.send(s.user, machine, target, value, reason_text,
                                              self.cfg.command_timeout_s)  # fmt: skip
        if result is None:
            return JSONResponse({"command_id": cmd.command_id, "result": None,
                                 "error": f"no CommandResult within {self.cfg.command_timeout_s:g} s"},
                                status_code=504)  # fmt: skip
        return JSONResponse({"command_id": cmd.command_id, "result": result.to_dict()})

    async def alarms_api(self, request: Request) -> Response:
        if not self.may_view(request):
            return self.refuse("auth", 401, "login required")
        if self.alarms is None:
            return JSONResponse({"summary": [], "shelved": [], "events": []})
        return JSONResponse(self.alarms.snapshot())

    async def alarm_action(self, request: Request) -> Response:
        from roadtwin.dashboard.alarms import AlarmError

        if (refused := self.post_guard(request)) is not None:
            return refused
        s = self.session(request)
        if s is None or s.role != ROLE_OPERATOR:
            return self.refuse("auth", 401 if s is None else 403, "operator login required")
        data = await self.json_body(request)
        if data is None or self.alarms is None:
            return self.refuse("bad_input", 400, "expected a JSON object")
        machine, alarm, action = data.get("machine"), data.get("alarm"), data.get("action")
        reason, shelve_s = data.get("reason", ""), data.get("shelve_s", 0)
        if not (isinstance(machine, str) and isinstance(alarm, str) and isinstance(action, str)
                and isinstance(reason, str) and len(reason) <= MAX_REASON
                and re.fullmatch(r"[^\x00-\x1f]*", reason) is not None
                and isinstance(shelve_s, int | float) and not isinstance(shelve_s, bool)
                and math.isfinite(shelve_s)):  # fmt: skip
            return self.refuse("bad_input", 400, "expected {machine, alarm, action, reason, "
                               "shelve_s}")  # fmt: skip
        try:
            out = self.alarms.act(machine, alarm, action, s.user, reason, float(shelve_s))
        except AlarmError as exc:
            return self.refuse("bad_input", 409, str(exc))
        self.counters.count("alarms.actions")
        return JSONResponse(out)

    async def ws(self, websocket: WebSocket) -> None:
        if not self.same_origin(websocket):
            self.counters.count("http.rejected.csrf")
            await websocket.close(code=1008)
            return
        if not self.may_view(websocket):
            self.counters.count("http.rejected.auth")
            await websocket.close(code=1008)
            return
        await websocket.accept()
        client = self.hub.attach(asyncio.get_running_loop())

        async def reader() -> None:  # notices the close; browsers send nothing else
            try:
                while True:
                    await websocket.receive_text()
            except WebSocketDisconnect:
                pass

        closed = asyncio.ensure_future(reader())
        try:
            while not closed.done() and not client.closed:
                waker = asyncio.ensure_future(client.event.wait())
                await asyncio.wait({waker, closed}, return_when=asyncio.FIRST_COMPLETED)
                waker.cancel()
                client.event.clear()
                frames = client.take()
                if frames and not closed.done():
                    await websocket.send_text("[" + ",".join(frames) + "]")
                    self.counters.count("ws.sent", len(frames))
            if client.closed and not closed.done():
                await websocket.close(code=1001)  # going away: the server stops
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        finally:
            closed.cancel()
            self.hub.detach(client)


class _SecurityHeaders:
    """ASGI middleware: CSP and friends on every HTTP response."""

    def __init__(self, app: Any, dash: Dashboard) -> None:
        self.app = app
        self.headers = [(b"content-security-policy", dash.csp.encode()),
                        (b"x-content-type-options", b"nosniff"),
                        (b"referrer-policy", b"no-referrer"),
                        (b"x-frame-options", b"DENY")]  # fmt: skip
        if dash.tls:
            self.headers.append((b"strict-transport-security", b"max-age=31536000"))

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Any) -> None:
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + self.headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


def build_app(dash: Dashboard) -> Any:
    three = three_dir(dash.site)
    if not (three / "build" / "three.module.js").exists():
        from roadtwin.services import ServiceError

        raise ServiceError(f"dashboard: three.js not found at {three}; run `npm ci` at the "
                           "repository root (or set [dashboard] node_modules)")  # fmt: skip
    static = Path(str(resources.files("roadtwin.dashboard").joinpath("static")))
    routes = [
        Route("/", dash.index),
        Route("/api/session", dash.get_session),
        Route("/api/login", dash.login, methods=["POST"]),
        Route("/api/logout", dash.logout, methods=["POST"]),
        Route("/api/site", dash.site_info),
        Route("/api/history", dash.history_api),
        Route("/api/command", dash.command, methods=["POST"]),
        Route("/api/alarms", dash.alarms_api),
        Route("/api/alarm", dash.alarm_action, methods=["POST"]),
        WebSocketRoute("/ws", dash.ws),
        Mount("/static", StaticFiles(directory=static)),
        Mount("/vendor/three", StaticFiles(directory=three)),
        Mount("/vendor/uplot", StaticFiles(directory=three.parent / "uplot" / "dist",
                                           check_dir=False)),
    ]
    return _SecurityHeaders(Starlette(routes=routes), dash)
