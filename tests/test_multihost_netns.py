"""deploy/MULTI-HOST.md on one machine: the services split over Linux network namespaces
(issue 13), one "host" each for the router, uwb-ingest (with the simulated anchors on its
segment), the other services, and a read-only client, joined by a bridge; the bus secured as
the page says (mutual TLS with a certificate per identity, the generated access control).

The client, a viewer, sees every service alive with its Health and the data flowing; the
twin-store (another namespace) stores poses. Needs root (ip netns); skipped otherwise.
"""

from __future__ import annotations

import os
import secrets
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from helpers import up_site
from roadtwin.config import load_site
from roadtwin.up import _raw_site, dump_toml, secure_local_bus

pytestmark = pytest.mark.integration

#: Bound for the services to come up and data to flow (not a speed assertion).
LIVENESS_S = 60.0
STOP_S = 20.0
SUBNET = "10.99.{}.{}"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture()
def hosts() -> Iterator[dict[str, str]]:
    """{role: namespace} for router, ingest, rest, client, with addresses 10.99.N.1..4."""
    tag = secrets.token_hex(2)
    net = int(tag, 16) % 200 + 20
    switch = f"rtsw{tag}"
    roles = ("router", "ingest", "rest", "client")
    made: list[str] = []
    try:
        try:
            _ip("netns", "add", switch)
        except (OSError, subprocess.CalledProcessError) as exc:
            pytest.skip(f"no network namespaces here: {exc}")
        made.append(switch)
        _ip("-n", switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", switch, "link", "set", "br0", "up")
        out = {}
        for i, role in enumerate(roles, start=1):
            ns = f"rt{tag}{role}"
            _ip("netns", "add", ns)
            made.append(ns)
            a, b = f"v{tag}{i}a", f"v{tag}{i}b"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", switch)
            _ip("link", "set", b, "netns", ns)
            _ip("-n", switch, "link", "set", a, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", SUBNET.format(net, i) + "/24", "dev", b)
            _ip("-n", ns, "link", "set", b, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            out[role] = ns
            out[role + ".ip"] = SUBNET.format(net, i)
        yield out
    finally:
        for ns in reversed(made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _start(ns: str, argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv],
                                stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ))  # fmt: skip


def test_services_across_namespaces_on_the_secured_bus(hosts, tmp_path: Path) -> None:
    base_path = up_site(tmp_path, 0.5)
    data, _ = _raw_site(base_path)
    endpoint = f"tcp/{hosts['router.ip']}:7447"
    data["bus"]["connect"] = [endpoint]
    data["bus"]["router"] = {"listen": [endpoint]}
    data["ingest"]["udp_host"] = hosts["ingest.ip"]
    data["ingest"]["clock_epoch_unix_ns"] = time.time_ns()
    assert secure_local_bus(data, load_site(base_path))  # roadtwin certs bus + the policy
    site_path = tmp_path / "multihost.toml"
    site_path.write_text(dump_toml(data), encoding="utf-8")
    site = load_site(site_path)
    assert site.acl.enabled and site.bus.connect == (f"tls/{hosts['router.ip']}:7447",)
    layout = [("router", "router"), ("rest", "twin-store"), ("rest", "archiver"),
              ("rest", "pose-fusion"), ("rest", "locator"), ("ingest", "uwb-ingest")]  # fmt: skip
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for role, service in layout:
            procs.append(_start(hosts[role], ["-m", "roadtwin.cli", "service", service,
                                              "--config", str(site_path)],
                                tmp_path / f"{service}.log"))  # fmt: skip
        procs.append(_start(hosts["ingest"], ["-m", "roadtwin.sim.live", "--config",
                                              str(site_path)], tmp_path / "sim.log"))  # fmt: skip
        wanted = {s for _r, s in layout if s != "router"}
        limit = time.monotonic() + LIVENESS_S
        last = ""
        while True:
            st = subprocess.run(
                ["ip", "netns", "exec", hosts["client"], sys.executable, "-m", "roadtwin.cli",
                 "status", "--config", str(site_path), "--json", "--timeout", "2",
                 "--identity", "viewer.main"],
                capture_output=True, text=True, timeout=LIVENESS_S)  # fmt: skip
            last = st.stdout + st.stderr
            if st.returncode == 0:
                import json

                got = json.loads(st.stdout)
                alive = {s["service"] for s in got["services"] if s["alive"] and s["status"]}
                if wanted <= alive and "pose" in got["rates_hz"]:
                    break
            for p in procs:
                assert p.poll() is None, f"a service exited: {p.args}; logs in {tmp_path}"
            assert time.monotonic() < limit, last
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(STOP_S)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert [p.returncode for p in procs[:-1]] == [0] * (len(procs) - 1), tmp_path
    db = sqlite3.connect(site.store.sqlite_path)
    try:
        (n_pose,) = db.execute("SELECT COUNT(*) FROM machine_pose").fetchone()
    finally:
        db.close()
    assert n_pose > 0
