"""Write a simulation as the file set of the offline CLI (DESIGN.md formats, exact headers).

anchors.json      {"frame": "roadway", "anchors": [{"id": "A1", "position": [x, y, z]}, ...]}
                  (+ "roadway": {"axis_m", "width_m", "height_m"} where the scenario has one)
body.json         {"tags": {"E": [bx, by, bz], ...}, "track_gauge_m": B, "origin_height_m": h}
                                                               (the selected machine)
tdoa.csv          t,tag,anchor_a,anchor_b,tdoa_m
truth_fixes.csv   t,tag,x,y,z                                  (every blink of every tag)
truth_pose.csv    t,x,y,z,heading_deg,pitch_deg,roll_deg       (the selected machine)
plc.csv           t,name,value                                 (its PLC: inclinometer, tracks)

plc.csv is what the machine's PLC reports (`roadtwin.sim.machine_dynamics.working_data`, the
model plc-sim serves too): the inclinometer reads the true pitch and roll plus its bias and
white noise, the crawler speeds are the truth's advance and yaw rate (v -/+ omega B / 2),
sampled at PLC_RATE_HZ from PLC_OFFSET_S on (between the blinks, on the same clock as
tdoa.csv).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import ConfigError
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import Simulation, TdoaRows, async_pairs, simulate, sync_frames
from roadtwin.sim.site import (
    Machine,
    Scenario,
    indoor,
    indoor_walk,
    many_tags,
    paper_lab,
    roadway,
    roadway8,
    roadway_100,
    roadway_tags,
    roadway_vehicle,
    roof_only,
    walls_roof,
)
from roadtwin.site_roadway import roadway_json

TDOA_HEADER = "t,tag,anchor_a,anchor_b,tdoa_m"
FIXES_HEADER = "t,tag,x,y,z"
POSE_HEADER = "t,x,y,z,heading_deg,pitch_deg,roll_deg"

#: Decimal places in the CSV files: 1 ns for times, 1 nm for lengths, 1e-9 deg for angles, far
#: below every physical error, so the files carry the simulation at full useful precision.
DECIMALS = 9

#: Sample rate and first sample time of plc.csv (s): 10 Hz, half a blink after the blinks.
PLC_RATE_HZ = 10.0
PLC_OFFSET_S = 0.05
#: The PLC variables plc.csv carries (DESIGN.md, PLC.csv).
PLC_NAMES = ("inclinometer_pitch_deg", "inclinometer_roll_deg", "track_left_speed_mps",
             "track_right_speed_mps")

SCENARIOS = ("paper_lab", "roadway", "many_tags", "indoor", "roof_only", "walls_roof",
             "roadway_100", "roadway_tags", "indoor_walk", "roadway_vehicle", "roadway8")
MODES = ("sync", "async")
#: Named channels of `roadtwin simulate --channel` and the site file's [site] sim_channel.
CHANNELS = ("nlos", "los", "realistic")


def channel_by_name(name: str) -> ChannelConfig:
    """"nlos" (ChannelConfig(): Markov NLOS episodes, outliers, misses), "los" (line of sight
    only) or "realistic" (ChannelConfig.realistic(): heavy tails, antenna pattern, anchor clock
    residuals, burst losses on top of "nlos")."""
    if name == "nlos":
        return ChannelConfig()
    if name == "los":
        return ChannelConfig.los()
    if name == "realistic":
        return ChannelConfig.realistic()
    raise ConfigError(f"channel must be one of {CHANNELS}, got {name!r}")


def _fmt(a: NDArray) -> NDArray:
    return np.char.mod(f"%.{DECIMALS}f", np.asarray(a, dtype=float))


def _write_csv(path: Path, header: str, columns: list[NDArray]) -> None:
    """Write string columns (each (N,)) joined by commas, vectorised (no per-row Python)."""
    if columns and columns[0].shape[0]:
        line = columns[0].astype(object)
        for c in columns[1:]:
            line = line + "," + c.astype(object)
        body = "\n".join(line.tolist()) + "\n"
    else:
        body = ""
    path.write_text(header + "\n" + body, encoding="utf-8")


def write_tdoa_csv(path: Path, rows: TdoaRows) -> None:
    tags = np.asarray(rows.tag_ids, dtype=object)
    anc = np.asarray(rows.anchor_ids, dtype=object)
    _write_csv(
        path,
        TDOA_HEADER,
        [_fmt(rows.t_s), tags[rows.tag], anc[rows.anchor_a], anc[rows.anchor_b], _fmt(rows.tdoa_m)],
    )


def write_scenario_files(
    out_dir: str | Path,
    scenario: Scenario,
    duration_s: float | None = None,
    seed: int = 0,
    mode: str = "sync",
    los: bool = False,
    channel: ChannelConfig | None = None,
    reference: str = "first",
    machine: str | None = None,
) -> dict[str, Path]:
    """Simulate and write the five files into out_dir (created). Returns {name: path}.

    mode: "sync" (reference-anchor frames) or "async" (one ring pair per blink).
    los: use ChannelConfig.los() (ignored when channel is given). machine: whose body and truth
    pose to write (default the scenario's first machine); truth_fixes.csv holds all tags.
    """
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    cfg = channel if channel is not None else (ChannelConfig.los() if los else ChannelConfig())
    sim = simulate(scenario, duration_s, seed, cfg)
    rows = sync_frames(sim.records, reference) if mode == "sync" else async_pairs(sim.records)
    return write_simulation(out_dir, sim, rows, machine)


def write_simulation(
    out_dir: str | Path, sim: Simulation, rows: TdoaRows, machine: str | None = None
) -> dict[str, Path]:
    """Write an already computed simulation and TDOA rows (see write_scenario_files)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = sim.scenario
    mach = sc.machines[0] if machine is None else sc.machine(machine)
    paths = {
        k: out / f"{k}.{ext}"
        for k, ext in (
            ("anchors", "json"),
            ("body", "json"),
            ("tdoa", "csv"),
            ("truth_fixes", "csv"),
            ("truth_pose", "csv"),
            ("plc", "csv"),
        )
    }
    anchors: dict[str, object] = {
        "frame": sc.frame,
        "anchors": [{"id": a.id, "position": [float(v) for v in a.position]} for a in sc.anchors],
    }
    if sc.roadway is not None:
        anchors["roadway"] = roadway_json(sc.roadway)
    paths["anchors"].write_text(json.dumps(anchors, indent=2) + "\n", encoding="utf-8")
    body: dict[str, object] = {"tags": {k: [float(v) for v in b] for k, b in mach.tags.items()}}
    body.update(body_options(sc, mach))
    paths["body"].write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
    write_tdoa_csv(paths["tdoa"], rows)
    rec, truth = sim.records, sim.truth
    tags = np.asarray(rec.tag_ids, dtype=object)
    p = truth.tag_pos_m
    _write_csv(
        paths["truth_fixes"],
        FIXES_HEADER,
        [_fmt(rec.t_s), tags[rec.tag], _fmt(p[:, 0]), _fmt(p[:, 1]), _fmt(p[:, 2])],
    )
    write_plc_csv(paths["plc"], mach, sim.duration_s, sim.seed)
    t = truth.pose_t_s[mach.id]
    c = truth.pose_pos_m[mach.id]
    a = truth.pose_angles_deg[mach.id]
    _write_csv(
        paths["truth_pose"],
        POSE_HEADER,
        [
            _fmt(t),
            _fmt(c[:, 0]),
            _fmt(c[:, 1]),
            _fmt(c[:, 2]),
            _fmt(a[:, 0]),
            _fmt(a[:, 1]),
            _fmt(a[:, 2]),
        ],
    )
    return paths


def body_options(sc: Scenario, mach: Machine) -> dict[str, float]:
    """BODY.json's track_gauge_m (the simulated PLC's) and origin_height_m: the machine
    centre's height over the floor at the start (the scenario's roadway floor where it has
    one, else z = 0, the floor of the built-in scenarios)."""
    from roadtwin.sim.machine_dynamics import DEFAULT_PARAMS

    if mach.origin_height_m is not None:  # a machine the scenario stands on its floor
        return {"track_gauge_m": DEFAULT_PARAMS.track_gauge_m,
                "origin_height_m": float(mach.origin_height_m)}
    centre, _ = mach.trajectory.evaluate(np.array([0.0]))
    floor = 0.0
    rw = getattr(sc, "roadway", None)
    if rw is not None:
        from roadtwin.geometry.roadway import floor_height

        floor = float(floor_height(rw, centre)[0])
    return {"track_gauge_m": DEFAULT_PARAMS.track_gauge_m,
            "origin_height_m": round(float(centre[0, 2]) - floor, DECIMALS)}


def simulated_plc(mach: Machine, duration_s: float, seed: int) -> tuple[NDArray, dict[str, NDArray]]:
    """(t_s (S,), {name: values (S,)}) of the machine's simulated PLC (module docstring)."""
    from roadtwin.sim.machine_dynamics import working_data

    t = np.arange(PLC_OFFSET_S, duration_s, 1.0 / PLC_RATE_HZ)
    t_ns = np.round(t * 1e9).astype(np.int64)
    wd = working_data(t_ns, 0, duration_s + 1.0, mach.trajectory, seed=seed)
    return t, {n: np.asarray(wd[n], dtype=float) for n in PLC_NAMES}


def write_plc_csv(path: Path, mach: Machine, duration_s: float, seed: int) -> None:
    """plc.csv of the machine (module docstring), long form t,name,value."""
    t, wd = simulated_plc(mach, duration_s, seed)
    ts = np.repeat(_fmt(t), len(PLC_NAMES))
    names = np.tile(np.asarray(PLC_NAMES, dtype=object), t.size)
    vals = np.stack([wd[n] for n in PLC_NAMES], axis=1).ravel()
    _write_csv(path, "t,name,value", [ts, names.astype(str), _fmt(vals)])


def build_scenario(name: str, n_tags: int = 1000, motion: str = "stop_and_go") -> Scenario:
    """Scenario by name: "paper_lab" (motion "stop_and_go" | "continuous"), "roadway",
    "many_tags" (n_tags tags in the roadway), "indoor" (cluttered 8-anchor hall, a flying tag),
    and the roadways of issue 20 (each with its roadway model): "roof_only" (40 m, 10 anchors
    on the roof at one height), "walls_roof" (40 m, 8 anchors on walls and roof every 5.7 m),
    "roadway_100" (100 m, 21 staggered anchors every 5 m, three roadheaders), "roadway_tags"
    (that roadway with n_tags single tags at 0.3 - 2.5 m); and for issue 23 "indoor_walk" (the
    hall, a person walking and stopping), "roadway_vehicle" (a shuttle car, stop and go),
    "roadway8" (40 m, 8 anchors, a roadheader cutting, standing, tramming)."""
    if name == "paper_lab":
        return paper_lab(motion)
    if name == "roadway":
        return roadway()
    if name == "many_tags":
        return many_tags(n_tags)
    if name == "indoor":
        return indoor()
    if name == "roof_only":
        return roof_only()
    if name == "walls_roof":
        return walls_roof()
    if name == "roadway_100":
        return roadway_100()
    if name == "roadway_tags":
        return roadway_tags(n_tags)
    if name == "indoor_walk":
        return indoor_walk()
    if name == "roadway_vehicle":
        return roadway_vehicle()
    if name == "roadway8":
        return roadway8()
    raise ConfigError(f"scenario must be one of {SCENARIOS}, got {name!r}")


def simulate_to_dir(
    out_dir: str | Path,
    scenario: str = "paper_lab",
    *,
    duration_s: float | None = None,
    seed: int = 0,
    mode: str = "sync",
    los: bool = False,
    motion: str = "stop_and_go",
    n_tags: int = 1000,
    sigma_toa_m: float | None = None,
    p_miss: float | None = None,
    nlos: bool | None = None,
    reference: str = "first",
    machine: str | None = None,
    channel: str | None = None,
    nlos_share: float | None = None,
) -> dict[str, Path]:
    """CLI entry (`roadtwin simulate`): build a named scenario, pick the channel, write the files.

    los=True starts from ChannelConfig.los(); sigma_toa_m / p_miss / nlos override single
    parameters of the chosen channel when given; nlos_share (0 < f < 1) sets the share of time
    a link is obstructed (mean_clear_s = mean_obstructed_s (1 - f) / f). channel: a name of
    CHANNELS (wins over los).
    """
    sc = build_scenario(scenario, n_tags=n_tags, motion=motion)
    cfg = channel_by_name(channel if channel is not None else ("los" if los else "nlos"))
    changes: dict[str, float | bool] = {}
    if sigma_toa_m is not None:
        changes["sigma_toa_m"] = float(sigma_toa_m)
    if p_miss is not None:
        changes["p_miss"] = float(p_miss)
    if nlos is not None:
        changes["nlos"] = bool(nlos)
    if nlos_share is not None:
        if not 0.0 < nlos_share < 1.0:
            raise ConfigError(f"nlos_share must be in (0, 1), got {nlos_share!r}")
        changes["mean_clear_s"] = cfg.mean_obstructed_s * (1.0 - nlos_share) / nlos_share
    cfg = cfg.with_(**changes) if changes else cfg
    return write_scenario_files(out_dir, sc, duration_s, seed, mode, los, cfg, reference, machine)
