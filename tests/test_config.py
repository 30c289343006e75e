"""Site file: the embedded default, the deploy example, and clear errors on bad files."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from roadtwin.config import load_site, parse_site
from roadtwin.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "site.example.toml"
ROUTER_JSON5 = REPO / "deploy" / "zenoh-router.json5"
DEFAULT_TOML = REPO / "services" / "roadtwin" / "data" / "site_default.toml"


def test_default_site_is_the_paper_lab():
    site = load_site(None)
    assert site.name == "paper-lab" and site.source == "<default site>"
    assert site.anchor_ids == ("A", "B", "C", "D")
    np.testing.assert_array_equal(
        site.anchor_positions_m(),
        [[0.0, 0.0, 2.8], [5.0, 0.0, 0.3], [5.0, 3.0, 2.8], [0.0, 3.0, 0.3]],
    )
    rh1 = site.machine("RH1")
    assert rh1.tag_ids == ("E", "F", "G") and site.tags == ("E", "F", "G")
    np.testing.assert_array_equal(
        rh1.body_positions_m(), [[-0.75, 0.75, 0.35], [0.75, 0.75, 0.35], [-0.75, -0.75, 0.35]]
    )
    assert site.machine_of_tag("F") is rh1
    assert site.router is not None and site.router.mode == "router"
    assert site.router.listen == ("tcp/127.0.0.1:7447",)
    assert site.bus.mode == "client" and site.bus.connect == ("tcp/127.0.0.1:7447",)
    assert site.bus.multicast_scouting is False
    assert (site.ingest.udp_host, site.ingest.udp_port) == ("127.0.0.1", 47600)
    assert site.var_dir == Path("./var")
    assert site.store.url == "" and Path(site.store.sqlite_path) == Path("var/roadtwin.sqlite3")
    assert Path(site.store.spool_dir) == Path("var/spool")
    assert Path(site.archive.dir) == Path("var/archive")
    assert site.plc.endpoint == "" and dict(site.plc.nodes) == {}


def test_embedded_default_is_the_packaged_file():
    assert load_site(DEFAULT_TOML) == parse_site(
        tomllib.loads(DEFAULT_TOML.read_text()), str(DEFAULT_TOML)
    )
    assert load_site(DEFAULT_TOML).anchors == load_site(None).anchors


def test_example_site_loads():
    import dataclasses

    from roadtwin.bus import acl

    site = load_site(EXAMPLE)
    assert site.name == "panel-3102-heading"
    assert len(site.anchors) == 6 and site.tags == ("E", "F", "G")
    assert site.bus.connect == ("tls/rt-app.mine.local:7447",)
    assert site.bus.tls is not None and site.bus.tls.enable_mtls
    assert site.router is not None and site.router.listen == ("tls/10.10.0.10:7447",)
    assert site.acl.enabled
    assert site.plc.machine == "RH1" and site.plc.nodes["methane_pct"] == "ns=2;s=RH1.Sensors.CH4"
    assert site.store.url.startswith("mysql://") and site.store.password_file
    conf = site.bus.for_identity("locator.main").to_zenoh()
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == (
        "/etc/roadtwin/tls/locator.main.pem"
    )
    here = dataclasses.replace(site.router, config_file=str(ROUTER_JSON5))
    router = acl.router_config(dataclasses.replace(site, router=here)).to_zenoh()
    assert json.loads(router.get_json("access_control"))["default_permission"] == "deny"


def test_router_config_file_is_valid_zenoh_config_that_takes_the_generated_policy():
    from roadtwin.bus import acl

    conf = zenoh.Config.from_file(str(ROUTER_JSON5))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("adminspace/permissions/write")) is False
    conf.insert_json5("access_control", json.dumps(acl.policy(load_site(EXAMPLE))))
    got = json.loads(conf.get_json("access_control"))
    assert got["enabled"] is True and got["default_permission"] == "deny"
    assert {s["id"] for s in got["subjects"]} >= {"uwb-ingest.main", "locator.main",
                                                 "plc-collector.main", "dashboard.main"}  # fmt: skip


# ---------------------------------------------------------------------------- bad files


def base() -> dict[str, Any]:
    return tomllib.loads(DEFAULT_TOML.read_text())


def with_change(path: str, value: Any) -> dict[str, Any]:
    """The default site with the value at dotted ``path`` replaced (``None`` deletes it)."""
    data = base()
    parts = path.split(".")
    node: Any = data
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    last = parts[-1]
    if isinstance(node, list):
        if value is None:
            del node[int(last)]
        else:
            node[int(last)] = value
    elif value is None:
        del node[last]
    else:
        node[last] = value
    return data


BAD = [
    ("site.name", None, "site.name: missing"),
    ("site.name", "lab/1", "site.name: 'lab/1' is not a valid id"),
    ("site.colour", "red", "site.colour: unknown key"),
    ("speed", 3, "speed: unknown key"),
    ("anchors.3", None, "anchors: 3 anchors; a 3-D fix needs 4"),
    ("anchors.1.id", "A", r"anchors\[1\].id: duplicate anchor id 'A'"),
    ("anchors.2.position_m", [5.0, 3.0], r"anchors\[2\].position_m: expected 3 numbers"),
    ("anchors.2.position_m", [5.0, "3", 2.8], r"anchors\[2\].position_m\[1\]: expected a number"),
    ("anchors.2.position_m", [5.0, 0.0, 0.3], r"anchors\[2\].position_m: same position"),
    ("anchors.0.height", 1.0, r"anchors\[0\].height: unknown key"),
    ("machines.0.tags.F", ["x", 0.75, 0.35], r"machines\[0\].tags.F\[0\]: expected a number"),
    ("machines.0.tags.F", [0.75, 0.75], r"machines\[0\].tags.F: expected 3 numbers"),
    ("machines.0.tags.G", None, r"machines\[0\].tags: 2 tags"),
    ("machines.0.tags.G", [0.0, 0.75, 0.35], r"machines\[0\].tags: tags are collinear"),
    ("machines.0.tags.A", [0.0, 0.0, 0.0], r"machines\[0\].tags.A: tag id 'A' is also an anchor"),
    ("machines.0.id", None, r"machines\[0\].id: missing"),
    ("machines.0.wheels", 4, r"machines\[0\].wheels: unknown key"),
    ("ingest.udp_port", 70000, "ingest.udp_port: expected 1..65535"),
    ("ingest.udp_port", "47600", "ingest.udp_port: expected an integer"),
    ("ingest.blink_timeout_ms", 0, "ingest.blink_timeout_ms: must be > 0"),
    ("ingest.reference_anchor", "Z", "ingest.reference_anchor: no anchor 'Z'"),
    ("ingest.udp_prot", 1, "ingest.udp_prot: unknown key"),
    ("locator.solver", "newton", "locator.solver: expected one of chan, taylor, chan-taylor"),
    ("locator.sigma_toa_m", -0.1, "locator.sigma_toa_m: must be > 0"),
    ("locator.sigma_toa_m", True, "locator.sigma_toa_m: expected a number"),
    ("locator.nlos_p_outlier", 1.0, "locator.nlos_p_outlier: must be < 1"),
    ("locator.nlos_mean_obstructed_s", 0, "locator.nlos_mean_obstructed_s: must be > 0"),
    ("locator.nlos_hypotheses", 2.5, "locator.nlos_hypotheses: expected an integer"),
    ("pose.fit_rms_bad_m", 0.01, "pose.fit_rms_bad_m: must be >= pose.fit_rms_degraded_m"),
    ("pose.stale_ms", 50.0, r"pose.stale_ms: must be >= pose.max_tag_skew_ms \(100.0\), got 50.0"),
    ("pose.max_tag_skew_ms", 0, "pose.max_tag_skew_ms: must be > 0"),
    ("pose.method", "fused", "pose.method: expected one of filter, rigid, paper"),
    ("locator.queue_size", 0, "locator.queue_size: must be > 0"),
    ("locator.max_gdop", 0, "locator.max_gdop: must be > 0"),
    ("site.max_ahead_s", 0, "site.max_ahead_s: must be > 0"),
    ("store.batch_size", 0, "store.batch_size: must be > 0"),
    ("archive.rotate_mb", -1, "archive.rotate_mb: must be > 0"),
    ("plc.endpoint", "http://plc:80", "plc.endpoint: expected opc.tcp://"),
    ("plc.machine", "RH9", "plc.machine: no machine 'RH9'"),
    ("plc.nodes", {"x": 1}, "plc.nodes.x: expected a string"),
    ("bus.mode", "broker", "bus.mode: expected one of router, peer, client"),
    ("bus.connect", ["127.0.0.1:7447"], "bus.connect: endpoint '127.0.0.1:7447'"),
    ("bus.connect", "tcp/127.0.0.1:7447", "bus.connect: expected a list"),
    ("bus.router.listen", ["tls/0.0.0.0:7447"], "bus.tls: listening on tls/0.0.0.0:7447"),
    ("bus.router.port", 7447, "bus.router.port: unknown key"),
    ("bus.tls", {"root_ca": "x"}, "bus.tls.root_ca: unknown key"),
    ("bus.multicast", True, "bus.multicast: unknown key"),
    ("var_dir", 3, "var_dir: expected a string"),
]


@pytest.mark.parametrize("path, value, message", BAD, ids=[f"{p}={v!r}" for p, v, _ in BAD])
def test_bad_site_is_a_config_error_naming_the_key(path, value, message):
    with pytest.raises(ConfigError, match=message) as info:
        parse_site(with_change(path, value), "bad.toml")
    assert str(info.value).startswith("bad.toml: ")


# issue 25 item 1: what the settings classes of the locator and pose-fusion used to check
# when the service started is refused when the site file loads, naming the key


def test_a_locator_chain_no_service_runs_is_refused_at_load():
    data = with_change("locator.filter", "none")
    data["locator"]["coupling"] = "tight"
    with pytest.raises(ConfigError, match=r"locator.coupling: no chain runs filter 'none' with "
                       r"coupling 'tight' on sync input") as info:  # fmt: skip
        parse_site(data, "bad.toml")
    assert str(info.value).startswith("bad.toml: ")
    data["locator"]["coupling"] = "auto"  # the snapshot chain
    assert parse_site(data, "ok.toml").locator.filter == "none"


def test_pose_method_paper_needs_tags_e_f_g_at_load():
    data = with_change("pose.method", "paper")
    assert parse_site(data, "ok.toml").pose.method == "paper"  # the default site: E, F, G
    tags = data["machines"][0]["tags"]
    data["machines"][0]["tags"] = {"H" if k == "G" else k: v for k, v in tags.items()}
    with pytest.raises(ConfigError, match=r"^bad.toml: pose.method: paper: machines\[0\] \(RH1\) "
                       r"needs tags E, F, G \(eq. 22-23\), has E, F, H$"):  # fmt: skip
        parse_site(data, "bad.toml")


def test_a_bad_value_in_the_site_file_exits_2_naming_the_key(tmp_path):
    import subprocess
    import sys

    text = DEFAULT_TOML.read_text()
    assert text.count("\n[pose]\n") == 1
    path = tmp_path / "site.toml"
    path.write_text(text.replace("\n[pose]\n", "\n[pose]\nstale_ms = 20.0\n"))
    proc = subprocess.run([sys.executable, "-m", "roadtwin.cli", "service", "pose-fusion",
                           "--config", str(path)], capture_output=True, text=True, timeout=120,
                          check=False)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "pose.stale_ms: must be >= pose.max_tag_skew_ms" in proc.stderr


def test_the_nlos_prior_reaches_the_locator_bank():
    from roadtwin.locator.service import settings_from_site
    from roadtwin.locator.tracking import TrackBank

    data = with_change("locator.nlos_mean_obstructed_s", 3.5)
    data["locator"]["nlos_hypotheses"] = 5
    site = parse_site(data, "site.toml")
    settings = settings_from_site(site)
    bank = TrackBank(1, settings.track_options(), len(settings.anchor_ids))
    assert bank.modes is not None
    assert bank.modes.model.mean_obstructed_s == 3.5
    assert bank.modes.x.shape[1] == 5  # hypotheses kept
    off = settings_from_site(parse_site(with_change("locator.nlos_modes", False), "site.toml"))
    assert TrackBank(1, off.track_options(), len(off.anchor_ids)).modes is None


def test_duplicate_machines_and_shared_tags_are_refused():
    data = base()
    data["machines"].append({"id": "RH1", "tags": {"H": [0, 0, 0], "I": [1, 0, 0]}})
    with pytest.raises(ConfigError, match=r"machines\[1\].id: duplicate machine id 'RH1'"):
        parse_site(data, "bad.toml")
    data["machines"][1] = {"id": "RH2", "tags": {"E": [0, 0, 0], "H": [1, 0, 0], "I": [0, 1, 0]}}
    with pytest.raises(ConfigError, match=r"machines\[1\].tags.E: tag 'E' is already on .*RH1"):
        parse_site(data, "bad.toml")


def test_missing_sections_and_files(tmp_path):
    with pytest.raises(ConfigError, match="site: missing"):
        parse_site({"anchors": base()["anchors"]}, "bad.toml")
    with pytest.raises(ConfigError, match="anchors: missing"):
        parse_site({"site": {"name": "x"}}, "bad.toml")
    with pytest.raises(ConfigError, match="cannot read site file"):
        load_site(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[site\nname = 'x'\n")
    with pytest.raises(ConfigError, match=r"broken.toml: invalid TOML"):
        load_site(broken)


def test_minimal_site_gets_the_documented_defaults(tmp_path):
    path = tmp_path / "min.toml"
    anchors = "".join(
        f'[[anchors]]\nid = "{a}"\nposition_m = {p}\n\n'
        for a, p in (("a", [0, 0, 3]), ("b", [9, 0, 1]), ("c", [9, 4, 3]), ("d", [0, 4, 1]))
    )
    path.write_text('[site]\nname = "min"\n[bus]\nconnect = ["tcp/10.0.0.2:7447"]\n' + anchors)
    site = load_site(path)
    assert site.machines == () and site.tags == ()
    assert site.anchors[1].position_m == (9.0, 0.0, 1.0)  # integers read as floats
    assert site.locator.solver == "chan-taylor" and site.locator.filter == "mckf"
    assert site.pose.method == "filter" and site.ingest.udp_port == 47600
    assert site.router is not None and site.router.listen == ("tcp/10.0.0.2:7447",)


@pytest.mark.parametrize(
    "positions",
    [
        [[0, 0, 1.5], [5, 0, 1.5], [5, 3, 1.5], [0, 3, 1.5]],  # one height: coplanar
        [[0, 1, 1.5], [10, 1, 1.5], [20, 1, 1.5], [30, 1, 1.5]],  # one line
    ],
    ids=["coplanar", "collinear"],
)
def test_unobservable_anchor_layout_is_refused_at_load(positions):
    """A layout that can never give a 3-D fix is a config error, not a silent site (issue 10)."""
    data = base()
    data["site"].pop("roadway")  # a roadway makes one plane of anchors enough (issue 20)
    data["anchors"] = [{"id": f"A{i}", "position_m": p} for i, p in enumerate(positions)]
    data.pop("machines", None)
    with pytest.raises(ConfigError, match="coplanar or collinear"):
        parse_site(data, "flat.toml")
