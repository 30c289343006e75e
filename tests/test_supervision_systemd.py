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
    from roadtwin import acl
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
