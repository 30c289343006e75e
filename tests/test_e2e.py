"""End to end: real zenoh router, every service as a subprocess, simulated anchors over UDP,
real MariaDB through a TCP proxy, in one run of the paper lab (LOS channel, 5 cm TOA noise):

- a hostile datagram flood hits the ingest port during the run;
- the proxy in front of MariaDB is stopped for 10 s mid-run, then restarted.

Then: (a) every blink sent is accounted for by ingest's counters and the stored poses match the
simulator truth; (c) no row is lost: machine_pose rows == MachinePose messages the archiver
recorded, and the outage really happened (the store spooled); (d) ingest survived and rejected
exactly the hostile datagrams; (b) replaying the archive through a fresh twin-store into an
empty database reproduces the same machine_pose rows, and a second replay adds none.
"""

from __future__ import annotations

import json
import random
import threading
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from helpers import STOP_GUARD_S
from roadtwin.archive.service import replay_main
from roadtwin.archive_format.reader import ArchiveReader
from roadtwin.messages import MachinePose
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import Simulation
from roadtwin.sim.live import run_live
from roadtwin.sim.site import paper_lab
from roadtwin.up import Stack, dump_toml, resolve_site, write_local_site
from roadtwin.uwb_wire import MAX_DATAGRAM_BYTES, AnchorReport, encode
from tcp_proxy import TcpProxy
from twin_store_db import HOST, PORT, ScratchDb, scratch_database

pytestmark = pytest.mark.integration

#: Simulated (and wall) seconds of the run, at real pace.
RUN_S = 16.0
#: MySQL outage: proxy stopped from OUTAGE_AT_S for OUTAGE_S (wall seconds after the start).
OUTAGE_AT_S = 3.0
OUTAGE_S = 10.0
#: Hostile flood: FLOOD_N datagrams of each kind, spread over FLOOD_S from FLOOD_AT_S.
FLOOD_AT_S = 2.0
FLOOD_S = 3.0
FLOOD_N = 300
#: TOA noise of the LOS channel (m), as in `roadtwin evaluate`.
SIGMA_TOA_M = 0.05
#: Accuracy bounds. Tag fixes after the MCKF are ~5-6 cm RMS (the offline evaluation); the
#: rigid fit of 3 tags averages them, so the centre is better than a single tag (measured
#: 4.6 cm). Angles come from 1.5 m tag baselines: roll ~ (z_E - z_G) / 1.5 m, so its error is
#: sqrt(2) sigma_z / 1.5 rad, 2.7 deg for sigma_z = 5 cm (measured: heading 1.1, pitch 2.3,
#: roll 2.7 deg); 4 deg allows sigma_z up to 7.4 cm, what the lab's weak vertical geometry gives.
POSITION_RMS_M = 0.2
ANGLE_RMS_DEG = 4.0
#: A stored pose is matched to the truth instant within this (s): one blink period is 0.1 s.
MATCH_TOL_S = 0.01
#: Longest wait for the store to backfill its spool after the outage (s).
BACKFILL_WAIT_S = 40.0
#: Longest wait for replayed rows to be committed (s).
REPLAY_WAIT_S = 30.0


@dataclass
class Run:
    site_path: Path
    var_dir: Path
    db: ScratchDb
    blinks_sent: int = 0
    valid_datagrams: int = 0
    hostile_datagrams: int = 0
    laps: list[tuple[Simulation, int]] = field(default_factory=list)
    ingest_counters: dict[str, int] = field(default_factory=dict)
    store_counters: dict[str, int] = field(default_factory=dict)
    epoch_ns: int = 0
    clean_stop: bool = False


def _hostile(rng: random.Random) -> list[bytes]:
    """Random bytes, valid-looking reports with a bad CRC, and oversize datagrams."""
    out = []
    for i in range(FLOOD_N):
        out.append(rng.randbytes(rng.randint(1, 200)))
        good = bytearray(encode([AnchorReport(tag="E", seq=10_000 + i, anchor="A", rx_ps=i)]))
        good[-1] ^= 0xFF  # corrupt the CRC-32 trailer
        out.append(bytes(good))
        out.append(rng.randbytes(MAX_DATAGRAM_BYTES + 1 + rng.randint(0, 500)))
    rng.shuffle(out)
    return out


def _flood(target: tuple[str, int], run: Run, stop: threading.Event) -> None:
    import socket

    dgrams = _hostile(random.Random(1234))
    pause = FLOOD_S / len(dgrams)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in dgrams:
            if stop.is_set():
                return
            s.sendto(d, target)
            run.hostile_datagrams += 1
            time.sleep(pause)


def _db_counters(db: ScratchDb, service: str) -> dict[str, int]:
    rows = db.query("SELECT counters_json, status FROM health WHERE service=%s", (service,))
    assert rows, f"no health row of {service}"
    return json.loads(str(rows[0][0]))


def secured(site_path: Path) -> Path:
    """The site as `roadtwin up` runs it (issue 13): the bus secured with mutual TLS, one
    certificate per identity and the generated access control; ``replay.main`` may re-publish
    (``[bus.router] replayers``). Returns the resolved site file."""
    data = tomllib.loads(site_path.read_text("utf-8"))
    data.setdefault("bus", {}).setdefault("router", {})["replayers"] = ["main"]
    site_path.write_text(dump_toml(data), "utf-8")
    site, resolved = resolve_site(site_path, secure_bus=True)
    assert site.acl.enabled and site.bus.tls is not None and site.bus.tls.enable_mtls
    assert all(ep.startswith("tls/") for ep in site.bus.connect)
    return resolved


@pytest.fixture(scope="module")
def db() -> Iterator[ScratchDb]:
    yield from scratch_database()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, db: ScratchDb) -> Iterator[Run]:
    tmp = tmp_path_factory.mktemp("e2e")
    with TcpProxy((HOST, PORT)) as proxy:
        site_path = write_local_site(
            tmp / "site.toml",
            tmp / "var",
            overrides={
                "ingest": {"health_interval_s": 1.0, "clock_epoch_unix_ns": time.time_ns()},
                "store": {
                    "url": db.url("roadtwin_store", port=proxy.port),
                    "admin_url": db.url("roadtwin_migrator", port=proxy.port),
                    "health_interval_s": 1.0,
                    "flush_interval_ms": 200.0,
                },
                "locator": {"sigma_toa_m": SIGMA_TOA_M},
            },
        )
        site_path = secured(site_path)
        r = Run(site_path, tmp / "var", db)
        stop = threading.Event()
        with Stack(site_path) as stack:
            stack.start_services()
            site = stack.site
            r.epoch_ns = site.ingest.clock_epoch_unix_ns

            def on_blink(_t_ns: int, n_heard: int) -> None:
                r.blinks_sent += 1
                r.valid_datagrams += n_heard

            def sender() -> None:
                run_live(
                    site,
                    stop=stop,
                    seed=5,
                    channel=ChannelConfig.los(SIGMA_TOA_M),
                    scenario=paper_lab(),
                    max_laps=1,
                    lap_s=RUN_S,
                    on_lap=lambda sim, off: r.laps.append((sim, off)),
                    on_blink=on_blink,
                )

            threads = [
                threading.Thread(target=sender, name="sim"),
                threading.Thread(
                    target=_flood,
                    args=((site.ingest.udp_host, site.ingest.udp_port), r, stop),
                    name="flood",
                ),
            ]
            t0 = time.monotonic()
            threads[0].start()
            time.sleep(FLOOD_AT_S)
            threads[1].start()
            time.sleep(max(0.0, t0 + OUTAGE_AT_S - time.monotonic()))
            proxy.stop()
            time.sleep(OUTAGE_S)
            proxy.start()
            for t in threads:
                t.join(timeout=RUN_S + 30)
            ingest = stack.procs[-1]
            assert ingest.name == "uwb-ingest" and ingest.alive(), "ingest died"
            # The store retries with exponential backoff (up to 8 s after a 10 s outage): wait
            # for its Health to show the spool drained before stopping.
            deadline = time.monotonic() + BACKFILL_WAIT_S
            while time.monotonic() < deadline:
                h = stack.watch.snapshot()[2].get("twin-store")
                if (
                    h
                    and h.counters.get("backfilled", 0) > 0
                    and not h.counters["spool_pending_rows"]
                ):
                    break
                time.sleep(0.2)
            r.clean_stop = stack.stop(STOP_GUARD_S)
            health = stack.watch.snapshot()[2]
            r.ingest_counters = dict(health["uwb-ingest"].counters)
        r.store_counters = _db_counters(db, "twin-store")
        yield r


def _archived_poses(var_dir: Path) -> list[MachinePose]:
    out = []
    for m in ArchiveReader(var_dir / "archive", roadtwin_only=True):
        if m.topic.endswith("/pose"):
            msg = m.decode()
            assert isinstance(msg, MachinePose)
            out.append(msg)
    return out


def _pose_rows(db: ScratchDb) -> list[tuple[object, ...]]:
    return db.query(
        "SELECT machine, t_ns, x_m, y_m, z_m, heading_deg, pitch_deg, roll_deg, quality "
        "FROM machine_pose ORDER BY machine, t_ns"
    )


def test_every_blink_is_accounted_for_and_ingest_survives_the_flood(run: Run) -> None:
    c = run.ingest_counters
    assert run.clean_stop
    assert run.blinks_sent > 0.9 * RUN_S * 30  # 3 tags at 10 Hz
    # LOS channel: every anchor hears every blink; no valid blink lost to the flood.
    rejected_blinks = c["too_few_anchors"] + c["stale_seq"] + c["unknown_tag"]
    assert c["frames_emitted"] == run.blinks_sent - rejected_blinks, c
    assert rejected_blinks == 0
    assert c["datagrams_ok"] == run.valid_datagrams
    assert c["reports_ok"] == run.valid_datagrams
    # Every hostile datagram counted as rejected under some reason; nothing else rejected.
    rejected = sum(v for k, v in c.items() if k.startswith("datagram_") and k != "datagram_ok")
    assert rejected == run.hostile_datagrams == 3 * FLOOD_N
    assert c["datagram_oversize"] == FLOOD_N
    assert c["datagrams_received"] == run.valid_datagrams + run.hostile_datagrams


def test_no_row_lost_through_the_mysql_outage(run: Run) -> None:
    s = run.store_counters
    assert s["write_failures"] > 0 and s["spooled"] > 0, s  # the outage did hit the store
    assert s["spool_pending_rows"] == 0
    archived = _archived_poses(run.var_dir)
    rows = _pose_rows(run.db)
    assert len(archived) > 0.9 * RUN_S * 10
    assert len(rows) == len(archived)
    assert [(r[0], int(r[1])) for r in rows] == sorted((p.machine, p.t_ns) for p in archived)
    (n_fix,) = run.db.query("SELECT COUNT(*) FROM tag_fix")[0]
    assert int(n_fix) == sum(
        1 for m in ArchiveReader(run.var_dir / "archive") if m.topic.endswith("/fix")
    )


def test_stored_poses_match_the_simulator_truth(run: Run) -> None:
    ((sim, offset_ps),) = run.laps
    truth_t = sim.truth.pose_t_s["RH1"]
    rows = np.array([[float(v) for v in r[1:8]] for r in _pose_rows(run.db)])
    # Row time -> lap time: t_ns = epoch + (offset_ps + rx_ps) / 1000, rx ~ t + range / c.
    t_lap = (rows[:, 0] - run.epoch_ns - offset_ps / 1000) / 1e9
    k = np.clip(np.searchsorted(truth_t, t_lap), 1, truth_t.size - 1)
    k = np.where(np.abs(truth_t[k - 1] - t_lap) < np.abs(truth_t[k] - t_lap), k - 1, k)
    assert np.all(np.abs(truth_t[k] - t_lap) < MATCH_TOL_S)
    # Skip the filter's convergence (first second).
    keep = t_lap > 1.0
    pos_err = rows[keep, 1:4] - sim.truth.pose_pos_m["RH1"][k[keep]]
    ang_err = rows[keep, 4:7] - sim.truth.pose_angles_deg["RH1"][k[keep]]
    pos_rms = float(np.sqrt(np.mean(np.sum(pos_err**2, axis=1))))  # sqrt(mean |p - p_true|^2)
    ang_rms = np.sqrt(np.mean(ang_err**2, axis=0))  # per angle
    print(
        f"pose error vs truth: position RMS {pos_rms * 100:.1f} cm, "
        f"heading/pitch/roll RMS {ang_rms.round(2).tolist()} deg over {keep.sum()} poses"
    )
    assert pos_rms < POSITION_RMS_M
    assert np.all(ang_rms < ANGLE_RMS_DEG)


def test_replaying_the_archive_reproduces_the_rows_once(run: Run, tmp_path: Path) -> None:
    expected = _pose_rows(run.db)
    for fresh in scratch_database():
        site_path = write_local_site(
            tmp_path / "site.toml",
            tmp_path / "var",
            overrides={
                "store": {
                    "url": fresh.url("roadtwin_store"),
                    "admin_url": fresh.url("roadtwin_migrator"),
                    "health_interval_s": 1.0,
                    "flush_interval_ms": 200.0,
                }
            },
        )
        with Stack(secured(site_path)) as stack:
            stack.start_services(["router", "twin-store"])
            first = replay_main(stack.site, run.var_dir / "archive", speed=None)
            assert first.published > 0 and first.undecodable == 0
            deadline = time.monotonic() + REPLAY_WAIT_S
            while fresh.count("machine_pose") < len(expected) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert _pose_rows(fresh) == expected
            replay_main(stack.site, run.var_dir / "archive", speed=None)
            assert stack.stop(STOP_GUARD_S)
        assert _pose_rows(fresh) == expected
        counters = _db_counters(fresh, "twin-store")
        assert counters["duplicates"] >= len(expected)
