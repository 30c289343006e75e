"""Bus benchmark: the router plain (tcp/) against secured (mutual TLS + the generated access
control, as `roadtwin up` runs it), on loopback, real router and clients.

A locator identity publishes TagFix messages on its tags' keys as fast as it can (throughput)
and then at a fixed rate (latency: publish -> a twin-store identity's callback, from the
message's own t_ns). Prints figures only (no assertions); each figure is the median of --runs.

    python tests/bench/bench_bus_security.py [--runs 3] [--messages 20000] [--rate 300]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from roadtwin import keys
from roadtwin.bus import Bus, BusPublisher
from roadtwin.bus.router import main as router_main
from roadtwin.config import load_site
from roadtwin.messages import Message, TagFix
from roadtwin.up import _raw_site, dump_toml, secure_local_bus, write_local_site

#: Wait for the last messages after the publisher stops (s).
DRAIN_S = 1.0


def _site(tmp: Path, secure: bool) -> Path:
    path = write_local_site(tmp / "site.toml", tmp / "var")
    if secure:
        data, _ = _raw_site(path)
        assert secure_local_bus(data, load_site(path))
        path.write_text(dump_toml(data), encoding="utf-8")
    return path


def _fix(site: str, tag: str, seq: int) -> TagFix:
    return TagFix(site=site, tag=tag, seq=seq, t_ns=time.time_ns(), x_m=1.0, y_m=2.0, z_m=0.5,
                  cov_m2=[1e-4, 0, 0, 1e-4, 0, 1e-4], solver="chan", filter="none",
                  n_anchors=4, residual_m=0.0)  # fmt: skip


def _run(secure: bool, messages: int, rate_hz: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        site = load_site(_site(Path(tmp), secure))
        stop, ready = threading.Event(), threading.Event()
        router = threading.Thread(target=router_main, args=(site,), daemon=True,
                                  kwargs={"stop": stop, "ready": lambda _b: ready.set()})  # fmt: skip
        router.start()
        ready.wait(20)
        got: list[float] = []
        lock = threading.Lock()

        def on_msg(_key: str, msg: Message) -> None:
            with lock:
                got.append((time.time_ns() - msg.t_ns) / 1e6)  # type: ignore[attr-defined]

        tags = site.tags
        with (Bus(site.bus.for_identity("twin-store.main")) as sub,
              Bus(site.bus.for_identity("locator.main")) as pub):  # fmt: skip
            sub.subscribe(keys.kind_wildcard(site.name, keys.KIND_FIX), on_msg)
            out = BusPublisher(pub)
            while not got:  # until the subscriber is known to the publisher
                out(_fix(site.name, tags[0], 0))
                time.sleep(0.05)
            with lock:
                got.clear()
            t0 = time.monotonic()
            for i in range(messages):
                out(_fix(site.name, tags[i % len(tags)], i + 1))
            time.sleep(DRAIN_S)
            with lock:
                n_tp = len(got)
                got.clear()
            throughput = n_tp / (time.monotonic() - t0 - DRAIN_S)
            period = 1.0 / rate_hz
            for i in range(int(rate_hz * 3)):
                out(_fix(site.name, tags[i % len(tags)], messages + i + 1))
                time.sleep(period)
            time.sleep(DRAIN_S)
            with lock:
                lat = list(got)
        stop.set()
        router.join(20)
    return {"throughput_msg_s": throughput, "received": n_tp / messages,
            "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99))}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--messages", type=int, default=20000)
    p.add_argument("--rate", type=float, default=300.0, help="messages/s of the latency part")
    args = p.parse_args(argv)
    print(f"bus benchmark: {args.messages} TagFix as fast as possible, then {args.rate:g}/s "
          f"for 3 s; median of {args.runs} runs")  # fmt: skip
    for secure in (False, True):
        runs = [_run(secure, args.messages, args.rate) for _ in range(args.runs)]
        fig = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        name = "mTLS + access control" if secure else "plain tcp, no access control"
        print(f"{name:30s}  throughput {fig['throughput_msg_s']:8.0f} msg/s "
              f"(received {fig['received']:.1%})  latency p50 {fig['p50_ms']:.2f} ms  "
              f"p99 {fig['p99_ms']:.2f} ms")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
