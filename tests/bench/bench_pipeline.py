"""Pipeline benchmarks: the whole stack (router + services as processes) on this machine.

The anchors are the load generator (roadtwin.sim.loadgen) in its OWN process: every datagram
of the run is encoded beforehand (real wire format, one report per datagram, a socket per
anchor), then sent at the anchors' rate, so the figures measure the pipeline, not the
simulator.

1. Latency at 30 blinks/s (paper lab, 3 tags at 10 Hz): blink (the pose's source time t_ns,
   the Unix time its datagrams were sent) -> MachinePose received on the bus by a client, and
   -> machine_pose row visible in the SQLite store (polled every POLL_S; includes the store's
   flush interval). p50 / p99.
2. Capacity: many_tags on the roadway (21 anchors on the walls and the roof; anchors farther
   than --max-range-m do not hear a blink), tags at 10 Hz, stepping the tag count, with one
   and with two locator processes (--locators): per step the share of tags with >= 99 % of
   their blinks as fixes, the fix loss, the pose age at a client (now - t_ns when a
   MachinePose arrives) p50 / p99, and what was shed.
3. Replay speed: the archive of a latency run replayed as fast as possible through a
   twin-store, in multiples of real time.

Each figure is the median over --runs runs. Prints figures only (no assertions).

    python tests/bench/bench_pipeline.py [--runs 3] [--seconds 10] [--tags 30,102,201,300]
        [--locators 1,2] [--ingest 1] [--max-range-m 30] [--skip-latency] [--skip-replay]
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from roadtwin.archive.service import replay_main
from roadtwin.messages import MachinePose, Message, TagFix
from roadtwin.sim.site import Scenario, many_tags, paper_lab
from roadtwin.up import Stack, dump_toml, write_local_site

#: SQLite poll period for the committed-row latency (s).
POLL_S = 0.02
#: Wait after the anchors stop, so the last blinks get through (s).
DRAIN_S = 2.0
#: A tag "keeps up" with this share of its blinks as fixes.
KEEP_UP = 0.99


def _site_file(tmp: Path, scenario: Scenario | None, locators: int, ingest: int) -> Path:
    """A local site on free ports; for a scenario, its anchors and machines."""
    base = None
    if scenario is not None:
        data = {
            "site": {"name": "bench"},
            "anchors": [{"id": a.id, "position_m": list(a.position)} for a in scenario.anchors],
            "machines": [
                {"id": m.id, "tags": {t: list(p) for t, p in m.tags.items()}}
                for m in scenario.machines
            ],
            "bus": {"mode": "client", "connect": ["tcp/127.0.0.1:1"]},
        }
        tmp.mkdir(parents=True, exist_ok=True)
        base = tmp / "base.toml"
        base.write_text(dump_toml(data), encoding="utf-8")
    return write_local_site(
        tmp / "site.toml",
        tmp / "var",
        base=base,
        overrides={
            "ingest": {"health_interval_s": 1.0, "clock_epoch_unix_ns": time.time_ns(),
                       "processes": ingest},
            "locator": {"shards": locators},
            "store": {"health_interval_s": 1.0},
        },
    )  # fmt: skip


def _services(locators: int, ingest: int, store: bool) -> list[str]:
    out = ["router"] + (["twin-store", "archiver"] if store else []) + ["pose-fusion"]
    out += ["locator"] if locators <= 1 else [f"locator@shard{i}" for i in range(locators)]
    out += ["uwb-ingest"] if ingest <= 1 else [f"uwb-ingest@shard{i}" for i in range(ingest)]
    return out


def _run(scenario: Scenario, seconds: float, tmp: Path, *, with_db_poll: bool, locators: int = 1,
         ingest: int = 1, max_range_m: float | None = None) -> dict[str, object]:  # fmt: skip
    lab = scenario.name == "paper_lab"
    site_path = _site_file(tmp, None if lab else scenario, locators, ingest)
    pose_age: list[float] = []
    row_lat: list[float] = []
    fixes: dict[str, set[int]] = {}
    lock = threading.Lock()
    with Stack(site_path) as stack:
        stack.start_services(_services(locators, ingest, store=with_db_poll or lab))
        for proc in stack.procs:  # `up` starts all at once (issue 22); UDP is not recovered
            if proc.name != "router":
                stack.wait_health(proc, 60.0)
        from roadtwin.bus import Bus

        def on_msg(_key: str, msg: Message) -> None:
            now = time.time_ns()
            if isinstance(msg, MachinePose):
                with lock:
                    pose_age.append((now - msg.t_ns) / 1e6)  # ms
            elif isinstance(msg, TagFix):
                with lock:
                    fixes.setdefault(msg.tag, set()).add(msg.seq)

        bus = Bus(stack.site.bus.for_identity("viewer.main")).open()
        name = stack.site.name
        bus.subscribe(f"roadtwin/{name}/machine/*/pose", on_msg)
        bus.subscribe(f"roadtwin/{name}/tag/*/fix", on_msg)
        summary = tmp / "loadgen.json"
        argv = [sys.executable, "-m", "roadtwin.sim.loadgen", "--config", str(site_path),
                "--seconds", str(seconds), "--los", "--summary", str(summary)]  # fmt: skip
        if max_range_m is not None:
            argv += ["--max-range-m", str(max_range_m)]
        cpu0 = {proc.pid: _cpu_s(proc.pid) for proc in stack.procs}
        sender = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        seen_t = 0
        db_path = Path(stack.site.store.sqlite_path)
        while sender.poll() is None:
            if with_db_poll and db_path.exists():
                con = sqlite3.connect(db_path)
                try:
                    rows = con.execute(
                        "SELECT t_ns FROM machine_pose WHERE t_ns > ?", (seen_t,)
                    ).fetchall()
                except sqlite3.Error:
                    rows = []
                finally:
                    con.close()
                now = time.time_ns()
                for (t,) in rows:
                    row_lat.append((now - t) / 1e6)
                    seen_t = max(seen_t, t)
            time.sleep(POLL_S)
        err = sender.stderr.read().decode() if sender.stderr else ""
        time.sleep(DRAIN_S)
        health = stack.watch.snapshot()[2]
        cpu: dict[str, float] = {}
        for proc in stack.procs:  # CPU seconds of each service during the run (not the load)
            base = proc.name.partition("@")[0]
            cpu[base] = cpu.get(base, 0.0) + _cpu_s(proc.pid) - cpu0.get(proc.pid, 0.0)
        bus.close()
        stack.stop()
    if sender.returncode != 0 or not summary.exists():
        raise SystemExit(f"loadgen failed: {err}")
    sent = json.loads(summary.read_text())
    blinks: dict[str, int] = sent["blinks"]
    share = {t: len(fixes.get(t, ())) / n for t, n in blinks.items() if n}
    shed = 0
    for h in health.values():
        shed += int(h.counters.get("shed_stale", 0)) + int(h.counters.get("dropped", 0))
    return {
        "blinks": sum(blinks.values()),
        "fixes": sum(len(v) for v in fixes.values()),
        "keep_up": sum(1 for v in share.values() if v >= KEEP_UP),
        "tags": len(blinks),
        "worst_share": min(share.values()) if share else float("nan"),
        "pose_age": pose_age,
        "row_lat": row_lat,
        "shed": shed,
        "sender_late_p99_ms": sent["late_ms_p99"],
        "cpu": cpu,
        "datagrams": sent["datagrams"],
        "archive": Path(stack.site.archive.dir),
    }


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process (Linux /proc), 0 if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0)
    # Multiples of 3: many_tags puts 3 tags on each machine, and a pose needs 3.
    p.add_argument("--tags", default="30,102,201,300")
    p.add_argument("--locators", default="1,2", help="locator processes per capacity step")
    p.add_argument("--ingest", type=int, default=1, help="uwb-ingest processes")
    p.add_argument("--max-range-m", type=float, default=30.0,
                   help="anchors farther than this do not hear a blink (roadway)")  # fmt: skip
    p.add_argument("--skip-latency", action="store_true")
    p.add_argument("--skip-replay", action="store_true")
    args = p.parse_args(argv)
    print("rerun: python tests/bench/bench_pipeline.py " + " ".join(sys.argv[1:]))
    print(f"host: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
    med = statistics.median
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        archive = None
        if not args.skip_latency:
            p50p, p99p, p50r, p99r = [], [], [], []
            for i in range(args.runs):
                r = _run(paper_lab(), args.seconds, tmp / f"lat{i}", with_db_poll=True)
                p50p.append(_pct(r["pose_age"], 50))  # type: ignore[arg-type]
                p99p.append(_pct(r["pose_age"], 99))  # type: ignore[arg-type]
                p50r.append(_pct(r["row_lat"], 50))  # type: ignore[arg-type]
                p99r.append(_pct(r["row_lat"], 99))  # type: ignore[arg-type]
                archive = r["archive"]
            print(f"latency at 30 blinks/s, median of {args.runs} runs of {args.seconds:g} s:")
            print(f"  blink -> pose on bus:   p50 {med(p50p):7.1f} ms   p99 {med(p99p):7.1f} ms")
            print(f"  blink -> committed row: p50 {med(p50r):7.1f} ms   p99 {med(p99r):7.1f} ms"
                  "  (SQLite, flush_interval_ms default)")  # fmt: skip
        print(f"capacity at 10 Hz per tag (many_tags roadway, 21 anchors, LOS, heard within "
              f"{args.max_range_m:g} m; {args.ingest} ingest process(es)):")  # fmt: skip
        for n_loc in (int(x) for x in args.locators.split(",")):
            best = 0
            for n in (int(x) for x in args.tags.split(",")):
                rows = [_run(many_tags(n), args.seconds, tmp / f"cap{n_loc}_{n}_{i}",
                             with_db_poll=False, locators=n_loc, ingest=args.ingest,
                             max_range_m=args.max_range_m) for i in range(args.runs)]  # fmt: skip
                loss = med([1.0 - int(r["fixes"]) / max(int(r["blinks"]), 1) for r in rows])  # type: ignore[call-overload]
                keep = med([int(r["keep_up"]) for r in rows])  # type: ignore[call-overload]
                age50 = med([_pct(r["pose_age"], 50) for r in rows])  # type: ignore[arg-type]
                age99 = med([_pct(r["pose_age"], 99) for r in rows])  # type: ignore[arg-type]
                shed = med([int(r["shed"]) for r in rows])  # type: ignore[call-overload]
                late = med([float(r["sender_late_p99_ms"]) for r in rows])  # type: ignore[arg-type]
                dg = med([int(r["datagrams"]) for r in rows]) / args.seconds  # type: ignore[call-overload]
                print(f"  [load {os.getloadavg()[0]:.1f}] {n_loc} locator(s), {n:4d} tags ({n * 10:5d} blinks/s, {dg:7.0f} "
                      f"datagrams/s): tags with >= 99 % fixes {keep:.0f}/{n}, fix loss "
                      f"{loss * 100:6.2f} %, pose age at a client p50 {age50:7.1f} ms p99 "
                      f"{age99:7.1f} ms, shed {shed:.0f}, sender late p99 {late:.1f} ms")  # fmt: skip
                cpu = {k: med([float(r["cpu"].get(k, 0.0)) for r in rows])  # type: ignore[union-attr]
                       for k in ("uwb-ingest", "locator", "pose-fusion", "router")}
                blinks_run = med([int(r["blinks"]) for r in rows])  # type: ignore[call-overload]
                per = {k: 1e6 * v / max(blinks_run, 1) for k, v in cpu.items()}
                print("      CPU per blink during the run (all processes of a service): "
                      + ", ".join(f"{k} {v:.0f} us" for k, v in per.items())
                      + f" -> one idle core per service would take ~"
                      f"{1e6 / max(per['locator'], per['uwb-ingest'], 1e-9):,.0f} blinks/s")  # fmt: skip
                if keep >= n:
                    best = n
            print(f"  {n_loc} locator(s): largest step with every tag >= 99 %: {best} tags")
        if not args.skip_replay and archive is not None:
            speeds = []
            for i in range(args.runs):
                site_path = _site_file(tmp / f"rep{i}", None, 1, 1)
                with Stack(site_path) as stack:
                    stack.start_services(["router", "twin-store"])
                    stats = replay_main(stack.site, archive, speed=None)
                    stack.stop()
                speeds.append(stats.achieved_speed)
            print(f"replay (as fast as possible, into a twin-store): x{med(speeds):.0f} real time "
                  f"({stats.published} messages)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
