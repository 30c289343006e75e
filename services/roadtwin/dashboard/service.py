"""`roadtwin service dashboard`: the web twin view on the shared ServiceLoop.

Subscribes to the site's poses, fixes, PLC samples, command results and Health
(``roadtwin/<site>/machine/*/pose`` ...) into the :class:`~roadtwin.dashboard.hub.Hub`, which
pushes them to the browsers; asks the bus once at start for the latest of each (so a page
opened on a quiet site shows the current state); serves the app (uvicorn, TLS with the
configured certificate) on a worker thread under the loop's WorkerGuard.

Health counters: ``messages.received``, ``ws.clients`` (now), ``ws.connects``, ``ws.sent``,
``ws.dropped`` (frames a slow browser lost), ``login.ok|failed|limited``,
``http.rejected.csrf|bad_input|auth``, ``history.queries|errors``,
``commands.sent|executed|rejected|failed|no_answer``, ``alarms.events|stored|store_errors``,
``alarms.actions``, plus the loop's and the bus's.

Alarms (:mod:`roadtwin.dashboard.alarms`) are evaluated here from every PlcSample, pose and
plc-collector Health, and every ``ALARM_TICK_S``; their summary is pushed to the browsers as
an ``alarms`` frame and their events stored in the store's ``alarm_event`` table. Each pose's
frame carries its guidance (:mod:`roadtwin.dashboard.guidance`) as ``extra``.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from roadtwin import keys
from roadtwin.commands.signing import load_private_key
from roadtwin.config import SiteConfig
from roadtwin.dashboard.alarms import AlarmEngine, AlarmStore
from roadtwin.dashboard.app import Dashboard, build_app
from roadtwin.dashboard.gateway import Gateway
from roadtwin.dashboard.history import reader_for
from roadtwin.dashboard.hub import PUSHED_KINDS, Hub
from roadtwin.messages import Health, MachinePose, Message, PlcSample
from roadtwin.services import STOP_POLL_S, Clock, Counters, ServiceError, ServiceLoop

_log = logging.getLogger(__name__)

SERVICE = "dashboard"
#: Longest wait for the HTTP server to listen before the service calls itself ready (s).
START_WAIT_S = 15.0
#: Bound of the start-up query for the latest values (s).
PRIME_TIMEOUT_S = 1.0
COUNTERS = ("messages.received", "ws.connects", "ws.sent", "ws.dropped", "login.ok",
            "login.failed", "login.limited", "login.delayed", "http.rejected.csrf",
            "http.rejected.bad_input",
            "http.rejected.auth", "history.queries", "history.errors", "commands.sent",
            "commands.executed", "commands.rejected", "commands.failed",
            "commands.no_answer")  # fmt: skip
#: The alarms' counters (roadtwin.dashboard.alarms).
COUNTERS += ("alarms.events", "alarms.stored", "alarms.store_errors", "alarms.actions")
#: How often the time-driven alarms (data stale, shelves ending) are evaluated (s).
ALARM_TICK_S = 0.5


@dataclass
class DashboardHandle:
    """What ``ready`` gets: the bound port, the URL, the app state."""

    url: str
    port: int
    dash: Dashboard


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ServiceError(f"dashboard: cannot listen on {host}:{port}: "
                           f"{exc.strerror or exc}") from None  # fmt: skip
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def main(site: SiteConfig, *, stop: threading.Event | None = None,
         ready: Callable[[DashboardHandle], None] | None = None,
         clock: Clock | None = None, port: int | None = None) -> int:  # fmt: skip
    """Run the dashboard until SIGINT/SIGTERM (or ``stop``); ``port`` overrides [dashboard]
    port (0: any free one, tests)."""
    import uvicorn

    cfg = site.dashboard
    counters = Counters(COUNTERS)
    clk = clock if clock is not None else Clock()
    tls = bool(cfg.tls_certificate)
    key = load_private_key(cfg.gateway_key) if cfg.gateway_key else None  # type: ignore[arg-type]
    hub = Hub(counters, clk.time_ns, cfg.client_queue)
    loop = ServiceLoop(SERVICE, site.name, cfg.instance, clock=clk, stop=stop,
                       counters=lambda: {**counters.snapshot(), "ws.clients": hub.clients()},
                       health_interval_s=cfg.health_interval_s, metrics=site.metrics)  # fmt: skip

    def publish_command(msg: Message) -> None:
        # a one-off put, as `roadtwin command send` does: urgent (ahead of the data traffic),
        # waiting rather than dropped under congestion (it runs in an executor thread)
        if loop.bus is None:
            loop.publish(msg)
        else:
            loop.bus.put(msg, urgent=True, block=True)

    gateway = Gateway(site.name, key, publish_command, counters, clk.time_ns)
    hub.observers.append(gateway.observe)
    dash = Dashboard(site, counters, hub, gateway, reader_for(site), tls=tls,
                     clock_ns=clk.time_ns)  # fmt: skip
    alarm_store = wire_alarms(site, dash, hub, counters, clk.time_ns)
    app = build_app(dash)
    sock = _bind(cfg.host, cfg.port if port is None else port)
    bound = sock.getsockname()[1]
    scheme = "https" if tls else "http"
    url = f"{scheme}://{cfg.host}:{bound}/"
    if not tls:
        _log.warning("dashboard: no [dashboard] tls_certificate: serving plain HTTP")
    uv = uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False,
                        ssl_certfile=cfg.tls_certificate or None,
                        ssl_keyfile=cfg.tls_private_key or None,
                        ws_ping_interval=20.0, timeout_graceful_shutdown=0.5, ws_ping_timeout=20.0)  # fmt: skip
    server = uvicorn.Server(uv)

    def work(stop_event: threading.Event) -> None:
        async def serve() -> None:
            async def watch() -> None:
                while not stop_event.is_set():
                    await asyncio.sleep(STOP_POLL_S)
                hub.shutdown()  # the browsers' WebSockets closed by us: a quick, clean stop
                await asyncio.sleep(STOP_POLL_S)
                server.should_exit = True

            async def alarm_tick() -> None:
                while True:
                    await asyncio.sleep(ALARM_TICK_S)
                    dash.alarms.tick()

            watcher = asyncio.ensure_future(watch())
            ticker = asyncio.ensure_future(alarm_tick())
            try:
                await server.serve(sockets=[sock])
            finally:
                watcher.cancel()
                ticker.cancel()

        server.should_exit = False
        try:
            asyncio.run(serve())
        except SystemExit as exc:  # uvicorn exits on a startup failure (a bad certificate)
            raise ServiceError(f"dashboard: the HTTP server could not start ({exc})") from None
        if not stop_event.is_set():
            raise ServiceError("dashboard: the HTTP server stopped")

    def on_ready() -> None:
        deadline = time.monotonic() + START_WAIT_S
        while not server.started and time.monotonic() < deadline and not loop.stop.is_set():
            time.sleep(0.02)
        _log.info("dashboard: serving %s (viewing %s, commands %s)", url, cfg.viewing,
                  "on" if gateway.enabled else "off")  # fmt: skip
        if ready is not None:
            ready(DashboardHandle(url, bound, dash))

    try:
        with loop.connect(site.bus):
            for kind in PUSHED_KINDS:
                loop.subscribe(keys.kind_wildcard(site.name, kind), hub.offer)
            _prime(loop, site, hub)
            return loop.run(work, ready=on_ready, status=lambda now, last: "ok")
    finally:
        sock.close()
        alarm_store.close()


def wire_alarms(site: SiteConfig, dash: Dashboard, hub: Hub, counters: Counters,
                clock_ns: Callable[[], int]) -> AlarmStore:  # fmt: skip
    """The alarm engine fed by the hub, its events stored, its summary pushed; each pose's
    frame annotated with its guidance."""
    from roadtwin.dashboard import guidance as gd
    from roadtwin.dashboard.scene import roadway

    hist = dash.history
    store = AlarmStore(counters.count, sqlite_path=hist.sqlite_path, mysql_url=hist.mysql_url)
    d = site.dashboard

    def on_event(ev: dict[str, object]) -> None:
        counters.count("alarms.events")
        store.put(ev)

    engine = AlarmEngine(
        site.name, tuple(m.id for m in site.machines), site.plc.commands.methane_limit_pct,
        d.stale_after_s, d.plc_stale_after_s, d.alarm_shelve_max_s, d.alarm_log_events,
        plc_machines=tuple(m.machine for m in site.plc.machines), on_event=on_event,
        on_change=lambda snap: hub.broadcast("alarms", snap), clock_ns=clock_ns,
    )  # fmt: skip
    dash.alarms = engine
    bodies = {m["id"]: m["body"]["height_m"] for m in dash.scene["machines"]}
    guide = gd.for_site(site, roadway(site), bodies)
    dash.guidance = guide

    def annotate_pose(msg: Message) -> dict[str, object] | None:
        assert isinstance(msg, MachinePose)
        g = guide.of(msg.machine, msg.x_m, msg.y_m, msg.z_m, msg.heading_deg, msg.pitch_deg)
        engine.on_pose(msg.machine, msg.t_ns, g)
        return {"guidance": g}

    def observe(key: str, msg: Message) -> None:
        if isinstance(msg, PlcSample):
            engine.on_plc(msg.machine, msg.t_ns, dict(msg.values), list(msg.flags))
        elif isinstance(msg, Health) and msg.service == "plc-collector":
            for name, value in msg.counters.items():
                if name.endswith(".link_up"):
                    engine.on_link(name[: -len(".link_up")], bool(value))

    hub.annotators[keys.KIND_POSE] = annotate_pose
    hub.observers.append(observe)
    return store


def _prime(loop: ServiceLoop, site: SiteConfig, hub: Hub) -> None:
    """The latest pose and PLC sample of each machine, from the services' queryables."""
    if loop.bus is None:
        return
    for kind in (keys.KIND_POSE, keys.KIND_PLC):
        for reply in loop.bus.get(keys.kind_wildcard(site.name, kind), PRIME_TIMEOUT_S):
            if reply.msg is not None:
                hub.offer(reply.key, reply.msg)


__all__ = ["SERVICE", "DashboardHandle", "main"]
