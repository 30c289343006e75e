"""Archiver and replay services over a REAL zenoh router on loopback; real .mcap files."""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
from mcap.reader import make_reader

from netutil import wait_until
from roadtwin import keys
from roadtwin import messages as m
from roadtwin.archive.service import replay_main, settings_from_site
from roadtwin.archive_format.reader import read_archive
from roadtwin.bus import Bus, BusConfig
from roadtwin.config import load_site
from test_archive import stream

pytestmark = pytest.mark.integration

#: Upper bound of any wait (a hang guard, not a speed assertion).
WAIT_S = 20.0


def site_file(tmp_path: Path, endpoint: str) -> Path:
    """The embedded default site, renamed "lab", connected to the test router, var in tmp."""
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    text = text.replace('name = "paper-lab"', 'name = "lab"')
    text = text.replace('connect = ["tcp/127.0.0.1:7447"]', f'connect = ["{endpoint}"]')
    text = text.replace('var_dir = "./var"', f'var_dir = "{tmp_path / "var"}"')
    assert f'connect = ["{endpoint}"]' in text and 'name = "lab"' in text
    path = tmp_path / "site.toml"
    path.write_text(text, encoding="utf-8")
    return path


ARCHIVER = (
    "import logging, sys\n"
    "from roadtwin.config import load_site\n"
    "from roadtwin.archive.service import main\n"
    "logging.basicConfig(level=logging.INFO)\n"
    "sys.exit(main(load_site(sys.argv[1])))\n"
)


def test_archiver_records_the_bus_and_closes_on_sigint(tmp_path, router_endpoint):
    site = load_site(site_file(tmp_path, router_endpoint))
    settings = settings_from_site(site)
    assert settings.dir == tmp_path / "var" / "archive" and settings.site == "lab"
    assert set(settings.anchors) == {"A", "B", "C", "D"}
    items = stream(70)
    health: queue.Queue[m.Message] = queue.Queue()
    proc = subprocess.Popen(
        [sys.executable, "-c", ARCHIVER, str(tmp_path / "site.toml")],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        with Bus(BusConfig(mode="client", connect=(router_endpoint,))) as bus:
            bus.subscribe(
                keys.health_key("lab", "archiver", "main"),
                lambda k, msg: health.put(msg),
                [m.Health],
            )
            first = health.get(timeout=WAIT_S)  # the archiver is subscribed once it says so
            assert first.status == "starting"
            pubs = {}
            for key, msg, _ in items:
                pub = pubs.get(key) or pubs.setdefault(key, bus.publisher(key, type(msg)))
                pub.put(msg)

            def on_disk() -> int:  # read the live file: chunks are cut every flush_s
                if not settings.dir.exists():  # made at the first write (under load: later)
                    return 0
                got, _ = read_archive(settings.dir, roadtwin_only=True)
                return sum(
                    1 for g in got if g.schema_name != "roadtwin.Health" or "locator" in g.topic
                )

            assert wait_until(lambda: on_disk() == len(items))
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out

    (path,) = settings.dir.glob("*.mcap")
    with open(path, "rb") as fh:  # footer and summary written on SIGINT
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        recs = [
            (c.topic, rec)
            for _, c, rec in reader.iter_messages()
            if "/health/archiver/" not in c.topic
        ]
    typed = [(topic, rec.data) for topic, rec in recs if topic.startswith("roadtwin/")]
    assert sorted(typed) == sorted((k, msg.to_json()) for k, msg, _ in items)
    for key in {k for k, _, _ in items}:  # order kept per key
        assert [d for t, d in typed if t == key] == [
            msg.to_json() for k, msg, _ in items if k == key
        ]
    assert {t for t, _ in recs} >= {"/tf", "/scene"}


def _drained(got: queue.Queue) -> bool:
    """True if a probe had arrived; empties the queue."""
    seen = False
    while not got.empty():
        seen = True
        got.get_nowait()
    return seen


def test_replay_main_publishes_the_archive_on_the_bus(tmp_path, router_endpoint):
    from test_archive import write_all

    items = stream(49)
    write_all(tmp_path / "arch", items, rotate_bytes=6000, chunk_size=1500)
    site = load_site(site_file(tmp_path, router_endpoint))
    got: queue.Queue[tuple[str, m.Message]] = queue.Queue()
    with Bus(BusConfig(mode="client", connect=(router_endpoint,))) as bus:
        bus.subscribe(keys.site_wildcard("lab"), lambda k, msg: got.put((k, msg)))
        # The subscription is routed once a probe comes back (no fixed sleep).
        probe = m.examples()[m.Health]
        probe = m.Health(**{**probe.to_dict(), "site": "lab", "service": "probe"})
        assert wait_until(lambda: (bus.put(probe), _drained(got))[1])
        stats = replay_main(site, tmp_path / "arch", speed=None)
        received: list[tuple[str, m.Message]] = []
        while len(received) < len(items):  # a late probe may still come: skip it
            k, msg = got.get(timeout=WAIT_S)
            if "/health/probe/" not in k:
                received.append((k, msg))
    assert stats.published == len(items)
    assert sorted((k, msg.to_json()) for k, msg in received) == sorted(
        (k, msg.to_json()) for k, msg, _ in items
    )
    for key in {k for k, _, _ in items}:
        assert [msg for k, msg in received if k == key] == [msg for k, msg, _ in items if k == key]
