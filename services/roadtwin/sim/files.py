"""Write a simulation as the file set of the offline CLI (DESIGN.md formats, exact headers).

anchors.json      {"frame": "roadway", "anchors": [{"id": "A1", "position": [x, y, z]}, ...]}
body.json         {"tags": {"E": [bx, by, bz], ...}}           (the selected machine)
tdoa.csv          t,tag,anchor_a,anchor_b,tdoa_m
truth_fixes.csv   t,tag,x,y,z                                  (every blink of every tag)
truth_pose.csv    t,x,y,z,heading_deg,pitch_deg,roll_deg       (the selected machine)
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
    Scenario,
    indoor,
    indoor_walk,
    many_tags,
    paper_lab,
    roadway,
    roadway8,
    roadway_vehicle,
)

TDOA_HEADER = "t,tag,anchor_a,anchor_b,tdoa_m"
FIXES_HEADER = "t,tag,x,y,z"
POSE_HEADER = "t,x,y,z,heading_deg,pitch_deg,roll_deg"

#: Decimal places in the CSV files: 1 ns for times, 1 nm for lengths, 1e-9 deg for angles, far
#: below every physical error, so the files carry the simulation at full useful precision.
DECIMALS = 9

SCENARIOS = ("paper_lab", "roadway", "many_tags", "indoor", "indoor_walk", "roadway_vehicle",
             "roadway8")  # fmt: skip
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
        )
    }
    anchors = {
        "frame": sc.frame,
        "anchors": [{"id": a.id, "position": [float(v) for v in a.position]} for a in sc.anchors],
    }
    paths["anchors"].write_text(json.dumps(anchors, indent=2) + "\n", encoding="utf-8")
    body = {"tags": {k: [float(v) for v in b] for k, b in mach.tags.items()}}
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


def build_scenario(name: str, n_tags: int = 1000, motion: str = "stop_and_go") -> Scenario:
    """Scenario by name: "paper_lab" (motion "stop_and_go" | "continuous"), "roadway",
    "many_tags" (n_tags tags in the roadway), "indoor" (cluttered 8-anchor hall, a flying tag),
    "indoor_walk" (the hall, a person walking and stopping), "roadway_vehicle" (a shuttle car,
    stop and go), "roadway8" (40 m, 8 anchors, a roadheader cutting, standing, tramming)."""
    if name == "paper_lab":
        return paper_lab(motion)
    if name == "roadway":
        return roadway()
    if name == "many_tags":
        return many_tags(n_tags)
    if name == "indoor":
        return indoor()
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
) -> dict[str, Path]:
    """CLI entry (`roadtwin simulate`): build a named scenario, pick the channel, write the files.

    los=True starts from ChannelConfig.los(); sigma_toa_m / p_miss / nlos override single
    parameters of the chosen channel when given. channel: a name of CHANNELS (wins over los).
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
    cfg = cfg.with_(**changes) if changes else cfg
    return write_scenario_files(out_dir, sc, duration_s, seed, mode, los, cfg, reference, machine)
