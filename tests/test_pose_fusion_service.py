"""Pose-fusion: tag fixes of a known pose -> the right MachinePose, once; on a real router."""

from __future__ import annotations

import time
import tomllib
from importlib import resources

import numpy as np
import pytest

from helpers import Inbox
from netutil import free_port, until, until_matched
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import SiteConfig, parse_site
from roadtwin.geometry.pose import rotation_from_euler
from roadtwin.messages import Health, MachinePose, PlcSample, TagFix
from roadtwin.pose_fusion import service as pf
from roadtwin.pose_fusion.service import PoseCore, settings_from_site

LIVENESS_S = 20.0  # bound for things to happen at all, not a speed assertion
CENTRE = np.array([2.5, 1.2, 0.7])
ANGLES = (12.0, 3.0, -2.0)  # heading, pitch, roll (deg)
MS = 1_000_000


def site_with(port: int = 7447, **pose: object) -> SiteConfig:
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data["bus"]["connect"] = [f"tcp/127.0.0.1:{port}"]
    data["bus"]["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data["pose"].update({"method": "rigid", **pose})  # these tests are of the rigid fit
    return parse_site(data, "test-site")


def world_tags(site: SiteConfig, centre=CENTRE, angles=ANGLES) -> dict[str, np.ndarray]:
    mach = site.machines[0]
    R = rotation_from_euler(*angles)
    return {t: R @ np.asarray(b) + centre for t, b in mach.tags.items()}  # w = R b + c


def fix(site: SiteConfig, tag: str, p, t_ns: int, seq: int = 1) -> TagFix:
    return TagFix(site=site.name, tag=tag, seq=seq, t_ns=t_ns, x_m=float(p[0]), y_m=float(p[1]),
                  z_m=float(p[2]), cov_m2=[1e-4, 0, 0, 1e-4, 0, 1e-4], solver="chan-taylor",
                  filter="mckf", n_anchors=4, residual_m=0.0)  # fmt: skip


def check_pose(pose: MachinePose, centre=CENTRE, angles=ANGLES) -> None:
    np.testing.assert_allclose([pose.x_m, pose.y_m, pose.z_m], centre, atol=1e-9)
    np.testing.assert_allclose([pose.heading_deg, pose.pitch_deg, pose.roll_deg], angles,
                               atol=1e-7)  # fmt: skip


def test_three_fixes_of_a_known_pose_give_that_pose_once():
    site = site_with()
    core = PoseCore(settings_from_site(site))
    w = world_tags(site)
    t = 1_000 * MS
    assert core.process([fix(site, "E", w["E"], t), fix(site, "F", w["F"], t)]) == []
    (pose,) = core.process([fix(site, "G", w["G"], t)])
    check_pose(pose)
    assert pose.machine == "RH1" and pose.t_ns == t and pose.tags == ["E", "F", "G"]
    assert pose.quality == "ok" and pose.flags == [] and pose.fit_rms_m < 1e-9
    assert pose.key() == keys.pose_key(site.name, "RH1")
    # its 1-sigma from the fixes' covariances (1 cm per axis): the fit's, as pose_covariance
    from roadtwin.geometry.pose import pose_covariance, rigid_fit

    body = np.array(list(site.machines[0].tags.values()))
    ref = rigid_fit(np.array([w[t] for t in ("E", "F", "G")]), body)
    want_m, want_deg = pose_covariance(ref, body, np.broadcast_to(1e-4 * np.eye(3), (3, 3, 3)))
    np.testing.assert_allclose(pose.sigma_m, want_m, rtol=1e-9)
    np.testing.assert_allclose(pose.sigma_deg, want_deg, rtol=1e-9)
    assert 0.004 < min(pose.sigma_m) and max(pose.sigma_m) < 0.02 and min(pose.sigma_deg) > 0.1
    # a repeated fix: no second pose, counted
    assert core.process([fix(site, "G", w["G"], t)]) == []
    assert core.counters()["rejected_duplicate"] == 1


def test_epochs_wait_for_every_tag_and_take_the_newest_time():
    site = site_with()
    core = PoseCore(settings_from_site(site))
    w0, w1 = world_tags(site), world_tags(site, CENTRE + np.array([0.1, 0.0, 0.0]))
    first = [fix(site, k, w0[k], 1_000 * MS) for k in "EFG"]
    assert len(core.process(first)) == 1
    # next epoch, tags in TDMA slots 2 ms apart: one pose, when the last tag arrives
    out = [p for k, dt in zip("EFG", (0, 2, 4), strict=True)
           for p in core.process([fix(site, k, w1[k], (1_100 + dt) * MS)])]  # fmt: skip
    assert len(out) == 1 and out[0].t_ns == 1_104 * MS
    check_pose(out[0], CENTRE + np.array([0.1, 0.0, 0.0]))


def test_skew_stale_residual_flags_and_unknown_tags():
    site = site_with(max_tag_skew_ms=50.0, stale_ms=400.0)
    core = PoseCore(settings_from_site(site))
    w = world_tags(site)
    # tags 80 ms apart exceed the skew: no pose until the late tag has a fresh fix
    assert core.process([fix(site, "E", w["E"], 1_000 * MS), fix(site, "F", w["F"], 1_000 * MS),
                         fix(site, "G", w["G"], 920 * MS)]) == []  # fmt: skip
    (pose,) = core.process([fix(site, "G", w["G"], 1_010 * MS)])
    assert pose.t_ns == 1_010 * MS
    # a 60 cm error on F bends the 3-tag fit: quality bad, residual flags
    bad = w["F"] + [0.0, 0.6, 0.0]
    out = core.process([fix(site, "E", w["E"], 1_100 * MS), fix(site, "F", bad, 1_100 * MS),
                        fix(site, "G", w["G"], 1_100 * MS)])  # fmt: skip
    assert len(out) == 1 and out[0].quality == "bad"
    assert any(f.startswith("tag_residual:") for f in out[0].flags)
    assert core.process([fix(site, "X9", w["E"], 1_200 * MS)]) == []
    assert core.process([fix(site, "E", w["E"], 900 * MS)]) == []
    c = core.counters()
    assert c["rejected_unknown_tag"] == 1 and c["rejected_out_of_order"] == 1


def test_a_dead_tag_of_a_four_tag_machine_is_flagged_stale():
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data["machines"][0]["tags"]["H"] = [0.75, -0.75, 0.35]
    site = parse_site(data, "four-tags")
    core = PoseCore(settings_from_site(site))
    w = world_tags(site)
    assert len(core.process([fix(site, k, w[k], 1_000 * MS) for k in "EFGH"])) == 1
    # H stops; after stale_ms (500 ms) the others form poses on their own, flagged
    poses = []
    for n in range(1, 8):
        poses += core.process([fix(site, k, w[k], (1_000 + 100 * n) * MS) for k in "EFG"])
    assert poses, "no pose without the dead tag"
    assert all(p.tags == ["E", "F", "G"] and "stale_tag:H" in p.flags for p in poses)
    assert all(p.quality == "degraded" for p in poses)
    assert poses[0].t_ns == 1_600 * MS  # the first epoch where H is older than 500 ms
    check_pose(poses[-1])


@pytest.mark.integration
def test_service_on_a_real_router(router_thread, main_thread):
    site = site_with(free_port(), health_interval_s=0.2)
    router = router_thread(site)
    svc = main_thread(pf.main, site).start()
    got = Inbox()
    of = got.of

    try:
        assert svc.ready.wait(LIVENESS_S)
        w = world_tags(site)
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [MachinePose, Health])
            # the subscriptions have propagated through the router, both ways
            until_matched(bus.publisher(keys.fix_key(site.name, k), TagFix)
                          for k in ("E", "F", "G", "nobody"))  # fmt: skip
            until(lambda: any(h.service == "pose-fusion" for h in of(Health)), "no Health")
            for k in "EFG":
                bus.put(fix(site, k, w[k], 5_000 * MS))
            bus.put(fix(site, "G", w["G"], 5_000 * MS))  # repeat: no second pose
            bus.put(fix(site, "nobody", w["G"], 5_000 * MS))
            until(lambda: svc.handle.counters()["fixes_received"] == 5, "fixes not received")
            until(lambda: len(of(MachinePose)) == 1, "no pose")
            until(lambda: any(h.service == "pose-fusion" and
                              h.counters.get("rejected_unknown_tag") == 1 for h in of(Health)),
                  "no heartbeat with the counters")  # fmt: skip
    finally:
        svc.close(LIVENESS_S)
        router.close(LIVENESS_S)
    assert (svc.rc, router.rc) == (0, 0)
    (pose,) = of(MachinePose)
    check_pose(pose)
    assert pose.t_ns == 5_000 * MS and pose.quality == "ok"



def plc(site: SiteConfig, t_ns: int, machine: str = "RH1", pitch: float = 0.5) -> PlcSample:
    return PlcSample(site=site.name, machine=machine, t_ns=t_ns,
                     values={"inclinometer_pitch_deg": pitch, "track_left_speed_mps": 0.05},
                     quality="good")  # fmt: skip


def test_the_latest_plc_sample_of_each_machine_is_kept_and_the_poses_are_unchanged():
    site = site_with()
    core = PoseCore(settings_from_site(site), clock_ns=lambda: 10_000 * MS)
    assert core.latest_plc("RH1") is None
    newer, older = plc(site, 2_000 * MS, pitch=0.7), plc(site, 1_000 * MS)
    core.take_plc([newer, older, plc(site, 2_000 * MS, pitch=9.0)])  # older, then a repeat
    core.take_plc([plc(site, 3_000 * MS, machine="RH9"), plc(site, 60_000 * MS)])
    assert core.latest_plc("RH1") == newer
    c = core.counters()
    assert (c["plc_samples_received"], c["plc_samples_kept"]) == (5, 1)
    assert (c["plc_rejected_out_of_order"], c["plc_rejected_unknown"],
            c["plc_rejected_future"]) == (2, 1, 1)  # fmt: skip
    w = world_tags(site)
    (pose,) = core.process([fix(site, k, w[k], 2_500 * MS) for k in "EFG"])
    check_pose(pose)


@pytest.mark.integration
def test_service_keeps_the_latest_plc_sample_from_the_bus(router_thread, main_thread):
    site = site_with(free_port(), health_interval_s=0.2)
    router = router_thread(site)
    svc = main_thread(pf.main, site).start()
    got = Inbox()
    now_ns = time.time_ns()
    try:
        assert svc.ready.wait(LIVENESS_S)
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [Health])
            until_matched([bus.publisher(keys.plc_key(site.name, "RH1"), PlcSample)])
            until(lambda: any(h.service == "pose-fusion" for h in got.of(Health)), "no Health")
            for n in range(3):
                bus.put(plc(site, now_ns + n * 100 * MS, pitch=float(n)))
            until(lambda: svc.handle.counters()["plc_samples_received"] == 3, "no PLC sample")
            until(lambda: any(h.service == "pose-fusion" and
                              h.counters.get("plc_samples_kept") == 3 for h in got.of(Health)),
                  "no heartbeat with the PLC counters")  # fmt: skip
            latest = svc.handle.latest_plc("RH1")
    finally:
        svc.close(LIVENESS_S)
        router.close(LIVENESS_S)
    assert (svc.rc, router.rc) == (0, 0)
    assert latest is not None and latest.t_ns == now_ns + 200 * MS
    assert latest.values["inclinometer_pitch_deg"] == 2.0 and latest.quality == "good"


def test_a_fit_mixing_new_and_old_tracks_of_a_jump_is_withheld():
    """After a lap jump the tags' tracks restart a frame or a few apart: a fit of restarted
    fixes (at the new place) with fixes of a track not yet restarted (the old place) is no pose
    of the machine: withheld and counted. Once every tag has restarted, poses come again; a
    restart whose fixes agree is published (degraded, flagged)."""
    import dataclasses

    from roadtwin.pose_fusion.service import FIX_FLAG_RESTART

    site = site_with()
    core = PoseCore(settings_from_site(site))
    old, new = world_tags(site), world_tags(site, centre=CENTRE - [2.5, 0.0, 0.0])
    t = 1_000 * MS

    def restart(f: TagFix) -> TagFix:
        return dataclasses.replace(f, flags=[FIX_FLAG_RESTART])

    assert len(core.process([fix(site, g, old[g], t) for g in ("E", "F", "G")])) == 1
    t += 100 * MS  # the jump: F and G restart at the new place, E's track is still at the old
    mixed = [fix(site, "E", old["E"], t), restart(fix(site, "F", new["F"], t)),
             restart(fix(site, "G", new["G"], t))]  # fmt: skip
    assert core.process(mixed) == []
    t += 100 * MS  # F, G filtered now (no flag), E still old: the same mix
    assert core.process([fix(site, "E", old["E"], t), fix(site, "F", new["F"], t),
                         fix(site, "G", new["G"], t)]) == []  # fmt: skip
    assert core.counters()["withheld_mixed_restart"] == 2
    t += 100 * MS  # E restarts too: every tag on its new track
    (pose,) = core.process([restart(fix(site, "E", new["E"], t)), fix(site, "F", new["F"], t),
                            fix(site, "G", new["G"], t)])  # fmt: skip
    check_pose(pose, centre=CENTRE - [2.5, 0.0, 0.0])
    assert pose.quality == "degraded" and "tag_restart:E" in pose.flags
    t += 100 * MS  # one tag restarts alone, in agreement: published as before
    (pose,) = core.process([fix(site, "E", new["E"], t), restart(fix(site, "F", new["F"], t)),
                            fix(site, "G", new["G"], t)])  # fmt: skip
    assert pose.quality == "degraded" and pose.flags == ["tag_restart:F"]
    assert core.counters()["withheld_mixed_restart"] == 2
