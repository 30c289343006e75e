"""One home per setting (issue 11): config.py's dataclasses feed the CLI, the locator service and
the site-file documentation, and reading the site file needs no zenoh."""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from roadtwin import config, site_doc
from roadtwin.cli import build_parser
from roadtwin.config import parse_site
from roadtwin.locator.settings import settings_from_site

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "site.example.toml"
DEFAULT_TOML = REPO / "services" / "roadtwin" / "data" / "site_default.toml"


def _locate_defaults() -> dict[str, object]:
    args = build_parser().parse_args(["locate", "--anchors", "a", "--input", "i", "--output", "o"])
    return vars(args)


def test_a_changed_default_reaches_the_cli_the_service_and_the_example(monkeypatch) -> None:
    assert site_doc.check_example(EXAMPLE.read_text()) == []

    @dataclasses.dataclass(frozen=True)
    class Changed(config.LocatorConfig):  # as an edit of the default in config.py would
        mckf_sigma: float = 3.25

    monkeypatch.setattr(config, "LocatorConfig", Changed)
    assert _locate_defaults()["mckf_sigma"] == 3.25
    site = parse_site(tomllib.loads(DEFAULT_TOML.read_text()), "site.toml")
    assert settings_from_site(site).mckf_sigma == 3.25
    assert settings_from_site(site).track_options().mckf_sigma == 3.25
    problems = site_doc.check_example(EXAMPLE.read_text())
    assert len(problems) == 1 and problems[0].startswith("locator.mckf_sigma: the example shows 2.0")


def test_the_check_of_the_example_fails_on_drift(tmp_path: Path) -> None:
    text = EXAMPLE.read_text().replace("max_gdop = 30.0", "max_gdop = 40.0")
    assert site_doc.check_example(text)[0].startswith("locator.max_gdop: the example shows 40.0")
    path = tmp_path / "site.toml"
    path.write_text(text.replace("batch_ms = 5.0", ""))
    assert site_doc.main(["--check", str(path)]) == 1
    assert site_doc.main(["--check", str(EXAMPLE)]) == 0


def test_cli_defaults_are_the_named_presets() -> None:
    d = _locate_defaults()
    assert d["accel_psd_m2ps3"] == config.OFFLINE_TAG.accel_psd_m2ps3
    assert d["speed_sigma"] == config.OFFLINE_TAG.speed_sigma_mps
    assert (d["solver"], d["filter"]) == (config.LocatorConfig.solver, config.LocatorConfig.filter)
    assert d["sigma_toa"] is None  # estimated from the data
    old = build_parser().parse_args(["locate", "--anchors", "a", "--input", "i", "--output", "o",
                                     "--accel-psd", "0.002"])  # fmt: skip
    assert old.accel_psd_m2ps3 == 0.002  # the flag's former name still works


def test_the_former_flat_keys_are_read_with_a_warning(caplog) -> None:
    data = tomllib.loads(DEFAULT_TOML.read_text())
    del data["locator"]["accel_psd_m2ps3"]
    data["locator"].update(accel_sigma_mps2=0.045, nlos_p_outlier=0.02)
    with caplog.at_level(logging.WARNING, logger="roadtwin.config"):
        old = parse_site(data, "old.toml").locator
    assert "locator.accel_sigma_mps2 is deprecated" in caplog.text
    assert "locator.nlos_p_outlier is deprecated" in caplog.text
    assert old.accel_psd_m2ps3 == 0.045**2 and old.nlos.p_outlier == 0.02
    data["locator"]["nlos"] = {"p_outlier": 0.03}
    with pytest.raises(config.ConfigError, match=r"locator\.nlos_p_outlier: given twice"):
        parse_site(data, "old.toml")


def test_config_imports_without_zenoh() -> None:
    code = (
        "import sys; sys.modules['zenoh'] = None\n"
        "import roadtwin.config as c\n"
        f"c.load_site(None); c.load_site({str(EXAMPLE)!r})\n"
        "import roadtwin.locator.batch, roadtwin.locator.settings, roadtwin.uwb_wire\n"
        "assert sys.modules['zenoh'] is None\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO / "services")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def test_bus_config_is_still_importable_from_bus() -> None:
    from roadtwin.bus import BusConfig, TlsConfig
    from roadtwin.bus import config as bus_config

    assert (BusConfig, TlsConfig) == (bus_config.BusConfig, bus_config.TlsConfig)


# -- issue 25: pose-fusion, plc-collector and twin-store derive from their config dataclass too


def _plc_site_data() -> dict[str, object]:
    data = tomllib.loads(DEFAULT_TOML.read_text())
    data["plc"] = {"endpoint": "opc.tcp://127.0.0.1:4840", "machine": "RH1",
                   "security_policy": "None", "security_mode": "Sign"}  # fmt: skip
    return data


#: (config class, field, changed default, the settings the service runs with)
_CHANGES = [
    ("PoseConfig", "max_tag_skew_ms", 120.0,
     lambda site: __import__("roadtwin.pose_fusion.service", fromlist=["x"])
     .settings_from_site(site)),
    ("PlcConfig", "sample_interval_ms", 750.0,
     lambda site: __import__("roadtwin.plc.collector", fromlist=["x"]).client_settings(site)[0]),
    ("StoreConfig", "batch_size", 640,
     lambda site: __import__("roadtwin.twin_store.service", fromlist=["x"])
     .settings_from_site(site)),
]  # fmt: skip


@pytest.mark.parametrize(("cls_name", "name", "value", "settings_of"), _CHANGES,
                         ids=[c[0] for c in _CHANGES])  # fmt: skip
def test_a_changed_service_default_reaches_the_cli_the_service_and_the_example(
    monkeypatch, cls_name: str, name: str, value: object, settings_of
) -> None:
    pytest.importorskip("asyncua")  # plc.collector
    import roadtwin.plc.collector
    import roadtwin.pose_fusion.service
    import roadtwin.twin_store.service  # noqa: F401  (imported before the patch below)

    assert site_doc.check_example(EXAMPLE.read_text()) == []
    base = getattr(config, cls_name)
    changed = dataclasses.make_dataclass(
        cls_name, [(name, type(value), dataclasses.field(default=value))], bases=(base,),
        frozen=True,
    )  # fmt: skip
    monkeypatch.setattr(config, cls_name, changed)
    # the CLI: `roadtwin service NAME` without --config runs the embedded default site
    site = parse_site(_plc_site_data(), "site.toml")
    assert getattr(settings_of(site), name) == value
    problems = site_doc.check_example(EXAMPLE.read_text())
    table = {"PoseConfig": "pose", "PlcConfig": "plc", "StoreConfig": "store"}[cls_name]
    assert len(problems) == 1 and problems[0].startswith(f"{table}.{name}: the example shows")


def test_every_settings_default_is_its_config_default() -> None:
    """The settings classes declare no default of their own: each is the config dataclass's."""
    pytest.importorskip("asyncua")
    from roadtwin.plc.client import ClientSettings
    from roadtwin.pose_fusion.service import PoseSettings
    from roadtwin.twin_store.service import StoreSettings

    for settings, cfg in ((PoseSettings, config.PoseConfig()), (ClientSettings, config.PlcConfig()),
                          (StoreSettings, config.StoreConfig())):  # fmt: skip
        shared = [f for f in dataclasses.fields(settings) if hasattr(cfg, f.name)
                  and f.default is not dataclasses.MISSING]  # fmt: skip
        assert shared, settings
        for f in shared:
            want = getattr(cfg, f.name)
            assert f.default == (int(want) if f.type in ("int", int) else want), (settings, f.name)
        ahead = {f.name: f.default for f in dataclasses.fields(settings)}.get("max_ahead_s")
        assert ahead == config.SiteSection.max_ahead_s


def test_shared_constants_have_one_home() -> None:
    import re

    from roadtwin import constants

    pattern = re.compile(r"^(NS_PER_S|DEFAULT_MAX_AHEAD_S|DEFAULT_HEALTH_INTERVAL_S)\s*=", re.M)
    homes = [p for p in (REPO / "services" / "roadtwin").rglob("*.py") if pattern.search(p.read_text())]
    assert homes == [Path(constants.__file__)]
