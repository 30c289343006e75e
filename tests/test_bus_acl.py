"""The router's own security on loopback (issue 13): TLS, mutual TLS, user/password and the
access-control policy generated from the site, each taking effect on `roadtwin service
router` with real clients.

"Refused" is shown against a positive control on the same router: the same message from the
identity that owns it arrives, the refused one never does (checked after a later message from
the owner has arrived, and a short settle on top).
"""

from __future__ import annotations

import threading
import time
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from netutil import free_port, until
from roadtwin import keys
from roadtwin.bus import Bus, BusConfig, BusError, TlsConfig, acl
from roadtwin.config import SiteConfig, parse_site
from roadtwin.errors import ConfigError
from roadtwin.messages import MachineCommand, MachinePose, Message, TagFix
from roadtwin.security.bus_pki import common_name, create_bus_pki

pytestmark = pytest.mark.integration

LIVENESS_S = 20.0  # bound for things to happen at all, not a speed assertion
#: After the owner's later message arrived, how long a refused one could still be on its way
#: (only where nothing of the offender's own can show it: an identity that may publish nothing).
SETTLE_S = 0.3
#: A client that must not get in gives up after this (s).
REFUSED_GIVE_UP_S = 1.0


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Any:
    site = site_for(free_port(), Path("/nonexistent"), tls=False, access_control=False,
                    replayers=("main",))  # fmt: skip
    return create_bus_pki(tmp_path_factory.mktemp("pki"), site.name, acl.identities(site),
                          passwords=True)  # fmt: skip


def site_for(port: int, pki_dir: Path, *, tls: bool = True, mtls: bool = True,
             users: bool = False, access_control: bool = True,
             replayers: tuple[str, ...] = ()) -> SiteConfig:  # fmt: skip
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    proto = "tls" if tls else "tcp"
    bus = data["bus"]
    bus["connect"] = [f"{proto}/127.0.0.1:{port}"]
    bus["router"] = {"listen": [f"{proto}/127.0.0.1:{port}"], "access_control": access_control,
                     "replayers": list(replayers)}  # fmt: skip
    if tls:
        bus["tls"] = {
            "root_ca_certificate": str(pki_dir / "ca.pem"),
            "listen_certificate": str(pki_dir / "router.pem"),
            "listen_private_key": str(pki_dir / "router.key.pem"),
            "enable_mtls": mtls,
        }
        if mtls:
            bus["tls"]["connect_certificate"] = str(pki_dir / "{identity}.pem")
            bus["tls"]["connect_private_key"] = str(pki_dir / "{identity}.key.pem")
    if users:
        bus["router"]["users_file"] = str(pki_dir / "users.txt")
        bus["auth"] = {"user": "{identity}", "password_file": str(pki_dir / "{identity}.password")}
    return parse_site(data, "test-site")


def fix(site: str, tag: str = "E", seq: int = 1) -> TagFix:
    return TagFix(site=site, tag=tag, seq=seq, t_ns=5 + seq, x_m=1.0, y_m=2.0, z_m=0.5,
                  cov_m2=[1e-4, 0, 0, 1e-4, 0, 1e-4], solver="chan", filter="none",
                  n_anchors=4, residual_m=0.0)  # fmt: skip


def pose(site: str, x_m: float = 1.0) -> MachinePose:
    return MachinePose(site=site, machine="RH1", t_ns=7, x_m=x_m, y_m=0.0, z_m=0.0,
                       heading_deg=0.0, pitch_deg=0.0, roll_deg=0.0, fit_rms_m=0.01,
                       tags=["E", "F", "G"], quality="ok")  # fmt: skip


def command(site: str, command_id: str = "c-1") -> MachineCommand:
    return MachineCommand(site=site, machine="RH1", command_id=command_id, t_ns=9,
                          operator="shift.boss", target="cutter_speed_setpoint", value=9999.0,
                          reason="test")  # fmt: skip


class Watcher:
    """A client subscribed to the whole site; what it received, in order."""

    def __init__(self, bus: Bus, site: str) -> None:
        self.got: list[Message] = []
        self._lock = threading.Lock()
        bus.subscribe(keys.site_wildcard(site), self._on)

    def _on(self, _key: str, msg: Message) -> None:
        with self._lock:
            self.got.append(msg)

    def has(self, msg: Message) -> bool:
        with self._lock:
            return msg in self.got


def client(site: SiteConfig, identity: str) -> Bus:
    return Bus(site.bus.for_identity(identity), connect_give_up_s=LIVENESS_S)


def publish_until_seen(bus: Bus, watcher: Watcher, msg: Message, what: str) -> None:
    """Put ``msg`` (again) until the watcher has it: a publisher's first put may precede the
    router telling it of the watcher."""
    until(lambda: bus.put(msg) or watcher.has(msg), what, LIVENESS_S, poll_s=0.05)


def refused_then_control(offender: Bus, bad: list[Message], owner: Bus, control: Message,
                         watcher: Watcher,
                         own: tuple[Message, Message] | None = None) -> None:  # fmt: skip
    """``offender`` puts ``bad``; ``owner`` then puts ``control`` until the watcher has it; then
    none of ``bad`` may have arrived.

    When is a refused message no longer on its way? Where the owner is the offender, its
    control went after ``bad`` on the same session (one link, in order): at once. With ``own``
    (two messages the offender may publish): the first reaches the watcher before ``bad`` (the
    offender's routes are up), the second is put after them until it arrives, and with it any of
    ``bad`` the router let through. Only for an offender that may publish nothing, a settle."""
    if own is not None:
        publish_until_seen(offender, watcher, own[0], f"{own[0].SCHEMA_NAME} of the offender")
    for m in bad:
        offender.put(m)
    publish_until_seen(owner, watcher, control, f"{control.SCHEMA_NAME} of its owner not seen")
    if own is not None:
        publish_until_seen(offender, watcher, own[1], f"{own[1].SCHEMA_NAME} of the offender")
    elif owner is not offender:
        time.sleep(SETTLE_S)  # nothing of the offender's own can come after them
    for m in bad:
        assert not watcher.has(m), f"the router let through {m.SCHEMA_NAME} of the wrong identity"


def test_certificates_carry_the_identities_and_keys_are_private(pki):
    for ident in pki.identities:
        assert common_name(pki.certificate(ident)) == ident
        assert pki.private_key(ident).stat().st_mode & 0o777 == 0o600
        assert pki.password_file(ident).stat().st_mode & 0o777 == 0o600
    assert pki.ca_key.stat().st_mode & 0o777 == 0o600
    assert pki.users_file.stat().st_mode & 0o777 == 0o600
    assert "viewer.main" in pki.identities and "dashboard.main" in pki.identities


def test_mtls_router_refuses_anonymous_and_plain_tcp_clients(pki, router_thread):
    port = free_port()
    site = site_for(port, pki.dir)
    router_thread(site, health_interval_s=0.2)
    anonymous = BusConfig(mode="client", connect=site.bus.connect,
                          tls=TlsConfig(root_ca_certificate=str(pki.ca)))  # fmt: skip
    with pytest.raises(BusError):
        Bus(anonymous, connect_give_up_s=REFUSED_GIVE_UP_S).open()
    plain = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    with pytest.raises(BusError):
        Bus(plain, connect_give_up_s=REFUSED_GIVE_UP_S).open()
    with client(site, "viewer.main") as viewer:  # the same router takes a known identity
        assert viewer.is_open


def test_tls_router_takes_a_client_of_its_ca_and_refuses_plain_tcp_and_other_cas(
    pki, router_thread, tmp_path
):
    """TLS without mTLS (no access control): the router's own certificate is what matters."""
    port = free_port()
    site = site_for(port, pki.dir, mtls=False, access_control=False)
    router_thread(site, health_interval_s=0.2)
    with Bus(site.bus, connect_give_up_s=LIVENESS_S) as ok:  # CA only, no client certificate
        assert ok.is_open
    plain = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    with pytest.raises(BusError):
        Bus(plain, connect_give_up_s=REFUSED_GIVE_UP_S).open()
    other = create_bus_pki(tmp_path / "other", "elsewhere", [])
    stranger = BusConfig(mode="client", connect=site.bus.connect,
                         tls=TlsConfig(root_ca_certificate=str(other.ca)))  # fmt: skip
    with pytest.raises(BusError):  # the router's certificate is not of this CA
        Bus(stranger, connect_give_up_s=REFUSED_GIVE_UP_S).open()


def test_viewer_reads_but_its_pose_and_command_are_refused(pki, router_thread):
    site = site_for(free_port(), pki.dir)
    router_thread(site, health_interval_s=0.2)
    name = site.name
    with (
        client(site, "viewer.main") as viewer,
        client(site, "twin-store.main") as store,
        client(site, "pose-fusion.main") as fusion,
        client(site, "locator.main") as loc,
    ):
        watcher, seen_by_viewer = Watcher(store, name), Watcher(viewer, name)
        # the viewer reads: a fix of the locator reaches it
        publish_until_seen(loc, seen_by_viewer, fix(name), "viewer did not receive a fix")
        refused_then_control(viewer, [pose(name, x_m=999.0), command(name)], fusion, pose(name),
                             watcher)  # fmt: skip


def test_locator_publishes_fixes_not_poses(pki, router_thread):
    site = site_for(free_port(), pki.dir)
    router_thread(site, health_interval_s=0.2)
    with (
        client(site, "twin-store.main") as store,
        client(site, "locator.main") as loc,
        client(site, "pose-fusion.main") as fusion,
    ):
        watcher = Watcher(store, site.name)
        publish_until_seen(loc, watcher, fix(site.name), "the locator's fix did not arrive")
        refused_then_control(loc, [pose(site.name, x_m=999.0)], fusion, pose(site.name),
                             watcher, own=(fix(site.name, seq=3), fix(site.name, seq=4)))  # fmt: skip
        # a tag the site does not have is not the locator's either
        refused_then_control(loc, [fix(site.name, tag="X")], loc, fix(site.name, seq=2),
                             watcher)  # fmt: skip


def test_pose_fusion_cannot_publish_commands(pki, router_thread):
    site = site_for(free_port(), pki.dir)
    router_thread(site, health_interval_s=0.2)
    with (
        client(site, "twin-store.main") as store,
        client(site, "pose-fusion.main") as fusion,
        client(site, "dashboard.main") as gateway,
    ):
        watcher = Watcher(store, site.name)
        refused_then_control(fusion, [command(site.name, "from-fusion")], gateway,
                             command(site.name, "from-gateway"), watcher,
                             own=(pose(site.name, x_m=3.0), pose(site.name, x_m=4.0)))  # fmt: skip


def test_replay_republishes_data_but_never_commands_and_only_when_the_site_says_so(
    pki, router_thread
):
    site = site_for(free_port(), pki.dir, replayers=("main",))
    assert "replay.main" in acl.identities(site)
    router_thread(site, health_interval_s=0.2)
    with (
        client(site, "twin-store.main") as store,
        client(site, "replay.main") as replay,
        client(site, "dashboard.main") as gateway,
    ):
        watcher = Watcher(store, site.name)
        publish_until_seen(replay, watcher, pose(site.name, x_m=2.0), "a replayed pose not seen")
        publish_until_seen(replay, watcher, fix(site.name, seq=7), "a replayed fix not seen")
        refused_then_control(replay, [command(site.name, "replayed")], gateway,
                             command(site.name, "from-gateway"), watcher,
                             own=(pose(site.name, x_m=3.0), pose(site.name, x_m=4.0)))  # fmt: skip
    # a site that names no replayer: replay.main's certificate is of the CA, but it has no grant
    site = site_for(free_port(), pki.dir)
    assert "replay.main" not in acl.identities(site)
    router_thread(site, health_interval_s=0.2)
    with (
        client(site, "twin-store.main") as store,
        client(site, "replay.main") as replay,
        client(site, "pose-fusion.main") as fusion,
    ):
        refused_then_control(replay, [pose(site.name, x_m=999.0)], fusion, pose(site.name),
                             Watcher(store, site.name))  # fmt: skip


def test_user_password_router_refuses_a_wrong_password(pki, router_thread, tmp_path):
    site = site_for(free_port(), pki.dir, tls=False, users=True)
    router_thread(site, health_interval_s=0.2)
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    cfg = site.bus.for_identity("viewer.main")
    bad = BusConfig(mode="client", connect=cfg.connect,
                    auth=type(cfg.auth)(user="viewer.main", password_file=str(wrong)))  # fmt: skip
    with pytest.raises(BusError):
        Bus(bad, connect_give_up_s=REFUSED_GIVE_UP_S).open()
    with client(site, "twin-store.main") as store, client(site, "locator.main") as loc:
        watcher = Watcher(store, site.name)
        publish_until_seen(loc, watcher, fix(site.name), "fix under user/password not seen")
        refused_then_control(loc, [pose(site.name, x_m=999.0)], loc, fix(site.name, seq=2),
                             watcher)  # fmt: skip


def test_router_config_file_is_read_first(pki, router_thread, tmp_path):
    """[bus.router] config_file: the router takes a zenoh JSON5 file; the site's settings go on
    top. Here the file carries the generated policy and the site turns its own off."""
    port = free_port()
    site = site_for(port, pki.dir, access_control=False)
    policy_file = tmp_path / "router.json5"
    policy_file.write_text(acl.policy_json5(site_for(port, pki.dir)))
    import dataclasses

    with_file = dataclasses.replace(
        site, router=dataclasses.replace(site.router, config_file=str(policy_file))
    )
    router_thread(with_file, health_interval_s=0.2)
    with (
        client(site, "twin-store.main") as store,
        client(site, "locator.main") as loc,
        client(site, "pose-fusion.main") as fusion,
    ):
        watcher = Watcher(store, site.name)
        publish_until_seen(loc, watcher, fix(site.name), "fix did not arrive")
        refused_then_control(loc, [pose(site.name, x_m=999.0)], fusion, pose(site.name),
                             watcher)  # fmt: skip


def test_access_control_needs_a_way_to_tell_clients_apart():
    with pytest.raises(ConfigError, match="access_control"):
        site_for(free_port(), Path("/x"), tls=False)


def test_identity_placeholder_without_identity_is_a_config_error(pki):
    site = site_for(free_port(), pki.dir)
    with pytest.raises(ConfigError, match="identity"):
        site.bus.to_zenoh()


def test_example_policy_is_the_one_generated_from_the_example_site():
    """deploy/access-control.example.json5 is `roadtwin acl --config deploy/site.example.toml`
    (regenerate it when this fails)."""
    import json

    import zenoh

    from roadtwin.config import load_site

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    site = load_site(deploy / "site.example.toml")
    example = deploy / "access-control.example.json5"

    def body(text: str) -> list[str]:
        return [line for line in text.splitlines() if not line.startswith("//")]

    assert body(example.read_text()) == body(acl.policy_json5(site))
    loaded = json.loads(zenoh.Config.from_file(str(example)).get_json("access_control"))
    assert [r["id"] for r in loaded["rules"]] == [r["id"] for r in acl.policy(site)["rules"]]
    assert zenoh.Config.from_file(str(deploy / "zenoh-router.json5"))  # the router's base file


def test_certs_bus_and_acl_commands(tmp_path, capsys):
    """`roadtwin certs bus` issues one certificate per identity `roadtwin acl --identities`
    lists, keys 0600, and prints paths only (nothing secret)."""
    from roadtwin.cli import main as cli

    assert cli(["acl", "--identities"]) == 0
    identities = capsys.readouterr().out.split()
    assert "locator.main" in identities and "viewer.main" in identities
    out_dir = tmp_path / "pki"
    assert cli(["certs", "bus", "--dir", str(out_dir), "--passwords"]) == 0
    captured = capsys.readouterr()
    printed = captured.out + captured.err
    assert "PRIVATE KEY" not in printed
    for ident in identities:
        assert str(out_dir / f"{ident}.pem") in printed
        assert common_name(out_dir / f"{ident}.pem") == ident
        assert (out_dir / f"{ident}.key.pem").stat().st_mode & 0o777 == 0o600
        password = (out_dir / f"{ident}.password").read_text().strip()
        assert password not in printed
    assert cli(["certs", "bus", "--dir", str(out_dir)]) != 0  # never replaced without --force
    assert cli(["acl"]) == 0
    assert '"default_permission": "deny"' in capsys.readouterr().out
