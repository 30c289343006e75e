"""How long `roadtwin up` takes to stop: SIGINT -> `up` exited, with its default budget
(4.5 s, after which it kills what is left and exits 1).

Each run starts `roadtwin up` on the embedded default site in a fresh working directory (its
own var/), waits until it has printed its table (every service started) plus --settle seconds
of data, sends SIGINT and times the exit. Printed per run: the stop time, the exit code and
whether a child had to be killed; then the median. Tests assert that every child exits by itself
(with a generous hang guard); the budget itself is this figure. No assertions.

    python tests/bench/bench_up_stop.py [--runs 5] [--settle 5]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time


def one_run(settle_s: float) -> tuple[float, int, bool]:
    """(stop seconds, exit code, a child was killed) of one `up` run."""
    with tempfile.TemporaryDirectory(prefix="bench-up-stop-") as work:
        proc = subprocess.Popen([sys.executable, "-m", "roadtwin.cli", "up"], cwd=work,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("logs:"):
                break
        time.sleep(settle_s)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=120)[0]
        stop_s = time.monotonic() - t0
        return stop_s, proc.returncode, "killed after the grace period" in rest


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--settle", type=float, default=5.0, help="s of data before the SIGINT")
    args = ap.parse_args()
    times = []
    for i in range(args.runs):
        stop_s, rc, killed = one_run(args.settle)
        times.append(stop_s)
        print(f"run {i + 1}: stop {stop_s:.2f} s, exit {rc}, "
              f"{'a child was killed' if killed else 'every child exited by itself'}")
    print(f"median stop over {args.runs} runs: {statistics.median(times):.2f} s "
          f"(max {max(times):.2f} s; budget 4.5 s)")
    one, five, fifteen = os.getloadavg()
    print(f"load average at the end: {one:.1f} {five:.1f} {fifteen:.1f} (1, 5, 15 min)")
    print(f"rerun: python tests/bench/bench_up_stop.py --runs {args.runs} --settle {args.settle}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
