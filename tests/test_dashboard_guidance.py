"""The twin view's guidance numbers and alarm states, without a browser.

Guidance: on a curved axis polyline, the chainage, transverse and vertical offsets, heading
and pitch errors and the distance to the face match a computation by hand. Alarms: the
ISA-18.2 states (raise, ack, clear; returned unacknowledged), shelving needs a reason and
ends, and a lost PLC link suppresses the PLC-value alarms (one alarm for one cause)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from roadtwin.dashboard.alarms import AlarmEngine, AlarmError, read_events
from roadtwin.dashboard.guidance import Guidance, Tolerances, wrap180
from roadtwin.geometry.roadway import Roadway

NS = 1_000_000_000


def test_guidance_matches_a_hand_computation_on_a_curved_axis() -> None:
    # floor centreline: 10 m east rising 0.5 m, then 45 deg to the left over 10 x 10 m rising 0.5 m
    rw = Roadway(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.5], [20.0, 10.0, 1.0]]), 4.0, 3.5)
    g = Guidance(rw, Tolerances(0.15, 0.3, 2.0, 2.0), {"RH1": 1.0}, face_chainage_m=30.0)
    out = g.of("RH1", 15.0, 6.0, 2.0, heading_deg=50.0, pitch_deg=3.0)
    # by hand: second segment d = (10, 10), |d| = sqrt(200); rel = p - P1 = (5, 6)
    seg = math.sqrt(200.0)
    u = (5 * 10 + 6 * 10) / 200.0  # 0.55
    assert out["chainage_m"] == pytest.approx(10.0 + u * seg)  # 17.778 m
    # transverse: t x rel with t = (1, 1)/sqrt 2: (6 - 5)/sqrt 2 = +0.707 m, to the left
    assert out["transverse_m"] == pytest.approx(1.0 / math.sqrt(2.0))
    # vertical: z - floor(0.5 + 0.55 * 0.5) - design height 1.0 = 0.225 m
    assert out["vertical_m"] == pytest.approx(2.0 - 0.775 - 1.0)
    assert out["design_heading_deg"] == pytest.approx(45.0)
    assert out["heading_err_deg"] == pytest.approx(5.0)
    grade = math.degrees(math.atan2(0.5, seg))  # 2.025 deg
    assert out["pitch_err_deg"] == pytest.approx(3.0 - grade)
    assert out["face_distance_m"] == pytest.approx(30.0 - (10.0 + u * seg))
    assert out["length_m"] == pytest.approx(10.0 + seg)
    # against the tolerances: transverse 0.71 > 0.15 and heading 5 > 2 out; vertical 0.225 < 0.3
    assert out["out_of_tolerance"] == ["transverse", "heading"]
    # on the first segment, right of the axis, heading across the wrap
    first = g.of("RH1", 4.0, -0.1, 1.2, heading_deg=359.0, pitch_deg=2.5)
    assert first["chainage_m"] == pytest.approx(4.0)
    assert first["transverse_m"] == pytest.approx(-0.1)
    assert first["vertical_m"] == pytest.approx(1.2 - 0.2 - 1.0)
    assert first["heading_err_deg"] == pytest.approx(-1.0)
    assert first["pitch_err_deg"] == pytest.approx(2.5 - math.degrees(math.atan2(0.5, 10.0)))
    assert first["out_of_tolerance"] == []
    assert wrap180(181.0) == pytest.approx(-179.0)


def test_a_machine_standing_level_on_the_floor_is_on_the_design_height() -> None:
    """The design height of a machine's origin defaults to its origin_height_m (the height it
    stands at when level): the lab's machine on the floor is at vertical 0, not +0.35 m off
    (half its body) in a standing out-of-tolerance bar; [dashboard] design_height_m wins."""
    import dataclasses

    from roadtwin.config import load_site
    from roadtwin.dashboard import guidance as gd
    from roadtwin.dashboard.scene import roadway

    site = load_site(None)
    assert site.machines[0].origin_height_m == pytest.approx(0.7)
    g = gd.for_site(site, roadway(site), {"RH1": 0.7})
    out = g.of("RH1", 2.0, 1.5, 0.7, heading_deg=0.0, pitch_deg=0.0)
    assert out["vertical_m"] == pytest.approx(0.0) and out["out_of_tolerance"] == []
    site2 = dataclasses.replace(site, dashboard=dataclasses.replace(site.dashboard,
                                                                     design_height_m=1.0))
    out2 = gd.for_site(site2, roadway(site2), {"RH1": 0.7}).of("RH1", 2.0, 1.5, 0.7, 0.0, 0.0)
    assert out2["vertical_m"] == pytest.approx(-0.3)


class Clock:
    def __init__(self) -> None:
        self.t = 1_800_000_000 * NS

    def __call__(self) -> int:
        return self.t


def engine(clock: Clock, events: list[dict]) -> AlarmEngine:
    return AlarmEngine("lab", ("RH1", "RH2"), 1.0, 2.0, 5.0, plc_machines=("RH1",),
                       on_event=events.append, clock_ns=clock)  # fmt: skip


def plc(methane: float = 0.3, **over: object) -> dict:
    return {"methane_pct": methane, "emergency_stop": False, "fault_code": 0,
            "hydraulic_pressure_mpa": 15.0, "oil_temperature_c": 40.0, **over}  # fmt: skip


def active(e: AlarmEngine) -> set[str]:
    return {f"{a['machine']}:{a['alarm']}:{a['state']}" for a in e.snapshot()["summary"]}


def test_alarm_states_ack_clear_and_returned_unacked() -> None:
    clock, events = Clock(), []
    e = engine(clock, events)
    e.on_plc("RH1", clock.t, plc(), [])
    assert active(e) == set()
    e.on_plc("RH1", clock.t, plc(1.4, emergency_stop=True, fault_code=417,
                                 hydraulic_pressure_mpa=31.0, oil_temperature_c=77.0), [])  # fmt: skip
    assert active(e) == {"RH1:methane:active_unacked", "RH1:estop:active_unacked",
                         "RH1:fault:active_unacked", "RH1:hydraulic:active_unacked",
                         "RH1:oil:active_unacked"}  # fmt: skip
    summary = e.snapshot()["summary"]
    assert [a["priority"] for a in summary][:2] == ["high", "high"]  # by priority first
    assert "1.40 %" in next(a for a in summary if a["alarm"] == "methane")["message"]
    e.act("RH1", "methane", "ack", "operator", "seen")
    with pytest.raises(AlarmError):
        e.act("RH1", "methane", "ack", "operator")  # nothing to acknowledge
    clock.t += NS
    e.on_plc("RH1", clock.t, plc(0.3), [])  # everything back to normal, acks pending but one
    assert active(e) == {"RH1:estop:returned_unacked", "RH1:fault:returned_unacked",
                         "RH1:hydraulic:returned_unacked", "RH1:oil:returned_unacked"}  # fmt: skip
    for code in ("estop", "fault", "hydraulic", "oil"):
        e.act("RH1", code, "ack", "operator")
    assert active(e) == set()
    acks = [ev for ev in events if ev["event"] == "ack"]
    assert len(acks) == 5 and all(ev["operator"] == "operator" for ev in acks)
    assert [ev["event"] for ev in events if ev["alarm"] == "methane"] == ["raise", "ack", "clear"]


def test_shelve_needs_a_reason_and_ends() -> None:
    clock, events = Clock(), []
    e = engine(clock, events)
    e.on_plc("RH1", clock.t, plc(2.0), [])
    with pytest.raises(AlarmError):
        e.act("RH1", "methane", "shelve", "operator", "", 60.0)
    with pytest.raises(AlarmError):
        e.act("RH1", "methane", "shelve", "operator", "sensor recalibration", 1e6)
    e.act("RH1", "methane", "shelve", "operator", "sensor recalibration", 60.0)
    snap = e.snapshot()
    assert snap["summary"] == [] and snap["shelved"][0]["shelved_by"] == "operator"
    clock.t += 61 * NS
    e.on_plc("RH1", clock.t, plc(2.0), [])  # still high
    e.tick()
    assert active(e) == {"RH1:methane:active_unacked"}
    assert [ev["event"] for ev in events] == ["raise", "shelve", "unshelve"]


def test_a_lost_plc_link_is_one_alarm_and_suppresses_the_plc_values() -> None:
    clock, events = Clock(), []
    e = engine(clock, events)
    e.on_link("RH1", False)  # the collector's first Health, before it connected: no alarm yet
    e.tick()
    assert active(e) == set()
    e.on_plc("RH1", clock.t, plc(), [])
    e.on_link("RH1", True)
    assert active(e) == set()
    e.on_link("RH1", False)
    assert active(e) == {"RH1:plc_comm:active_unacked"}
    e.tick()  # while it is down the PLC values' alarms keep their state (none raised)
    assert active(e) == {"RH1:plc_comm:active_unacked"}
    e.on_link("RH1", True)
    clock.t += NS
    e.on_plc("RH1", clock.t, plc(3.0), [])  # the link is back: the values are judged again
    assert active(e) == {"RH1:plc_comm:returned_unacked", "RH1:methane:active_unacked"}
    # PLC data older than plc_stale_s is a lost link too; RH2 has no PLC: never raised
    clock.t += 6 * NS
    e.tick()
    assert "RH1:plc_comm:active_unacked" in active(e)
    assert not [a for a in e.snapshot()["summary"] if a["machine"] == "RH2"]
    # a PLC that never sends: down once the start-up grace (plc_stale_s) is over
    late = engine(clock, [])
    late.tick()
    assert active(late) == set()
    clock.t += 6 * NS
    late.tick()
    assert active(late) == {"RH1:plc_comm:active_unacked"}
    assert "since the start" in late.snapshot()["summary"][0]["message"]


def test_pose_stale_and_off_course() -> None:
    clock, events = Clock(), []
    e = engine(clock, events)
    g = {"transverse_m": 0.4, "transverse_tol_m": 0.15, "transverse_out": True}
    e.on_pose("RH2", clock.t - 10 * NS, g)  # a pose 10 s old: stale, its course not judged
    assert active(e) == {"RH2:pose_stale:active_unacked"}
    e.on_pose("RH2", clock.t, g)
    assert active(e) == {"RH2:pose_stale:returned_unacked", "RH2:off_course:active_unacked"}
    clock.t += 3 * NS
    e.tick()
    assert "RH2:pose_stale:active_unacked" in active(e)


def test_roadtwin_up_plc_alarm_raises_them_in_the_simulator(tmp_path: Path) -> None:
    from importlib import resources

    from roadtwin.errors import ConfigError
    from roadtwin.plc.sim_server import PlcSim
    from roadtwin.up import resolve_site

    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    config = tmp_path / "site.toml"
    config.write_text(text.replace('var_dir = "./var"', f'var_dir = "{tmp_path / "var"}"'))
    site, _ = resolve_site(config, secure_bus=False, plc_alarms=("RH1:methane", "estop"))
    assert site.plc.sim.alarms == ("RH1:methane", "estop")
    sim = PlcSim(site)  # not started: the alarms are raised from its first scan
    assert sim.machines["RH1"].overrides == {"methane_pct": 1.6}
    assert sim.machines["RH1"].emergency_stop
    for bad in ("methane_high", "RH9:oil"):
        with pytest.raises(ConfigError, match="--plc-alarm"):
            resolve_site(config, secure_bus=False, plc_alarms=(bad,))


def test_stored_alarm_events_are_counted_by_roadtwin_stats(tmp_path: Path) -> None:
    """Engine -> AlarmStore -> alarm_event (migration 0009, SQLite) -> stats' shift figures."""
    from roadtwin.dashboard.alarms import AlarmStore
    from roadtwin.services import Counters
    from roadtwin.stats.shift import shift_alarms
    from roadtwin.stats.sources import Source
    from roadtwin.twin_store.backend import SQLiteBackend

    path = tmp_path / "store.sqlite3"
    be = SQLiteBackend(path)
    be.open()
    assert 9 in be.apply_migrations()
    be.close()
    counters = Counters(("alarms.stored", "alarms.store_errors"))
    store = AlarmStore(counters.count, sqlite_path=str(path))
    clock = Clock()
    e = AlarmEngine("lab", ("RH1",), 1.0, 2.0, 5.0, plc_machines=("RH1",), on_event=store.put,
                    clock_ns=clock)  # fmt: skip
    t0 = clock.t
    e.on_plc("RH1", clock.t, plc(1.5, emergency_stop=True), [])  # 2 high
    clock.t += NS
    e.on_plc("RH1", clock.t, plc(0.3, oil_temperature_c=80.0), [])  # 1 medium; 2 clear
    e.act("RH1", "methane", "ack", "operator")
    e.act("RH1", "oil", "shelve", "operator", "cooler repair", 600.0)
    store.close()
    assert counters.snapshot()["alarms.stored"] == 7 and not counters.snapshot()["alarms.store_errors"]
    rows = read_events(str(path))
    assert [(r["alarm"], r["event"]) for r in rows][-2:] == [("methane", "ack"), ("oil", "shelve")]
    assert rows[-1]["operator"] == "operator" and rows[-1]["t_utc"].startswith("2027-01-15 08:00:01")
    with Source(str(path)) as src:
        figures = shift_alarms(src.scan("alarm"), t0, clock.t + NS)
    assert figures == {"alarms_raised": 3, "alarms_raised_high": 2, "alarms_raised_medium": 1,
                       "alarms_raised_low": 0, "alarms_acked": 1, "alarms_shelved": 1}  # fmt: skip


def test_limit_alarms_have_a_deadband() -> None:
    """ISA-18.2: a value hovering at its limit raises once, not at every sample."""
    clock, events = Clock(), []
    e = engine(clock, events)
    for ch4 in (1.01, 0.99, 1.02, 0.97, 1.01):  # within 5 % below the 1 % limit: stays on
        clock.t += NS
        e.on_plc("RH1", clock.t, plc(ch4), [])
    assert [ev["event"] for ev in events] == ["raise"]
    e.on_plc("RH1", clock.t + NS, plc(0.94), [])
    assert [ev["event"] for ev in events] == ["raise", "clear"]
    g = {"transverse_m": 0.16, "transverse_tol_m": 0.15, "transverse_out": True}
    e.on_pose("RH2", clock.t, g)
    e.on_pose("RH2", clock.t + 1, {**g, "transverse_m": -0.13, "transverse_out": False})
    assert "RH2:off_course:active_unacked" in active(e)  # 0.13 > 0.8 x 0.15: still on
    e.on_pose("RH2", clock.t + 2, {**g, "transverse_m": 0.11, "transverse_out": False})
    assert "RH2:off_course:returned_unacked" in active(e)


def test_the_collectors_outage_sample_is_a_lost_link_at_once() -> None:
    clock, events = Clock(), []
    e = engine(clock, events)
    e.on_plc("RH1", clock.t, plc(), [])
    outage = [f"bad:{n}:BadNoCommunication" for n in plc()] + ["no_communication"]
    e.on_plc("RH1", clock.t + 1, {}, outage)
    assert active(e) == {"RH1:plc_comm:active_unacked"}
    assert "no communication" in e.snapshot()["summary"][0]["message"]
    e.on_plc("RH1", clock.t + 2, plc(), [])  # the first sample after the reconnection
    assert active(e) == {"RH1:plc_comm:returned_unacked"}
