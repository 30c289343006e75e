"""The whole stack on a secured bus (issue 13): `roadtwin up`'s default (mutual TLS, a
certificate per identity, the access control generated from the site). Every service's real
declarations (liveliness token, Health queryable and heartbeat, its subscriptions and outputs)
must pass the generated policy: a viewer sees each one alive with a Health, and data flows
from the anchors to the poses; what the policy does not grant (a viewer's pose) is refused.
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from helpers import up_site
from netutil import until
from roadtwin import keys
from roadtwin.bus import Bus, acl, status
from roadtwin.messages import MachinePose
from roadtwin.up import Stack, resolve_site, site_services

pytestmark = pytest.mark.integration

LIVENESS_S = 30.0  # bound for the stack to come up and data to flow, not a speed assertion


def _poses_after(db_path: str, t_ns: int) -> int:
    """How many poses measured after t_ns the store has written (0 while it holds a lock)."""
    try:
        db = sqlite3.connect(db_path, timeout=1.0)
        try:
            (n,) = db.execute("SELECT COUNT(*) FROM machine_pose WHERE t_ns > ?", (t_ns,)).fetchone()
        finally:
            db.close()
    except sqlite3.OperationalError:
        return 0
    return int(n)


def test_secured_stack_passes_the_generated_policy(tmp_path: Path) -> None:
    site, site_path = resolve_site(up_site(tmp_path, 0.5), secure_bus=True)
    assert site.acl.enabled and site.bus.connect[0].startswith("tls/")
    assert site.bus.tls is not None and site.bus.tls.enable_mtls
    with Stack(site_path) as stack:
        stack.start_all()
        running = set(site_services(site)) - {"router", "plc-sim"}
        granted = {(g.service, g.instance) for g in acl.grants(site) if g.live}
        expected = {k for k in granted if k[0] in running}
        assert len(expected) == len(running), (running, granted)
        limit = time.monotonic() + LIVENESS_S
        while True:
            got = status.collect(site, window_s=1.0, timeout_s=3.0, identity="viewer.main")
            alive = {(s.service, s.instance) for s in got.services if s.alive}
            with_health = {(s.service, s.instance) for s in got.services if s.status}
            flowing = {"tdoa", "fix", "pose", "plc"} <= set(got.rates_hz)
            if expected <= alive and expected <= with_health and flowing:
                break
            assert time.monotonic() < limit, (
                f"missing alive {expected - alive}, health {expected - with_health}, "
                f"rates {got.rates_hz}"
            )
        for s in got.services:
            if (s.service, s.instance) in expected:
                assert s.counters.get("bus.rejected", 0) == 0, (s.service, s.counters)
        # the viewer reads, and late joiners get the latest values; but a pose it puts never
        # reaches the store
        with Bus(site.bus.for_identity("viewer.main")) as viewer:
            for kind in (keys.KIND_FIX, keys.KIND_POSE, keys.KIND_TDOA, keys.KIND_PLC):
                replies = viewer.get(keys.kind_wildcard(site.name, kind), timeout_s=3.0)
                assert [r for r in replies if r.msg is not None], f"no latest {kind}"
            fake_ns = time.time_ns()
            viewer.put(MachinePose(site=site.name, machine="RH1", t_ns=fake_ns,
                                   x_m=999.0, y_m=0.0, z_m=0.0, heading_deg=0.0, pitch_deg=0.0,
                                   roll_deg=0.0, fit_rms_m=0.0, tags=["E", "F", "G"],
                                   quality="ok"))  # fmt: skip
            # the store has written poses measured after the viewer's: had the router let the
            # viewer's through, the store would hold it by now
            until(lambda: _poses_after(site.store.sqlite_path, fake_ns) > 0,
                  "the store wrote no pose measured after the viewer's", LIVENESS_S)  # fmt: skip
    db = sqlite3.connect(site.store.sqlite_path)
    try:
        (n_pose,) = db.execute("SELECT COUNT(*) FROM machine_pose").fetchone()
        (n_fake,) = db.execute("SELECT COUNT(*) FROM machine_pose WHERE x_m > 900").fetchone()
    finally:
        db.close()
    assert n_pose > 0
    assert n_fake == 0
