"""Locator service: the micro-batch core on simulator frames, and the service on a real router."""

from __future__ import annotations

import tomllib
from importlib import resources

import numpy as np
import pytest
import zenoh

from helpers import Inbox
from netutil import free_port, until, until_matched
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import SiteConfig, parse_site
from roadtwin.locator import service as loc
from roadtwin.locator.service import LocatorCore, settings_from_site
from roadtwin.messages import Health, TagFix, TdoaFrame
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import Simulation, simulate, sync_frames
from roadtwin.sim.site import paper_lab

LIVENESS_S = 20.0  # bound for things to happen at all, not a speed assertion
SETTLE_NS = 1_000_000_000  # filters converge from their first fix within ~1 s
SEED = 11
SIGMA_TOA_M = 0.03
#: LOS tolerance: the paper-lab CRLB is a few cm at sigma 3 cm; 0.3 m is "a few decimetres".
LOS_TOL_M = 0.3


def site_with(port: int = 7447, **locator: object) -> SiteConfig:
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data["bus"]["connect"] = [f"tcp/127.0.0.1:{port}"]
    data["bus"]["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data["locator"].update({"sigma_toa_m": SIGMA_TOA_M, **locator})
    return parse_site(data, "test-site")


def sim_frames(site: SiteConfig, duration_s: float = 4.0) -> tuple[list[TdoaFrame], Simulation]:
    """One TdoaFrame per simulated blink (the rows of sync_frames grouped by blink)."""
    sim = simulate(paper_lab(), duration_s, SEED, ChannelConfig.los(SIGMA_TOA_M))
    rows = sync_frames(sim.records)
    rec = sim.records
    frames = []
    for b in np.unique(rows.blink):
        sel = np.flatnonzero(rows.blink == b)
        frames.append(
            TdoaFrame(
                site=site.name,
                tag=rec.tag_ids[rec.tag[b]],
                seq=int(rec.seq[b]),
                t_ns=round(float(rec.t_s[b]) * 1e9),
                anchor_a=rows.anchor_ids[rows.anchor_a[sel[0]]],
                anchor_b=[rows.anchor_ids[i] for i in rows.anchor_b[sel]],
                tdoa_m=[float(v) for v in rows.tdoa_m[sel]],
                rx_count=1 + sel.size,
                source="sim",
            )
        )
    return frames, sim


def truth_of(sim: Simulation) -> dict[tuple[str, int], np.ndarray]:
    rec = sim.records
    return {
        (rec.tag_ids[rec.tag[b]], round(float(rec.t_s[b]) * 1e9)): sim.truth.tag_pos_m[b]
        for b in range(rec.t_s.size)
    }


def errors(fixes: list[TagFix], sim: Simulation) -> np.ndarray:
    truth = truth_of(sim)
    t0 = min(f.t_ns for f in fixes)
    return np.array(
        [
            np.linalg.norm(np.array([f.x_m, f.y_m, f.z_m]) - truth[(f.tag, f.t_ns)])
            for f in fixes
            if f.t_ns - t0 >= SETTLE_NS
        ]
    )


@pytest.mark.parametrize("filt", ["none", "kf", "mckf"])
def test_core_matches_truth_in_los(filt):
    site = site_with(filter=filt)
    frames, sim = sim_frames(site)
    core = LocatorCore(settings_from_site(site))
    fixes = []
    for i in range(0, len(frames), 7):  # micro-batches of 7 frames: several per tag
        fixes += core.process(frames[i : i + 7])
    assert len(fixes) == len(frames)  # 4 anchors hear every LOS blink: one fix per frame
    err = errors(fixes, sim)
    assert err.size > 0 and err.max() < LOS_TOL_M
    assert {f.filter for f in fixes} == {filt} and {f.solver for f in fixes} == {"chan-taylor"}
    by_key = {(f.tag, f.t_ns): f for f in frames}
    for fix in fixes:
        frame = by_key[(fix.tag, fix.t_ns)]
        assert fix.seq == frame.seq and fix.n_anchors == 4
        assert fix.cov_m2[0] > 0 and fix.cov_m2[3] > 0 and fix.cov_m2[5] > 0
        assert fix.residual_m >= 0
    c = core.counters()
    assert c["frames_processed"] == len(frames) and c["tags"] == 3


def test_one_batch_with_many_frames_of_a_tag_equals_frame_by_frame():
    site = site_with(filter="mckf")
    frames, _ = sim_frames(site, 2.0)
    one = LocatorCore(settings_from_site(site)).process(frames[::-1])  # reversed: sorted inside
    step = LocatorCore(settings_from_site(site))
    each = [f for fr in frames for f in step.process([fr])]
    assert [(f.tag, f.t_ns) for f in one] == [(f.tag, f.t_ns) for f in each]
    np.testing.assert_allclose([[f.x_m, f.y_m, f.z_m] for f in one],
                               [[f.x_m, f.y_m, f.z_m] for f in each], atol=1e-9)  # fmt: skip


@pytest.mark.parametrize("filt", ["kf", "mckf"])
def test_core_runs_the_chain_of_roadtwin_locate(filt):
    """NLOS frames of 8 anchors (the MCKF's tight path) and of 2-3 (partial blinks): the
    service's fixes are those of `roadtwin locate` on the same frames."""
    from roadtwin.evaluate import anchor_set, tdoa_table
    from roadtwin.locator.batch import LocateOptions, locate_table
    from roadtwin.sim.files import build_scenario

    channel = ChannelConfig(sigma_toa_m=SIGMA_TOA_M, p_miss=0.3)  # many partial blinks
    sim = simulate(build_scenario("indoor"), 6.0, SEED, channel)
    rows = sync_frames(sim.records)
    data = tomllib.loads(
        resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    )
    data["anchors"] = [
        {"id": a, "position_m": [float(v) for v in p]}
        for a, p in zip(sim.scenario.anchor_ids, sim.scenario.anchor_positions, strict=True)
    ]
    data["locator"].update({"sigma_toa_m": SIGMA_TOA_M, "filter": filt})
    data["site"].pop("roadway")  # another room's anchors; `roadtwin locate` here has none
    site = parse_site(data, "test-site")
    frames = []
    for blk in np.unique(rows.blink):
        sel = np.flatnonzero(rows.blink == blk)
        frames.append(TdoaFrame(
            site=site.name, tag=rows.tag_ids[rows.tag[sel[0]]], seq=int(blk),
            t_ns=round(float(rows.t_s[sel[0]]) * 1e9),
            anchor_a=rows.anchor_ids[rows.anchor_a[sel[0]]],
            anchor_b=[rows.anchor_ids[i] for i in rows.anchor_b[sel]],
            tdoa_m=[float(v) for v in rows.tdoa_m[sel]], rx_count=1 + sel.size, source="sim",
        ))  # fmt: skip
    # one micro-batch: the same padding and rounds as the batch run, so the same arithmetic
    # (eq. 20 stops the MCKF within 1e-6 relative; other paddings round differently, and under
    # NLOS a gate decision flipped by that noise grows into a different track)
    core = LocatorCore(settings_from_site(site))
    fixes = core.process(frames)
    live = settings_from_site(site)  # the same process noise and start velocity as the service
    opts = LocateOptions(filter=filt, sigma_toa_m=SIGMA_TOA_M, accel_psd_m2ps3=live.accel_psd_m2ps3,
                         speed_sigma_mps=live.speed_sigma_mps)  # fmt: skip
    ref = locate_table(tdoa_table(rows), anchor_set(sim), opts)
    sizes = {f.n_anchors for f in fixes}
    assert 3 in sizes and max(sizes) >= 7  # partial blinks and frames of many anchors
    big_tight = sum(loc.FLAG_TIGHT in f.flags and f.n_anchors >= 6 for f in fixes)
    if filt == "mckf":
        assert big_tight > 0
    else:  # the KF takes a big frame tightly only when its snapshot fix was refused
        assert big_tight <= core.counters()["snapshot_failed"]
    got = {(f.tag, f.t_ns): (f.x_m, f.y_m, f.z_m) for f in fixes}
    want = {(str(tg), round(t * 1e9)): p
            for tg, t, p in zip(ref.tag, ref.t_s, ref.pos_m, strict=True)}  # fmt: skip
    assert len(got) == len(want) > 100
    common = sorted(set(got) & set(want))
    assert len(common) == len(want)
    np.testing.assert_allclose([got[k] for k in common], [want[k] for k in common], atol=1e-6)


def test_bad_frames_are_counted_not_fatal():
    site = site_with(filter="kf")
    frames, _ = sim_frames(site, 1.0)
    core = LocatorCore(settings_from_site(site))
    assert len(core.process(frames[:9])) == 9
    f = frames[9]
    unknown = TdoaFrame(**{**f.to_dict(), "anchor_b": ["B", "C", "Z9"]})
    other_site = TdoaFrame(**{**f.to_dict(), "site": "elsewhere"})
    out = core.process([unknown, other_site, frames[0], frames[3]])  # two old frames
    assert out == []
    assert core.process([frames[9], frames[9]]) != []  # the second copy is a duplicate
    c = core.counters()
    assert c["rejected_unknown_anchor"] == 1
    assert c["rejected_site"] == 1
    assert c["rejected_out_of_order"] == 2
    assert c["rejected_duplicate"] == 1


def test_frames_of_three_anchors_use_the_track_or_are_rejected():
    for filt, want in (("none", "rejected_too_few_anchors"), ("kf", None)):
        site = site_with(filter=filt)
        frames, sim = sim_frames(site, 2.0)
        core = LocatorCore(settings_from_site(site))
        core.process(frames[:-3])
        short = [TdoaFrame(**{**f.to_dict(), "anchor_b": f.anchor_b[:2], "tdoa_m": f.tdoa_m[:2]})
                 for f in frames[-3:]]  # fmt: skip
        out = core.process(short)
        if want:
            assert out == [] and core.counters()[want] == 3
        else:
            assert len(out) == 3 and all(f.flags == ["tight"] and f.n_anchors == 3 for f in out)
            truth = truth_of(sim)
            for fix in out:
                assert (
                    np.linalg.norm(
                        [
                            fix.x_m - truth[(fix.tag, fix.t_ns)][0],
                            fix.y_m - truth[(fix.tag, fix.t_ns)][1],
                            fix.z_m - truth[(fix.tag, fix.t_ns)][2],
                        ]
                    )
                    < LOS_TOL_M
                )


def test_tight_frame_before_any_track_is_counted():
    site = site_with(filter="mckf")
    frames, _ = sim_frames(site, 1.0)
    f = frames[0]
    short = TdoaFrame(**{**f.to_dict(), "anchor_b": f.anchor_b[:1], "tdoa_m": f.tdoa_m[:1]})
    assert LocatorCore(settings_from_site(site)).process([short]) == []


@pytest.mark.integration
def test_service_on_a_real_router(router_thread, main_thread):
    site = site_with(free_port(), filter="mckf", health_interval_s=0.2)
    router = router_thread(site)
    svc = main_thread(loc.main, site).start()
    got = Inbox()
    of = got.of

    try:
        assert svc.ready.wait(LIVENESS_S)
        frames, sim = sim_frames(site, 3.0)
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [TagFix, Health])
            pub = {}
            for f in frames:
                if f.key() not in pub:
                    pub[f.key()] = bus.publisher(f.key(), TdoaFrame)
            # the subscriptions have propagated through the router, both ways
            until_matched(pub.values())
            until(lambda: any(h.service == "locator" for h in of(Health)), "no locator Health")
            for f in frames:
                pub[f.key()].put(f)
            bad = TdoaFrame(**{**frames[-1].to_dict(), "anchor_a": "Q", "seq": 999})
            bus.put(bad)
            garbage_key = keys.tdoa_key(site.name, "E")
            bus.session.put(garbage_key, b"{not json",
                            encoding=zenoh.Encoding.APPLICATION_JSON.with_schema("roadtwin.TdoaFrame"))  # fmt: skip

            def done() -> bool:
                c = svc.handle.counters()
                return c["frames_received"] == len(frames) + 1 and len(of(TagFix)) == len(frames)

            until(done, "fixes did not come back")
            until(lambda: any(h.service == "locator" and h.counters.get("bus.rejected.payload") == 1
                              and h.counters.get("rejected_unknown_anchor") == 1
                              for h in of(Health)), "no heartbeat with the reject counters")  # fmt: skip
    finally:
        svc.close(LIVENESS_S)
        router.close(LIVENESS_S)
    assert (svc.rc, router.rc) == (0, 0)
    fixes = of(TagFix)
    assert all(f.key() == keys.fix_key(site.name, f.tag) for f in fixes)
    err = errors(fixes, sim)
    assert err.size > 0 and err.max() < LOS_TOL_M
    c = svc.handle.counters()
    assert c["fixes_published"] == len(frames) and c["dropped"] == 0
    final = [h for h in of(Health) if h.service == "locator"]
    assert final and final[0].status in ("starting", "ok")

