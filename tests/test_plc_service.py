"""plc-sim as a process and plc-collector on a real router: PlcSample on the bus, the PLC
killed (SIGKILL) and restarted mid-run survived, the gap reported, nothing duplicated."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import Inbox
from netutil import free_port, wait_until
from plc_fixtures import PASSWORD, make_pki, plc_site_text
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.config import load_site
from roadtwin.messages import Health, PlcSample
from roadtwin.plc import collector as pc

pytestmark = pytest.mark.integration
WAIT_S = 30.0
SERVICES_DIR = Path(__file__).resolve().parents[1] / "services"


def write_site(tmp: Path, bus_port: int, plc_port: int) -> Path:
    pki = make_pki(tmp / "pki")
    path = tmp / "site.toml"
    path.write_text(plc_site_text(tmp, pki, bus_port, plc_port))
    return path


def start_sim(site_path: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(SERVICES_DIR)}
    return subprocess.Popen([sys.executable, "-m", "roadtwin.cli", "service", "plc-sim",
                             "--config", str(site_path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip


def test_collector_publishes_and_survives_a_killed_plc(
    tmp_path: Path, router_thread, main_thread
) -> None:
    site_path = write_site(tmp_path, free_port(), free_port())
    site = load_site(site_path)
    router = router_thread(site)
    got = Inbox()

    def samples() -> list[PlcSample]:
        return got.of(PlcSample)

    def health() -> list[Health]:
        return [m for m in got.of(Health) if m.service == "plc-collector"]

    sim = start_sim(site_path)
    col = main_thread(pc.main, site)
    try:
        with Bus(site.bus) as bus:
            bus.subscribe(keys.site_wildcard(site.name), got, [PlcSample, Health])
            col.start()  # the asserts below wait for what they count (no fixed sleep)
            assert col.ready.wait(WAIT_S)
            assert wait_until(lambda: len(samples()) >= 10, WAIT_S), "no samples"
            assert wait_until(lambda: any(h.status == "ok" for h in health()), WAIT_S)
            sim.send_signal(signal.SIGKILL)
            sim.wait(10)
            n = len(samples())
            assert wait_until(lambda: not col.handle.all_connected(), WAIT_S)
            assert wait_until(lambda: any(h.status == "degraded" for h in health()), WAIT_S)
            time.sleep(1.0)
            sim = start_sim(site_path)
            assert wait_until(lambda: len(samples()) >= n + 10, WAIT_S), "no samples after"
            assert wait_until(lambda: any(h.counters.get("RH1.gaps") == 1 for h in health()),
                              WAIT_S)  # fmt: skip
            # the command path's entry: write, read back, from another thread
            out = col.handle.write("RH1", "cutter_speed_setpoint_rpm", 38.0)
            assert out.ok and out.value == 38.0
    finally:
        col.close(WAIT_S)
        router.close(WAIT_S)
        sim.send_signal(signal.SIGTERM)
        _, err = sim.communicate(timeout=WAIT_S)
    assert sim.returncode == 0, err.decode()[-2000:]
    assert (col.rc, router.rc) == (0, 0)
    xs = samples()
    t = [x.t_ns for x in xs]
    assert t == sorted(set(t))  # in order, none twice across the kill
    gapped = [x for x in xs if any(f.startswith("gap_ms:") for f in x.flags)]
    assert len(gapped) == 1 and xs.index(gapped[0]) >= n
    # the outage is on the record (issue 22): one bad sample without values at its start;
    # another only at index 0, when the collector started before the simulator listened
    outage = [i for i, x in enumerate(xs) if x.quality != "good"]
    assert all(not xs[i].values and "no_communication" in xs[i].flags for i in outage)
    # (the kill's may reach the bus before n is read, so it is told apart from the start's by
    # coming after a good sample, not by n)
    after_kill = [i for i in outage if i > 0]
    assert len(after_kill) == 1 and after_kill[0] < xs.index(gapped[0]), (outage, n)
    assert xs[after_kill[0] - 1].quality == "good", outage
    assert all(x.site == site.name for x in xs)
    assert PASSWORD not in err.decode()  # the sim's log never shows a password
