"""Pipeline benchmarks: the whole stack (router + services as processes) on this machine.

1. Latency at 30 blinks/s (paper lab, 3 tags at 10 Hz): blink (datagram send time, which is the
   pose's source time t_ns) -> MachinePose received on the bus, and -> machine_pose row visible
   in the SQLite store (polled every POLL_S; includes the store's flush interval). p50 / p99.
2. Capacity: many_tags scenarios (roadway, 21 anchors) at 10 Hz per tag, stepping the tag count;
   per step the loss = 1 - fixes published / blinks sent. The largest step with zero loss.
3. Replay speed: the archive of a latency run replayed as fast as possible through a
   twin-store, in multiples of real time.

Each figure is the median over --runs runs. Prints figures only (no assertions).

    python tests/bench/bench_pipeline.py [--runs 3] [--seconds 10] [--tags 30,100,200,300]
"""

from __future__ import annotations

import argparse
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from roadtwin.archive.service import replay_main
from roadtwin.messages import MachinePose, Message
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.live import run_live
from roadtwin.sim.site import Scenario, many_tags, paper_lab
from roadtwin.up import Stack, dump_toml, write_local_site

#: SQLite poll period for the committed-row latency (s).
POLL_S = 0.02
#: Wait after the anchors stop, so the last blinks get through (s).
DRAIN_S = 1.5


def _site_file(tmp: Path, scenario: Scenario | None) -> Path:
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
            "ingest": {"health_interval_s": 1.0, "clock_epoch_unix_ns": time.time_ns()},
            "store": {"health_interval_s": 1.0},
        },
    )


def _run(scenario: Scenario, seconds: float, tmp: Path, with_db_poll: bool) -> dict[str, object]:
    site_path = _site_file(tmp, None if scenario.name == "paper_lab" else scenario)
    pose_lat: list[float] = []
    row_lat: list[float] = []
    with Stack(site_path) as stack:
        stack.start_services()
        from roadtwin.bus import Bus

        def on_msg(_key: str, msg: Message) -> None:
            if isinstance(msg, MachinePose):
                pose_lat.append((time.time_ns() - msg.t_ns) / 1e6)  # ms

        bus = Bus(stack.site.bus.for_identity("viewer.main")).open()
        bus.subscribe(f"roadtwin/{stack.site.name}/machine/*/pose", on_msg)
        stop = threading.Event()
        sent = {"blinks": 0}

        def on_blink(_t: int, _n: int) -> None:
            sent["blinks"] += 1

        sender = threading.Thread(
            target=run_live,
            kwargs=dict(
                site=stack.site,
                stop=stop,
                channel=ChannelConfig.los(),
                scenario=scenario,
                max_laps=1,
                lap_s=seconds,
                on_blink=on_blink,
            ),
        )
        sender.start()
        seen_t = 0
        db_path = Path(stack.site.store.sqlite_path)
        while sender.is_alive():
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
        time.sleep(DRAIN_S)
        fixes = stack.watch.snapshot()[0]
        ingest = stack.watch.snapshot()[2].get("uwb-ingest")
        bus.close()
        stack.stop()
    frames = int(ingest.counters.get("frames_emitted", 0)) if ingest else 0
    return {
        "blinks": sent["blinks"],
        "frames": frames,
        "fixes": fixes,
        "pose_lat": pose_lat,
        "row_lat": row_lat,
        "archive": Path(stack.site.archive.dir),
    }


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0)
    # Multiples of 3: many_tags puts 3 tags on each machine, and a pose needs 3.
    p.add_argument("--tags", default="30,102,201,300")
    args = p.parse_args(argv)
    print("rerun: python tests/bench/bench_pipeline.py " + " ".join(sys.argv[1:]))
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        # 1. Latency.
        p50p, p99p, p50r, p99r = [], [], [], []
        archive = None
        for i in range(args.runs):
            r = _run(paper_lab(), args.seconds, tmp / f"lat{i}", with_db_poll=True)
            p50p.append(_pct(r["pose_lat"], 50))  # type: ignore[arg-type]
            p99p.append(_pct(r["pose_lat"], 99))  # type: ignore[arg-type]
            p50r.append(_pct(r["row_lat"], 50))  # type: ignore[arg-type]
            p99r.append(_pct(r["row_lat"], 99))  # type: ignore[arg-type]
            archive = r["archive"]
        med = statistics.median
        print(f"latency at 30 blinks/s, median of {args.runs} runs of {args.seconds:g} s:")
        print(f"  blink -> pose on bus:   p50 {med(p50p):7.1f} ms   p99 {med(p99p):7.1f} ms")
        print(
            f"  blink -> committed row: p50 {med(p50r):7.1f} ms   p99 {med(p99r):7.1f} ms"
            "  (SQLite, flush_interval_ms default)"
        )
        # 2. Capacity.
        print("capacity at 10 Hz per tag (many_tags, 21 anchors, LOS):")
        best = 0
        for n in (int(x) for x in args.tags.split(",")):
            losses, frame_losses = [], []
            for i in range(args.runs):
                r = _run(many_tags(n), args.seconds, tmp / f"cap{n}_{i}", with_db_poll=False)
                blinks = int(r["blinks"])  # type: ignore[call-overload]
                frame_losses.append(1.0 - int(r["frames"]) / blinks if blinks else float("nan"))  # type: ignore[call-overload]
                losses.append(1.0 - int(r["fixes"]) / blinks if blinks else float("nan"))  # type: ignore[call-overload]
            loss = med(losses)
            print(
                f"  {n:4d} tags ({n * 10:5d} blinks/s): ingest frame loss {med(frame_losses) * 100:6.2f} %, fix loss {loss * 100:6.2f} %  runs {[round(x * 100, 2) for x in losses]}"
            )
            if loss <= 0:
                best = n
        print(f"  largest step with zero loss: {best} tags")
        # 3. Replay speed.
        speeds = []
        for i in range(args.runs):
            site_path = _site_file(tmp / f"rep{i}", None)
            with Stack(site_path) as stack:
                stack.start_services(["router", "twin-store"])
                stats = replay_main(stack.site, archive, speed=None)
                stack.stop()
            speeds.append(stats.achieved_speed)
        print(
            f"replay (as fast as possible, into a twin-store): x{med(speeds):.0f} real time "
            f"({stats.published} messages)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
