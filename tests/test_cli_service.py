"""`roadtwin service NAME` as a real process: SIGINT exit, unknown names, no router."""

from __future__ import annotations

import signal
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from netutil import free_port, until
from roadtwin.bus import Bus, BusConfig
from roadtwin.messages import Health, Message

pytestmark = pytest.mark.integration

LIVENESS_S = 20.0  # bound for the process to come up at all, not a speed assertion
#: The brief's contract: a service exits within 5 s of SIGINT.
SIGINT_EXIT_S = 5.0
CLI = [sys.executable, "-m", "roadtwin.cli"]


def site_file(tmp_path: Path, port: int) -> Path:
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    text = text.replace('var_dir = "./var"', f'var_dir = "{tmp_path / "var"}"')
    text = text.replace('filter = "mckf"', 'filter = "mckf"\nhealth_interval_s = 0.2')
    path = tmp_path / "site.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("name", ["locator", "pose-fusion"])
def test_service_process_exits_0_on_sigint(tmp_path, name):
    port = free_port()
    cfg = site_file(tmp_path, port)
    got: list[Message] = []
    with Bus(BusConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))) as router:
        router.subscribe("roadtwin/paper-lab/health/**", lambda k, m: got.append(m), [Health])
        proc = subprocess.Popen([*CLI, "service", name, "--config", str(cfg)],
                                stderr=subprocess.PIPE, text=True)  # fmt: skip
        try:
            def heard() -> bool:
                assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
                return any(m.service == name for m in got)

            until(heard, "no heartbeat", LIVENESS_S, poll_s=0.02)
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(SIGINT_EXIT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err = proc.stderr.read() if proc.stderr else ""
        assert rc == 0, err
        assert "Traceback" not in err
        # logfmt lines from the service
        assert any(line.startswith("ts=") and f"msg=\"starting {name}" in line
                   for line in err.splitlines()), err  # fmt: skip
        until(lambda: any(m.service == name and m.status == "stopping" for m in got),
              "no final heartbeat", LIVENESS_S)  # fmt: skip


def test_unknown_service_exits_2_with_one_line():
    res = subprocess.run([*CLI, "service", "nosuch"], capture_output=True, text=True,
                         timeout=LIVENESS_S)  # fmt: skip
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown service 'nosuch'" in lines[0] and "locator" in lines[0]


def test_no_router_is_one_clear_line_and_nonzero(tmp_path):
    cfg = site_file(tmp_path, free_port())  # nothing listens there
    res = subprocess.run([*CLI, "service", "locator", "--config", str(cfg)], capture_output=True,
                         text=True, timeout=LIVENESS_S)  # fmt: skip
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    errors = [ln for ln in res.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and "router" in errors[0], res.stderr
