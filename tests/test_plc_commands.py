"""The command path: signed MachineCommands through a real zenoh router to plc-collector and a
real asyncua simulator (SignAndEncrypt, username); accepted, and refused for every check, each
with its audit row, none of the refused reaching the PLC (read back by an independent asyncua
client, a reader user); replay refused across a collector restart. Unit tests of the
canonical encoding, the signature and the pure checks."""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import io
import os
import stat
import time
from collections.abc import Iterator
from contextlib import redirect_stdout
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from helpers import Inbox, MainThread
from netutil import free_port, wait_until
from plc_fixtures import READER, READER_PASSWORD, Pki, make_pki, plc_site_text
from roadtwin import cli, keys
from roadtwin.bus import Bus
from roadtwin.bus.router import main as router_main
from roadtwin.commands.client import parse_value, signed_command
from roadtwin.config import PlcCommandsConfig, SiteConfig, load_site, parse_site
from roadtwin.errors import ConfigError
from roadtwin.messages import CommandResult, Health, MachineCommand
from roadtwin.plc import audit as pa
from roadtwin.plc import collector as pc
from roadtwin.plc import commands as pcmd
from roadtwin.plc import security as sec
from roadtwin.plc import sim_server
from roadtwin.plc_variables import BY_NAME, DEFAULT_NAMESPACE_URI
from roadtwin.twin_store.service import main as store_main

WAIT_S = 30.0
T0 = 1_765_620_000_000_000_000


# ------------------------------------------------------------------ unit: encoding, signature


def _cmd(**over: Any) -> MachineCommand:
    base = dict(site="lab", machine="RH1", command_id="c-1", t_ns=T0, operator="alice",
                target="cutting_head_speed_setpoint", value=40.0, reason="test")  # fmt: skip
    return MachineCommand(**{**base, **over})


def test_a_changed_field_breaks_the_signature() -> None:
    key = Ed25519PrivateKey.generate()
    kid = pcmd.key_id_for("alice", key.public_key())
    signed = pcmd.sign(_cmd(), key, kid)
    assert signed.key_id == kid and signed.sig_alg == "ed25519" and signed.signature
    assert pcmd.verify(signed, key.public_key())
    # through the wire and back: still valid
    assert pcmd.verify(MachineCommand.from_json(signed.to_json()), key.public_key())
    changes = dict(site="lab2", machine="RH2", command_id="c-2", t_ns=T0 + 1, operator="bob",
                   target="travel_speed_setpoint", value=41.0, reason="other",
                   key_id="alice-0000000000000000", sig_alg="hmac")  # fmt: skip
    assert set(changes) == set(pcmd.SIGNED_FIELDS)
    for name, value in changes.items():
        assert not pcmd.verify(dataclasses.replace(signed, **{name: value}), key.public_key()), name
    assert not pcmd.verify(signed, Ed25519PrivateKey.generate().public_key())
    assert not pcmd.verify(dataclasses.replace(signed, signature="not base64!"), key.public_key())
    bad = bytearray(base64.b64decode(signed.signature))
    bad[0] ^= 1
    forged = dataclasses.replace(signed, signature=base64.b64encode(bad).decode())
    assert not pcmd.verify(forged, key.public_key())


def test_canonical_encoding() -> None:
    a = pcmd.canonical_bytes(_cmd(value=40.0))
    assert a == pcmd.canonical_bytes(_cmd(value=40))  # one number, whatever its JSON type
    assert a != pcmd.canonical_bytes(_cmd(value=40.5))
    assert pcmd.canonical_bytes(_cmd(value=True)) != pcmd.canonical_bytes(_cmd(value=1))
    assert a.startswith(pcmd.DOMAIN)
    assert b"\nvalue:6:num:40\n" in a and b"\nt_ns:19:1765620000000000000\n" in a
    # length-prefixed: moving text between fields changes the bytes
    assert pcmd.canonical_bytes(_cmd(reason="ab", operator="x")) != pcmd.canonical_bytes(
        _cmd(reason="b", operator="xa"))
    assert b"signature" not in a  # the signature signs everything but itself


def test_operator_keys_file(tmp_path: Path) -> None:
    key = pcmd.generate_key("alice", tmp_path / "alice.pem")
    assert stat.S_IMODE(os.stat(tmp_path / "alice.pem").st_mode) == 0o600
    with pytest.raises(FileExistsError):  # never overwritten
        pcmd.generate_key("alice", tmp_path / "alice.pem")
    parsed = pcmd.parse_operator_keys(f"# operators\n{key.line()}\n")
    assert list(parsed) == [key.key_id] and parsed[key.key_id].operator == "alice"
    priv = pcmd.load_private_key(tmp_path / "alice.pem")
    assert pcmd.key_id_for("alice", priv.public_key()) == key.key_id
    for bad in ("alice", f"{key.line()} extra", key.line().replace("ed25519", "rsa"),
                "alice k1 ed25519 AAAA", f"{key.line()}\n{key.line()}"):  # fmt: skip
        with pytest.raises(ConfigError):
            pcmd.parse_operator_keys(bad)


def test_parse_value() -> None:
    assert parse_value("true") is True and parse_value("False") is False
    assert parse_value("40") == 40 and isinstance(parse_value("40"), int)
    assert parse_value("0.05") == 0.05


# ------------------------------------------------------------------ unit: the checks


def _site_with_commands(extra: str) -> SiteConfig:
    import tomllib

    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data.setdefault("plc", {})["commands"] = tomllib.loads(extra)
    return parse_site(data, "<test>")


def test_commands_config_errors() -> None:
    cfg = _site_with_commands('[operators]\n"alice" = { roles = ["operator"], machines = ["RH1"] }')
    assert cfg.plc.commands.operators["alice"].roles == ("operator",)
    for bad in ('[operators]\nalice = { roles = ["pilot"], machines = ["RH1"] }',
                '[operators]\nalice = { roles = ["operator"], machines = ["RH9"] }',
                '[roles]\nx = ["self_destruct"]',
                '[targets.t]\nvariable = "stop_cutting"\ntype = "bool"\nmin = 0',
                '[targets.t]\nvariable = "x"\nmin = 5.0\nmax = 1.0',
                '[targets.t]\nvariable = "x"',
                'max_age_s = 0',
                'colour = "red"'):  # fmt: skip
        with pytest.raises(ConfigError):
            _site_with_commands(bad)


def _policy(keys_: dict[str, pcmd.OperatorKey], **over: Any) -> pcmd.CommandPolicy:
    from roadtwin.config import OperatorGrant

    cfg = dataclasses.replace(PlcCommandsConfig(), operators={
        "alice": OperatorGrant(("operator",), ("RH1",)),
        "bob": OperatorGrant(("safety",), ("*",)),
    }, **over)  # fmt: skip
    return pcmd.CommandPolicy(cfg, keys_, "lab", ["RH1"])


def _reading(**values: Any) -> dict[str, pcmd.PlcReading]:
    base = {"emergency_stop": False, "methane_pct": 0.2, "fault_code": 0,
            "cutter_speed_setpoint_rpm": 46.0, "stop_cutting": True}  # fmt: skip
    return {k: pcmd.PlcReading(v, True) for k, v in {**base, **values}.items()}


def test_policy_checks_in_order() -> None:
    alice, bob, eve = (Ed25519PrivateKey.generate() for _ in range(3))
    ka = pcmd.OperatorKey("alice", pcmd.key_id_for("alice", alice.public_key()), alice.public_key())
    kb = pcmd.OperatorKey("bob", pcmd.key_id_for("bob", bob.public_key()), bob.public_key())
    policy = _policy({ka.key_id: ka, kb.key_id: kb})
    now = T0

    def check(cmd: MachineCommand) -> str:
        r = policy.authenticate(cmd, now)
        if r is not None:
            return r.check
        a = policy.admit(cmd)
        return a.check if isinstance(a, pcmd.Refusal) else "ok"

    assert check(pcmd.sign(_cmd(), alice, ka.key_id)) == "ok"
    assert check(_cmd()) == "unsigned"
    assert check(pcmd.sign(_cmd(site="other"), alice, ka.key_id)) == "wrong_site"
    assert check(pcmd.sign(_cmd(machine="RH2"), alice, ka.key_id)) == "unknown_machine"
    assert check(pcmd.sign(_cmd(operator="eve"), eve, "eve-1")) == "unknown_operator"
    # bob's key claiming to be alice: the operator field alone proves nothing
    assert check(pcmd.sign(_cmd(), bob, kb.key_id)) == "unknown_key"
    assert check(pcmd.sign(_cmd(), eve, ka.key_id)) == "bad_signature"
    assert check(dataclasses.replace(pcmd.sign(_cmd(), alice, ka.key_id), value=41.0)) == "bad_signature"
    assert check(pcmd.sign(_cmd(t_ns=now - 6 * 10**9), alice, ka.key_id)) == "stale"
    assert check(pcmd.sign(_cmd(t_ns=now + 6 * 10**9), alice, ka.key_id)) == "future"
    assert check(pcmd.sign(_cmd(target="self_destruct"), alice, ka.key_id)) == "unknown_target"
    assert check(pcmd.sign(_cmd(operator="bob"), bob, kb.key_id)) == "not_authorised"
    assert check(pcmd.sign(_cmd(value=61.0), alice, ka.key_id)) == "out_of_range"
    assert check(pcmd.sign(_cmd(value=True), alice, ka.key_id)) == "out_of_range"
    assert check(pcmd.sign(_cmd(target="ack_fault", value=False), alice, ka.key_id)) == "out_of_range"
    assert check(pcmd.sign(_cmd(operator="bob", target="stop_cutting", value=True), bob,
                           kb.key_id)) == "ok"  # fmt: skip


def test_rate_and_interlocks() -> None:
    policy = _policy({})
    speed = _cmd(value=50.0)
    adm = policy.admit(speed)
    assert isinstance(adm, pcmd.Admitted)

    def plc(cmd: MachineCommand, last: int | None = None, **state: Any) -> str:
        a = policy.admit(cmd)
        assert isinstance(a, pcmd.Admitted)
        r = policy.plc_checks(cmd, a, _reading(**state), T0, last)
        return "ok" if r is None else r.check

    assert plc(speed) == "ok"  # 46 -> 50 within 10/s x 1 s
    assert plc(_cmd(value=57.0)) == "rate_of_change"  # 11 > 10
    assert plc(speed, last=T0 - 200_000_000) == "rate_of_change"  # 4 > 10/s x 0.2 s
    assert plc(speed, cutter_speed_setpoint_rpm=None) == "rate_of_change"  # unknown reference
    assert plc(speed, emergency_stop=True) == "interlock_estop"
    assert plc(speed, methane_pct=1.2) == "interlock_methane"
    assert plc(speed, methane_pct=1.0) == "ok"  # at the limit, not above
    assert plc(speed, fault_code=7) == "interlock_fault"
    assert plc(speed, fault_code=None) == "interlock_unknown"
    start = _cmd(target="start_cutting", value=True)
    a = policy.admit(start)
    assert isinstance(a, pcmd.Admitted) and a.write_value is False  # inverted
    assert plc(start, emergency_stop=True) == "interlock_estop"
    for target in ("stop_cutting", "ack_fault"):  # a stop is never blocked by an interlock
        cmd = _cmd(target=target, value=True)
        assert plc(cmd, emergency_stop=True, methane_pct=3.0, fault_code=9, stop_cutting=None) == "ok"


def test_audit_replay_survives_reopen(tmp_path: Path) -> None:
    path = tmp_path / "audit.sqlite3"
    cmd = _cmd(key_id="k", sig_alg="ed25519", signature="x")
    with pa.CommandAudit(path) as audit:
        seq = audit.first_sight(cmd, T0, T0 - 10**9)
        assert seq is not None
        audit.decide(seq, "executed", "", "done", T0 + 1, 40.0)
        audit.refused(_cmd(command_id="c-9"), T0, False, "unsigned", "no signature")
    with pa.CommandAudit(path) as audit:
        assert audit.first_sight(cmd, T0 + 5, T0 - 10**9) is None
        assert audit.prune_seen(T0 + 1) == 1  # dated before the window: forgotten
    rows = pa.read_rows(path)
    assert [(r["command_id"], r["outcome"], r["check_name"]) for r in rows] == [
        ("c-1", "executed", ""), ("c-9", "rejected", "unsigned"), ("c-1", "rejected", "replayed")]
    assert rows[0]["read_back_json"] == "40.0" and rows[1]["authenticated"] == 0


class FakePlc:
    """The collector's read/write as the processor sees them, recording every write."""

    def __init__(self, write_ok: bool = True) -> None:
        self.values: dict[str, Any] = {"emergency_stop": False, "methane_pct": 0.2,
                                       "fault_code": 0, "cutter_speed_setpoint_rpm": 46.0,
                                       "stop_cutting": False}  # fmt: skip
        self.writes: list[tuple[str, Any]] = []
        self.write_ok = write_ok

    def read(self, machine: str, names: list[str], timeout_s: float) -> dict[str, tuple[Any, int]]:
        return {n: (self.values[n], 0) for n in names if n in self.values}

    def write(self, machine: str, name: str, value: Any, timeout_s: float) -> Any:
        from roadtwin.plc.client import WriteOutcome

        self.writes.append((name, value))
        if not self.write_ok:
            return WriteOutcome(False, "BadUserAccessDenied", 0x801F0000)
        self.values[name] = value
        return WriteOutcome(True, "Good", 0, value)


def _processor(tmp: Path, plc: FakePlc) -> tuple[Any, Ed25519PrivateKey, str, list[CommandResult]]:
    from roadtwin.plc.command_service import CommandProcessor

    key = Ed25519PrivateKey.generate()
    ok = pcmd.OperatorKey("alice", pcmd.key_id_for("alice", key.public_key()), key.public_key())
    out: list[CommandResult] = []
    proc = CommandProcessor(_policy({ok.key_id: ok}), pa.CommandAudit(tmp / "a.sqlite3"), plc,
                            out.append, lambda: T0)  # fmt: skip
    return proc, key, ok.key_id, out


def test_processor_write_failure_and_audit_failure(tmp_path: Path,
                                                   caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    plc = FakePlc(write_ok=False)
    proc, key, kid, out = _processor(tmp_path, plc)
    with caplog.at_level("INFO", logger="roadtwin.plc.command_service"):
        res = proc.handle(pcmd.sign(_cmd(value=44.0), key, kid))
    assert (res.status, res.check) == ("failed", "plc_write") and "BadUserAccessDenied" in res.message
    # one structured line per decision: who, what, the outcome and the check
    assert "operator=alice" in caplog.text and "outcome=failed check=plc_write" in caplog.text
    assert [r["outcome"] for r in proc.audit.rows()] == ["failed"]
    # no audit row, no command: with the audit file unusable nothing is written
    proc.audit.close()
    plc.write_ok, plc.writes = True, []
    res = proc.handle(pcmd.sign(_cmd(command_id="c-2", value=44.0), key, kid))
    assert (res.status, res.check) == ("rejected", "audit_unavailable") and plc.writes == []
    assert out[-1] == res
    c = proc.counters.snapshot()
    assert (c["commands.failed"], c["commands.rejected.audit_unavailable"]) == (1, 1)


def test_commands_queued_at_the_stop_are_answered_audited_not_executed(tmp_path: Path) -> None:
    import threading

    plc = FakePlc()
    proc, key, kid, out = _processor(tmp_path, plc)
    stop = threading.Event()
    stop.set()  # the collector is stopping: the loop ends at once, the queue is drained
    proc.inbox.put(pcmd.sign(_cmd(command_id="q-1", value=44.0), key, kid))
    proc.inbox.put(pcmd.sign(_cmd(command_id="q-2", value=44.0), key, "alice:forged"))
    proc.run(stop)
    assert plc.writes == []
    assert [(r.command_id, r.status, r.check) for r in out] == [
        ("q-1", "rejected", "stopping"),
        ("q-2", "rejected", "unknown_key"),  # authentication still comes first
    ]
    assert [(r["command_id"], r["outcome"], r["check_name"]) for r in proc.audit.rows()] == [
        ("q-1", "rejected", "stopping"),
        ("q-2", "rejected", "unknown_key"),
    ]
    assert proc.counters.snapshot()["commands.rejected.stopping"] == 1


def test_processor_rate_counts_from_the_last_executed_command(tmp_path: Path) -> None:
    plc = FakePlc()
    proc, key, kid, _ = _processor(tmp_path, plc)
    assert proc.handle(pcmd.sign(_cmd(command_id="a", value=50.0), key, kid)).status == "executed"
    # the fake clock stands still: no time has passed since, so no further change is allowed
    res = proc.handle(pcmd.sign(_cmd(command_id="b", value=51.0), key, kid))
    assert res.check == "rate_of_change"
    assert plc.writes == [("cutter_speed_setpoint_rpm", 50.0)]


# ------------------------------------------------------------------ integration


OPERATORS = ("alice", "bob", "carol")


def write_site(tmp: Path, pki: Pki, bus_port: int, plc_port: int) -> Path:
    commands = f"""
[plc.commands]
operators_file = "{tmp / 'operators.keys'}"
audit_file = "{tmp / 'audit.sqlite3'}"
max_age_s = 30.0

[plc.commands.operators]
alice = {{ roles = ["operator"], machines = ["RH1"] }}
bob = {{ roles = ["safety"], machines = ["*"] }}

"""
    text = plc_site_text(tmp, pki, bus_port, plc_port, commands)
    text = text.replace('var_dir = "./var"', f'var_dir = "{tmp / "var"}"', 1)
    text = text.replace("[store]\n", "[store]\nflush_interval_ms = 100.0\n", 1)
    path = tmp / "site.toml"
    path.write_text(text)
    return path


class Rig:
    """Router, simulator and collector on threads; a bus client; the operators' keys."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.pki = make_pki(tmp / "pki")
        self.keys: dict[str, tuple[Ed25519PrivateKey, str]] = {}
        lines = []
        for name in (*OPERATORS, "mallory"):
            k = pcmd.generate_key(name, tmp / "keys" / f"{name}.pem")
            self.keys[name] = (pcmd.load_private_key(tmp / "keys" / f"{name}.pem"), k.key_id)
            if name != "mallory":  # mallory's key was never added to the site
                lines.append(k.line())
        (tmp / "operators.keys").write_text("\n".join(lines) + "\n")
        self.site_path = write_site(tmp, self.pki, free_port(), free_port())
        self.site = load_site(self.site_path)
        self.audit_path = tmp / "audit.sqlite3"
        self.threads: list[MainThread] = []
        self.got = Inbox()

    def start(self) -> None:
        self._thread(router_main)
        sim = self._thread(sim_server.main)
        self.sim: sim_server.PlcSim = sim.handle
        self.bus = Bus(self.site.bus).__enter__()
        self.bus.subscribe(keys.kind_wildcard(self.site.name, keys.KIND_CMD_RESULT), self.got,
                           [CommandResult])  # fmt: skip
        self.bus.subscribe(keys.kind_wildcard(self.site.name, keys.KIND_HEALTH), self.got, [Health])
        self._thread(store_main)
        self.collector = self._thread(pc.main)
        assert wait_until(self.collector.handle.all_connected, WAIT_S)

    def _thread(self, main: Any) -> MainThread:
        t = MainThread(main, self.site).start()
        self.threads.append(t)
        assert t.ready.wait(WAIT_S), f"{main.__module__} did not come up"
        return t

    def restart_collector(self) -> None:
        assert self.collector.close(WAIT_S) == 0
        self.threads.remove(self.collector)
        self.collector = self._thread(pc.main)
        assert wait_until(self.collector.handle.all_connected, WAIT_S)

    def close(self) -> None:
        if hasattr(self, "bus"):
            self.bus.__exit__(None, None, None)
        for t in reversed(self.threads):
            t.close(WAIT_S)

    # commands
    def command(self, operator: str = "alice", target: str = "cutting_head_speed_setpoint",
                value: Any = 48.0, *, key_of: str | None = None, t_ns: int | None = None,
                sign: bool = True, **over: Any) -> MachineCommand:  # fmt: skip
        key, _ = self.keys[key_of or operator]
        cmd = signed_command(self.site.name, "RH1", operator, key, target, value, "test",
                             clock_ns=(lambda: t_ns) if t_ns is not None else time.time_ns)
        if not sign:
            cmd = dataclasses.replace(cmd, key_id="", sig_alg="", signature="")
        return dataclasses.replace(cmd, **over) if over else cmd

    def send(self, cmd: MachineCommand) -> CommandResult:
        """Publish ``cmd``, return the new CommandResult for it (a replay gets another one)."""

        def mine() -> list[CommandResult]:
            return [r for r in self.got.of(CommandResult) if r.command_id == cmd.command_id]

        n = len(mine())
        self.bus.put(cmd, urgent=True, block=True)  # as the dashboard and `command send` do
        assert wait_until(lambda: len(mine()) > n, WAIT_S), f"no result for {cmd}"
        return mine()[n]

    def audit_rows(self, command_id: str) -> list[dict[str, Any]]:
        return [r for r in pa.read_rows(self.audit_path) if r["command_id"] == command_id]

    def plc(self, *names: str) -> dict[str, Any]:
        """The simulator's nodes now, read by an independent asyncua client (a reader user)."""

        async def read() -> dict[str, Any]:
            client = Client(self.site.plc.machines[0].endpoint, timeout=10)
            cert = sec.load_cert(self.pki.site.client)
            client.application_uri = sec.application_uri(cert)
            await client.set_security(sec.POLICIES["Basic256Sha256"], str(self.pki.site.client),
                                      str(self.pki.site.client_key),
                                      mode=sec.MODES["SignAndEncrypt"])  # fmt: skip
            client.set_user(READER)
            client.set_password(READER_PASSWORD)
            async with client:
                out = {}
                ns = await client.get_namespace_index(DEFAULT_NAMESPACE_URI)
                for n in names:
                    node = client.get_node(f"ns={ns};s=RH1.{BY_NAME[n].path}")
                    out[n] = await node.read_value()
                return out

        return asyncio.run(read())


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = Rig(tmp_path_factory.mktemp("commands"))
    try:
        r.start()
        yield r
    finally:
        r.close()


SPEED = "cutter_speed_setpoint_rpm"


@pytest.mark.integration
def test_accepted_command_is_written_read_back_and_audited(rig: Rig) -> None:
    before = rig.plc(SPEED)[SPEED]
    cmd = rig.command(value=before + 4.0)
    res = rig.send(cmd)
    assert (res.status, res.check) == ("executed", ""), res.message
    assert str(before + 4.0) in res.message
    assert rig.plc(SPEED)[SPEED] == before + 4.0
    (row,) = rig.audit_rows(cmd.command_id)
    assert (row["outcome"], row["check_name"], row["operator"], row["authenticated"]) == (
        "executed", "", "alice", 1)
    assert row["key_id"] == rig.keys["alice"][1] and row["read_back_json"] == str(before + 4.0)


def _refusals(rig: Rig, cur: float) -> list[tuple[str, MachineCommand]]:
    now = time.time_ns()
    forged = rig.command(value=cur + 1.0)
    return [
        ("unsigned", rig.command(value=cur + 1.0, sign=False)),
        ("bad_signature", dataclasses.replace(forged, value=cur + 2.0)),  # altered after signing
        ("bad_signature", rig.command(key_of="mallory", value=cur + 1.0,
                                      key_id=rig.keys["alice"][1])),  # forged with another key
        ("unknown_operator", rig.command("mallory", value=cur + 1.0)),
        ("unknown_key", rig.command(key_of="carol", value=cur + 1.0,
                                    key_id=rig.keys["carol"][1])),  # carol's key, alice's name
        ("not_authorised", rig.command("carol", value=cur + 1.0)),  # a key, no role
        ("not_authorised", rig.command("bob", value=cur + 1.0)),  # safety role: stops only
        ("unknown_target", rig.command(target="boom_swing_deg", value=cur + 1.0)),
        ("out_of_range", rig.command(value=61.0)),
        ("out_of_range", rig.command(value=19.0)),
        ("rate_of_change", rig.command(value=cur - 15.0)),
        ("stale", rig.command(value=cur + 1.0, t_ns=now - 60 * 10**9)),
        ("future", rig.command(value=cur + 1.0, t_ns=now + 60 * 10**9)),
    ]


@pytest.mark.integration
def test_every_refusal_is_answered_audited_and_never_reaches_the_plc(rig: Rig) -> None:
    cur = rig.plc(SPEED)[SPEED]
    for check, cmd in _refusals(rig, cur):
        res = rig.send(cmd)
        assert (res.status, res.check) == ("rejected", check), (check, res.message)
        assert res.message.startswith(f"{check}: ")
        (row,) = rig.audit_rows(cmd.command_id)
        assert (row["outcome"], row["check_name"], row["operator"]) == ("rejected", check,
                                                                        cmd.operator)
        assert rig.plc(SPEED)[SPEED] == cur, f"{check} reached the PLC"


@pytest.mark.integration
def test_replay_refused_also_after_a_collector_restart(rig: Rig) -> None:
    stop = rig.command("bob", "stop_cutting", True)
    assert rig.send(stop).status == "executed"
    assert rig.plc("stop_cutting")["stop_cutting"] is True
    # the cutter is released again by alice, then bob's old stop is replayed
    assert rig.send(rig.command("alice", "start_cutting", True)).status == "executed"
    assert rig.plc("stop_cutting")["stop_cutting"] is False
    res = rig.send(stop)
    assert (res.status, res.check) == ("rejected", "replayed")
    rig.restart_collector()
    res = rig.send(stop)
    assert (res.status, res.check) == ("rejected", "replayed"), res.message
    assert rig.plc("stop_cutting")["stop_cutting"] is False  # the replay did not stop it
    rows = rig.audit_rows(stop.command_id)
    assert [(r["outcome"], r["check_name"]) for r in rows] == [
        ("executed", ""), ("rejected", "replayed"), ("rejected", "replayed")]


def _wait_plc(rig: Rig, name: str, value: Any) -> None:
    assert wait_until(lambda: rig.plc(name)[name] == value, WAIT_S), (name, value)


@pytest.mark.integration
@pytest.mark.parametrize("interlock", ["estop", "methane", "fault", "unknown"])
def test_interlocks_refuse_motion_but_never_a_stop(rig: Rig, interlock: str) -> None:
    assert rig.send(rig.command("bob", "stop_cutting", True)).status == "executed"
    travel = rig.plc("travel_speed_setpoint_mps")["travel_speed_setpoint_mps"]
    if interlock == "estop":
        rig.sim.set_emergency_stop("RH1", True)
        _wait_plc(rig, "emergency_stop", True)
    elif interlock == "methane":
        rig.sim.override("RH1", "methane_pct", 1.5)
        _wait_plc(rig, "methane_pct", 1.5)
    elif interlock == "fault":
        rig.sim.inject_fault("RH1", 42)
        _wait_plc(rig, "fault_code", 42)
    else:  # the methane sensor fails: fail safe, no motion without knowing the gas
        rig.sim.set_status("RH1", "methane_pct", ua.StatusCodes.BadSensorFailure)
        assert wait_until(lambda: rig.sim.value("RH1", "methane_pct") is None, WAIT_S)
    try:
        for cmd in (rig.command("alice", "start_cutting", True),
                    rig.command("alice", "travel_speed_setpoint", round(travel + 0.01, 3))):
            res = rig.send(cmd)
            assert (res.status, res.check) == ("rejected", f"interlock_{interlock}"), res.message
            (row,) = rig.audit_rows(cmd.command_id)
            assert row["check_name"] == f"interlock_{interlock}"
        assert rig.plc("stop_cutting", "travel_speed_setpoint_mps") == {
            "stop_cutting": True, "travel_speed_setpoint_mps": travel}
        # a stop is always allowed; so is acknowledging the fault (which clears it)
        assert rig.send(rig.command("bob", "stop_cutting", True)).status == "executed"
        ack = rig.send(rig.command("bob", "ack_fault", True))
        assert ack.status == "executed", ack.message
        if interlock == "fault":
            _wait_plc(rig, "fault_code", 0)
    finally:
        rig.sim.set_emergency_stop("RH1", False)
        rig.sim.override("RH1", "methane_pct", None)
        rig.sim.inject_fault("RH1", 0)
        rig.sim.set_status("RH1", "methane_pct", None)
    assert wait_until(lambda: rig.plc("emergency_stop", "methane_pct", "fault_code")
                      == {"emergency_stop": False, "methane_pct": pytest.approx(0.3, abs=0.2),
                          "fault_code": 0}, WAIT_S)  # fmt: skip


@pytest.mark.integration
def test_commands_and_results_reach_the_twin_store(rig: Rig) -> None:
    import sqlite3

    ok = rig.command("bob", "stop_cutting", True)
    bad = rig.command(value=61.0)
    assert rig.send(ok).status == "executed" and rig.send(bad).check == "out_of_range"

    def rows() -> dict[str, tuple[str, str, str]]:
        db = sqlite3.connect(rig.site.store.sqlite_path)
        try:
            got = db.execute(
                "SELECT c.command_id, c.operator, r.status, r.message FROM machine_command c"
                " JOIN command_result r ON r.command_id = c.command_id"
                " WHERE c.command_id IN (?, ?)", (ok.command_id, bad.command_id)).fetchall()
        except sqlite3.OperationalError:  # tables not created yet
            return {}
        finally:
            db.close()
        return {cid: (op, status, msg) for cid, op, status, msg in got}

    assert wait_until(lambda: len(rows()) == 2, WAIT_S), rows()
    got = rows()
    assert got[ok.command_id][:2] == ("bob", "executed")
    assert got[bad.command_id][:2] == ("alice", "rejected")
    assert got[bad.command_id][2].startswith("out_of_range: ")


@pytest.mark.integration
def test_health_counts_every_refusal_reason(rig: Rig) -> None:
    def latest() -> dict[str, int]:
        hs = [h for h in rig.got.of(Health) if h.service == "plc-collector"]
        return hs[-1].counters if hs else {}

    res = rig.send(rig.command(sign=False))
    assert res.check == "unsigned"
    assert wait_until(lambda: latest().get("commands.rejected.unsigned", 0) >= 1, WAIT_S)
    c = latest()
    assert all(f"commands.rejected.{k}" in c for k in pcmd.CHECKS)  # every reason reported
    assert c["commands.rejected"] >= c["commands.rejected.unsigned"]


@pytest.mark.integration
def test_cli_keygen_and_send(rig: Rig, tmp_path: Path) -> None:
    out = io.StringIO()
    with redirect_stdout(out):
        rc = cli.main(["command", "keygen", "--operator", "dave", "--out",
                       str(tmp_path / "dave.pem")])  # fmt: skip
    assert rc == 0 and stat.S_IMODE(os.stat(tmp_path / "dave.pem").st_mode) == 0o600
    assert "dave dave-" in out.getvalue()
    before = rig.plc(SPEED)[SPEED]
    argv = ["command", "send", "--config", str(rig.site_path), "--operator", "alice",
            "--key", str(rig.tmp / "keys" / "alice.pem"), "--machine", "RH1",
            "--target", "cutting_head_speed_setpoint", "--value", str(before - 2.0),
            "--reason", "cli test"]  # fmt: skip
    out = io.StringIO()
    with redirect_stdout(out):
        rc = cli.main(argv)
    res = CommandResult.from_json(out.getvalue().strip())
    assert (rc, res.status) == (0, "executed"), out.getvalue()
    assert rig.plc(SPEED)[SPEED] == before - 2.0
    # dave's key is not on the site: refused, non-zero exit
    argv[argv.index("--operator") + 1] = "dave"
    argv[argv.index("--key") + 1] = str(tmp_path / "dave.pem")
    out = io.StringIO()
    with redirect_stdout(out):
        rc = cli.main(argv)
    assert rc == cli.EXIT_COMMAND["rejected"]
    assert CommandResult.from_json(out.getvalue().strip()).check == "unknown_operator"
    assert rig.plc(SPEED)[SPEED] == before - 2.0

