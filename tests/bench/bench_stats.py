"""`roadtwin stats table2` over a generated stretch of one machine at 10 Hz, from MariaDB and
from an MCAP archive: wall time and peak memory (RSS) of the stats process.

Run:  python tests/bench/bench_stats.py --hours 168          # one week: ~6.05 million poses
      python tests/bench/bench_stats.py --hours 2 --sources mysql,mcap   # quick
      python tests/bench/bench_stats.py --hours 168 --keep /tmp/week     # fill once, rerun
Generates a machine advancing along the roadway axis (0.5 mm/s, noise 2 cm / 0.3 deg), writes
it into a scratch MariaDB database (127.0.0.1:3306, root, dropped afterwards) with the real
migrations and day partitions, and into a zstd MCAP archive with the real ArchiveWriter, writes
the truth as the reference CSV, then runs `roadtwin stats table2` in a child process per source
and prints its wall time and peak RSS (VmHWM of the child, polled) and the load average. Figures
only, no assertion. ``--keep DIR`` keeps the data (and the database) for the next run: a
week's fill takes far longer than its statistics.
"""

from __future__ import annotations

import argparse
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

EPOCH_NS = 1_765_584_000 * 10**9  # 2025-12-13 00:00 UTC
RATE_HZ = 10
BATCH = 20_000


def generate(hours: float, seed: int = 1) -> dict[str, np.ndarray]:
    n = int(hours * 3600 * RATE_HZ)
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=np.int64) * (10**9 // RATE_HZ)
    x = 0.0005 * t / 1e9
    truth = {"t_ns": t, "x": x, "y": np.full(n, 1.5), "z": np.full(n, 0.7),
             "heading": np.zeros(n), "pitch": np.full(n, 1.0), "roll": np.zeros(n)}  # fmt: skip
    pose = {
        k: v + rng.normal(0, 0.02 if k in "xyz" else 0.3, n)
        for k, v in truth.items()
        if k != "t_ns"
    }
    return {"t_ns": t, **{f"ref_{k}": v for k, v in truth.items() if k != "t_ns"}, **pose}


def write_reference(g: dict[str, np.ndarray], path: Path) -> None:
    import polars as pl

    pl.DataFrame({
        "t": g["t_ns"] / 1e9, "x": g["ref_x"], "y": g["ref_y"], "z": g["ref_z"],
        "heading_deg": g["ref_heading"], "pitch_deg": g["ref_pitch"], "roll_deg": g["ref_roll"],
    }).write_csv(path)  # fmt: skip


def fill_mysql(g: dict[str, np.ndarray], db: str) -> float:
    import pymysql

    from roadtwin.twin_store.backend import MySQLBackend
    from roadtwin.twin_store.rows import t_utc_text
    from twin_store_db import apply_ci_init

    apply_ci_init()
    be = MySQLBackend(f"mysql://roadtwin_migrator:ci-migrator@127.0.0.1:3306/{db}")
    be.apply_migrations()
    days = int(g["t_ns"][-1] // (86_400 * 10**9)) + 1
    be.ensure_day_partitions(EPOCH_NS, days_ahead=days)
    t0 = time.perf_counter()
    conn = pymysql.connect(host="127.0.0.1", user="root", password="", database=db)
    sql = ("INSERT INTO machine_pose (site, machine, t_ns, t_utc, x_m, y_m, z_m, heading_deg,"
           " pitch_deg, roll_deg, fit_rms_m, tags_json, quality, flags_json) VALUES"
           " (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s)")  # fmt: skip
    n = g["t_ns"].size
    with conn.cursor() as cur:
        for a in range(0, n, BATCH):
            rows = [
                ("bench", "RH1", int(EPOCH_NS + g["t_ns"][i]), t_utc_text(int(EPOCH_NS + g["t_ns"][i])),
                 float(g["x"][i]), float(g["y"][i]), float(g["z"][i]), float(g["heading"][i]),
                 float(g["pitch"][i]), float(g["roll"][i]), 0.01, '["E","F","G"]', "ok", "[]")
                for i in range(a, min(a + BATCH, n))
            ]  # fmt: skip
            cur.executemany(sql, rows)
            conn.commit()
    conn.close()
    return time.perf_counter() - t0


def fill_mcap(g: dict[str, np.ndarray], folder: Path) -> float:
    from roadtwin.archive.writer import ArchiveWriter
    from roadtwin.messages import MachinePose

    t0 = time.perf_counter()
    with ArchiveWriter(folder, foxglove_channels=False) as w:
        for i in range(g["t_ns"].size):
            t = int(EPOCH_NS + g["t_ns"][i])
            m = MachinePose(
                site="bench", machine="RH1", t_ns=t, x_m=float(g["x"][i]), y_m=float(g["y"][i]),
                z_m=float(g["z"][i]), heading_deg=float(g["heading"][i]),
                pitch_deg=float(g["pitch"][i]), roll_deg=float(g["roll"][i]), fit_rms_m=0.01,
                tags=["E", "F", "G"], quality="ok",
            )  # fmt: skip
            w.write(m.key(), m, t)
    return time.perf_counter() - t0


def run_stats(source: str, ref: Path, out: Path) -> tuple[float, float]:
    cmd = [sys.executable, "-m", "roadtwin.cli", "stats", "table2", "--source", source,
           "--reference", str(ref), "--reference-epoch-ns", str(EPOCH_NS), "--out", str(out)]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, env={**os.environ})
    # The peak of the stats program's own memory: VmHWM of its address space, polled until it
    # exits (monotonic, so the last read is the peak up to then). Not the child's ru_maxrss:
    # that carries the parent's peak across the exec (a first run, which generates the week in
    # this process, read 631 MiB for both sources).
    hwm_kib = 0
    while proc.poll() is None:
        try:
            status = Path(f"/proc/{proc.pid}/status").read_text()
            hwm_kib = max(hwm_kib, int(status.split("VmHWM:")[1].split()[0]))
        except (OSError, IndexError, ValueError):
            pass  # exiting
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"stats failed ({proc.returncode}): {' '.join(cmd)}")
    return wall, hwm_kib / 1024


def mysql_source(g: dict[str, np.ndarray] | None, keep: Path | None) -> tuple[str, str]:
    """(database, fill figure) of the poses: a scratch database, or the one ``keep`` names
    (filled once, kept for the next run)."""
    import pymysql

    named = keep / "database.txt" if keep else None
    if named is not None and named.exists():
        return named.read_text().strip(), "kept"
    db = f"roadtwin_test_bench_{secrets.token_hex(4)}"
    root = pymysql.connect(host="127.0.0.1", user="root", password="", autocommit=True)
    root.cursor().execute(f"CREATE DATABASE `{db}`")
    root.close()
    assert g is not None
    fill = fill_mysql(g, db)
    if named is not None:
        named.write_text(db)
    return db, f"{fill:.1f} s"


def drop_database(db: str) -> None:
    import pymysql

    root = pymysql.connect(host="127.0.0.1", user="root", password="", autocommit=True)
    root.cursor().execute(f"DROP DATABASE IF EXISTS `{db}`")
    root.close()


def mcap_source(g: dict[str, np.ndarray] | None, folder: Path) -> str:
    """Fill figure of the archive in ``folder`` ("kept" when it is already there)."""
    if (folder / "done").exists():
        return "kept"
    assert g is not None
    fill = fill_mcap(g, folder)
    (folder / "done").write_text("")
    return f"{fill:.1f} s"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=168.0, help="hours at 10 Hz (168 = a week)")
    ap.add_argument("--sources", default="mysql,mcap", help="mysql,mcap")
    ap.add_argument("--keep", type=Path, help="keep the generated data (reference, archive, "
                    "database) in this folder and reuse it on a rerun with the same --hours")  # fmt: skip
    args = ap.parse_args()
    sources = args.sources.split(",")
    n = int(args.hours * 3600 * RATE_HZ)
    print(f"bench_stats: {n} poses ({args.hours} h at {RATE_HZ} Hz), one machine")
    with tempfile.TemporaryDirectory() as tmp:
        data = args.keep or Path(tmp)
        data.mkdir(parents=True, exist_ok=True)
        ref = data / "ref.csv"
        g = None if ref.exists() else generate(args.hours)
        if g is not None:
            write_reference(g, ref)
        if "mysql" in sources:
            db, fill = mysql_source(g, args.keep)
            try:
                wall, rss = run_stats(
                    f"mysql://roadtwin_reader:ci-reader@127.0.0.1:3306/{db}", ref, Path(tmp) / "o1"
                )
                print(f"  MySQL: fill {fill}; stats table2 wall {wall:.1f} s "
                      f"({n / wall:,.0f} poses/s), peak RSS {rss:.0f} MiB")  # fmt: skip
            finally:
                if args.keep is None:
                    drop_database(db)
        if "mcap" in sources:
            if g is None and not (data / "archive" / "done").exists():
                g = generate(args.hours)
            fill = mcap_source(g, data / "archive")
            size = sum(p.stat().st_size for p in (data / "archive").glob("*.mcap")) / 2**20
            wall, rss = run_stats(str(data / "archive"), ref, Path(tmp) / "o2")
            print(f"  MCAP ({size:.0f} MiB): fill {fill}; stats table2 wall {wall:.1f} s "
                  f"({n / wall:,.0f} poses/s), peak RSS {rss:.0f} MiB")  # fmt: skip
    keep = f" --keep {args.keep}" if args.keep else ""
    print(f"rerun: python tests/bench/bench_stats.py --hours {args.hours:g} "
          f"--sources {args.sources}{keep}")  # fmt: skip
    print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
