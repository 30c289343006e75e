"""pose-fusion with the machine pose filter ([pose] method = "filter", the default): TdoaFrames of
the body tags and the machine's PlcSamples -> MachinePose with its inputs; on a real router."""

from __future__ import annotations

import ast
import dataclasses
import re
import signal
import subprocess
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from helpers import STOP_GUARD_S, Inbox
from netutil import free_port, until_matched, wait_until
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import SiteConfig, load_site, parse_site
from roadtwin.geometry.pose import rotation_from_euler
from roadtwin.messages import Health, MachinePose, PlcSample, TdoaFrame
from roadtwin.pose_fusion import service as pf
from roadtwin.pose_fusion.filter_core import filter_core_from_site
from roadtwin.up import write_local_site

LIVENESS_S = 30.0  # bound for things to happen at all, not a speed assertion
CENTRE = np.array([2.5, 1.2, 0.7])
ANGLES = (4.0, 1.5, -1.0)  # heading, pitch, roll (deg)
MS = 1_000_000
#: TdoaFrames of the flood: ~15 s of the filter's work on an idle core, put in ~1 s.
FLOOD_FRAMES = 9000


def site_with(port: int = 7447) -> SiteConfig:
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data["bus"]["connect"] = [f"tcp/127.0.0.1:{port}"]
    data["bus"]["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data["pose"]["health_interval_s"] = 0.2
    return parse_site(data, "test-site")


def frames(site: SiteConfig, t_ns: int, seq: int) -> list[TdoaFrame]:
    """Exact frames of the machine at CENTRE / ANGLES, anchor A the reference."""
    m = site.machines[0]
    R = rotation_from_euler(*ANGLES)
    pos = site.anchor_positions_m()
    ids = list(site.anchor_ids)
    out = []
    for tag, b in zip(m.tag_ids, m.body_positions_m(), strict=True):
        w = R @ b + CENTRE
        r = np.linalg.norm(pos - w, axis=1)
        out.append(TdoaFrame(site=site.name, tag=tag, seq=seq, t_ns=t_ns, anchor_a=ids[0],
                             anchor_b=ids[1:], tdoa_m=[float(v - r[0]) for v in r[1:]],
                             rx_count=len(ids), source="test"))  # fmt: skip
    return out


def plc(site: SiteConfig, t_ns: int, pitch: float, roll: float) -> PlcSample:
    return PlcSample(site=site.name, machine="RH1", t_ns=t_ns, quality="good",
                     values={"inclinometer_pitch_deg": pitch, "inclinometer_roll_deg": roll,
                             "track_left_speed_mps": 0.0, "track_right_speed_mps": 0.0})  # fmt: skip


def test_the_core_fuses_the_plc_and_drops_a_bad_feed():
    site = site_with()
    t0 = 1_000_000 * MS
    core = filter_core_from_site(site, clock_ns=lambda: t0 + 60_000 * MS)
    poses = []
    for n in range(40):
        t = t0 + n * 100 * MS
        pitch = 95.0 if 20 <= n < 25 else ANGLES[1]  # a broken inclinometer for 0.5 s
        core.take_plc([plc(site, t + 50 * MS, pitch, ANGLES[2])])
        poses += core.process(frames(site, t, n))
    assert len(poses) == 40
    last = poses[-1]
    assert np.allclose([last.x_m, last.y_m, last.z_m], CENTRE, atol=2e-3)
    assert np.allclose([last.heading_deg, last.pitch_deg, last.roll_deg], ANGLES, atol=0.05)
    assert "inclinometer" in last.inputs and "odometry" in last.inputs and "uwb" in last.inputs
    assert "standstill_plc" in last.inputs and len(last.sigma_m) == 3
    broken = [p for p in poses if 21 <= (p.t_ns - t0) // (100 * MS) <= 25]
    assert all("plc_out_of_range" in p.flags or "plc_jump" in p.flags for p in broken)
    assert all("inclinometer" not in p.inputs for p in broken)
    c = core.counters()
    assert c["plc_refused"] >= 5 and c["epochs"] == 40


def test_service_with_a_real_router_uses_the_plc_sample(router_thread, main_thread):
    site = site_with(free_port())
    assert site.pose.method == "filter"
    router = router_thread(site)
    svc = main_thread(pf.main, site).start()
    got = Inbox()
    t0 = time.time_ns() - 10_000 * MS
    try:
        assert svc.ready.wait(LIVENESS_S)
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [MachinePose, Health])
            # the service's subscriptions have reached this session (the test's own is
            # waited for below: it waits for poses, whichever comes first)
            probes = [bus.publisher(plc(site, t0, 0.0, 0.0).key(), PlcSample),
                      *(bus.publisher(f.key(), TdoaFrame) for f in frames(site, t0, 0))]
            until_matched(probes)
            for p in probes:
                p.close()
            for n in range(30):
                t = t0 + n * 100 * MS
                bus.put(plc(site, t - 30 * MS, ANGLES[1], ANGLES[2]))
                time.sleep(0.005)  # the PLC sample before the blink, as on site
                for f in frames(site, t, n):
                    bus.put(f)
            limit = time.monotonic() + LIVENESS_S
            while not any("inclinometer" in p.inputs for p in got.of(MachinePose)):
                assert time.monotonic() < limit, "no pose using the PLC sample"
                time.sleep(0.01)
            while not any(h.service == "pose-fusion" and h.counters.get("plc_samples_kept", 0)
                          for h in got.of(Health)):  # fmt: skip
                assert time.monotonic() < limit, "no heartbeat with the PLC counters"
                time.sleep(0.01)
    finally:
        svc.close(LIVENESS_S)
        router.close(LIVENESS_S)
    assert (svc.rc, router.rc) == (0, 0)
    fused = [p for p in got.of(MachinePose) if "inclinometer" in p.inputs]
    p = fused[-1]
    assert np.allclose([p.pitch_deg, p.roll_deg], ANGLES[1:], atol=0.1)
    assert np.allclose([p.x_m, p.y_m, p.z_m], CENTRE, atol=0.01)


@pytest.mark.integration
def test_a_flooded_service_stops_by_itself_and_leaves_its_backlog(
    tmp_path: Path, router_endpoint: str
) -> None:
    """SIGTERM while the filter works through a flood (issue 22): the process exits by itself
    with code 0, having handled the queue for at most STOP_DRAIN_S and counted the rest
    (``unprocessed_at_stop``), instead of working through the whole backlog (6 s at a load
    average of 20). The bound on the wait is a hang guard, not a speed assertion."""
    site_file = write_local_site(tmp_path / "site.toml", tmp_path / "var",
                                 overrides={"bus": {"connect": [router_endpoint]},
                                            "pose": {"health_interval_s": 0.2}})  # fmt: skip
    site = load_site(site_file)
    assert site.pose.method == "filter"
    proc = subprocess.Popen([sys.executable, "-m", "roadtwin.cli", "service", "pose-fusion",
                             "--config", str(site_file)], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    got = Inbox()
    epochs = FLOOD_FRAMES // len(site.machines[0].tag_ids)
    t0 = time.time_ns() - (epochs + 10) * 100 * MS  # all in the past, 10 Hz apart
    try:
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [MachinePose, Health])
            assert wait_until(lambda: any(h.service == pf.SERVICE for h in got.of(Health)),
                              LIVENESS_S), "pose-fusion did not come up"  # fmt: skip
            for n in range(epochs):
                for f in frames(site, t0 + n * 100 * MS, n):
                    bus.put(f)
            # it is working on the flood: poses come out, far fewer than the epochs queued
            assert wait_until(lambda: got.of(MachinePose), LIVENESS_S), "no pose from the flood"
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(STOP_GUARD_S)  # a hang guard
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log = proc.stderr.read() if proc.stderr is not None else ""
    assert rc == 0, log[-3000:]
    final = re.search(r"pose-fusion: stopped; counters (\{[^}]*\})", log)
    assert final is not None, log[-3000:]
    counters = ast.literal_eval(final.group(1))
    assert counters["unprocessed_at_stop"] > 0, counters
    assert counters["poses_published"] < epochs, counters
    assert "left unprocessed" in log


#: Machines of the overload test, each at 10 Hz: ~10x what the filter works on one core.
OVERLOAD_MACHINES = 100
#: How long the overload test puts frames (s).
OVERLOAD_S = 5.0


@pytest.mark.integration
def test_an_overloaded_filter_sheds_old_frames_keeps_the_plc_and_every_machine_stays_fresh(
    router_thread, main_thread
):
    """100 machines at 10 Hz, in real time, far beyond what the filter works (issue 24): each
    machine's frames older than BACKLOG_KEEP_S before its newest in a batch are shed and
    counted (``shed_stale``), the heartbeat says degraded/overloaded, every PLC sample is
    still taken (never shed), nothing overflows the inbox, and every machine gets the pose of
    its last epoch: the filter works on fresh frames, not on a backlog that only grows."""
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    port = free_port()
    data["bus"]["connect"] = [f"tcp/127.0.0.1:{port}"]
    data["bus"]["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data["pose"]["health_interval_s"] = 0.2
    rh1 = data["machines"][0]
    data["machines"] = [{**rh1, "id": f"M{k:03d}",
                         "tags": {f"M{k:03d}{t}": b for t, b in rh1["tags"].items()}}
                        for k in range(OVERLOAD_MACHINES)]  # fmt: skip
    data.pop("plc", None)
    site = parse_site(data, "test-site")
    router = router_thread(site)
    svc = main_thread(pf.main, site).start()
    got = Inbox()
    template = frames(site, 0, 0)  # the first machine's; every machine stands at the same pose
    last: dict[str, int] = {}
    plc_sent = 0
    try:
        assert svc.ready.wait(LIVENESS_S)
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [MachinePose, Health])
            probe = bus.publisher(template[0].key(), TdoaFrame)
            until_matched([probe])
            probe.close()
            end = time.monotonic() + OVERLOAD_S
            n = 0
            while time.monotonic() < end:
                t = time.time_ns()
                for m in site.machines:
                    if n % 10 == 0:  # 1 Hz PLC per machine
                        bus.put(dataclasses.replace(plc(site, t - 30 * MS, *ANGLES[1:]),
                                                    machine=m.id))  # fmt: skip
                        plc_sent += 1
                    for f, tag in zip(template, m.tag_ids, strict=True):
                        bus.put(dataclasses.replace(f, tag=tag, t_ns=t, seq=n))
                    last[m.id] = t
                n += 1
                time.sleep(max(0.0, 0.1 - (time.time_ns() - t) / 1e9))
            newest: dict[str, int] = {}

            def every_machine_has_its_last_epoch() -> bool:
                for p in got.of(MachinePose):
                    newest[p.machine] = max(newest.get(p.machine, 0), p.t_ns)
                return all(newest.get(m) == t for m, t in last.items())

            assert wait_until(every_machine_has_its_last_epoch, LIVENESS_S), (
                sorted(m for m, t in last.items() if newest.get(m) != t)[:10])
            core = svc.handle
            assert wait_until(lambda: core.counters()["plc_samples_kept"] == plc_sent,
                              LIVENESS_S), (plc_sent, core.counters())  # fmt: skip
            assert wait_until(lambda: any(h.service == pf.SERVICE and h.status == "degraded"
                                          and h.reason == "overloaded" for h in got.of(Health)),
                              LIVENESS_S), "no overloaded heartbeat"  # fmt: skip
    finally:
        svc.close(LIVENESS_S)
        router.close(LIVENESS_S)
    assert (svc.rc, router.rc) == (0, 0)
    c = core.counters()
    assert c["shed_stale"] > 0 and c["dropped"] == 0, c
    assert c["frames_received"] + c["shed_stale"] == 3 * n * OVERLOAD_MACHINES, (n, c)
    assert c["plc_samples_received"] == c["plc_samples_kept"] == plc_sent, c
    for m in site.machines:
        p = max((p for p in got.of(MachinePose) if p.machine == m.id), key=lambda p: p.t_ns)
        assert np.allclose([p.x_m, p.y_m, p.z_m], CENTRE, atol=0.02), p
