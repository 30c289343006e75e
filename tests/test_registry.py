"""One list of services (roadtwin.registry): the entry points, the metrics ports, `up`'s start
order, the generated access control and the systemd units all agree with it."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

from roadtwin import keys, registry

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "deploy" / "systemd"


def test_names_are_unique_and_entry_points_exist() -> None:
    names = [s.name for s in registry.REGISTRY]
    assert len(names) == len(set(names))
    for spec in registry.REGISTRY:
        module, _, func = spec.entry.partition(":")
        pytest.importorskip("zenoh")
        pytest.importorskip("asyncua")
        assert callable(getattr(importlib.import_module(module), func)), spec.entry


def test_services_py_is_the_registry() -> None:
    from roadtwin import services

    assert services.SERVICES == registry.entry_points()
    assert services.METRICS_PORT_OFFSET == registry.metrics_offsets()
    offsets = sorted(services.METRICS_PORT_OFFSET.values())
    assert offsets == list(range(len(offsets)))  # distinct ports, no hole
    for name in services.SERVICES:
        assert services.resolve(name) is not None


def test_up_starts_the_registry_in_its_order() -> None:
    up = pytest.importorskip("roadtwin.up")
    assert up.SERVICES == registry.start_order()
    assert up.SERVICES[0] == "router"
    started = set(up.SERVICES) | {up.SIM_PLC}
    assert started == {s.name for s in registry.REGISTRY}
    # consumers start before producers: every reader of a kind before its publisher
    pos = {n: i for i, n in enumerate(up.SERVICES)}
    for spec in registry.bus_services():
        for kind in spec.reads:
            for prod in registry.bus_services():
                if kind in prod.publishes:
                    assert pos[spec.name] < pos[prod.name], (spec.name, prod.name)
    assert set(up.HEALTH_NAME) == set(up.SERVICES) - {"router"}


def test_the_access_control_grants_the_registry() -> None:
    from roadtwin.bus import acl
    from roadtwin.config import load_site

    site = load_site(ROOT / "deploy" / "site.example.toml")
    grants = {g.service: g for g in acl.grants(site)}
    bus = registry.bus_services()
    assert [g.service for g in acl.grants(site)][: len(bus)] == [s.name for s in bus]
    for spec in bus:
        g = grants[spec.name]
        want = {keys.kind_wildcard(site.name, k) for k in spec.publishes}
        assert set(g.queryables) == want | {keys.health_key(site.name, spec.name, g.instance)}
        assert g.reads_liveliness == spec.reads_site
    assert {s.name for s in registry.REGISTRY if not s.bus} == {"router", "plc-sim"}


def test_the_committed_units_are_the_generated_ones(tmp_path: Path) -> None:
    """deploy/systemd is `roadtwin units --out deploy/systemd`, byte for byte: a registry change
    (a service, its name, its order) that is not regenerated fails here."""
    from roadtwin import cli, systemd_units

    generated = systemd_units.generate()
    assert {p.name for p in UNITS.glob("*.service")} == set(generated)
    for name, text in generated.items():
        assert (UNITS / name).read_bytes() == text.encode("utf-8"), \
            f"{name} drifts from the registry: roadtwin units --out deploy/systemd"  # fmt: skip
    assert systemd_units.drift(UNITS) == []
    assert set(systemd_units.TEXTS) == set(registry.units().values())
    # the command line writes the same files, and --check finds a drifted, a missing and an
    # unregistered one
    assert cli.main(["units", "--out", str(tmp_path)]) == 0
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == \
        {n: t.encode("utf-8") for n, t in generated.items()}  # fmt: skip
    assert cli.main(["units", "--out", str(tmp_path), "--check"]) == 0
    (tmp_path / "roadtwin-locator.service").write_text("[Unit]\n")
    (tmp_path / "roadtwin-archiver.service").unlink()
    (tmp_path / "roadtwin-gone.service").write_text("[Unit]\n")
    assert cli.main(["units", "--out", str(tmp_path), "--check"]) == 1
    assert sorted(systemd_units.drift(tmp_path)) == [f"roadtwin-{n}.service" for n in
                                                     ("archiver", "gone", "locator")]  # fmt: skip


def test_unit_ordering_follows_the_start_order() -> None:
    """Every unit but the router's starts after the router's (the first of `up`'s order)."""
    from roadtwin import systemd_units

    first = registry.start_order()[0]
    for spec in registry.REGISTRY:
        if spec.unit is None:
            continue
        text = systemd_units.render(spec)
        (after,) = re.findall(r"^After=(.*)$", text, re.M)
        assert after.split()[0] == "network-online.target"
        assert (registry.BY_NAME[first].unit in after.split()) == (spec.name != first), spec.name
    with pytest.raises(ValueError):
        systemd_units.render(registry.BY_NAME["plc-sim"])


def test_one_systemd_unit_per_registered_unit() -> None:
    files = {p.name for p in UNITS.glob("*.service")}
    assert files == set(registry.units())
    for unit, name in registry.units().items():
        text = (UNITS / unit).read_text()
        (exec_start,) = re.findall(r"^ExecStart=(.*)$", text, re.M)
        assert re.search(rf"roadtwin service {re.escape(name)}( |$)", exec_start), unit
        assert f"SupplementaryGroups=roadtwin-{name}" in text, unit
        after = re.findall(r"^After=(.*)$", text, re.M)
        if name != "router":
            assert "roadtwin-router.service" in " ".join(after), unit
