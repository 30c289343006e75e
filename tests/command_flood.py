"""A flood of forged and unsigned commands with a signed stop in the middle (issue 22): the
rig (router, plc-sim, twin-store, plc-collector as processes) and one run of it, shared by
tests/test_hostile_commands.py and tests/bench/bench_command_flood.py."""

from __future__ import annotations

import base64
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from netutil import until_matched, wait_until
from plc_fixtures import WAIT_S
from roadtwin import keys
from roadtwin.bus import Bus
from roadtwin.messages import CommandResult, Health, MachineCommand
from test_plc_commands import Rig

FLOOD = 5000
#: The stop goes out once this many flood commands were published (mid-flood).
STOP_AFTER = 1500


def routed(rig: Rig, console: Bus) -> None:
    """Wait until the router knows of ``console``'s subscribers (the collector, in another
    process, publishes the answer): ``console`` subscribes to a probe key after them, of a site
    of its own so that no reader of the rig's site matches it, and a probe session's publisher
    there is told of it once the router has the console's declarations, in their order."""
    probe = keys.health_key(f"{rig.site.name}-probe", "console", "main")
    console.subscribe(probe, lambda _k, _m: None, [Health])
    with Bus(rig.site.bus) as prober:
        until_matched([prober.publisher(probe, Health)])


class ProcessRig(Rig):
    """The rig with router, plc-sim, twin-store and plc-collector each in a process of its
    own (`roadtwin service NAME`), as a site runs them: the flood, sent from the test
    process, does not share the collector's interpreter."""

    SERVICES = ("router", "plc-sim", "twin-store", "plc-collector")

    def start(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []
        for name in self.SERVICES:
            self.procs.append(self._spawn(name))
            if name == "router":
                self.bus = Bus(self.site.bus).__enter__()  # retries until the router is up
                self.bus.subscribe(keys.kind_wildcard(self.site.name, keys.KIND_CMD_RESULT),
                                   self.got, [CommandResult])  # fmt: skip
                self.bus.subscribe(keys.kind_wildcard(self.site.name, keys.KIND_HEALTH),
                                   self.got, [Health])  # fmt: skip

        def up(service: str, pred: Any = lambda c: True) -> bool:
            hs = [h for h in self.got.of(Health) if h.service == service]
            return bool(hs) and pred(hs[-1].counters)

        assert wait_until(lambda: up("twin-store"), 3 * WAIT_S), "twin-store not up"
        assert wait_until(lambda: up("plc-collector", lambda c: c.get("connected") == 1),
                          3 * WAIT_S), "plc-collector not connected"  # fmt: skip

    def _spawn(self, name: str) -> subprocess.Popen[bytes]:
        logs = self.tmp / "logs"
        logs.mkdir(exist_ok=True)
        with open(logs / f"{name}.log", "ab") as log:
            return subprocess.Popen(
                [sys.executable, "-m", "roadtwin.cli", "service", name, "--config",
                 str(self.site_path)], stdout=log, stderr=subprocess.STDOUT)  # fmt: skip

    def stop_service(self, name: str) -> None:
        """Stop one service as its supervisor would (SIGINT), and wait for it to exit."""
        proc = self.procs[self.SERVICES.index(name)]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(WAIT_S) == 0, f"{name} exited with {proc.returncode}"

    def start_service(self, name: str) -> None:
        self.procs[self.SERVICES.index(name)] = self._spawn(name)

    def close(self) -> None:
        if hasattr(self, "bus"):
            self.bus.__exit__(None, None, None)
        for proc in reversed(getattr(self, "procs", [])):
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(WAIT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(WAIT_S)


def flood_commands(rig: Rig, n: int = FLOOD, tag: str = "flood") -> list[Any]:
    """Unsigned (the dashboard's way), forged with alice's key id (they need the signature
    check), and an unknown key, aimed at stop_cutting (the safety lane) and a set-point."""
    alice_kid = rig.keys["alice"][1]
    bad_sig = base64.b64encode(os.urandom(64)).decode()
    out = []
    for i in range(n):
        target, value = (("stop_cutting", True) if i % 2 else
                         ("cutting_head_speed_setpoint", 50.0))  # fmt: skip
        base = rig.command("alice", target, value, sign=False, command_id=f"{tag}-{i}")
        kind = i % 5
        if kind in (0, 1, 2):
            out.append(base)  # unsigned
        elif kind == 3:
            out.append(dataclasses.replace(base, key_id=alice_kid, sig_alg="ed25519",
                                           signature=bad_sig))  # forged  # fmt: skip
        else:
            out.append(dataclasses.replace(base, operator="operator", key_id="operator-1",
                                           sig_alg="ed25519", signature=bad_sig))  # fmt: skip
    return out


def collector_health(rig: Rig) -> dict[str, int]:
    hs = [h for h in rig.got.of(Health) if h.service == "plc-collector"]
    return hs[-1].counters if hs else {}



@dataclasses.dataclass
class FloodRun:
    """One flood with a stop: what was sent and what came back."""

    stop: MachineCommand
    result: CommandResult
    latency_s: float  # put of the stop -> its CommandResult received
    put_ns: int  # the wall clock at the put of the stop (the collector's received_ns is too)
    published: int
    sent_before_stop: int
    flood_s: float
    received_before: int  # the collector's commands.received before the flood


def flood_with_stop(rig: Rig, n: int = FLOOD, stop_after: int = STOP_AFTER,
                    tag: str = "flood") -> FloodRun:  # fmt: skip
    """Start the cutter, publish ``n`` forged/unsigned commands from a session of their own
    and, once ``stop_after`` are out, bob's signed stop_cutting from another; wait for the
    stop's answer (WAIT_S at most)."""
    executed = collector_health(rig).get("commands.executed", 0)
    assert rig.send(rig.command("alice", "start_cutting", True)).status == "executed"
    assert wait_until(lambda: collector_health(rig).get("commands.executed", 0) > executed,
                      WAIT_S)  # fmt: skip
    flood = flood_commands(rig, n, tag)
    before = collector_health(rig).get("commands.received", 0)
    published = 0
    started = threading.Event()

    def attacker() -> None:
        nonlocal published
        with Bus(rig.site.bus) as bus:  # a session of its own, as a compromised host
            for i, cmd in enumerate(flood):
                bus.put(cmd)
                published += 1
                if i == stop_after:
                    started.set()

    got: list[tuple[float, CommandResult]] = []
    stop = rig.command("bob", "stop_cutting", True)

    def on_result(_k: str, m: object) -> None:
        if isinstance(m, CommandResult) and m.command_id == stop.command_id:
            got.append((time.monotonic(), m))

    with Bus(rig.site.bus) as operator:  # bob's console, connected before the flood
        operator.subscribe(keys.cmd_result_key(rig.site.name, "RH1"), on_result,
                           [CommandResult])  # fmt: skip
        routed(rig, operator)
        t_flood0 = time.monotonic()
        flooder = threading.Thread(target=attacker, daemon=True)
        flooder.start()
        assert started.wait(WAIT_S)
        t0, put_ns = time.monotonic(), time.time_ns()
        sent_during = published
        operator.put(stop, urgent=True, block=True)  # as `roadtwin command send` does
        assert wait_until(lambda: bool(got), WAIT_S), "no answer to the stop"
        latency_s = got[0][0] - t0
    flooder.join(WAIT_S)
    return FloodRun(stop, got[0][1], latency_s, put_ns, published, sent_during,
                    time.monotonic() - t_flood0, before)  # fmt: skip
