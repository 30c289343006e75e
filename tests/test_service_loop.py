"""The shared ServiceLoop, and what it makes every service offer on the bus.

Unit: the loop with an injected clock and no bus (Health times from that clock, counters,
the final Health, a failing worker). On a real router: a client that joins late gets the
latest pose by `get` (wildcards too); liveliness shows a killed service gone; `roadtwin
status` lists every service of a running `roadtwin up`; the metrics endpoint serves the
Health counters.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from helpers import STOP_GUARD_S
from netutil import free_port, wait_until
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import MetricsConfig
from roadtwin.messages import Health, MachinePose, Message
from roadtwin.pose_fusion import service as pf
from roadtwin.services import EXIT_WORKER_FAILED, Clock, Counters, ServiceLoop, metrics_port
from roadtwin.up import SERVICES, write_local_site
from test_pose_fusion_service import MS, fix, site_with, world_tags

#: Bound of any wait (a hang guard, not a speed assertion).
WAIT_S = 30.0


class FakeClock:
    """Wall and monotonic time that move only when told."""

    def __init__(self) -> None:
        self.ns = 1_700_000_000 * 10**9
        self.mono_s = 100.0

    def clock(self) -> Clock:
        return Clock(time_ns=lambda: self.ns, monotonic=lambda: self.mono_s)


def test_loop_health_takes_the_injected_clock_and_ends_stopping() -> None:
    fake = FakeClock()
    got: list[Message] = []
    counts = Counters(("handled",))
    loop = ServiceLoop("pose-fusion", "lab", "main", counters=counts.snapshot,
                       health_interval_s=0.02, clock=fake.clock(), publish=got.append)  # fmt: skip
    inbox = loop.inbox(2, on_drop=lambda: counts.count("dropped"))
    seen: list[int] = []
    statuses: list[tuple[int, int]] = []

    def handle(batch: list[int]) -> None:
        seen.extend(batch)
        counts.count("handled", len(batch))

    def status(now: dict[str, int], last: dict[str, int]) -> str:
        statuses.append((now["handled"], last["handled"]))
        return "degraded" if now["handled"] > last["handled"] else "ok"

    with loop.connect():
        fake.mono_s += 7.5  # uptime of every Health below: 7.5 s by the injected clock
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(loop.run_batches(inbox, handle,
                                                                           status=status)))
        t.start()
        for k in range(3):  # more than the inbox holds: one dropped, counted
            inbox.put(k)
        assert wait_until(lambda: any(isinstance(m, Health) and m.status == "degraded"
                                      for m in list(got)), WAIT_S)  # fmt: skip
        loop.stop.set()
        t.join(WAIT_S)
    assert result == [0] and not t.is_alive()
    health = [m for m in got if isinstance(m, Health)]
    assert health[0].status == "starting" and health[-1].status == "stopping"
    assert {h.t_ns for h in health} == {fake.ns}
    assert all(h.uptime_s == 7.5 for h in health[1:])
    last = health[-1].counters
    assert last["handled"] + last["dropped"] == 3 and sorted(seen) == list(range(last["handled"]))
    assert last["worker_crashes"] == 0
    assert health[-1].key() == keys.health_key("lab", "pose-fusion", "main")
    assert any(now > before for now, before in statuses)  # the status saw the counters rise


def test_a_worker_that_keeps_failing_fails_the_loop() -> None:
    got: list[Message] = []
    loop = ServiceLoop("locator", "lab", "main", counters=dict, health_interval_s=0.05,
                       publish=got.append)  # fmt: skip

    def worker(stop: threading.Event) -> None:
        raise RuntimeError("bug")

    with loop.connect():
        assert loop.run(worker) == EXIT_WORKER_FAILED
    health = [m for m in got if isinstance(m, Health)]
    assert health[-1].status == "failed" and health[-1].counters["worker_crashes"] == 6


def _pose_fusion(site, **kw):
    stop = threading.Event()
    up = threading.Event()
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(pf.main(site, stop=stop,
                                                          ready=lambda c: up.set(), **kw)))
    t.start()
    assert up.wait(WAIT_S)
    return stop, t, rc


@pytest.mark.integration
def test_late_joiner_gets_the_latest_pose_by_get(router_endpoint: str) -> None:
    port = int(router_endpoint.rsplit(":", 1)[1])
    site = site_with(port, health_interval_s=0.2)
    stop, t, rc = _pose_fusion(site)
    try:
        w = world_tags(site)
        poses: list[MachinePose] = []
        with Bus(site.bus) as early:
            early.subscribe(keys.kind_wildcard(site.name, keys.KIND_POSE),
                            lambda k, m: poses.append(m), [MachinePose])  # type: ignore[arg-type,misc]
            pub = early.publisher(keys.fix_key(site.name, "E"), type(fix(site, "E", w["E"], 0)))
            assert wait_until(pub.has_subscribers, WAIT_S)
            for j, t_ms in enumerate((5_000, 5_100)):
                for k in "EFG":
                    early.put(fix(site, k, w[k], t_ms * MS, seq=j + 1))
            assert wait_until(lambda: len(poses) == 2, WAIT_S)
        with Bus(site.bus) as late:  # joins after the poses were published
            for selector in (keys.pose_key(site.name, "RH1"),
                             keys.kind_wildcard(site.name, keys.KIND_POSE),
                             keys.site_wildcard(site.name)):  # fmt: skip
                replies = late.get(selector)
                got = [r.msg for r in replies if isinstance(r.msg, MachinePose)]
                assert got == [poses[-1]], selector
            (r,) = [r for r in late.get(keys.pose_key(site.name, "RH1"))]
            assert r.key == poses[-1].key() and r.error == ""
            health = [r.msg for r in late.get(keys.kind_wildcard(site.name, keys.KIND_HEALTH))]
            assert [h.service for h in health if isinstance(h, Health)] == ["pose-fusion"]
    finally:
        stop.set()
        t.join(WAIT_S)
    assert rc == [0]


@pytest.mark.integration
def test_metrics_endpoint_serves_the_health_counters(router_endpoint: str) -> None:
    port = int(router_endpoint.rsplit(":", 1)[1])
    site = site_with(port, health_interval_s=0.2)
    http = free_port()
    metrics = MetricsConfig(enabled=True, port=http - metrics_port(MetricsConfig(port=0),
                                                                   "pose-fusion"))  # fmt: skip
    site = dataclasses.replace(site, metrics=metrics)
    assert metrics_port(metrics, "pose-fusion") == http
    stop, t, rc = _pose_fusion(site)
    try:
        with Bus(site.bus) as bus:
            w = world_tags(site)
            bus.put(fix(site, "nobody", w["E"], 5_000 * MS))

            def scrape() -> str:
                with urllib.request.urlopen(f"http://127.0.0.1:{http}/metrics", timeout=5) as r:
                    return r.read().decode()

            want = ('roadtwin_health_counter{counter="rejected_unknown_tag",instance="main",'
                    f'service="pose-fusion",site="{site.name}"}} 1.0')  # fmt: skip
            assert wait_until(lambda: want in scrape(), WAIT_S), scrape()
            text = scrape()
            assert 'counter="bus.received"' in text and "roadtwin_service_uptime_seconds" in text
    finally:
        stop.set()
        t.join(WAIT_S)
    assert rc == [0]


def _cli(*args: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "roadtwin.cli", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip


@pytest.mark.integration
def test_liveliness_shows_a_killed_service_gone(tmp_path: Path, router_endpoint: str) -> None:
    port = int(router_endpoint.rsplit(":", 1)[1])
    site = site_with(port)
    site_file = write_local_site(tmp_path / "site.toml", tmp_path / "var",
                                 overrides={"bus": {"connect": [router_endpoint]}})  # fmt: skip
    live = keys.live_key(site.name, "pose-fusion", "main")
    with Bus(site.bus) as watcher:
        assert live not in watcher.alive(keys.live_wildcard(site.name))
        proc = _cli("service", "pose-fusion", "--config", str(site_file), cwd=tmp_path)
        try:
            assert wait_until(lambda: live in watcher.alive(keys.live_wildcard(site.name)),
                              WAIT_S)  # fmt: skip
            proc.send_signal(signal.SIGKILL)  # no goodbye: the router sees the session drop
            proc.wait(WAIT_S)
            assert wait_until(lambda: live not in watcher.alive(keys.live_wildcard(site.name)),
                              WAIT_S)  # fmt: skip
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.mark.integration
def test_status_lists_every_service_of_a_running_up(tmp_path: Path) -> None:
    site_file = write_local_site(tmp_path / "site.toml", tmp_path / "var",
                                 overrides={"ingest": {"health_interval_s": 1.0},
                                            "store": {"health_interval_s": 1.0}})  # fmt: skip
    up = _cli("up", "--config", str(site_file), "--stop-budget", str(STOP_GUARD_S), cwd=tmp_path)
    wanted = {s for s in SERVICES if s != "router"}
    last: dict[str, object] = {}

    def listed() -> bool:
        st = subprocess.run([sys.executable, "-m", "roadtwin.cli", "status", "--config",
                             str(site_file), "--timeout", "2"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=WAIT_S)  # fmt: skip
        if st.returncode != 0:
            return False
        last.update(json.loads(st.stdout))  # stdout is a pipe: JSON
        alive = {s["service"] for s in last["services"] if s["alive"]}  # type: ignore[attr-defined]
        return wanted <= alive

    try:
        assert wait_until(listed, 150.0), last  # hang guard: a busy host starts `up` slowly
        services = {s["service"]: s for s in last["services"]}  # type: ignore[attr-defined]
        for name in wanted:
            assert services[name]["status"] in ("starting", "ok", "degraded"), services[name]
            assert "bus.published" in services[name]["counters"]
        assert last["rates_hz"]
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(STOP_GUARD_S + 10.0)
        finally:
            if up.poll() is None:
                up.kill()
                up.wait()
    assert up.returncode == 0


def test_status_exits_non_zero_without_a_router(tmp_path: Path) -> None:
    site_file = write_local_site(tmp_path / "site.toml", tmp_path / "var",
                                 overrides={"bus": {"connect": [f"tcp/127.0.0.1:{free_port()}"]}})  # fmt: skip
    started = time.monotonic()
    st = subprocess.run([sys.executable, "-m", "roadtwin.cli", "status", "--config",
                         str(site_file), "--timeout", "1"], cwd=tmp_path, capture_output=True,
                        text=True, timeout=WAIT_S)  # fmt: skip
    assert st.returncode != 0 and "status: error" in st.stderr, st.stderr
    assert time.monotonic() - started < WAIT_S  # bounded (a hang guard)
