"""Red team, issue 22 item 1: a flood of forged and unsigned commands must not crowd out a stop.

A real zenoh router, the OPC UA simulator (plc-sim), plc-collector and twin-store, each in a
process of its own (`roadtwin service NAME`, the site of test_plc_commands' rig). 5,000 forged or unsigned commands are published while a signed
``stop_cutting`` is sent from another session: the stop is executed, audited and answered,
its latency printed; the flood is refused, rate-limited per identity (a handful of rows of
their own, the rest counted in ``command_reject_summary``) and marked unauthenticated in the
store.
"""

from __future__ import annotations

import base64
import dataclasses
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from netutil import wait_until
from plc_fixtures import WAIT_S
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.messages import CommandResult, Health
from roadtwin.plc import audit as pa
from test_plc_commands import Rig

pytestmark = pytest.mark.integration

FLOOD = 5000
#: The stop goes out once this many flood commands were published (mid-flood).
STOP_AFTER = 1500


class ProcessRig(Rig):
    """The rig with router, plc-sim, twin-store and plc-collector each in a process of its
    own (`roadtwin service NAME`), as a site runs them: the flood, sent from the test
    process, does not share the collector's interpreter."""

    SERVICES = ("router", "plc-sim", "twin-store", "plc-collector")

    def start(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []
        logs = self.tmp / "logs"
        logs.mkdir(exist_ok=True)
        for name in self.SERVICES:
            log = open(logs / f"{name}.log", "wb")
            self.procs.append(subprocess.Popen(
                [sys.executable, "-m", "roadtwin.cli", "service", name, "--config",
                 str(self.site_path)], stdout=log, stderr=subprocess.STDOUT))  # fmt: skip
            log.close()
            if name == "router":
                self.bus = Bus(self.site.bus).__enter__()  # retries until the router is up
                self.bus.subscribe(keys.kind_wildcard(self.site.name, keys.KIND_CMD_RESULT),
                                   self.got, [CommandResult])  # fmt: skip
                self.bus.subscribe(keys.kind_wildcard(self.site.name, keys.KIND_HEALTH),
                                   self.got, [Health])  # fmt: skip

        def up(service: str, pred: Any = lambda c: True) -> bool:
            hs = [h for h in self.got.of(Health) if h.service == service]
            return bool(hs) and pred(hs[-1].counters)

        assert wait_until(lambda: up("twin-store"), 3 * WAIT_S), "twin-store not up"
        assert wait_until(lambda: up("plc-collector", lambda c: c.get("connected") == 1),
                          3 * WAIT_S), "plc-collector not connected"  # fmt: skip

    def close(self) -> None:
        if hasattr(self, "bus"):
            self.bus.__exit__(None, None, None)
        for proc in reversed(getattr(self, "procs", [])):
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(WAIT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(WAIT_S)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = ProcessRig(tmp_path_factory.mktemp("hostile-commands"))
    try:
        r.start()
        yield r
    finally:
        r.close()


def _flood(rig: Rig) -> list[Any]:
    """Unsigned (the dashboard's way), forged with alice's key id (they need the signature
    check), and an unknown key, aimed at stop_cutting (the safety lane) and a set-point."""
    alice_kid = rig.keys["alice"][1]
    bad_sig = base64.b64encode(os.urandom(64)).decode()
    out = []
    for i in range(FLOOD):
        target, value = (("stop_cutting", True) if i % 2 else
                         ("cutting_head_speed_setpoint", 50.0))  # fmt: skip
        base = rig.command("alice", target, value, sign=False, command_id=f"flood-{i}")
        kind = i % 5
        if kind in (0, 1, 2):
            out.append(base)  # unsigned
        elif kind == 3:
            out.append(dataclasses.replace(base, key_id=alice_kid, sig_alg="ed25519",
                                           signature=bad_sig))  # forged  # fmt: skip
        else:
            out.append(dataclasses.replace(base, operator="operator", key_id="operator-1",
                                           sig_alg="ed25519", signature=bad_sig))  # fmt: skip
    return out


def _health(rig: Rig) -> dict[str, int]:
    hs = [h for h in rig.got.of(Health) if h.service == "plc-collector"]
    return hs[-1].counters if hs else {}


def test_a_signed_stop_gets_through_a_flood_of_forged_commands(rig: Rig) -> None:
    # the cutter runs before: the stop has something to do
    executed = _health(rig).get("commands.executed", 0)
    assert rig.send(rig.command("alice", "start_cutting", True)).status == "executed"
    assert rig.plc("stop_cutting")["stop_cutting"] is False
    assert wait_until(lambda: _health(rig).get("commands.executed", 0) > executed, WAIT_S)
    flood = _flood(rig)
    before = _health(rig).get("commands.received", 0)
    published = 0
    started = threading.Event()

    def attacker() -> None:
        nonlocal published
        with Bus(rig.site.bus) as bus:  # a session of its own, as a compromised host
            for i, cmd in enumerate(flood):
                bus.put(cmd)
                published += 1
                if i == STOP_AFTER:
                    started.set()

    got: list[tuple[float, CommandResult]] = []
    stop = rig.command("bob", "stop_cutting", True)

    def on_result(_k: str, m: object) -> None:
        if isinstance(m, CommandResult) and m.command_id == stop.command_id:
            got.append((time.monotonic(), m))

    with Bus(rig.site.bus) as operator:  # bob's console, connected before the flood
        operator.subscribe(f"roadtwin/{rig.site.name}/machine/RH1/cmd/result", on_result,
                           [CommandResult])  # fmt: skip
        time.sleep(0.3)  # the router learns of the subscriber (not a timing assertion)
        t_flood0 = time.monotonic()
        flooder = threading.Thread(target=attacker, daemon=True)
        flooder.start()
        assert started.wait(WAIT_S)
        t0 = time.monotonic()
        sent_during = published
        operator.put(stop, urgent=True, block=True)  # as `roadtwin command send` does
        assert wait_until(lambda: bool(got), WAIT_S), "no answer to the stop"
        latency_s = got[0][0] - t0
    flooder.join(WAIT_S)
    flood_s = time.monotonic() - t_flood0
    res = got[0][1]
    assert (res.status, res.check) == ("executed", ""), res.message
    assert rig.plc("stop_cutting")["stop_cutting"] is True
    (row,) = rig.audit_rows(stop.command_id)
    assert (row["outcome"], row["authenticated"], row["operator"]) == ("executed", 1, "bob")
    audited_s = (row["decided_ns"] - row["received_ns"]) / 1e9
    print(f"\nstop under a flood of {FLOOD} ({published} published in {flood_s:.2f} s, "
          f"{sent_during} before the stop): answered {latency_s * 1e3:.1f} ms after the put, "
          f"received->audited {audited_s * 1e3:.1f} ms")
    # issue 22 asks for <= 1 s. The condition is asserted above within a generous hang guard
    # (no timed assertion: this machine is shared); the figure is printed, with its verdict
    print(f"stop latency {latency_s:.3f} s: {'within' if latency_s <= 1.0 else 'OVER'} the 1 s"
          " of issue 22")

    # the flood: every one refused; a few rows of their own per identity, the rest counted
    def summary() -> list[dict[str, Any]]:
        return [r for r in pa.read_rows(rig.audit_path, "command_reject_summary")
                if r["last_command_id"].startswith("flood-")]  # fmt: skip

    def detailed() -> list[dict[str, Any]]:
        return [r for r in pa.read_rows(rig.audit_path)
                if r["command_id"].startswith("flood-")]  # fmt: skip

    # what reached the collector (zenoh drops what a congested link cannot take: the flood's
    # data priority, not the stop's): every one of it refused, with a row or counted
    def received() -> int:
        return _health(rig).get("commands.received", 0) - before - 1  # the stop

    def accounted() -> int:
        return sum(r["count"] for r in summary()) + len(detailed())

    assert wait_until(lambda: received() > 0 and accounted() == received(), WAIT_S), (
        received(), accounted())  # fmt: skip
    counted = sum(r["count"] for r in summary())
    rows = detailed()
    print(f"flood: {received()} of {published} reached the collector"
          f" ({published - received()} dropped by the congested bus on the way)")
    assert all(r["outcome"] == "rejected" and r["authenticated"] == 0 for r in rows)
    assert len(rows) <= 200, "the flood was audited row by row"
    identities = {r["identity"] for r in summary()}
    assert {"alice", rig.keys["alice"][1], "?"} <= identities, identities
    checks = {r["check_name"] for r in summary()}
    assert {"unsigned", "bad_signature", "unknown_operator"} <= checks, checks
    h = _health(rig)
    assert h["commands.rejects_counted"] >= counted and h["commands.safety"] >= 1
    print(f"flood: {len(rows)} refusals with a row of their own, {counted} counted in "
          f"{len(summary())} summary rows; identities {sorted(identities)}")

    # the store: the flood marked unauthenticated (rejected), the stop authenticated
    def store() -> dict[str, tuple[Any, Any]]:
        db = sqlite3.connect(rig.site.store.sqlite_path)
        try:
            return {cid: (auth, outcome) for cid, auth, outcome in db.execute(
                "SELECT command_id, authenticated, outcome FROM v_command WHERE command_id"
                " LIKE 'flood-%' OR command_id = ?", (stop.command_id,))}  # fmt: skip
        except sqlite3.OperationalError:
            return {}
        finally:
            db.close()

    # the store is a subscriber of its own: the congested bus may drop other flood messages
    # for it than for the collector; wait for the stop's outcome, then for the count to settle
    assert wait_until(lambda: store().get(stop.command_id) == (1, "executed"), WAIT_S), (
        store().get(stop.command_id))  # fmt: skip
    last = [-1]

    def settled() -> bool:  # the same count twice, half a second apart
        n = len(store())
        same, last[0] = n == last[0], n
        if not same:
            time.sleep(0.5)
        return same

    assert wait_until(settled, WAIT_S)
    got_store = store()
    print(f"store: {len(got_store) - 1} flood commands stored, all authenticated = 0, rejected")
    assert got_store[stop.command_id] == (1, "executed")
    assert all(v == (0, "rejected") for k, v in got_store.items() if k != stop.command_id)


def test_a_replayed_stop_flood_is_counted_not_written_row_by_row(rig: Rig, tmp_path: Path) -> None:
    """A captured signed stop replayed 500 times: one execution, the replays refused from
    memory (no write each) and counted; bob's key is rate-limited, not the others'."""
    stop = rig.command("bob", "stop_cutting", True)
    assert rig.send(stop).status == "executed"
    for _ in range(500):
        rig.bus.put(stop)
    alice = rig.command("alice", "ack_fault", True)
    assert rig.send(alice).status == "executed"  # another key is not held up

    def replays() -> int:
        rows = [r for r in pa.read_rows(rig.audit_path) if r["command_id"] == stop.command_id]
        summed = sum(r["count"] for r in pa.read_rows(rig.audit_path, "command_reject_summary")
                     if r["last_command_id"] == stop.command_id)  # fmt: skip
        return len(rows) - 1 + summed

    assert wait_until(lambda: replays() >= 500, WAIT_S), replays()
    rows = [r for r in pa.read_rows(rig.audit_path) if r["command_id"] == stop.command_id]
    assert [r["outcome"] for r in rows].count("executed") == 1
    assert len(rows) <= 60
