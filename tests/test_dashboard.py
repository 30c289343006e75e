"""The dashboard server (real router, twin-store on SQLite, uvicorn with TLS): live frames
pushed over the WebSocket, late joiners, a slow browser's queue, the history API with its time
range, login (scrypt users file, session cookie flags, rate limit), CSRF refusals, the command
gateway's signature, bad input refused and counted."""

from __future__ import annotations

import asyncio
import json
import os
import stat
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from dashboard_fixtures import (
    READER_PW,
    READER_USER,
    WAIT_S,
    DashRig,
    pose,
    rig_fixture,
    write_site,
)
from netutil import wait_until
from roadtwin import keys
from roadtwin.config import load_site
from roadtwin.dashboard import provision
from roadtwin.dashboard.hub import Client, Hub
from roadtwin.messages import MachineCommand
from roadtwin.plc import commands as pcmd
from roadtwin.services import Counters

NS = 1_000_000_000


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DashRig]:
    yield from rig_fixture(tmp_path_factory.mktemp("dash"), with_plc=False)


def ws_connect(rig: DashRig, origin: str | None = None, cookie: str | None = None):  # type: ignore[no-untyped-def]
    headers = {"Cookie": cookie} if cookie else None
    return connect(f"wss://127.0.0.1:{rig.port}/ws", ssl=rig.ssl_context(),
                   origin=origin or rig.origin, additional_headers=headers,
                   open_timeout=WAIT_S)  # fmt: skip


def frames_until(ws, pred, timeout_s: float = WAIT_S) -> list[dict]:  # type: ignore[no-untyped-def]
    got: list[dict] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            batch = json.loads(ws.recv(timeout=max(0.05, deadline - time.monotonic())))
        except TimeoutError:
            break
        got.extend(batch)
        if any(pred(f) for f in batch):
            return got
    raise AssertionError(f"no matching frame in {len(got)}: {got[-3:]}")


@pytest.mark.integration
def test_pose_is_pushed_and_a_late_joiner_gets_the_latest(rig: DashRig) -> None:
    name = rig.site.name
    with ws_connect(rig) as ws:
        rig.bus.put(pose(name, "RH1", 1.234))
        got = frames_until(ws, lambda f: f["kind"] == "pose" and f["msg"]["x_m"] == 1.234)
        f = next(f for f in got if f["kind"] == "pose" and f["msg"]["x_m"] == 1.234)
        assert f["key"] == keys.pose_key(name, "RH1") and f["msg"]["machine"] == "RH1"
        assert f["rx_ns"] > 0
    with ws_connect(rig) as late:  # nothing new published: the latest comes first
        frames_until(late, lambda f: f["kind"] == "pose" and f["msg"]["x_m"] == 1.234)
    assert rig.counters()["ws.sent"] >= 2


@pytest.mark.integration
def test_websocket_from_another_origin_is_refused(rig: DashRig) -> None:
    before = rig.counters()["http.rejected.csrf"]
    with pytest.raises(InvalidStatus):
        ws_connect(rig, origin="https://evil.example")
    assert rig.counters()["http.rejected.csrf"] == before + 1


def test_a_slow_browser_loses_its_oldest_frames_and_they_are_counted() -> None:
    loop = asyncio.new_event_loop()
    try:
        counters = Counters()
        client = Client(loop, 3, counters)
        for i in range(10):
            client.push(str(i))  # from "the bus thread": never blocks
        assert client.take() == ["7", "8", "9"]
        assert client.dropped == 7 and counters.get("ws.dropped") == 7
        hub = Hub(counters, time.time_ns, 3)
        a = hub.attach(loop)
        hub.offer(keys.pose_key("lab", "RH1"), pose("lab", "RH1", 1.0))
        assert json.loads(a.take()[0])["msg"]["x_m"] == 1.0
    finally:
        loop.close()


@pytest.mark.integration
def test_history_api_serves_a_time_range_from_the_store(rig: DashRig) -> None:
    name = rig.site.name
    t0 = time.time_ns() - 60 * NS
    for i in range(50):  # 0.1 s apart, a minute ago
        rig.bus.put(pose(name, "RH1", 0.1 * i, t_ns=t0 + i * NS // 10))
    last: dict = {}

    def stored() -> bool:
        status, _, body = rig.http("GET", "/api/history?machine=RH1&since_s=120")
        last.update(body or {})
        return status == 200 and len([p for p in body["pose"] if t0 <= p[0] < t0 + 5 * NS]) == 50

    assert wait_until(stored, WAIT_S), last
    rows = [p for p in last["pose"] if t0 <= p[0] < t0 + 5 * NS]
    assert [r[0] for r in rows] == sorted(r[0] for r in rows)  # oldest first
    assert last["pose_columns"][:2] == ["t_ns", "x_m"] and last["available"] is True
    # an explicit range: exactly the rows inside it
    lo, hi = t0 + 10 * NS // 10, t0 + 19 * NS // 10
    status, _, body = rig.http("GET", f"/api/history?machine=RH1&from_ns={lo}&to_ns={hi}")
    assert status == 200 and [p[0] for p in body["pose"]] == [
        t0 + i * NS // 10 for i in range(10, 20)
    ]
    assert body["pose"][0][1] == pytest.approx(1.0)
    # each row's guidance, as the live frames carry it (the lab's axis: y 1.5 m, along x)
    g = {c: i for i, c in enumerate(body["guidance_columns"])}
    first = body["guidance"][0]
    assert first[g["t_ns"]] == lo and first[g["transverse_m"]] == pytest.approx(0.0)
    assert first[g["chainage_m"]] == pytest.approx(1.0) and first[g["heading_err_deg"]] == 5.0
    # thinned to max_points, the newest kept
    status, _, body = rig.http(
        "GET", f"/api/history?machine=RH1&from_ns={t0}&to_ns={hi}&max_points=5"
    )
    assert status == 200 and len(body["pose"]) == 5 and body["pose"][-1][0] == hi


@pytest.mark.integration
def test_bad_history_input_is_refused_and_counted(rig: DashRig) -> None:
    before = rig.counters()["http.rejected.bad_input"]
    bad = ["/api/history?machine=RH9&since_s=10", "/api/history?machine=RH1",
           "/api/history?machine=RH1&since_s=nan", "/api/history?machine=RH1&since_s=-5",
           "/api/history?machine=RH1&since_s=1e9", "/api/history?machine=RH1&from_ns=abc",
           "/api/history?machine=RH1&from_ns=20&to_ns=10",
           "/api/history?machine=RH1&since_s=10&max_points=1"]  # fmt: skip
    for path in bad:
        status, _, body = rig.http("GET", path)
        assert status == 400 and "error" in body, (path, status, body)
    assert rig.counters()["http.rejected.bad_input"] == before + len(bad)
    # and the Health heartbeat carries it
    assert wait_until(lambda: any(h.counters.get("http.rejected.bad_input", 0) >= before + len(bad)
                                  for h in rig.dashboard_health()), WAIT_S)  # fmt: skip


@pytest.mark.integration
def test_login_sets_a_strict_http_only_secure_cookie(rig: DashRig) -> None:
    status, _, body = rig.http("POST", "/api/login", {"user": "operator", "password": "wrong"})
    assert status == 401 and "error" in body
    status, hdrs, body = rig.http("POST", "/api/login",
                                  {"user": "operator", "password": rig.password})  # fmt: skip
    assert status == 200 and body == {"user": "operator", "role": "operator"}
    cookie = hdrs["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "secure" in cookie
    assert rig.password not in json.dumps(body)
    session = hdrs["set-cookie"].split(";", 1)[0]
    _, _, me = rig.http("GET", "/api/session", cookie=session)
    assert me["user"] == "operator" and me["role"] == "operator"
    _, _, anon = rig.http("GET", "/api/session")
    assert anon["user"] is None
    # the users file holds a scrypt hash, 0600; the password file too
    users = Path(rig.site.dashboard.users_file)
    assert stat.S_IMODE(os.stat(users).st_mode) == 0o600
    assert rig.password not in users.read_text() and "scrypt$" in users.read_text()
    # logged out: the session is gone on the server
    assert rig.http("POST", "/api/logout", {}, cookie=session)[0] == 200
    _, _, after = rig.http("GET", "/api/session", cookie=session)
    assert after["user"] is None
    assert rig.counters()["login.ok"] >= 1 and rig.counters()["login.failed"] >= 1


@pytest.mark.integration
def test_posts_without_the_header_or_from_another_origin_are_refused(rig: DashRig) -> None:
    before = rig.counters()["http.rejected.csrf"]
    creds = {"user": "operator", "password": rig.password}
    assert rig.http("POST", "/api/login", creds, csrf=False)[0] == 403
    assert (
        rig.http("POST", "/api/login", creds, headers={"Origin": "https://evil.example"})[0] == 403
    )
    assert rig.http("POST", "/api/login", creds, headers={"Sec-Fetch-Site": "cross-site"})[0] == 403
    cookie = rig.login()
    cmd = {"machine": "RH1", "target": "stop_cutting", "value": True, "reason": "x"}
    assert rig.http("POST", "/api/command", cmd, cookie=cookie, csrf=False)[0] == 403
    assert rig.http("POST", "/api/command", cmd, cookie=cookie,
                    headers={"Origin": "https://evil.example"})[0] == 403  # fmt: skip
    assert rig.counters()["http.rejected.csrf"] == before + 5


@pytest.mark.integration
def test_commands_need_an_operator_and_are_signed_for_them_by_the_gateway(rig: DashRig) -> None:
    cmd = {"machine": "RH1", "target": "stop_cutting", "value": True, "reason": "test stop"}
    assert rig.http("POST", "/api/command", cmd)[0] == 401  # no session
    reader = rig.login(READER_USER, READER_PW)
    assert rig.http("POST", "/api/command", cmd, cookie=reader)[0] == 403  # a reader
    op = rig.login()
    before = rig.counters()["http.rejected.bad_input"]
    for bad in ({**cmd, "machine": "RH9"}, {**cmd, "value": "true"}, {**cmd, "value": None},
                {**cmd, "target": "a/b"}, {**cmd, "reason": "x" * 201}, {**cmd, "reason": "\n"}):  # fmt: skip
        assert rig.http("POST", "/api/command", bad, cookie=op)[0] == 400, bad
    assert rig.http("POST", "/api/command", b"[1", cookie=op)[0] == 400
    assert rig.http("POST", "/api/command", b"{" + b" " * 10_000 + b"}", cookie=op)[0] == 400
    assert rig.counters()["http.rejected.bad_input"] == before + 8
    # no plc-collector on this rig: the command goes out signed, nobody answers
    status, _, body = rig.http("POST", "/api/command", cmd, cookie=op)
    assert status == 504 and body["result"] is None
    sent = [c for c in rig.got.of(MachineCommand) if c.command_id == body["command_id"]]
    assert len(sent) == 1
    c = sent[0]
    gw = pcmd.load_private_key(Path(rig.site.dashboard.gateway_key)).public_key()
    assert c.operator == "operator" and c.key_id == pcmd.key_id_for("operator", gw)
    assert pcmd.verify(c, gw) and "via dashboard" in c.reason
    # the operators file plc-collector reads trusts exactly that key for that operator
    trusted = pcmd.load_operator_keys(rig.site.plc.commands.operators_file)
    assert trusted[c.key_id].operator == "operator"
    assert rig.counters()["commands.no_answer"] == 1


@pytest.mark.integration
def test_alarm_actions_need_an_operator_and_a_real_alarm(rig: DashRig) -> None:
    """POST /api/alarm: the CSRF header, an operator (not a reader), an alarm that can take
    the action; the summary is readable by any viewer. The acknowledgement is audited.
    (Before the rate-limit test: that one uses up this address's logins.)"""
    name = rig.site.name
    status, _, body = rig.http("GET", "/api/alarms")
    assert status == 200 and {"summary", "shelved", "events"} <= set(body)
    ack = {"machine": "RH1", "alarm": "pose_stale", "action": "ack", "reason": "seen"}
    op = rig.login()
    assert rig.http("POST", "/api/alarm", ack, cookie=op, csrf=False)[0] == 403
    assert rig.http("POST", "/api/alarm", ack, cookie=rig.login(READER_USER, READER_PW))[0] == 403
    assert rig.http("POST", "/api/alarm", ack)[0] == 401
    assert rig.http("POST", "/api/alarm", {**ack, "alarm": "nope"}, cookie=op)[0] == 409
    assert rig.http("POST", "/api/alarm", {**ack, "shelve_s": "x"}, cookie=op)[0] == 400
    # a pose 30 s old raises pose_stale: now it can be acknowledged, once
    rig.bus.put(pose(name, "RH1", 1.0, t_ns=time.time_ns() - 30 * NS))

    def raised() -> bool:
        _, _, b = rig.http("GET", "/api/alarms")
        return any(a["alarm"] == "pose_stale" and not a["acked"] for a in b["summary"])

    assert wait_until(raised, WAIT_S)
    status, _, body = rig.http("POST", "/api/alarm", ack, cookie=op)
    assert status == 200 and body["acked_by"] == "operator" and body["acked"] is True
    assert rig.http("POST", "/api/alarm", ack, cookie=op)[0] == 409
    _, _, snap = rig.http("GET", "/api/alarms")
    assert any(e["event"] == "ack" and e["operator"] == "operator" and e["reason"] == "seen"
               for e in snap["events"])  # fmt: skip
    assert rig.counters()["alarms.actions"] == 1


@pytest.mark.integration
def test_viewing_login_needs_a_session_for_site_history_and_websocket(tmp_path: Path) -> None:
    gen = rig_fixture(tmp_path, with_plc=False, dashboard={"viewing": "login"})
    rig = next(gen)
    try:
        assert rig.http("GET", "/api/site")[0] == 401
        assert rig.http("GET", "/api/history?machine=RH1&since_s=5")[0] == 401
        assert rig.http("GET", "/")[0] == 200  # the page itself: its login form
        with pytest.raises(InvalidStatus):
            ws_connect(rig)
        cookie = rig.login(READER_USER, READER_PW)
        status, _, scene = rig.http("GET", "/api/site", cookie=cookie)
        assert status == 200 and scene["machines"][0]["id"] == "RH1"
        assert "gateway" not in json.dumps(scene) and rig.password not in json.dumps(scene)
        with ws_connect(rig, cookie=cookie) as ws:
            rig.bus.put(pose(rig.site.name, "RH1", 3.0))
            frames_until(ws, lambda f: f["kind"] == "pose" and f["msg"]["x_m"] == 3.0)
    finally:
        gen.close()


@pytest.mark.integration
def test_failed_logins_are_rate_limited(rig: DashRig) -> None:
    # last in the module: it locks this client address out for login_window_s
    for _ in range(rig.site.dashboard.login_attempts):
        assert rig.http("POST", "/api/login", {"user": "operator", "password": "nope"})[0] == 401
    status, _, body = rig.http("POST", "/api/login",
                               {"user": "operator", "password": rig.password})  # fmt: skip
    assert status == 429 and "too many" in body["error"]
    assert rig.counters()["login.limited"] >= 1


def test_provisioning_is_0600_and_kept(tmp_path: Path) -> None:
    data: dict = {}
    pw = provision.provision_dashboard(data, tmp_path)
    d = data["dashboard"]
    for p in (pw, d["users_file"], d["gateway_key"], d["tls_private_key"],
              data["plc"]["commands"]["operators_file"]):  # fmt: skip
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600, p
    key1 = Path(d["gateway_key"]).read_bytes()
    cert1 = Path(d["tls_certificate"]).read_bytes()
    again: dict = {}
    provision.provision_dashboard(again, tmp_path)
    assert Path(again["dashboard"]["gateway_key"]).read_bytes() == key1
    assert Path(again["dashboard"]["tls_certificate"]).read_bytes() == cert1
    lines = Path(again["plc"]["commands"]["operators_file"]).read_text().splitlines()
    assert len(lines) == 1  # not appended twice
    assert data["plc"]["commands"]["operators"]["operator"]["roles"] == ["operator"]


def test_site_file_dashboard_errors(tmp_path: Path) -> None:
    from roadtwin.errors import ConfigError

    base = Path(__file__).parents[1] / "services/roadtwin/data/site_default.toml"
    for bad in ('viewing = "public"', "port = 0", 'tls_certificate = "a.pem"', "history_s = 0",
                "colour = 1"):  # fmt: skip
        p = tmp_path / "s.toml"
        p.write_text(base.read_text() + f"\n[dashboard]\n{bad}\n")
        with pytest.raises(ConfigError, match="dashboard"):
            load_site(p)


@pytest.mark.integration
def test_service_process_stops_on_sigint_with_a_browser_connected(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys

    from netutil import free_port
    from roadtwin.bus import Bus, BusConfig
    from roadtwin.messages import Health

    port = free_port()
    site_path, _ = write_site(tmp_path, with_plc=False, dashboard={"port": port})
    site = load_site(site_path)
    got: list[Health] = []
    with Bus(BusConfig(mode="router", listen=tuple(site.router.listen))) as router:  # type: ignore[union-attr]
        router.subscribe(keys.kind_wildcard(site.name, keys.KIND_HEALTH),
                         lambda _k, m: got.append(m), [Health])  # fmt: skip
        proc = subprocess.Popen([sys.executable, "-m", "roadtwin.cli", "service", "dashboard",
                                 "--config", str(site_path)], stderr=subprocess.PIPE, text=True)  # fmt: skip
        try:
            assert wait_until(lambda: any(h.service == "dashboard" for h in got), WAIT_S)
            ctx = ssl_context_for(site)
            assert wait_until(lambda: _listening(port), WAIT_S)
            with connect(f"wss://127.0.0.1:{port}/ws", ssl=ctx,
                         origin=f"https://127.0.0.1:{port}", open_timeout=WAIT_S):  # fmt: skip
                proc.send_signal(signal.SIGINT)
                rc = proc.wait(5.0)  # the brief's contract: a service exits within 5 s
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err = proc.stderr.read() if proc.stderr else ""
        assert rc == 0, err
        assert "Traceback" not in err
        assert wait_until(lambda: any(h.service == "dashboard" and h.status == "stopping"
                                      for h in got), WAIT_S)  # fmt: skip


def ssl_context_for(site):  # type: ignore[no-untyped-def]
    import ssl

    return ssl.create_default_context(cafile=site.dashboard.tls_certificate)


def _listening(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0

