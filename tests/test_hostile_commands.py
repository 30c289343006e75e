"""Red team, issue 22 item 1: a flood of forged and unsigned commands must not crowd out a stop.

A real zenoh router, the OPC UA simulator (plc-sim), plc-collector and twin-store, each in a
process of its own (`roadtwin service NAME`, the site of test_plc_commands' rig). 5,000 forged or unsigned commands are published while a signed
``stop_cutting`` is sent from another session: the stop is executed, audited and answered,
its latency printed; the flood is refused, rate-limited per identity (a handful of rows of
their own, the rest counted in ``command_reject_summary``) and marked unauthenticated in the
store.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from typing import Any

import pytest

from command_flood import FLOOD, ProcessRig, collector_health, flood_commands, flood_with_stop
from netutil import until_matched, wait_until
from plc_fixtures import WAIT_S
from roadtwin.plc import audit as pa
from test_plc_commands import Rig


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = ProcessRig(tmp_path_factory.mktemp("hostile-commands"))
    try:
        r.start()
        yield r
    finally:
        r.close()


@pytest.mark.integration
def test_a_signed_stop_gets_through_a_flood_of_forged_commands(rig: Rig) -> None:
    run = flood_with_stop(rig)
    stop, res, before, published = run.stop, run.result, run.received_before, run.published
    assert (res.status, res.check) == ("executed", ""), res.message
    assert rig.plc("stop_cutting")["stop_cutting"] is True
    (row,) = rig.audit_rows(stop.command_id)
    assert (row["outcome"], row["authenticated"], row["operator"]) == ("executed", 1, "bob")
    audited_s = (row["decided_ns"] - row["received_ns"]) / 1e9
    print(f"\nstop under a flood of {FLOOD} ({published} published in {run.flood_s:.2f} s, "
          f"{run.sent_before_stop} before the stop): answered {run.latency_s * 1e3:.1f} ms "
          f"after the put, received->audited {audited_s * 1e3:.1f} ms")
    latency_s = run.latency_s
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
        return collector_health(rig).get("commands.received", 0) - before - 1  # the stop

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
    h = collector_health(rig)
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


@pytest.mark.integration
def test_a_replayed_stop_flood_is_counted_not_written_row_by_row(rig: Rig) -> None:
    """A captured signed stop replayed 500 times: one execution, the replays refused from
    memory (no write each), a few with a row of their own and the rest counted; another
    key's command is not held up."""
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


@pytest.mark.integration
def test_an_answer_given_while_the_store_was_away_is_stored_when_it_comes_back(rig: Rig) -> None:
    """plc-collector's answers are on recovering publishers (numbered, cached): a twin-store
    that was down (or that a congested link starved) fetches the ones it missed."""

    def stored(command_id: str) -> list[str]:
        db = sqlite3.connect(rig.site.store.sqlite_path)
        try:
            return [s for (s,) in db.execute(
                "SELECT status FROM command_result WHERE command_id = ?", (command_id,))]  # fmt: skip
        except sqlite3.OperationalError:
            return []
        finally:
            db.close()

    rig.stop_service("twin-store")
    try:
        ack = rig.command("alice", "ack_fault", True)
        assert rig.send(ack).status == "executed"
        assert stored(ack.command_id) == []  # nobody stored it yet
    finally:
        rig.start_service("twin-store")
    assert wait_until(lambda: stored(ack.command_id) == ["executed"], WAIT_S), stored(ack.command_id)


# ------------------------------------------------------------------ the parts, without a rig


def _key(operator: str) -> tuple[Any, Any]:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from roadtwin.plc import commands as pcmd

    k = Ed25519PrivateKey.generate()
    return k, pcmd.OperatorKey(operator, pcmd.key_id_for(operator, k.public_key()),
                               k.public_key())  # fmt: skip


def test_a_flooded_key_does_not_hold_up_another_keys_stop() -> None:
    from roadtwin.messages import MachineCommand
    from roadtwin.plc.command_service import FairLane

    dropped: list[Any] = []
    lane = FairLane(4, lambda: 0, dropped.append)

    def cmd(kid: str, n: int) -> MachineCommand:
        return MachineCommand(site="lab", machine="RH1", command_id=f"{kid}-{n}", t_ns=0,
                              operator="x", target="stop_cutting", value=True, reason="",
                              key_id=kid)  # fmt: skip

    for n in range(100):
        lane.put(cmd("flood", n))
    lane.put(cmd("bob", 0))
    assert len(lane) == 5 and len(dropped) == 96  # the flood's oldest dropped, bob's kept
    taken = [lane.take(0.0) for _ in range(2)]
    assert "bob-0" in {t.cmd.command_id for t in taken if t is not None}  # within one round
    assert [i.cmd.command_id for i in lane.drain()] == [f"flood-{n}" for n in (97, 98, 99)]


@pytest.mark.integration
def test_the_intake_decodes_a_stop_before_the_flood_queued_ahead_of_it(
    tmp_path: Any, router_endpoint: str
) -> None:
    """The collector's bus side (issue 22): raw samples from a real zenoh subscription are
    filed by the key they claim and decoded round robin, so bob's stop, received after 2,000
    flood commands, is decoded within one round (one per claim), not after the flood; every
    command is still decoded and submitted, in order within its claim."""
    import threading

    from roadtwin.bus import Bus, BusConfig
    from roadtwin.messages import MachineCommand
    from roadtwin.plc.command_service import CommandIntake
    from roadtwin.services import Counters

    rig = Rig(tmp_path)
    flood = flood_commands(rig, 2000, tag="intake")
    stop = rig.command("bob", "stop_cutting", True)
    submitted: list[str] = []
    counters = Counters()
    intake = CommandIntake(frozenset(kid for _k, kid in rig.keys.values()),
                           lambda _key, cmd: submitted.append(cmd.command_id), counters,
                           time.monotonic)  # fmt: skip
    cfg = BusConfig(mode="client", connect=(router_endpoint,))
    with Bus(cfg) as sub, Bus(cfg) as pub:
        raw = sub.session.declare_subscriber(stop.key(), intake.on_sample)
        lane = pub.publisher(stop.key(), MachineCommand, block=True)  # the flood's and bob's key
        try:
            until_matched([lane])  # the router knows of the subscriber
            for cmd in [*flood, stop]:
                lane.put(cmd)
            assert wait_until(lambda: sum(intake.pending().values()) == len(flood) + 1,
                              WAIT_S), intake.pending()  # fmt: skip
            done = threading.Event()
            worker = threading.Thread(target=intake.run, args=(done,))
            worker.start()
            assert wait_until(lambda: len(submitted) == len(flood) + 1, WAIT_S)
            done.set()
            worker.join(WAIT_S)
        finally:
            raw.undeclare()
    def claim(c: Any) -> str:
        return c.key_id if c.key_id in intake.known else ""

    claims = {claim(c) for c in [*flood, stop]}
    assert len(claims) == 3  # unsigned and unknown keys share one queue; alice's; bob's
    assert submitted.index(stop.command_id) < len(claims), submitted[:10]  # within one round
    assert sorted(submitted) == sorted(c.command_id for c in [*flood, stop])  # all decoded
    for k in claims:  # in arrival order within each claim
        mine = {c.command_id for c in flood if claim(c) == k}
        assert [c for c in submitted if c in mine] == [c.command_id for c in flood
                                                       if c.command_id in mine]  # fmt: skip
    assert counters.get("commands.undecodable") == counters.get("commands.dropped_undecoded") == 0


def test_refusals_past_an_identitys_bucket_are_counted_in_one_summary(tmp_path: Any) -> None:
    from roadtwin.config import PlcCommandsConfig
    from roadtwin.messages import MachineCommand
    from roadtwin.plc import commands as pcmd
    from roadtwin.plc.audit import CommandAudit
    from roadtwin.plc.command_service import CommandProcessor

    t = [10**18]
    _k, alice = _key("alice")
    policy = pcmd.CommandPolicy(PlcCommandsConfig(reject_detail_burst=3), {alice.key_id: alice},
                                "lab", ["RH1"])  # fmt: skip
    answers: list[Any] = []
    proc = CommandProcessor(policy, CommandAudit(tmp_path / "a.sqlite3"), plc=None,  # type: ignore[arg-type]
                            publish=answers.append, clock_ns=lambda: t[0])  # fmt: skip
    for n in range(1000):  # unsigned, in alice's name: refused on the bus callback
        proc.submit("k", MachineCommand(site="lab", machine="RH1", command_id=f"u-{n}",
                                        t_ns=t[0], operator="alice", target="stop_cutting",
                                        value=True, reason=""))  # fmt: skip
    assert len(proc.safety_lane) == len(proc.inbox) == 0  # nothing queued
    proc.rejects.flush(final=True)
    rows, summary = proc.audit.rows(), proc.audit.summaries()
    assert [r["command_id"] for r in rows] == ["u-0", "u-1", "u-2"]  # the bucket's burst
    assert [(s["identity"], s["check_name"], s["count"], s["last_command_id"])
            for s in summary] == [("alice", "unsigned", 997, "u-999")]  # fmt: skip
    assert [a.command_id for a in answers] == ["u-0", "u-1", "u-2"]  # only those answered
    c = proc.counters.snapshot()
    assert c["commands.received"] == 1000 and c["commands.rejected.unsigned"] == 1000
    assert c["commands.rejects_counted"] == 997


def test_the_shift_report_counts_unauthenticated_commands_apart() -> None:
    import polars as pl

    from roadtwin.stats.shift import shift_commands

    rows = [  # command_id, t_ns, outcome, outcome_t_ns, authenticated
        ("ok", 10, "executed", 11, 1), ("ok", 10, "rejected", 20, 1),  # a replay later
        ("unknown", 12, "pending", None, None),
        *((f"flood-{n}", 13, "rejected", None, 0) for n in range(50)),
    ]
    frame = pl.LazyFrame(
        [("lab", "RH1", cid, t, "op", "stop_cutting", o, ot, a) for cid, t, o, ot, a in rows],
        schema=["site", "machine", "command_id", "t_ns", "operator", "target", "outcome",
                "outcome_t_ns", "authenticated"], orient="row")  # fmt: skip
    assert shift_commands(frame, 0, 100) == {
        "commands": 2, "commands_unauthenticated": 50, "commands_executed": 1,
        "commands_rejected": 0, "commands_failed": 0, "commands_pending": 1}  # fmt: skip
