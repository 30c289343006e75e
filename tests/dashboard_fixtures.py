"""What the dashboard tests share: a site secured as `roadtwin up` secures it (self-signed TLS,
gateway key trusted by plc-collector, an operator login), the services on threads (router,
twin-store, optionally plc-sim + plc-collector, the dashboard on a free port), HTTPS and
WebSocket clients that verify the dashboard's certificate."""

from __future__ import annotations

import http.client
import json
import ssl
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from helpers import Inbox, MainThread
from netutil import free_port, wait_until
from plc_fixtures import make_pki, plc_site_text
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import SiteConfig, load_site
from roadtwin.dashboard import provision
from roadtwin.dashboard.service import DashboardHandle
from roadtwin.dashboard.service import main as dashboard_main
from roadtwin.messages import CommandResult, Health, MachinePose
from roadtwin.plc import security as sec
from roadtwin.up import dump_toml

#: Hang guard of every wait (not a speed assertion).
WAIT_S = 30.0
READER_USER, READER_PW = "watcher", "just watching"


def write_site(
    tmp: Path, *, with_plc: bool, dashboard: dict[str, Any] | None = None, machines: int = 1,
    site: dict[str, Any] | None = None, plc_sim: dict[str, Any] | None = None,
) -> tuple[Path, Path]:
    """(site file, operator password file) of a secured local site on free ports; ``site`` and
    ``plc_sim`` update its [site] and [plc.sim] tables."""
    pki = make_pki(tmp / "pki")
    commands = f"""
[plc.commands]
audit_file = "{tmp / "audit.sqlite3"}"
max_age_s = 30.0
"""
    text = plc_site_text(tmp, pki, free_port(), free_port(), commands)
    data = tomllib.loads(text)
    data["var_dir"] = str(tmp / "var")
    data["site"].update(site or {})
    data["plc"]["sim"].update(plc_sim or {})
    for i in range(2, machines + 1):  # more machines like RH1 (their PLC: none)
        tags = {f"{t}{i}": p for t, p in data["machines"][0]["tags"].items()}
        data["machines"].append({"id": f"RH{i}", "tags": tags})
    if not with_plc:
        plc = data["plc"]
        for k in ("endpoint", "machine"):
            plc.pop(k, None)
    data.setdefault("store", {})["flush_interval_ms"] = 100.0
    data["dashboard"] = {"host": "127.0.0.1", "health_interval_s": 0.5, "stale_after_s": 2.0,
                         "command_timeout_s": 5.0, **(dashboard or {})}  # fmt: skip
    pw_file = provision.provision_dashboard(data, tmp / "var")
    assert pw_file is not None
    sec.add_user(data["dashboard"]["users_file"], READER_USER, READER_PW, sec.ROLE_READER)
    path = tmp / "site.toml"
    path.write_text(dump_toml(data))
    return path, pw_file


class DashRig:
    """Router, twin-store, [plc-sim, plc-collector,] dashboard on threads; a bus client."""

    def __init__(self, tmp: Path, *, with_plc: bool, dashboard: dict[str, Any] | None = None,
                 machines: int = 1, site: dict[str, Any] | None = None,
                 plc_sim: dict[str, Any] | None = None) -> None:  # fmt: skip
        self.tmp = tmp
        self.site_path, pw_file = write_site(tmp, with_plc=with_plc, dashboard=dashboard,
                                             machines=machines, site=site, plc_sim=plc_sim)  # fmt: skip
        self.password = pw_file.read_text().strip()
        self.site: SiteConfig = load_site(self.site_path)
        self.with_plc = with_plc
        self.threads: list[MainThread] = []
        self.got = Inbox()
        self.dash_thread: MainThread | None = None

    def start(self) -> DashRig:
        from roadtwin.bus.router import main as router_main
        from roadtwin.plc import collector, sim_server
        from roadtwin.twin_store.service import main as store_main

        self._thread(router_main)
        self.bus = Bus(self.site.bus).__enter__()
        for kind in (keys.KIND_HEALTH, keys.KIND_CMD_RESULT, keys.KIND_CMD):
            self.bus.subscribe(keys.kind_wildcard(self.site.name, kind), self.got)
        self._thread(store_main)
        if self.with_plc:
            self.sim = self._thread(sim_server.main).handle
            c = self._thread(collector.main)
            assert wait_until(c.handle.all_connected, WAIT_S)
        self.start_dashboard()
        return self

    def start_dashboard(self, port: int = 0) -> DashboardHandle:
        self.dash_thread = self._thread(dashboard_main, port=port)
        self.handle: DashboardHandle = self.dash_thread.handle
        self.port = self.handle.port
        return self.handle

    def stop_dashboard(self) -> None:
        assert self.dash_thread is not None
        assert self.dash_thread.close(WAIT_S) == 0
        self.threads.remove(self.dash_thread)
        self.dash_thread = None

    def _thread(self, main: Any, **kwargs: Any) -> MainThread:
        t = MainThread(main, self.site, **kwargs).start()
        self.threads.append(t)
        assert t.ready.wait(WAIT_S), f"{main.__module__} did not come up"
        return t

    def close(self) -> None:
        if hasattr(self, "bus"):
            self.bus.__exit__(None, None, None)
        for t in reversed(self.threads):
            t.close(WAIT_S)

    # ------------------------------------------------------------ clients

    @property
    def origin(self) -> str:
        return f"https://127.0.0.1:{self.port}"

    def ssl_context(self) -> ssl.SSLContext:
        """Verifies the dashboard's (self-signed) certificate, host name included."""
        return ssl.create_default_context(cafile=self.site.dashboard.tls_certificate)

    def http(self, method: str, path: str, body: Any = None, *, headers: dict[str, str] | None = None,
             cookie: str | None = None, csrf: bool = True,
             source: str | None = None) -> tuple[int, dict[str, str], Any]:  # fmt: skip
        """One request; ``source``: the client's address (another loopback, 127.0.0.2)."""
        conn = http.client.HTTPSConnection("127.0.0.1", self.port, context=self.ssl_context(),
                                           timeout=WAIT_S,
                                           source_address=(source, 0) if source else None)  # fmt: skip
        h = {"Content-Type": "application/json"}
        if csrf and method == "POST":
            h["X-Roadtwin"] = "1"
        if cookie:
            h["Cookie"] = cookie
        h.update(headers or {})
        data = (
            json.dumps(body).encode() if body is not None and not isinstance(body, bytes) else body
        )
        try:
            conn.request(method, path, body=data, headers=h)
            resp = conn.getresponse()
            raw = resp.read()
            hdrs = {k.lower(): v for k, v in resp.getheaders()}
            if "set-cookie" in hdrs:
                hdrs["set-cookie"] = "\n".join(v for k, v in resp.getheaders()
                                               if k.lower() == "set-cookie")  # fmt: skip
        finally:
            conn.close()
        try:
            parsed = json.loads(raw) if raw else None
        except ValueError:
            parsed = raw
        return resp.status, hdrs, parsed

    def login(self, user: str = provision.UP_OPERATOR, password: str | None = None) -> str:
        status, hdrs, body = self.http("POST", "/api/login",
                                       {"user": user, "password": password or self.password})  # fmt: skip
        assert status == 200, body
        return hdrs["set-cookie"].split(";", 1)[0]

    def counters(self) -> dict[str, int]:
        return self.handle.dash.counters.snapshot()

    def dashboard_health(self) -> list[Health]:
        return [h for h in self.got.of(Health) if h.service == "dashboard"]

    def results(self) -> list[CommandResult]:
        return self.got.of(CommandResult)


def pose(site: str, machine: str, x: float, *, t_ns: int | None = None, heading: float = 5.0,
         **over: Any) -> MachinePose:  # fmt: skip
    base = dict(site=site, machine=machine, t_ns=t_ns if t_ns is not None else time.time_ns(),
                x_m=x, y_m=1.5, z_m=0.6, heading_deg=heading, pitch_deg=1.0, roll_deg=-0.5,
                fit_rms_m=0.012, tags=["E", "F", "G"], quality="ok", flags=[])  # fmt: skip
    base.update(over)
    return MachinePose(**base)


def rig_fixture(tmp: Path, **kw: Any) -> Iterator[DashRig]:
    rig = DashRig(tmp, **kw)
    try:
        rig.start()
        yield rig
    finally:
        rig.close()
