"""Capacity (issue 24) on real parts: a zenoh router and the services as processes, real UDP
from the load generator (roadtwin.sim.loadgen, its own sockets, one per anchor).

- two locators with disjoint tag shards: every tag's fixes arrive, each (tag, seq) once;
- a locator killed: the other reports its tags as served by nobody and, with takeover,
  locates them itself;
- uwb-ingest on two processes (SO_REUSEPORT, assembly sharded by tag): every blink sent
  arrives as exactly one frame;
- overload: a slow ingest sheds stale datagrams, says "degraded" (overloaded, with the lag),
  and publishes fresh frames again once the burst is over.
"""

from __future__ import annotations

import signal
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from netutil import until, wait_until
from roadtwin.bus import Bus
from roadtwin.config import load_site
from roadtwin.locator.shard import locator_plan
from roadtwin.messages import Health, Message, TagFix, TdoaFrame
from roadtwin.sharding import shard_of, shard_tags
from roadtwin.sim import loadgen
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.site import Scenario, many_tags
from roadtwin.up import Stack, dump_toml, instance_site_file, write_local_site

pytestmark = pytest.mark.integration

WAIT_S = 60.0


def _site(tmp: Path, scenario: Scenario, overrides: dict) -> Path:
    data = {
        "site": {"name": "cap"},
        "anchors": [{"id": a.id, "position_m": list(a.position)} for a in scenario.anchors],
        "machines": [
            {"id": m.id, "tags": {t: list(p) for t, p in m.tags.items()}} for m in scenario.machines
        ],
        "bus": {"mode": "client", "connect": ["tcp/127.0.0.1:1"]},
    }
    tmp.mkdir(parents=True, exist_ok=True)
    base = tmp / "base.toml"
    base.write_text(dump_toml(data), encoding="utf-8")
    ov = {"ingest": {"health_interval_s": 0.5, "clock_epoch_unix_ns": time.time_ns() - 10**9},
          "locator": {"health_interval_s": 0.5, "filter": "kf"}}  # fmt: skip
    for k, v in overrides.items():
        ov.setdefault(k, {}).update(v)
    return write_local_site(tmp / "site.toml", tmp / "var", base=base, overrides=ov)


def _start(stack: Stack, names: list[str]) -> None:
    """Start the services and wait for each one's first Health: `up` starts them all at once
    (issue 22), but these tests send UDP, which nobody recovers if ingest is not bound yet."""
    stack.start_services(names)
    for proc in stack.procs:
        if proc.name != "router":
            assert stack.wait_health(proc, WAIT_S), f"{proc.name}: no Health"


class Sink:
    """Everything on roadtwin/cap/** seen by a client session."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.fixes: list[TagFix] = []
        self.frames: list[TdoaFrame] = []
        self.health: dict[tuple[str, str], Health] = {}
        self.reports: dict[tuple[str, str], list[dict[str, int]]] = {}

    def __call__(self, _key: str, msg: Message) -> None:
        with self.lock:
            if isinstance(msg, TagFix):
                self.fixes.append(msg)
            elif isinstance(msg, TdoaFrame):
                self.frames.append(msg)
            elif isinstance(msg, Health):
                self.health[(msg.service, msg.instance)] = msg
                self.reports.setdefault((msg.service, msg.instance), []).append(msg.counters)

    def counter(self, service: str, instance: str, name: str) -> int:
        with self.lock:
            h = self.health.get((service, instance))
            return -1 if h is None else int(h.counters.get(name, -1))

    def settled(self, service: str, instances: list[str], name: str) -> Callable[[], bool]:
        """A predicate: from now on, every instance has sent two Health reports in a row with
        the same counter ``name``: it stopped moving, the work it counts is done (and what it
        published before that Health has arrived)."""
        with self.lock:
            start = {i: len(self.reports.get((service, i), [])) for i in instances}

        def done() -> bool:
            with self.lock:
                seen = {i: self.reports.get((service, i), [])[start[i]:] for i in instances}
            return all(len(r) >= 2 and name in r[-1] and r[-1][name] == r[-2].get(name)
                       for r in seen.values())  # fmt: skip

        return done


def _send(site_path: Path, scenario: Scenario, seconds: float, stop: threading.Event | None = None,
          seq_offset: int = 0):
    site = load_site(site_path)
    load = loadgen.prepare_for_site(site, seconds, scenario=scenario, channel=ChannelConfig.los(),
                                    seq_offset=seq_offset)  # fmt: skip
    return load, loadgen.send(load, loadgen.target_of(site), stop)


#: The measured run's sequence numbers start here; a warm-up run (seq 0 ..) goes first.
MEASURED_SEQ = 100


def _warm_up(site_path: Path, scenario: Scenario, seen: Callable[[], set[str]]) -> None:
    """One second of blinks until every tag has been seen once: the services declare a
    publisher per key at its first message, and a put before the router has told the new
    publisher of the subscribers is not delivered (zenoh matching), so the measured run
    starts with every publisher matched."""
    tags = set(load_site(site_path).tags)
    _send(site_path, scenario, 1.0)
    assert wait_until(lambda: seen() >= tags, WAIT_S), tags - seen()


def test_shard_split_is_stable_disjoint_and_keeps_machines_together() -> None:
    tags = [f"M{m:04d}{t}" for m in range(40) for t in "EFG"]
    mo = {t: t[:5] for t in tags}
    parts = [shard_tags(tags, mo, i, 3) for i in range(3)]
    assert sum(len(p) for p in parts) == len(tags) and frozenset().union(*parts) == set(tags)
    assert all(p for p in parts)  # each shard has work
    for p in parts:  # the tags of a machine stay together
        assert {t[:5] for t in p}.isdisjoint({t[:5] for q in parts if q is not p for t in q})
    assert shard_of("M0001", 3) == shard_of("M0001", 3) == 2 - (2 - shard_of("M0001", 3))


def test_two_locators_own_disjoint_tags_and_every_fix_arrives_once(tmp_path: Path) -> None:
    sc = many_tags(12, site="paper_lab")
    site_path = _site(tmp_path, sc, {"locator": {"shards": 2}})
    site = load_site(site_path)
    plans = [locator_plan(load_site(instance_site_file(site_path, f"locator@shard{i}")))
             for i in range(2)]  # fmt: skip
    assert plans[0] and plans[1] and not plans[0].own & plans[1].own
    assert plans[0].own | plans[1].own == set(site.tags)
    sink = Sink()
    with Stack(site_path) as stack:
        _start(stack, ["router", "locator@shard0", "locator@shard1", "uwb-ingest"])
        with Bus(site.bus).open() as bus:
            bus.subscribe("roadtwin/cap/**", sink)
            _warm_up(site_path, sc, lambda: {f.tag for f in list(sink.fixes)})
            load, _sent = _send(site_path, sc, 3.0, seq_offset=MEASURED_SEQ)
            blinks = sum(load.blinks.values())

            def measured() -> list[TagFix]:
                with sink.lock:
                    return [f for f in sink.fixes if f.seq >= MEASURED_SEQ]

            assert wait_until(lambda: len(measured()) >= 0.95 * blinks, WAIT_S), len(measured())
            # the locators are done: anything duplicated was published, and has arrived
            until(sink.settled("locator", ["shard0", "shard1"], "fixes_published"),
                  "the locators' fixes_published never stopped moving", WAIT_S)  # fmt: skip
            published = [sink.counter("locator", f"shard{i}", "fixes_published") for i in range(2)]
            conflicts = [sink.counter("locator", f"shard{i}", "shard_conflicts") for i in range(2)]
        assert stack.stop(), [(p.name, p.popen.returncode, p.killed) for p in stack.procs]
    with sink.lock:
        keys = [(f.tag, f.seq) for f in sink.fixes]
    assert len(keys) == len(set(keys)), "a fix arrived twice"
    keys = [k for k in keys if k[1] >= MEASURED_SEQ]
    assert {t for t, _ in keys} == set(site.tags)
    assert all(p > 0 for p in published) and conflicts == [0, 0]
    by_tag: dict[str, int] = {}
    for t, _ in keys:
        by_tag[t] = by_tag.get(t, 0) + 1
    assert all(by_tag[t] >= 0.9 * load.blinks[t] for t in site.tags), by_tag


def test_a_killed_locator_is_reported_and_its_tags_taken_over(tmp_path: Path) -> None:
    sc = many_tags(12, site="paper_lab")
    site_path = _site(tmp_path, sc, {"locator": {"shards": 2, "takeover": True}})
    site = load_site(site_path)
    gone = locator_plan(load_site(instance_site_file(site_path, "locator@shard1")))
    assert gone is not None and gone.own
    sink = Sink()
    stop = threading.Event()
    with Stack(site_path) as stack:
        _start(stack, ["router", "locator@shard0", "locator@shard1", "uwb-ingest"])
        with Bus(site.bus).open() as bus:
            bus.subscribe("roadtwin/cap/**", sink)
            sender = threading.Thread(target=_send, args=(site_path, sc, 40.0, stop))
            sender.start()
            try:
                assert wait_until(lambda: {f.tag for f in list(sink.fixes)} == set(site.tags),
                                  WAIT_S)  # fmt: skip
                victim = next(p for p in stack.procs if p.name == "locator@shard1")
                victim.popen.send_signal(signal.SIGKILL)
                victim.popen.wait(10)
                victim.handled = True
                killed_ns = time.time_ns()
                # reported: shard0 sees its neighbour's tags served by nobody ...
                assert wait_until(lambda: sink.counter("locator", "shard0", "tags_taken_over")
                                  == len(gone.own), WAIT_S)  # fmt: skip
                # ... and, taking over, locates them itself
                assert wait_until(lambda: {f.tag for f in list(sink.fixes) if f.t_ns > killed_ns
                                           and f.tag in gone.own} == gone.own, WAIT_S)  # fmt: skip
                with sink.lock:
                    h = sink.health[("locator", "shard0")]
                assert h.counters["shard_conflicts"] == 0
            finally:
                stop.set()
                sender.join(WAIT_S)
        stack.stop()


def test_ingest_on_two_processes_loses_nothing(tmp_path: Path) -> None:
    sc = many_tags(12)  # the roadway: 21 anchors, so the kernel spreads them over both
    site_path = _site(tmp_path, sc, {"ingest": {"processes": 2}})
    site = load_site(site_path)
    sink = Sink()
    with Stack(site_path) as stack:
        _start(stack, ["router", "uwb-ingest@shard0", "uwb-ingest@shard1"])
        with Bus(site.bus).open() as bus:
            bus.subscribe("roadtwin/cap/**", sink)
            _warm_up(site_path, sc, lambda: {f.tag for f in list(sink.frames)})
            until(sink.settled("uwb-ingest", ["shard0", "shard1"], "datagrams_received"),
                  "the warm-up's datagrams were never all counted", WAIT_S)  # fmt: skip
            before = sum(max(sink.counter("uwb-ingest", f"shard{i}", "datagrams_received"), 0)
                         for i in range(2))  # fmt: skip
            load, sent = _send(site_path, sc, 3.0, seq_offset=MEASURED_SEQ)
            blinks = sum(load.blinks.values())
            assert sent.send_errors == 0

            def measured() -> list[TdoaFrame]:
                with sink.lock:
                    return [f for f in sink.frames if f.seq >= MEASURED_SEQ]

            assert wait_until(lambda: len(measured()) >= blinks, WAIT_S), (len(measured()), blinks)
            # the shards are done: a frame emitted twice was emitted, and has arrived
            until(sink.settled("uwb-ingest", ["shard0", "shard1"], "frames_emitted"),
                  "the ingest shards' frames_emitted never stopped moving", WAIT_S)  # fmt: skip

            def settled() -> bool:
                return sum(max(sink.counter("uwb-ingest", f"shard{i}", "datagrams_received"), 0)
                           for i in range(2)) >= before + sent.datagrams  # fmt: skip

            assert wait_until(settled, WAIT_S)
            forwarded = [sink.counter("uwb-ingest", f"shard{i}", "datagrams_forwarded")
                         for i in range(2)]  # fmt: skip
            received = [sink.counter("uwb-ingest", f"shard{i}", "datagrams_received")
                        for i in range(2)]  # fmt: skip
        assert stack.stop(), [(p.name, p.popen.returncode, p.killed) for p in stack.procs]
    with sink.lock:
        keys = [(f.tag, f.seq) for f in sink.frames]
    assert len(keys) == len(set(keys))  # no frame twice
    assert len([k for k in keys if k[1] >= MEASURED_SEQ]) == blinks  # and none lost
    assert all(r > 0 for r in received), received  # both processes took datagrams
    assert sum(forwarded) > 0  # and handed the other shard's on


def test_overloaded_ingest_sheds_stale_datagrams_and_recovers() -> None:
    from roadtwin.uwb_ingest.assembly import AssemblerConfig
    from roadtwin.uwb_ingest.service import IngestServer, IngestSettings
    from roadtwin.uwb_wire import AnchorReport, encode

    anchors = ("A", "B", "C", "D")
    pos = ((0.0, 0.0, 2.8), (5.0, 0.0, 0.3), (5.0, 3.0, 2.8), (0.0, 3.0, 0.3))
    epoch = time.time_ns()
    asm = AssemblerConfig(site="lab", anchors=anchors, anchor_positions_m=pos,
                          tags=frozenset({"E"}), blink_timeout_ms=20.0,
                          clock_epoch_unix_ns=epoch)  # fmt: skip
    settings = IngestSettings(asm, udp_port=0, health_interval_s=0.2, max_lag_ms=100.0,
                              batch_datagrams=8)  # fmt: skip
    slow = threading.Event()
    slow.set()
    got: list[Message] = []

    def publish(msg: Message) -> None:
        if isinstance(msg, TdoaFrame) and slow.is_set():
            time.sleep(0.05)  # a publisher that cannot keep up
        got.append(msg)

    server = IngestServer(settings, publish)
    addr = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    loop.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def blink(seq: int) -> None:
        t_ps = (time.time_ns() - epoch) * 1000
        for k, a in enumerate(anchors):
            tx.sendto(encode([AnchorReport("E", seq, a, t_ps + k * 1000)]), addr)

    try:
        for seq in range(300):  # a burst: 300 blinks at once, the publisher needs 15 s
            blink(seq)
        assert wait_until(lambda: server.counters["shed_stale"] > 0, WAIT_S)
        assert wait_until(lambda: any(isinstance(m, Health) and m.status == "degraded"
                                      and m.reason == "overloaded" for m in list(got)), WAIT_S)  # fmt: skip
        slow.clear()  # the burst is over: the publisher keeps up again
        assert wait_until(lambda: server.counters["datagrams_received"] == 1200, WAIT_S)
        n_before = sum(isinstance(m, TdoaFrame) for m in list(got))
        for seq in range(300, 310):
            blink(seq)
            time.sleep(0.03)
        assert wait_until(lambda: {m.seq for m in list(got) if isinstance(m, TdoaFrame)}
                          >= set(range(300, 310)), WAIT_S)  # fmt: skip
        assert wait_until(lambda: isinstance(got[-1], Health) and got[-1].status == "ok"
                          if got else False, WAIT_S)  # fmt: skip
    finally:
        stop.set()
        loop.join(10)
        server.close()
        tx.close()
    c = server.counters
    assert c["overloaded"] >= 1 and c["shed_stale"] > 0
    assert n_before + c["shed_stale"] // 4 <= 300 + 10  # shed ones never became frames
    assert c["datagrams_received"] == 1240


def test_each_shard_identity_may_publish_only_its_tags_fixes(tmp_path: Path) -> None:
    from roadtwin import keys
    from roadtwin.bus import acl

    sc = many_tags(30, site="paper_lab")
    site = load_site(_site(tmp_path, sc, {"locator": {"shards": 2, "takeover": True},
                                          "ingest": {"processes": 2}}))  # fmt: skip
    grants = {g.identity: g for g in acl.grants(site)}
    assert "locator.main" not in grants and "uwb-ingest.main" not in grants
    mo = {t: m.id for m in site.machines for t in m.tags}
    for i in range(2):
        own = shard_tags(site.tags, mo, i, 2)
        nxt = shard_tags(site.tags, mo, 1 - i, 2)
        g = grants[f"locator.shard{i}"]
        fixes = {k for k in g.publishes if k.endswith("/fix")}
        assert fixes == {keys.fix_key(site.name, t) for t in own | nxt}  # takeover: the next's
        assert set(g.claims) == {f"roadtwin/{site.name}/claim/locator/{t}/shard{i}" for t in own}
        ing = grants[f"uwb-ingest.shard{i}"]
        assert {k for k in ing.publishes if k.endswith("/tdoa")} == {
            keys.tdoa_key(site.name, t) for t in own}
    policy = acl.policy(site)
    assert any(r["id"] == "locator.shard0/read-claims" for r in policy["rules"])


def test_inbox_sheds_the_oldest_and_what_waited_too_long() -> None:
    from roadtwin.services import Inbox

    dropped: list[int] = []
    stale: list[int] = []
    box: Inbox[int] = Inbox(3, lambda: dropped.append(1), shed_oldest=True)
    for k in range(5):
        box.put(k)
    assert box.drain() == [2, 3, 4] and len(dropped) == 2  # the freshest kept
    box = Inbox(0, None, max_wait_s=0.05, on_stale=stale.append)
    box.put(1)
    time.sleep(0.1)
    box.put(2)
    assert box.take(1.0) == [2] and stale == [1] and box.pop_lag_s() >= 0.05
    # a never_stale type (pose-fusion's PLC samples) is kept however long it waited
    stale.clear()
    box = Inbox(0, None, max_wait_s=0.05, on_stale=stale.append, never_stale=(str,))
    box.put(1)
    box.put("plc")
    time.sleep(0.1)
    box.put(2)
    assert box.take(1.0) == ["plc", 2] and stale == [1]


def test_the_router_lets_a_shard_publish_its_tags_fixes_only(tmp_path: Path, router_thread) -> None:
    """Mutual TLS and the generated access control (as `roadtwin up` runs the bus): the
    identity of each locator shard may publish the fixes of its own tags, never another's."""
    import tomllib
    from importlib import resources

    import test_bus_acl as b
    from roadtwin.bus import acl
    from roadtwin.config import parse_site
    from roadtwin.security.bus_pki import create_bus_pki
    from roadtwin.up import free_port

    def site_with_shards(port: int, pki_dir: Path):
        data = tomllib.loads(resources.files("roadtwin").joinpath("data/site_default.toml")
                             .read_text("utf-8"))  # fmt: skip
        body = {"E": [0.75, 0.0, 0.0], "F": [-0.75, 0.5, 0.0], "G": [-0.75, -0.5, 0.0]}
        # crc32 puts M0001 in shard 1 and M0004 in shard 0 of 2
        data["machines"] = [{"id": "M0001", "tags": {f"M0001{t}": p for t, p in body.items()}},
                            {"id": "M0004", "tags": {f"M0004{t}": p for t, p in body.items()}}]  # fmt: skip
        data.pop("plc", None)
        data.setdefault("locator", {})["shards"] = 2
        bus = data["bus"]
        bus["connect"] = [f"tls/127.0.0.1:{port}"]
        bus["router"] = {"listen": [f"tls/127.0.0.1:{port}"], "access_control": True}
        bus["tls"] = {"root_ca_certificate": str(pki_dir / "ca.pem"),
                      "listen_certificate": str(pki_dir / "router.pem"),
                      "listen_private_key": str(pki_dir / "router.key.pem"),
                      "enable_mtls": True,
                      "connect_certificate": str(pki_dir / "{identity}.pem"),
                      "connect_private_key": str(pki_dir / "{identity}.key.pem")}  # fmt: skip
        return parse_site(data, "test-site")

    plain = site_with_shards(free_port(), tmp_path)
    assert {"locator.shard0", "locator.shard1"} <= set(acl.identities(plain))
    pki = create_bus_pki(tmp_path / "pki", plain.name, acl.identities(plain))
    site = site_with_shards(free_port(), pki.dir)
    assert shard_of("M0001", 2) == 1 and shard_of("M0004", 2) == 0
    router_thread(site, health_interval_s=0.2)
    with (
        b.client(site, "twin-store.main") as store,
        b.client(site, "locator.shard0") as s0,
        b.client(site, "locator.shard1") as s1,
    ):
        watcher = b.Watcher(store, site.name)
        b.publish_until_seen(s0, watcher, b.fix(site.name, tag="M0004E"), "shard0's own fix")
        b.publish_until_seen(s1, watcher, b.fix(site.name, tag="M0001E"), "shard1's own fix")
        b.refused_then_control(s0, [b.fix(site.name, tag="M0001F")], s1,
                               b.fix(site.name, tag="M0001F", seq=2), watcher)  # fmt: skip
        b.refused_then_control(s1, [b.fix(site.name, tag="M0004G")], s0,
                               b.fix(site.name, tag="M0004G", seq=2), watcher)  # fmt: skip


def test_two_locators_claiming_one_tag_are_reported(tmp_path: Path) -> None:
    import sys
    import tomllib

    sc = many_tags(6, site="paper_lab")
    site_path = _site(tmp_path, sc, {})
    site = load_site(site_path)
    shared = sorted(site.tags)[0]
    files = []
    for inst in ("a", "b"):
        data = tomllib.loads(site_path.read_text(encoding="utf-8"))
        data["locator"].update(instance=inst, shard_index=0, shard_tags=[shared])
        f = tmp_path / f"site.{inst}.toml"
        f.write_text(dump_toml(data), encoding="utf-8")
        files.append(f)
    sink = Sink()
    with Stack(site_path) as stack:
        _start(stack, ["router"])
        with Bus(site.bus).open() as bus:
            bus.subscribe("roadtwin/cap/**", sink)
            for inst, f in zip(("a", "b"), files, strict=True):
                stack.start(f"locator@{inst}", [sys.executable, "-m", "roadtwin.cli", "service",
                                                "locator", "--config", str(f)])  # fmt: skip

            def reported(inst: str) -> bool:
                with sink.lock:
                    h = sink.health.get(("locator", inst))
                return (h is not None and h.counters.get("shard_conflicts", 0) >= 1
                        and h.status == "degraded" and h.reason == "shard_conflict")  # fmt: skip

            assert wait_until(lambda: reported("a") and reported("b"), WAIT_S)
        stack.stop()
