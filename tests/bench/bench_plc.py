"""PLC sample latency: OPC UA source timestamp -> committed plc_sample row, at 20 variables x 10 Hz.

The stack of `roadtwin up` without the UWB side: router, twin-store, plc-sim and plc-collector
as processes, secured as `up` runs them (Basic256Sha256 SignAndEncrypt, a username). The
simulator scans every 100 ms and stamps each scan's values with SourceTimestamp = the scan time;
the collector subscribes all 20 variables of the default layout at sample_interval_ms = 100.
The benchmark polls the SQLite store every POLL_S and takes, for each new row,
latency = (wall time it is first seen) - t_ns (the row's source time; same host, one clock).
The figure includes the store's batching ([store] flush_interval_ms: the default 1000 ms, and
100 ms) and the poll period. With --mysql URL the store writes MariaDB/MySQL instead (polled
the same way). p50 / p99 per run; the medians over --runs are printed. No assertions.

    python tests/bench/bench_plc.py [--runs 3] [--seconds 20] [--flush-ms 1000,100] [--mysql URL]
"""

from __future__ import annotations

import argparse
import sqlite3
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from roadtwin.plc_variables import VARIABLES
from roadtwin.up import Stack, resolve_site, write_local_site

#: Poll period of the store (s).
POLL_S = 0.02
#: Services of the run, in start order.
NAMES = ("router", "twin-store", "plc-sim", "plc-collector")
#: Samples of the first seconds are left out (the collector connects, the store migrates) (s).
WARMUP_S = 2.0
SCAN_MS = 100.0


def _site(tmp: Path, flush_ms: float, mysql: str | None) -> Path:
    store: dict[str, object] = {"health_interval_s": 1.0, "flush_interval_ms": flush_ms}
    if mysql:
        store["url"] = mysql
    base = write_local_site(tmp / "site.toml", tmp / "var", overrides={
        "plc": {"sample_interval_ms": SCAN_MS}, "store": store,
    })  # fmt: skip
    _site_cfg, path = resolve_site(base)  # the simulated PLC, as `up` gives it
    return path


def _poller(site_path: Path, mysql: str | None) -> Callable[[int], list[int]]:
    """new_rows(after_t_ns) -> t_ns of the plc_sample rows committed after it."""
    if mysql:
        import pymysql

        u = urlsplit(mysql)

        def new_rows_mysql(after: int) -> list[int]:
            try:
                con = pymysql.connect(host=u.hostname, port=u.port or 3306, user=u.username,
                                      password=u.password or "", database=u.path.lstrip("/"),
                                      autocommit=True)  # fmt: skip
            except pymysql.Error:
                return []
            try:
                with con.cursor() as cur:
                    cur.execute("SELECT t_ns FROM plc_sample WHERE t_ns > %s", (after,))
                    return [int(r[0]) for r in cur.fetchall()]
            except pymysql.Error:
                return []
            finally:
                con.close()

        return new_rows_mysql
    from roadtwin.config import load_site

    db = Path(load_site(site_path).store.sqlite_path)

    def new_rows_sqlite(after: int) -> list[int]:
        if not db.exists():
            return []
        con = sqlite3.connect(db)
        try:
            return [int(t) for (t,) in con.execute("SELECT t_ns FROM plc_sample WHERE t_ns > ?",
                                                  (after,))]  # fmt: skip
        except sqlite3.Error:
            return []
        finally:
            con.close()

    return new_rows_sqlite


def _run(tmp: Path, seconds: float, flush_ms: float,
         mysql: str | None) -> tuple[list[float], float, int]:  # fmt: skip
    """(latencies in ms, rows per second of source time, values per row) of one run."""
    site_path = _site(tmp, flush_ms, mysql)
    new_rows = _poller(site_path, mysql)
    lat: list[float] = []
    times: list[int] = []
    with Stack(site_path) as stack:
        stack.start_services(NAMES)
        start_ns = time.time_ns()
        seen = start_ns + round(WARMUP_S * 1e9)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rows = new_rows(seen)
            now = time.time_ns()
            for t in rows:
                lat.append((now - t) / 1e6)
                times.append(t)
                seen = max(seen, t)
            time.sleep(POLL_S)
        n_vars = len(stack.site.plc.machines[0].nodes) or len(VARIABLES)  # {}: every variable
        stack.stop()
    span_s = (max(times) - min(times)) / 1e9 if len(times) > 1 else float("nan")
    return lat, (len(times) - 1) / span_s, n_vars


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--flush-ms", default="1000,100", help="[store] flush_interval_ms values")
    p.add_argument("--mysql", default=None, help="mysql://user:pass@host:port/db (default SQLite)")
    args = p.parse_args(argv)
    print("rerun: python tests/bench/bench_plc.py " + " ".join(sys.argv[1:]))
    store = "MySQL" if args.mysql else "SQLite"
    with tempfile.TemporaryDirectory() as td:
        for flush in (float(x) for x in args.flush_ms.split(",")):
            p50, p99, rates = [], [], []
            for i in range(args.runs):
                lat, rate, n_vars = _run(Path(td) / f"f{flush:g}_{i}", args.seconds, flush,
                                         args.mysql)  # fmt: skip
                p50.append(_pct(lat, 50))
                p99.append(_pct(lat, 99))
                rates.append(rate)
            med = statistics.median
            print(f"{n_vars} variables x {1000 / SCAN_MS:g} Hz, {store}, flush_interval_ms "
                  f"{flush:g}, median of {args.runs} runs of {args.seconds:g} s: "
                  f"source timestamp -> committed row p50 {med(p50):7.1f} ms  "
                  f"p99 {med(p99):7.1f} ms  ({med(rates):.1f} rows per s of source time)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
