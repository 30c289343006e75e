"""The systemd units (deploy/systemd): restart on failure, and a system call filter that keeps
the hardening yet lets numpy run (issue 10: @resources forbade OpenBLAS's mbind, SIGSYS).

The effective filter is computed the way systemd.exec(5) defines it: the first
SystemCallFilter= line sets the kind (allow list here), later lines add ("name") or remove
("~name") calls; groups are expanded by the real ``systemd-analyze syscall-filter``.
"""

from __future__ import annotations

import subprocess
from functools import cache
from pathlib import Path

import pytest

UNITS = sorted((Path(__file__).resolve().parents[1] / "deploy" / "systemd").glob("*.service"))


@cache
def _group(name: str) -> frozenset[str]:
    """Calls of a systemd group (@name, nested groups expanded) or the call itself."""
    if not name.startswith("@"):
        return frozenset({name})
    text = subprocess.run(
        ["systemd-analyze", "syscall-filter", "--no-pager", name],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    out: set[str] = set()
    for line in text.splitlines()[1:]:
        item = line.strip()
        if not item or item.startswith("#"):
            continue
        out |= _group(item.split()[0])
    return frozenset(out)


def _settings(unit: Path, key: str) -> list[str]:
    return [
        line.split("=", 1)[1].strip()
        for line in unit.read_text().splitlines()
        if line.startswith(f"{key}=")
    ]


def _allowed(unit: Path) -> set[str]:
    lines = _settings(unit, "SystemCallFilter")
    assert lines and not lines[0].startswith("~"), "expected an allow list first"
    allowed: set[str] = set()
    for value in lines:
        deny = value.startswith("~")
        for name in value.lstrip("~").split():
            calls = _group(name)
            allowed = allowed - calls if deny else allowed | calls
    return allowed


def test_units_found() -> None:
    assert {u.stem for u in UNITS} >= {
        "roadtwin-router",
        "roadtwin-twin-store",
        "roadtwin-archiver",
        "roadtwin-locator",
        "roadtwin-pose-fusion",
        "roadtwin-uwb-ingest",
        "roadtwin-plc-collector",
    }


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.stem)
def test_unit_runs_one_identity_of_the_example_site(unit: Path) -> None:
    """Each unit runs one service whose bus identity the example site's policy names, and only
    that unit gets the group that reads the identity's key (issue 13)."""
    from roadtwin.bus import acl
    from roadtwin.config import load_site

    site = load_site(unit.parents[1] / "site.example.toml")
    service = unit.stem.removeprefix("roadtwin-")
    (exec_start,) = _settings(unit, "ExecStart")
    assert f" service {service} --config /etc/roadtwin/site.toml" in exec_start
    if service != "router":
        assert f"{service}.main" in acl.identities(site)
    assert _settings(unit, "SupplementaryGroups") == [f"roadtwin-{service}"]
    assert "{identity}" in site.bus.tls.connect_certificate


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.stem)
def test_unit_restarts_on_failure(unit: Path) -> None:
    assert _settings(unit, "Restart") == ["on-failure"]
    (sec,) = _settings(unit, "RestartSec")
    assert float(sec) > 0
    assert _settings(unit, "KillSignal") == ["SIGINT"]  # the clean stop of every service


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.stem)
def test_filter_allows_numpy_and_keeps_the_hardening(unit: Path) -> None:
    allowed = _allowed(unit)
    assert "mbind" in allowed  # OpenBLAS (numpy) buffers
    for call in ("read", "sendto", "epoll_wait", "futex", "mmap", "clone3"):
        assert call in allowed
    # Still denied: the rest of @resources and @privileged.
    for call in ("setpriority", "sched_setaffinity", "setrlimit", "set_mempolicy"):
        assert call not in allowed
    for call in ("chroot", "setuid", "mount", "reboot"):
        assert call not in allowed
    assert _settings(unit, "SystemCallErrorNumber") == ["EPERM"]


#: Bound for a service under the filter to publish its first Health or to stop (not a speed
#: assertion).
SERVICE_WAIT_S = 30.0


def test_without_mbind_numpy_dies_of_the_filter() -> None:
    """The emulation reproduces issue 13's finding: @resources without mbind kills numpy."""
    seccomp_filter = pytest.importorskip("seccomp_filter")
    if not seccomp_filter.available():
        pytest.skip("no libseccomp")
    import sys

    unit = next(u for u in UNITS if u.stem == "roadtwin-locator")
    code = "import numpy; a = numpy.ones((400, 400)); print((a @ a).sum())"
    for allowed, rc in ((_allowed(unit), 0), (_allowed(unit) - {"mbind"}, -31)):
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             preexec_fn=seccomp_filter.allow_only(
                                 allowed, seccomp_filter.SCMP_ACT_KILL_PROCESS))  # fmt: skip
        assert run.returncode == rc, run.stderr


@pytest.mark.integration
@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.stem)
def test_real_service_runs_under_its_units_filter(unit: Path, tmp_path: Path) -> None:
    """The service of the unit, as the unit starts it, under the unit's effective system call
    filter (a call outside it fails with the unit's SystemCallErrorNumber=), on the secured bus
    of `roadtwin up` (TLS, access control): it publishes its Health and stops cleanly on SIGINT.

    (With "kill" instead of EPERM, twin-store and plc-collector die here of fchown: SQLite
    gives its journal to the database's owner when it runs as root, as this test does; under
    the unit's User=roadtwin it does not call it.)"""
    seccomp_filter = pytest.importorskip("seccomp_filter")
    if not seccomp_filter.available():
        pytest.skip("no libseccomp")
    import errno as errnos
    import signal
    import sys
    import threading
    import time

    from helpers import up_site
    from roadtwin import keys
    from roadtwin.bus import Bus
    from roadtwin.bus.router import main as router_main
    from roadtwin.messages import Health
    from roadtwin.up import resolve_site

    (errno_name,) = _settings(unit, "SystemCallErrorNumber")
    errno = getattr(errnos, errno_name)
    site, site_path = resolve_site(up_site(tmp_path, 0.5), secure_bus=True)
    service = unit.stem.removeprefix("roadtwin-")
    stop = threading.Event()
    router = None
    if service != "router":
        ready = threading.Event()
        router = threading.Thread(target=router_main, args=(site,), daemon=True,
                                  kwargs={"stop": stop, "ready": lambda _b: ready.set()})  # fmt: skip
        router.start()
        assert ready.wait(SERVICE_WAIT_S)
    proc = subprocess.Popen(
        [sys.executable, "-m", "roadtwin.cli", "service", service, "--config", str(site_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        preexec_fn=seccomp_filter.allow_only(_allowed(unit), seccomp_filter.scmp_act_errno(errno)),
    )  # fmt: skip
    try:
        seen = threading.Event()
        instance = {"plc-collector": site.plc.instance}.get(service, "main")
        health = keys.health_key(site.name, service, instance)
        with Bus(site.bus.for_identity("viewer.main"), connect_give_up_s=SERVICE_WAIT_S) as bus:
            bus.subscribe(health, lambda _k, m: seen.set(), [Health])
            limit = time.monotonic() + SERVICE_WAIT_S
            while not seen.wait(0.1):
                assert proc.poll() is None, f"{service} died: {proc.returncode}"
                assert time.monotonic() < limit, f"no Health of {service}"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=SERVICE_WAIT_S)
        assert proc.returncode == 0, err[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stop.set()
        if router is not None:
            router.join(SERVICE_WAIT_S)
