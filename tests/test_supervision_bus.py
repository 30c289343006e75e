"""A service that cannot reach its router (issue 10): retries it logs, SIGINT/SIGTERM honoured
while connecting, and a clear non-zero exit; also zenoh's "wait forever" timeout bounded."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from netutil import free_port, wait_until
from roadtwin.bus import Bus, BusConfig, BusError
from roadtwin.up import write_local_site

pytestmark = pytest.mark.integration

#: Bound for the process to exit after the signal (the brief: 5 s after SIGINT).
SIGNAL_EXIT_S = 5.0
#: Bound for anything else (a hang guard).
WAIT_S = 30.0


def _site(tmp_path: Path) -> Path:
    # Nobody listens on the router port; zenoh is told to wait for it forever.
    return write_local_site(
        tmp_path / "site.toml",
        tmp_path / "var",
        router_port=free_port(),
        overrides={"bus": {"zenoh": {"connect/timeout_ms": "-1"}}},
    )


@pytest.mark.parametrize(
    ("name", "sig"),
    [("archiver", signal.SIGTERM), ("twin-store", signal.SIGINT), ("locator", signal.SIGTERM)],
)
def test_signal_while_connecting_exits_promptly_nonzero(tmp_path: Path, name: str, sig: int):
    site = _site(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "roadtwin.cli", "service", name, "--config", str(site)],
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    assert proc.stderr is not None
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)  # type: ignore[arg-type]
    reader.start()
    try:
        def retried() -> bool:  # a retry, logged
            assert proc.poll() is None, "".join(lines)
            return any("not reachable (attempt 1" in ln for ln in lines)

        assert wait_until(retried, WAIT_S, poll_s=0.05), "".join(lines)
        proc.send_signal(sig)
        rc = proc.wait(SIGNAL_EXIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(WAIT_S)
    err = "".join(lines)
    assert rc != 0, err
    assert "Traceback" not in err
    assert f"{name}: cannot open zenoh session (client): stopped while connecting" in err


def test_gives_up_in_bounded_time_even_when_zenoh_would_wait_forever():
    cfg = BusConfig(
        mode="client",
        connect=(f"tcp/127.0.0.1:{free_port()}",),
        extra_json5=(("connect/timeout_ms", "-1"),),
    )
    bus = Bus(cfg, connect_give_up_s=3.0)
    with pytest.raises(
        BusError, match=r"no connection to tcp/127\.0\.0\.1:\d+ after [2-9] attempts in"
    ):
        bus.open()
    assert bus.connect_attempts >= 2


def test_stop_event_ends_the_wait():
    stop = threading.Event()
    cfg = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",))
    bus = Bus(cfg, connect_give_up_s=WAIT_S, stop=stop)
    threading.Timer(0.3, stop.set).start()
    with pytest.raises(BusError, match="stopped while connecting"):
        bus.open()


def test_connects_when_the_router_comes_late():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    opened: list[Bus] = []

    def late_router() -> None:
        time.sleep(0.6)  # the router comes up late: the service must wait for it (simulated)
        opened.append(Bus(BusConfig(mode="router", listen=(endpoint,))).open())

    t = threading.Thread(target=late_router)
    t.start()
    try:
        with Bus(BusConfig(mode="client", connect=(endpoint,)), connect_give_up_s=WAIT_S) as bus:
            assert bus.is_open and bus.connect_attempts >= 2
    finally:
        t.join(WAIT_S)
        for b in opened:
            b.close()
