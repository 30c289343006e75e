"""uwb-ingest as a real process on a real zenoh router: frames on the bus, clean SIGINT exit."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from netutil import until
from roadtwin.bus import Bus, BusConfig
from roadtwin.messages import Health, Message, TdoaFrame
from roadtwin.uwb_ingest.assembly import SPEED_OF_LIGHT_MPS
from roadtwin.uwb_wire import AnchorReport, encode

pytestmark = pytest.mark.integration

ANCHORS = ("A1", "A2", "A3", "A4")
POS = ((0.0, 0.0, 2.8), (5.0, 0.0, 0.3), (5.0, 3.0, 2.8), (0.0, 3.0, 0.3))
LIVENESS_S = 20.0  # bound for the process to come up / exit, not a speed assertion

_SERVICE = """
import json, logging, sys
from roadtwin.config import parse_site
from roadtwin.uwb_ingest.service import main
logging.basicConfig(level=logging.INFO)
site = json.loads(sys.argv[1])
site["bus"] = {"mode": "client", "connect": [sys.argv[2]]}
sys.exit(main(parse_site(site)))
"""


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])



def test_service_process_publishes_frames_and_stops_on_sigint() -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    udp_port = _free_port(socket.SOCK_DGRAM)
    site = {
        "site": {"name": "lab"},
        "anchors": [{"id": a, "position_m": list(p)} for a, p in zip(ANCHORS, POS, strict=True)],
        "machines": [{"id": "rh1", "tags": {"E": [0.5, 0, 0], "F": [0, 0.5, 0], "G": [0, 0, 0.5]}}],
        "ingest": {
            "udp_host": "127.0.0.1",
            "udp_port": udp_port,
            "health_interval_s": 0.3,
            "clock_epoch_unix_ns": time.time_ns() - 60 * 10**9,  # anchor clock zero a minute ago
        },
    }
    got: list[tuple[str, Message]] = []
    lock = threading.Lock()

    def on_msg(key: str, msg: Message) -> None:
        with lock:
            got.append((key, msg))

    def health() -> list[Health]:
        with lock:
            return [m for _, m in got if isinstance(m, Health)]

    with Bus(BusConfig(mode="router", listen=(endpoint,))) as router:
        router.subscribe("roadtwin/lab/**", on_msg)
        proc = subprocess.Popen(
            [sys.executable, "-c", _SERVICE, json.dumps(site), endpoint],
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            until(lambda: health(), "no heartbeat from uwb-ingest")
            pos = np.array([1.5, 1.0, 1.2])
            dist = np.linalg.norm(np.asarray(POS) - pos, axis=1)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                tx.sendto(b"\x00garbage", ("127.0.0.1", udp_port))
                for seq in range(5):
                    for a, d in zip(ANCHORS, dist, strict=True):
                        rx = 10**12 * (seq + 1) + round(d / SPEED_OF_LIGHT_MPS * 1e12)
                        tx.sendto(encode([AnchorReport("E", seq, a, rx)]), ("127.0.0.1", udp_port))

            def frames() -> list[tuple[str, TdoaFrame]]:
                with lock:
                    return [(k, m) for k, m in got if isinstance(m, TdoaFrame)]

            until(lambda: len(frames()) == 5, "frames did not arrive on the bus")
            until(lambda: health()[-1].counters.get("datagram_truncated") == 1, "no reject count")
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(LIVENESS_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert rc == 0, proc.stderr.read() if proc.stderr else ""
        until(lambda: health()[-1].status == "stopping", "no final heartbeat")
    fs = frames()
    assert [k for k, _ in fs] == ["roadtwin/lab/uwb/E/tdoa"] * 5
    assert [m.seq for _, m in fs] == [0, 1, 2, 3, 4]
    for _, f in fs:
        want = [dist[ANCHORS.index(b)] - dist[0] for b in f.anchor_b]
        np.testing.assert_allclose(f.tdoa_m, want, atol=1e-3)
    assert health()[-1].counters["frames_emitted"] == 5
