"""Long run of the live twin against the simulator's truth (issue 10).

Runs ``roadtwin up --duration N`` on the EMBEDDED default site (the paper's lab, stop-and-go
laps that jump back to the start every lap) in a temporary working directory, so its var/ is
fresh; subscribes on the router of the site file ``up`` writes (var/up/site.toml) to

- the simulator's truth ``roadtwin-sim/<site>/machine/*/truth`` (sim-anchors, ``--truth``),
- the measured poses ``roadtwin/<site>/machine/*/pose``,
- the Health of every service (the locator's restart counters ``track.track_restarts_*``),

and prints per minute of the run (pose t_ns since the anchors' clock epoch): the machine
position error |p_pose - p_truth| (median, p95, max, count) and the share of ok / degraded / bad
poses. The truth is interpolated linearly at each pose's t_ns within a lap (nearest sample
across the jump between laps). At the end it reads the stored poses from var/roadtwin.sqlite3
and compares their count with the poses seen on the bus.

The default site uses fixed ports (router tcp/127.0.0.1:7447, ingest udp 47600): the bench
stops at once when they are taken.

    PYTHONPATH=services python tests/bench/bench_longrun.py [--seconds 600] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import SiteConfig, load_site
from roadtwin.messages import Health, MachinePose, Message

#: Default run length (s).
DEFAULT_SECONDS = 600.0
#: Bin width of the table (s).
BIN_S = 60.0
#: Ports of the embedded default site (router TCP, ingest UDP).
DEFAULT_ROUTER_PORT = 7447
DEFAULT_UDP_PORT = 47600
#: Longest wait for `up` to write its site file (s).
SITE_FILE_WAIT_S = 30.0
#: Truth samples further apart than this are not interpolated between (a lap jump), m.
JUMP_M = 0.3
#: Extra time `up` gets beyond --seconds to stop (s).
STOP_GRACE_S = 60.0


@dataclass
class Collected:
    truth: dict[str, list[tuple[int, float, float, float]]] = field(default_factory=dict)
    poses: list[tuple[str, int, float, float, float, str]] = field(default_factory=list)
    health: dict[str, Health] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_truth(self, key: str, msg: Message) -> None:
        assert isinstance(msg, MachinePose)
        with self.lock:
            self.truth.setdefault(msg.machine, []).append((msg.t_ns, msg.x_m, msg.y_m, msg.z_m))

    def on_site(self, key: str, msg: Message) -> None:
        with self.lock:
            if isinstance(msg, MachinePose):
                self.poses.append((msg.machine, msg.t_ns, msg.x_m, msg.y_m, msg.z_m, msg.quality))
            elif isinstance(msg, Health):
                self.health[msg.service] = msg


def ports_free() -> list[str]:
    """The default site's ports that are taken (empty: free)."""
    taken = []
    for kind, port in (
        (socket.SOCK_STREAM, DEFAULT_ROUTER_PORT),
        (socket.SOCK_DGRAM, DEFAULT_UDP_PORT),
    ):
        with socket.socket(socket.AF_INET, kind) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME-WAIT is no owner
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                taken.append(f"{'tcp' if kind == socket.SOCK_STREAM else 'udp'}/{port}")
    return taken


def truth_at(truth: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Truth position at t_ns: linear between the two neighbouring samples, nearest sample when
    they are more than JUMP_M apart (the jump back to the start between laps). truth: (N, 4)
    rows t_ns, x, y, z sorted by t_ns. NaN outside the truth's time span."""
    t = truth[:, 0]
    j = np.clip(np.searchsorted(t, t_ns), 1, len(t) - 1)
    t0, t1 = t[j - 1], t[j]
    p0, p1 = truth[j - 1, 1:], truth[j, 1:]
    w = np.clip((t_ns - t0) / np.maximum(t1 - t0, 1), 0.0, 1.0)[:, None]
    lin = p0 + w * (p1 - p0)  # p = p0 + (t - t0) / (t1 - t0) (p1 - p0)
    near = np.where((w < 0.5), p0, p1)
    jump = np.linalg.norm(p1 - p0, axis=1) > JUMP_M
    out = np.where(jump[:, None], near, lin)
    outside = (t_ns < t[0]) | (t_ns > t[-1])
    out[outside] = np.nan
    return out


def table(col: Collected, epoch_ns: int) -> tuple[str, dict[str, int]]:
    """The per-minute table (markdown) and totals."""
    lines = [
        "| minute | poses | median (m) | p95 (m) | max (m) | ok / degraded / bad (%) |",
        "|---|---|---|---|---|---|",
    ]
    with col.lock:
        poses = list(col.poses)
        truths = {m: np.array(sorted(v), dtype=float) for m, v in col.truth.items()}
    totals = {"poses": len(poses), "no_truth": 0}
    if not poses:
        return "\n".join(lines), totals
    machine = np.array([p[0] for p in poses])
    t_ns = np.array([p[1] for p in poses], dtype=float)
    pos = np.array([p[2:5] for p in poses], dtype=float)
    quality = np.array([p[5] for p in poses])
    err = np.full(len(poses), np.nan)
    for m, tr in truths.items():
        sel = machine == m
        if sel.any() and len(tr) >= 2:
            err[sel] = np.linalg.norm(pos[sel] - truth_at(tr, t_ns[sel]), axis=1)
    totals["no_truth"] = int(np.isnan(err).sum())
    minute = np.floor((t_ns - epoch_ns) / 1e9 / BIN_S).astype(int)
    for b in np.unique(minute):
        sel = (minute == b) & np.isfinite(err)
        n_all = int((minute == b).sum())
        q = quality[minute == b]
        share = " / ".join(f"{100 * np.mean(q == k):.0f}" for k in ("ok", "degraded", "bad"))
        if sel.any():
            e = err[sel]
            lines.append(
                f"| {b} | {n_all} | {np.median(e):.3f} | {np.percentile(e, 95):.3f} | "
                f"{e.max():.3f} | {share} |"
            )
        else:
            lines.append(f"| {b} | {n_all} | - | - | - | {share} |")
    return "\n".join(lines), totals


def lap_table(col: Collected, site: SiteConfig, seed: int = 0) -> str:
    """Every lap of the run against `roadtwin evaluate` on the same simulated blinks.

    The simulated anchors (``up``'s sim-anchors: seed 0, the default NLOS channel, laps of the
    scenario's length aligned to the grid epoch + k * lap) send lap number j with seed
    ``seed + j``; so a pose at t_ns lies in grid lap g = (t_ns - epoch) // lap and was measured
    on the blinks of seed ``seed + g - g0`` (g0: the grid lap of the first truth sample; that
    first lap is joined part-way, the last may be cut by the stop). Evaluate
    (``score_simulation``, the default chain chan-taylor + mckf, from a fresh start) is run on
    each lap's simulation; both sides leave out the first SETTLE_S of a lap.
    """
    from roadtwin.evaluate import SETTLE_S, score_simulation
    from roadtwin.sim.channel import ChannelConfig
    from roadtwin.sim.generate import simulate
    from roadtwin.sim.live import scenario_for_site

    lines = [
        "| lap (seed) | poses | live RMSE (m) | live max (m) | evaluate RMSE (m) |"
        " evaluate max-norm (m) | part |",
        "|---|---|---|---|---|---|---|",
    ]
    with col.lock:
        poses = list(col.poses)
        truths = {m: np.array(sorted(v), dtype=float) for m, v in col.truth.items()}
    sc = scenario_for_site(site)
    machine = sc.machines[0].id
    tr = truths.get(machine)
    if tr is None or len(tr) < 2:
        return "(no truth)"
    mine = [p for p in poses if p[0] == machine]
    t_ns = np.array([p[1] for p in mine], dtype=float)
    err = np.linalg.norm(np.array([p[2:5] for p in mine], dtype=float) - truth_at(tr, t_ns), axis=1)
    epoch = site.ingest.clock_epoch_unix_ns
    probe = simulate(sc, None, seed, ChannelConfig())
    lap_ns = round(probe.duration_s * 1e9)
    g = ((t_ns - epoch) // lap_ns).astype(int)
    g0 = int((tr[0, 0] - epoch) // lap_ns)
    lap_t_s = (t_ns - epoch - g * lap_ns) / 1e9
    for lap in np.unique(g):
        sel = (g == lap) & (lap_t_s >= SETTLE_S) & np.isfinite(err)
        if not sel.any():
            continue
        k = int(lap - g0)
        sim = probe if k == 0 else simulate(sc, None, seed + k, ChannelConfig())
        score = score_simulation(sim, "chan-taylor", "mckf")
        e = err[sel]
        covered = (lap_t_s[sel].max() - lap_t_s[sel].min() + SETTLE_S) / probe.duration_s
        lines.append(
            f"| {k} ({seed + k}) | {e.size} | {np.sqrt(np.mean(e**2)):.3f} | {e.max():.3f} | "
            f"{score.machine_rmse_m:.3f} | {np.linalg.norm(score.machine_max_abs_xyz_m):.3f} | "
            f"{'whole' if covered > 0.97 else f'{100 * covered:.0f} %'} |"
        )
    return "\n".join(lines)


def stored_poses(sqlite_path: Path) -> tuple[int, int]:
    """(rows in machine_pose, rows flagged truth)."""
    with sqlite3.connect(f"file:{sqlite_path}?mode=ro", uri=True) as db:
        rows = db.execute("SELECT flags_json FROM machine_pose").fetchall()
    return len(rows), sum(1 for (f,) in rows if "truth" in json.loads(f))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, help="run length (s)")
    p.add_argument("--keep", default=None, help="working directory to use and keep")
    args = p.parse_args(argv)
    taken = ports_free()
    if taken:
        print(
            f"bench_longrun: ports of the default site taken: {', '.join(taken)}", file=sys.stderr
        )
        return 2
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_longrun_"))
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    site_file = work / "var" / "up" / "site.toml"
    out_path = work / "up.out"
    cmd = [sys.executable, "-m", "roadtwin.cli", "up", "--duration", str(args.seconds)]
    col = Collected()
    t0 = time.monotonic()
    with open(out_path, "wb") as out:
        up = subprocess.Popen(
            cmd, cwd=work, stdout=out, stderr=subprocess.STDOUT, env=os.environ.copy()
        )
        try:
            while not site_file.exists():
                if up.poll() is not None or time.monotonic() - t0 > SITE_FILE_WAIT_S:
                    print(out_path.read_text(), file=sys.stderr)
                    raise SystemExit("bench_longrun: `up` wrote no site file")
                time.sleep(0.05)
            time.sleep(0.2)  # written in one go; let the write finish
            os.chdir(work)  # up's site file names its files (bus certificates) relative to it
            site = load_site(site_file)
            with Bus(site.bus.for_identity("viewer.main")) as bus:  # up's bus is secured
                bus.subscribe(keys.truth_wildcard(site.name), col.on_truth, [MachinePose])
                for kind in (keys.KIND_POSE, keys.KIND_HEALTH):
                    bus.subscribe(keys.kind_wildcard(site.name, kind), col.on_site)
                up.wait(timeout=args.seconds + STOP_GRACE_S)
        finally:
            if up.poll() is None:
                up.terminate()
                up.wait(timeout=STOP_GRACE_S)
    wall = time.monotonic() - t0
    tab, totals = table(col, site.ingest.clock_epoch_unix_ns)
    loc = col.health.get("locator")
    pose_h = col.health.get("pose-fusion")
    rows, truth_rows = stored_poses(work / site.store.sqlite_path)
    n_truth = sum(len(v) for v in col.truth.values())
    print(f"roadtwin up --duration {args.seconds:g} on the embedded default site ({wall:.0f} s wall, "
          f"exit {up.returncode}); truth samples {n_truth}, poses on the bus {totals['poses']} "
          f"({totals['no_truth']} outside the truth span)")  # fmt: skip
    print(tab)
    print("\nper lap, against `roadtwin evaluate` on the same simulated blinks:")
    print(lap_table(col, site))
    if loc is not None:
        c = loc.counters
        restarts = {k.removeprefix("track."): v for k, v in sorted(c.items()) if "restart" in k}
        print(f"locator Health {loc.status}: {restarts}; worker_errors {c.get('worker_errors')}, "
              f"rejected_update_failed {c.get('rejected_update_failed')}, dropped {c.get('dropped')}")  # fmt: skip
    if pose_h is not None:
        print(f"pose-fusion Health {pose_h.status}")
    print(f"stored poses (var/roadtwin.sqlite3 machine_pose): {rows}, on the bus: {totals['poses']}"
          f", flagged truth: {truth_rows}")  # fmt: skip
    print(f"up output: {out_path}")
    print("rerun: PYTHONPATH=services python tests/bench/bench_longrun.py "
          + shlex.join(["--seconds", f"{args.seconds:g}"]))  # fmt: skip
    return 0 if up.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
