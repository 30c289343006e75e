"""A small real pipeline run for the stats, views and Grafana tests.

The paper lab is simulated (seeded, LOS, 5 cm TOA noise, stop-and-go), every blink located by
the locator's batch chain (Chan-Taylor + MCKF, as `roadtwin evaluate`), the machine pose fitted
(rigid), and the resulting TagFix / MachinePose messages, with PLC samples, operator commands
and their results, and service Health derived from the same run, are written by the real
TwinStore into a backend (MariaDB or SQLite) and, for the MCAP tests, by the real
ArchiveWriter into an archive.

The run starts at RUN_EPOCH_NS = 2025-12-13 23:59:40 UTC and lasts RUN_S seconds: it crosses
UTC midnight (two day partitions) and, with the site's [shifts] calendar in Asia/Shanghai
(shifts at 00:00 / 08:00 / 16:00 local = 16:00 / 00:00 / 08:00 UTC), the boundary between the
"night" shift of 2025-12-14 (local) and the "day" shift.
"""

from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from roadtwin.config import load_site
from roadtwin.evaluate import (
    ROADHEADER_ACCEL_PSD,
    ROADHEADER_SPEED_SIGMA_MPS,
    anchor_set,
    tdoa_table,
)
from roadtwin.formats import FixTable
from roadtwin.locator.batch import Fixes, LocateOptions, locate_table
from roadtwin.messages import (
    CommandResult,
    Health,
    MachineCommand,
    MachinePose,
    Message,
    PlcSample,
    TagFix,
)
from roadtwin.pose_fusion.batch import PoseTable, poses_from_fixes
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import Simulation, simulate, sync_frames
from roadtwin.twin_store.backend import Backend
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore

RUN_EPOCH_NS = 1_765_670_380 * 1_000_000_000  # 2025-12-13 23:59:40 UTC
RUN_S = 40.0
SEED = 7
SIGMA_TOA_M = 0.05
SITE = "paper-lab"
MACHINE = "RH1"
#: Planned axis of the test site: from (0, 1.5, 0.7) along +x, 2 % up-grade.
AXIS_START = (0.0, 1.5, 0.7)
AXIS_END = (10.0, 1.5, 0.9)
#: PLC sampling period of the fixture (s) and the cutter current while cutting / not (A).
PLC_PERIOD_S = 0.5
CUT_A, IDLE_A = 120.0, 2.0
#: Seconds [from, to) after the start while the emergency stop is set (one alarm event).
ESTOP_S = (20.0, 23.0)
#: A PLC outage on the record (issue 22): one bad sample without values, between two good ones.
PLC_OUTAGE_S = 30.25
#: Commands: (seconds after start, command id, status of the result, or None = no result).
COMMANDS = (
    (5.0, "cmd-1", "executed"),
    (12.0, "cmd-2", "rejected"),
    (25.0, "cmd-3", "failed"),
    (30.0, "cmd-4", None),
)
#: A replay of cmd-1 (seconds after start): plc-collector answers it "rejected" (replayed);
#: v_command must keep cmd-1's first outcome, "executed".
REPLAY_S = (8.0, "cmd-1")
HEALTH_SERVICES = ("locator", "pose-fusion", "twin-store")
#: Poses dropped in [from, to) seconds after the start: a pose gap of ~2.1 s.
POSE_GAP_S = (32.0, 34.0)


def site_toml(tmp: Path) -> Path:
    """The embedded paper-lab site plus a planned axis and an Asia/Shanghai shift calendar."""
    from importlib import resources

    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    axis = (
        f"axis_start_m = [{', '.join(map(str, AXIS_START))}]\n"
        f"axis_end_m = [{', '.join(map(str, AXIS_END))}]\n"
    )
    # the fixture's own planned axis (the old keys, converted) in place of the lab's room
    start = text.index("[site.roadway]\n")
    text = text[:start] + text[text.index("\n[", start) + 1:]
    text = text.replace("[site]\n", "[site]\n" + axis, 1)
    text += (
        '\n[shifts]\ntimezone = "Asia/Shanghai"\nstarts = ["00:00", "08:00", "16:00"]\n'
        'names = ["night", "day", "evening"]\npose_gap_s = 1.0\n'
    )
    path = tmp / "site.toml"
    path.write_text(text, "utf-8")
    return path


@dataclass
class PipelineRun:
    sim: Simulation
    fixes: Fixes
    poses: PoseTable
    messages: list[Message]
    site_path: Path

    def t_ns(self, t_s: float) -> int:
        return RUN_EPOCH_NS + round(t_s * 1e9)


def _moving(sim: Simulation, t_s: np.ndarray) -> np.ndarray:
    """True where the truth pose moves (the fixture cuts while the machine stands)."""
    tt = sim.truth.pose_t_s[MACHINE]
    pos = sim.truth.pose_pos_m[MACHINE]
    v = np.r_[0.0, np.linalg.norm(np.diff(pos, axis=0), axis=1)]
    return v[np.clip(np.searchsorted(tt, t_s), 0, tt.size - 1)] > 1e-9


def build_run(tmp: Path, *, pose_gap: bool = True) -> PipelineRun:
    sc = build_scenario("paper_lab")
    sim = simulate(sc, RUN_S, SEED, ChannelConfig.los(SIGMA_TOA_M))
    opts = LocateOptions(
        solver="chan-taylor", filter="mckf", sigma_toa_m=SIGMA_TOA_M,
        accel_psd_m2ps3=ROADHEADER_ACCEL_PSD, speed_sigma_mps=ROADHEADER_SPEED_SIGMA_MPS,
    )  # fmt: skip
    fixes = locate_table(tdoa_table(sync_frames(sim.records)), anchor_set(sim), opts)
    body = {k: np.asarray(v, dtype=float) for k, v in sc.machines[0].tags.items()}
    poses = poses_from_fixes(
        FixTable(fixes.t_s, fixes.tag, fixes.pos_m, {}), body, method="rigid", max_gap_s=0.5
    )
    run = PipelineRun(sim, fixes, poses, [], site_toml(tmp))
    out: list[Message] = []
    for k in range(len(fixes)):
        c = fixes.cov_m2[k]
        out.append(TagFix(
            site=SITE, tag=str(fixes.tag[k]), seq=k, t_ns=run.t_ns(float(fixes.t_s[k])),
            x_m=float(fixes.pos_m[k, 0]), y_m=float(fixes.pos_m[k, 1]), z_m=float(fixes.pos_m[k, 2]),
            cov_m2=[float(c[0, 0]), float(c[0, 1]), float(c[0, 2]), float(c[1, 1]),
                    float(c[1, 2]), float(c[2, 2])],
            solver="chan-taylor", filter="mckf", n_anchors=int(fixes.n_anchors[k]),
            residual_m=0.0, flags=["nlos_suspected"] if k % 50 == 0 else [],
        ))  # fmt: skip
    fit = poses.fit
    for k in range(poses.t_s.size):
        if pose_gap and POSE_GAP_S[0] <= poses.t_s[k] < POSE_GAP_S[1]:
            continue
        rms = float(fit.rms_m[k])
        out.append(MachinePose(
            site=SITE, machine=MACHINE, t_ns=run.t_ns(float(poses.t_s[k])),
            x_m=float(fit.t[k, 0]), y_m=float(fit.t[k, 1]), z_m=float(fit.t[k, 2]),
            heading_deg=float(fit.heading_deg[k]), pitch_deg=float(fit.pitch_deg[k]),
            roll_deg=float(fit.roll_deg[k]), fit_rms_m=rms, tags=["E", "F", "G"],
            quality="ok" if rms < 0.05 else "degraded", flags=[],
        ))  # fmt: skip
    t_plc = np.arange(0.0, RUN_S, PLC_PERIOD_S)
    moving = _moving(sim, t_plc)
    for t, mv in zip(t_plc, moving, strict=True):
        estop = ESTOP_S[0] <= t < ESTOP_S[1]
        out.append(PlcSample(
            site=SITE, machine=MACHINE, t_ns=run.t_ns(float(t)),
            values={
                "cutter_current_a": IDLE_A if (mv or estop) else CUT_A,
                "track_left_speed_mps": 0.05 if mv else 0.0, "methane_pct": 0.21,
                "estop": bool(estop), "fault_code": 0, "operating_mode": "auto",
            },
            quality="good",
        ))  # fmt: skip
    out.append(PlcSample(
        site=SITE, machine=MACHINE, t_ns=run.t_ns(PLC_OUTAGE_S), values={}, quality="bad",
        flags=["bad:cutter_current_a:BadNoCommunication", "no_communication"],
    ))  # fmt: skip
    for t, cid, status in COMMANDS:
        out.append(MachineCommand(
            site=SITE, machine=MACHINE, command_id=cid, t_ns=run.t_ns(t), operator="op1",
            target="cutting_head_speed_rpm", value=40.0, reason="test",
            # signed, as the collector executes no other (the store has no keys here: NULL)
            key_id="op1-0000000000000000", sig_alg="ed25519", signature="c2lnbmVk",
        ))  # fmt: skip
        if status is not None:
            out.append(CommandResult(
                site=SITE, machine=MACHINE, command_id=cid, t_ns=run.t_ns(t + 0.2),
                status=status, message=status,
            ))  # fmt: skip
    t, cid = REPLAY_S
    out.append(CommandResult(
        site=SITE, machine=MACHINE, command_id=cid, t_ns=run.t_ns(t), status="rejected",
        message="replayed: command_id already seen", check="replayed",
    ))  # fmt: skip
    for i, t in enumerate(np.arange(0.0, RUN_S, 1.0)):
        for svc in HEALTH_SERVICES:
            out.append(Health(
                site=SITE, service=svc, instance="main", t_ns=run.t_ns(float(t)),
                status="starting" if i == 0 else "ok", uptime_s=float(t),
                counters={"in": i},
            ))  # fmt: skip
    run.messages = out
    return run


def store_run(run: PipelineRun, backend: Backend) -> dict[str, int]:
    """Write the run through the real TwinStore (migrations, site tables, batches)."""
    site = load_site(run.site_path)
    with tempfile.TemporaryDirectory() as spool_dir:
        store = TwinStore(backend, Spool(spool_dir, fsync=False), batch_size=500)
        store.start()
        backend.write_site(site, RUN_EPOCH_NS)
        for m in run.messages:
            store.submit(m)
            store.tick()
        store.close()
        counters = store.counters()
    assert counters["rejected"] == 0 and counters["db_rejected"] == 0, counters
    return counters


def archive_run(run: PipelineRun, folder: Path) -> Path:
    """Write the run's messages into an MCAP archive (real ArchiveWriter)."""
    from roadtwin.archive.writer import ArchiveWriter

    with ArchiveWriter(folder, foxglove_channels=False) as w:
        for m in sorted(run.messages, key=lambda m: m.t_ns):
            w.write(m.key(), m, m.t_ns)
    return folder


def with_epoch(msg: Message, t_ns: int) -> Message:
    return dataclasses.replace(msg, t_ns=t_ns)  # type: ignore[type-var]
