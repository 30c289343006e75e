"""At-least-once on the bus (issue 22): zenoh advanced publishers and subscribers through
`roadtwin service router` with TLS, identities and the generated access-control policy.

- a recovering subscriber (twin-store's identity) that restarts gets what was published while
  it was away, from the publisher's cache, then the live stream;
- a publisher of poses (pose-fusion's identity) can serve its cache through the policy; a
  dashboard (plain reader) still gets the live stream; a recovering subscriber of an identity
  that may not recover (foxglove's) gets no history: default deny holds under ``@adv``;
- the policy allows ``@adv`` keys only under each identity's own outputs and reads.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest
import zenoh

from netutil import free_port, wait_until
from roadtwin import keys
from roadtwin.bus import acl
from roadtwin.messages import MachinePose, Message
from test_bus_acl import LIVENESS_S, client, pki, pose, site_for  # noqa: F401 (fixture)

pytestmark = pytest.mark.integration

#: After the last live pose arrived, how long a refused history could still be on its way.
SETTLE_S = 1.0


class Got:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.poses: list[MachinePose] = []

    def __call__(self, _key: str, msg: Message) -> None:
        if isinstance(msg, MachinePose):
            with self._lock:
                self.poses.append(msg)

    def seqs(self) -> list[int]:
        with self._lock:
            return [p.t_ns for p in self.poses]


def _poses(site: str, first: int, n: int) -> list[MachinePose]:
    return [dataclasses.replace(pose(site), t_ns=1_000 + i) for i in range(first, first + n)]


def test_a_restarted_recovering_subscriber_gets_what_it_missed(pki, router_thread):  # noqa: F811
    site = site_for(free_port(), pki.dir)
    router_thread(site, health_interval_s=0.2)
    name = site.name
    with client(site, "pose-fusion.main") as fusion, client(site, "dashboard.main") as plain:
        pub = fusion.publisher(keys.pose_key(name, "RH1"), MachinePose, recover=True)
        live = Got()
        plain.subscribe(keys.site_wildcard(name), live)
        first = Got()
        store = client(site, "twin-store.main").open()
        store.subscribe(keys.site_wildcard(name), first, recover=True)
        # before the store goes away: put until the live stream reaches it (a probe, t_ns 999:
        # a new subscriber's declaration takes a moment to reach the publisher), then five
        probe = _poses(name, -1, 1)[0]
        assert wait_until(lambda: pub.put(probe) or 999 in first.seqs(), LIVENESS_S)
        for p in _poses(name, 0, 5):
            pub.put(p)
        assert wait_until(lambda: set(range(1_000, 1_005)) <= set(first.seqs()), LIVENESS_S), \
            first.seqs()
        store.close()
        # published while the store is away
        for p in _poses(name, 5, 20):
            pub.put(p)
        assert wait_until(lambda: set(range(1_000, 1_025)) <= set(live.seqs()), LIVENESS_S)
        again = Got()
        with client(site, "twin-store.main") as store2:
            store2.subscribe(keys.site_wildcard(name), again, recover=True)
            assert wait_until(lambda: set(range(1_005, 1_025)) <= set(again.seqs()), LIVENESS_S), \
                again.seqs()
            for p in _poses(name, 25, 5):
                pub.put(p)
            assert wait_until(lambda: set(range(1_000, 1_030)) <= set(again.seqs()), LIVENESS_S)
            assert store2.counters["missed"] == 0
        # the live stream of a plain reader is unchanged
        assert sorted(t for t in live.seqs() if t >= 1_000) == list(range(1_000, 1_030))
        # an identity that may not recover (foxglove reads the site, plainly) gets no history
        denied = Got()
        with client(site, "foxglove.main") as fox:
            fox.subscribe(keys.site_wildcard(name), denied, recover=True)
            time.sleep(SETTLE_S)
            pub.put(_poses(name, 30, 1)[0])
            assert wait_until(lambda: 1_030 in denied.seqs(), LIVENESS_S)
            time.sleep(SETTLE_S)
            assert 1_000 not in denied.seqs(), "history served to an identity without recovery"


def _history(bus, key_expr: str) -> list[str]:
    """The keys of the replies to the history query a recovering subscriber sends first (the
    caches answer with their samples' own keys, outside the query's: accepted as zenoh.ext
    does)."""
    replies = bus.session.get(key_expr, timeout=LIVENESS_S, accept_replies=zenoh.ReplyKeyExpr.ANY)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]


def test_the_first_history_query_of_a_recovering_reader_reaches_every_cache(pki, router_thread):  # noqa: F811
    """A restarted subscriber's first query (``<read>/@adv/**``) must get the caches: when the
    policy refused it, history came only from the per-publisher queries, and a live sample
    that came first made zenoh.ext drop the older history (kill -9 of the store lost poses)."""
    site = site_for(free_port(), pki.dir)
    router_thread(site, health_interval_s=0.2)
    name = site.name
    first_query = acl.history_queries([keys.site_wildcard(name)])[0]
    with client(site, "pose-fusion.main") as fusion:
        pub = fusion.publisher(keys.pose_key(name, "RH1"), MachinePose, recover=True)
        pub.put(pose(name))
        with client(site, "twin-store.main") as store:
            assert wait_until(lambda: _history(store, first_query), LIVENESS_S)
            assert _history(store, first_query) == [keys.pose_key(name, "RH1")]
        with client(site, "foxglove.main") as fox:  # reads the site, may not recover
            assert _history(fox, first_query) == []


def test_the_policy_allows_adv_keys_only_under_own_outputs_and_recovering_reads(pki):  # noqa: F811
    site = site_for(free_port(), pki.dir)
    pol = acl.policy(site)
    rules = {r["id"]: r for r in pol["rules"]}
    adv = {rid: r["key_exprs"] for rid, r in rules.items() if any("@adv" in k for k in r["key_exprs"])}
    fusion = adv["pose-fusion.main/recovery-publish"]
    assert fusion == [f"{keys.pose_key(site.name, m.id)}/@adv/pub/**" for m in site.machines]
    assert adv["twin-store.main/recovery-read"] == [f"{keys.site_wildcard(site.name)}/@adv/pub/**"]
    assert adv["archiver.main/recovery-read"] == [f"{keys.site_wildcard(site.name)}/@adv/pub/**"]
    readers = {rid.split("/")[0] for rid in adv if "/recovery-read" in rid}
    assert readers == {"twin-store.main", "archiver.main", "locator.main", "pose-fusion.main"}
    assert adv["locator.main/recovery-read"] == [
        f"{keys.kind_wildcard(site.name, keys.KIND_TDOA)}/@adv/pub/**"]
    assert not any("health" in k for ks in adv.values() for k in ks)
    assert pol["default_permission"] == "deny"


def test_a_span_the_cache_no_longer_holds_is_recorded_as_a_gap(
        pki, router_thread, main_thread, tmp_path):  # noqa: F811 (pki: the fixture)
    """Samples 4..9 of a publisher never reach the store nor the archiver and no cache holds
    them (a plain publisher that numbers its samples, as an advanced one does): both notice
    the jump in the numbers, ask for the span, get nothing, and record it: a bus_gap row in
    the store and a ``roadtwin.bus_gap`` record in the archive, each with the key and the 6."""
    import sqlite3

    from roadtwin.archive.service import main as archiver_main
    from roadtwin.archive_format.reader import read_bus_gaps
    from roadtwin.bus import encoding_for
    from roadtwin.twin_store.service import main as store_main

    base = site_for(free_port(), pki.dir)
    db = tmp_path / "store.sqlite3"
    site = dataclasses.replace(
        base, store=dataclasses.replace(base.store, sqlite_path=str(db),
                                        spool_dir=str(tmp_path / "spool")),
        archive=dataclasses.replace(base.archive, dir=str(tmp_path / "archive")))  # fmt: skip
    router_thread(site, health_interval_s=0.2)
    name = site.name
    key = keys.pose_key(name, "RH1")
    for main in (store_main, archiver_main):
        assert main_thread(main, site).start().ready.wait(LIVENESS_S)

    def gap_rows() -> list[tuple]:
        con = sqlite3.connect(db, timeout=10)
        try:
            return con.execute("SELECT service, key_expr, samples FROM v_bus_gap").fetchall()
        except sqlite3.OperationalError:  # not created yet
            return []
        finally:
            con.close()

    def stored() -> set[int]:
        con = sqlite3.connect(db, timeout=10)
        try:
            return {t for (t,) in con.execute("SELECT t_ns FROM machine_pose")}
        except sqlite3.OperationalError:
            return set()
        finally:
            con.close()

    with client(site, "pose-fusion.main") as fusion:
        zpub = fusion.session.declare_publisher(key, encoding=encoding_for(MachinePose))
        poses = _poses(name, 0, 12)

        def put(sn: int) -> None:
            zpub.put(poses[sn].to_json(), source_info=zenoh.SourceInfo(zpub.id, sn))

        for sn in range(4):  # until the store has them: the subscriptions are live
            put(sn)
        assert wait_until(lambda: {p.t_ns for p in poses[:4]} <= stored(), LIVENESS_S), stored()
        for sn in range(10, 12):  # 4..9 never sent
            put(sn)
        assert wait_until(lambda: gap_rows(), LIVENESS_S)
        assert gap_rows() == [("twin-store", key, 6)]
        assert {p.t_ns for p in poses[10:]} <= stored()
    main_thread_files = sorted((tmp_path / "archive").glob("*.mcap"))
    assert wait_until(lambda: any(read_bus_gaps(f) for f in
                                  sorted((tmp_path / "archive").glob("*.mcap"))), LIVENESS_S), \
        main_thread_files  # fmt: skip
    gaps = [g for f in sorted((tmp_path / "archive").glob("*.mcap")) for g in read_bus_gaps(f)]
    assert [(g["service"], g["key_expr"], g["samples"]) for g in gaps] == [("archiver", key, "6")]


def test_a_recorders_catch_up_queries_the_caches_again_no_older_than_its_history(
        pki, router_thread):  # noqa: F811
    """catch_up (twin-store, the archiver): CATCH_UP_AFTER_S after the start the caches are
    asked again and every sample handed over (the recorder de-duplicates), so a first history
    that came back late loses nothing; never older than the history asked for."""
    from roadtwin import bus as rb

    site = site_for(free_port(), pki.dir)
    router_thread(site, health_interval_s=0.2)
    name = site.name
    with client(site, "pose-fusion.main") as fusion:
        pub = fusion.publisher(keys.pose_key(name, "RH1"), MachinePose, recover=True)
        for p in _poses(name, 0, 10):
            pub.put(p)
        got = Got()
        with client(site, "twin-store.main") as store:
            store.subscribe(keys.site_wildcard(name), got, recover=True, catch_up=True)
            assert wait_until(lambda: store.counters[rb.C_CAUGHT_UP] >= 10,
                              rb.CATCH_UP_AFTER_S[0] + LIVENESS_S), store.counters  # fmt: skip
            assert set(range(1_000, 1_010)) <= set(got.seqs()), got.seqs()
        time.sleep(1.5)
        old = Got()
        with client(site, "twin-store.main") as store:  # asks for 1 s: the cache is older
            store.subscribe(keys.site_wildcard(name), old, recover=True, catch_up=True,
                            history_s=1.0)  # fmt: skip
            time.sleep(rb.CATCH_UP_AFTER_S[0] + SETTLE_S)
            assert old.seqs() == [] and store.counters[rb.C_CAUGHT_UP] == 0, old.seqs()
