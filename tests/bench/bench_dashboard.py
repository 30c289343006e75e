"""The twin view end to end: latency blink -> pose drawn in the browser (p50/p99, measured in the
page) with 3 machines at 10 Hz, and the frames per second of headless Chromium.

The whole stack of `roadtwin up` as processes (router, twin-store, archiver, dashboard,
pose-fusion, plc-sim + plc-collector, locator, uwb-ingest, the simulated anchors over UDP) on
the embedded paper lab with three machines (RH1-RH3, 3 tags each, 10 blinks/s per tag),
secured as `up` secures it (TLS, self-signed). Debian's headless Chromium (swiftshader WebGL)
opens the page. For each pose the page draws, it takes (wall clock at the end of the
requestAnimationFrame that rendered it) - MachinePose.t_ns, the blink time (the simulated
anchors' clock is the Unix time, see bench_pipeline.py): blink -> ingest -> locator ->
pose-fusion -> dashboard -> WebSocket -> drawn, on one host and one clock. FPS = frames the page
rendered / seconds
(animation frames; the scene is drawn in those where something changed, also printed). With --direct the poses are published straight on the bus (t_ns = now) at
the same rate, which isolates the dashboard + browser part. Figures only, no assertions.

    python tests/bench/bench_dashboard.py [--seconds 20] [--direct]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the browser helpers

from roadtwin.up import Stack, resolve_site, write_local_site

MACHINES = ("RH1", "RH2", "RH3")
#: Body layout of every machine (the paper lab's RH1).
TAGS = {"E": [-0.75, 0.75, 0.35], "F": [0.75, 0.75, 0.35], "G": [-0.75, -0.75, 0.35]}
WARMUP_S = 4.0
RATE_HZ = 10.0


def _site(tmp: Path) -> Path:
    base = write_local_site(tmp / "base.toml", tmp / "var")
    import tomllib

    from roadtwin.up import dump_toml

    data = tomllib.loads(base.read_text())
    data["machines"] = [{"id": m, "tags": {f"{t}{i + 1}": p for t, p in TAGS.items()}}
                        for i, m in enumerate(MACHINES)]  # fmt: skip
    data.setdefault("dashboard", {}).update({"health_interval_s": 1.0})
    base.write_text(dump_toml(data))
    _cfg, path = resolve_site(base)
    return path


def _direct(stack: Stack, stop: threading.Event) -> None:
    from roadtwin.bus import Bus
    from roadtwin.messages import MachinePose

    # the poses' owner on the secured bus (the generated policy lets no one else publish them)
    with Bus(stack.site.bus.for_identity("pose-fusion.main")) as bus:
        i = 0
        while not stop.wait(1 / RATE_HZ):
            for j, m in enumerate(MACHINES):
                bus.put(MachinePose(site=stack.site.name, machine=m, t_ns=time.time_ns(),
                                    x_m=1 + 0.01 * (i % 300), y_m=0.8 + j * 0.7, z_m=0.5,
                                    heading_deg=3.0, pitch_deg=0.5, roll_deg=0.2,
                                    fit_rms_m=0.01, tags=["E", "F", "G"], quality="ok"))  # fmt: skip
            i += 1


def main(argv: list[str] | None = None) -> int:
    from test_dashboard_browser import start_chromium

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--direct", action="store_true", help="poses straight on the bus, no UWB chain")
    args = p.parse_args(argv)
    print("rerun: python tests/bench/bench_dashboard.py " + " ".join(sys.argv[1:]))
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        site_path = _site(tmp)
        stop = threading.Event()
        with Stack(site_path) as stack:
            if args.direct:
                stack.start_services(("router", "dashboard"))
                feeder = threading.Thread(target=_direct, args=(stack, stop), daemon=True)
                feeder.start()
            else:
                stack.start_all()
            d = stack.site.dashboard
            url = f"https://127.0.0.1:{d.port}/"
            stack.wait_listening(next(p for p in stack.procs if p.name == "dashboard"),
                                 [("127.0.0.1", d.port)], 30.0)  # fmt: skip
            from roadtwin import keys
            from roadtwin.bus import Bus
            from roadtwin.messages import MachinePose

            on_bus: list[float] = []
            measuring = threading.Event()

            def seen(_key: str, msg: object) -> None:  # the same poses, on the bus here
                if measuring.is_set() and isinstance(msg, MachinePose):
                    on_bus.append((time.time_ns() - msg.t_ns) / 1e6)

            watcher = Bus(stack.site.bus.for_identity("viewer.main")).__enter__()
            watcher.subscribe(keys.kind_wildcard(stack.site.name, keys.KIND_POSE), seen)
            driver = start_chromium(tmp / "profile")
            try:
                driver.get(url)
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and not driver.execute_script(
                        "return window.__twin && window.__twin.site !== null"):  # fmt: skip
                    time.sleep(0.2)
                time.sleep(WARMUP_S)
                driver.execute_script("window.__twin.latencies = []")
                measuring.set()
                f0, r0, t0 = driver.execute_script(
                    "return [window.__twin.frames, window.__twin.renders, performance.now()]"
                )
                time.sleep(args.seconds)
                lat, f1, r1, t1, drawn = driver.execute_script(
                    "return [window.__twin.latencies, window.__twin.frames, "
                    "window.__twin.renders, performance.now(), window.__twin.drawn]")  # fmt: skip
                measuring.clear()
            finally:
                driver.quit()
                watcher.__exit__(None, None, None)
                stop.set()
            stack.stop()
    lat_a = np.array(lat, dtype=float)
    fps = (f1 - f0) / ((t1 - t0) / 1000)
    rps = (r1 - r0) / ((t1 - t0) / 1000)
    mode = "direct on the bus" if args.direct else "full pipeline (simulated anchors over UDP)"
    print(f"{len(MACHINES)} machines x {RATE_HZ:g} Hz, {mode}, {args.seconds:g} s; machines drawn: "
          f"{sorted(drawn)}")  # fmt: skip
    if lat_a.size:
        print(f"blink -> pose drawn: n={lat_a.size} ({lat_a.size / args.seconds:.1f}/s) "
              f"p50 {np.percentile(lat_a, 50):.0f} ms  p99 {np.percentile(lat_a, 99):.0f} ms  "
              f"max {lat_a.max():.0f} ms")  # fmt: skip
    else:
        print("blink -> pose drawn: no pose drawn")
    bus_a = np.array(on_bus, dtype=float)
    if bus_a.size:
        print(f"blink -> pose on the bus (a subscriber beside the browser, for comparison): "
              f"p50 {np.percentile(bus_a, 50):.0f} ms  p99 {np.percentile(bus_a, 99):.0f} ms")  # fmt: skip
    print(f"frames per second (headless Chromium, swiftshader): {fps:.1f} animation frames, "
          f"{rps:.1f} of them drew the scene (drawn on change)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
