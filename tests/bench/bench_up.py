"""`roadtwin up` start and stop (issue 22): the whole stack as a user starts it.

Per run, in a fresh directory with its own ports (tests/helpers.up_site: SQLite store, PKI
generated, the bus secured), ``python -m roadtwin.cli up --config site.toml``:

- start: seconds from the launch of `up` to the first machine_pose row committed in SQLite
  (polled every POLL_S);
- stop: after --seconds of running, seconds from SIGINT to the exit of `up`, and how many
  children `up` had to SIGKILL ("killed after the grace period" in its output).

Medians (and the worst) over --runs runs. Prints figures only (no assertions).

    python tests/bench/bench_up.py [--runs 3] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from helpers import start_up, up_site

#: Poll period of the SQLite file (s).
POLL_S = 0.05
#: Longest wait for the first pose (s).
START_LIMIT_S = 60.0
#: Longest wait for `up` to exit after SIGINT (s).
STOP_LIMIT_S = 30.0


def _first_pose(db: Path) -> bool:
    if not db.exists():
        return False
    try:
        con = sqlite3.connect(db, timeout=1)
        try:
            return con.execute("SELECT 1 FROM machine_pose LIMIT 1").fetchone() is not None
        finally:
            con.close()
    except sqlite3.OperationalError:  # not migrated yet, or locked
        return False


def run_once(seconds: float) -> tuple[float, float, int]:
    """(start s, stop s, children killed) of one run."""
    with tempfile.TemporaryDirectory(prefix="bench-up-") as tmp:
        site = up_site(Path(tmp), 1.0)
        db = Path(tmp) / "var" / "roadtwin.sqlite3"
        t0 = time.monotonic()
        proc = start_up(site)
        lines: list[str] = []
        assert proc.stdout is not None
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
        reader.start()
        try:
            while not _first_pose(db):
                if time.monotonic() - t0 > START_LIMIT_S or proc.poll() is not None:
                    raise SystemExit("no pose stored: " + "".join(lines)[-2000:])
                time.sleep(POLL_S)
            start_s = time.monotonic() - t0
            time.sleep(seconds)
            t1 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            proc.wait(STOP_LIMIT_S)
            stop_s = time.monotonic() - t1
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        reader.join(5)
        killed = sum("killed after the grace period" in line for line in lines)
        return start_s, stop_s, killed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="running time before the stop")
    args = ap.parse_args()
    starts, stops, kills = [], [], []
    for i in range(args.runs):
        s, t, k = run_once(args.seconds)
        starts.append(s)
        stops.append(t)
        kills.append(k)
        print(f"run {i + 1}: first pose stored {s:.2f} s after up started; stop {t:.2f} s; "
              f"{k} child(ren) SIGKILLed", flush=True)  # fmt: skip
    print(f"up start -> first stored pose: median {statistics.median(starts):.2f} s, "
          f"worst {max(starts):.2f} s")
    print(f"up stop (SIGINT -> exit): median {statistics.median(stops):.2f} s, "
          f"worst {max(stops):.2f} s; SIGKILLed children: {sum(kills)} in {args.runs} runs")
    one, five, fifteen = os.getloadavg()
    print(f"load average at the end: {one:.1f} {five:.1f} {fifteen:.1f} (1, 5, 15 min)")
    print(f"rerun: python tests/bench/bench_up.py --runs {args.runs} --seconds {args.seconds:g}")


if __name__ == "__main__":
    main()
