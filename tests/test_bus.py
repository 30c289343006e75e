"""Bus over a REAL zenoh router on loopback (scouting off) with two client sessions."""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from netutil import free_port, wait_until
from roadtwin import keys
from roadtwin import messages as m
from roadtwin.bus import (
    Bus,
    BusConfig,
    BusError,
    LatestValues,
    TlsConfig,
    decode_payload,
    encoding_for,
)
from roadtwin.errors import ConfigError, InputError

pytestmark = pytest.mark.integration

SAMPLES = m.examples()

#: Upper bound of any wait for the network (a hang guard, not a speed assertion).
WAIT_S = 15.0


@pytest.fixture
def clients(router_endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    cfg = BusConfig(mode="client", connect=(router_endpoint,))
    a, b = Bus(cfg, reject_log_every=1), Bus(cfg, reject_log_every=1)
    with a, b:
        yield a, b
    assert not a.is_open and not b.is_open


def collector() -> tuple[queue.Queue[tuple[str, m.Message]], Callable[[str, m.Message], None]]:
    got: queue.Queue[tuple[str, m.Message]] = queue.Queue()
    return got, lambda key, msg: got.put((key, msg))


# ---------------------------------------------------------------------------- config


def test_bus_config_maps_to_zenoh_config():
    cfg = BusConfig(
        mode="client",
        connect=["tls/router.mine.local:7447"],
        tls=TlsConfig(root_ca_certificate="/etc/roadtwin/ca.pem"),
        extra_json5=(("connect/timeout_ms", "-1"),),
    )
    assert cfg.connect == ("tls/router.mine.local:7447",)  # lists become tuples
    conf = cfg.to_zenoh()
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/router.mine.local:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == "/etc/roadtwin/ca.pem"
    assert json.loads(conf.get_json("connect/timeout_ms")) == -1


@pytest.mark.parametrize(
    "kwargs, where",
    [
        ({"mode": "broker", "connect": ("tcp/127.0.0.1:7447",)}, "bus.mode"),
        ({"mode": "client"}, "bus.connect"),
        ({"mode": "router"}, "bus.listen"),
        ({"mode": "client", "connect": ("127.0.0.1:7447",)}, "bus.connect"),
        ({"mode": "client", "connect": ("http/127.0.0.1:7447",)}, "unknown protocol"),
        ({"mode": "client", "connect": "tcp/127.0.0.1:7447"}, "list of endpoints"),
        ({"mode": "router", "listen": ("tls/0.0.0.0:7447",)}, "listen_certificate"),
        ({"mode": "client", "connect": ("tls/host:7447",)}, "root_ca_certificate"),
        (
            {"mode": "client", "connect": ("tcp/h:1",), "extra_json5": (("nope/x", "1"),)},
            "zenoh refused nope/x",
        ),
    ],
)
def test_bad_bus_config_is_a_config_error(kwargs, where):
    with pytest.raises(ConfigError, match=where):
        BusConfig(**kwargs).to_zenoh()


def test_open_without_router_is_a_bus_error():
    bus = Bus(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",)))
    with pytest.raises(BusError, match="cannot open zenoh session"):
        bus.open()
    bus.close()
    assert not bus.is_open


# ---------------------------------------------------------------------------- decode


def test_decode_payload_by_encoding():
    fix = SAMPLES[m.TagFix]
    enc = str(encoding_for(m.TagFix))
    assert enc == "application/json;roadtwin.TagFix"
    assert decode_payload(enc, fix.to_json()) == fix
    assert decode_payload("application/json", fix.to_json(), [m.TagFix]) == fix
    with pytest.raises(InputError, match="schema"):
        decode_payload("application/json", fix.to_json())
    with pytest.raises(InputError, match="encoding"):
        decode_payload("zenoh/bytes", fix.to_json())
    with pytest.raises(InputError, match="type"):
        decode_payload(enc, fix.to_json(), [m.MachinePose])
    with pytest.raises(InputError, match="missing field"):
        decode_payload(enc, b"{}")


# ---------------------------------------------------------------------------- pub/sub


def test_typed_messages_cross_the_router_with_their_schema(clients):
    a, b = clients
    got, on_msg = collector()
    b.subscribe(keys.site_wildcard("lab"), on_msg)
    encodings: queue.Queue[tuple[str, str]] = queue.Queue()
    raw = b.session.declare_subscriber(
        keys.site_wildcard("lab"), lambda s: encodings.put((str(s.key_expr), str(s.encoding)))
    )
    publishers = {t: a.publisher(SAMPLES[t].key(), t) for t in m.ALL_TYPES}
    assert wait_until(lambda: all(p.has_subscribers() for p in publishers.values()))

    for msg_type, pub in publishers.items():
        pub.put(SAMPLES[msg_type])
    received = [got.get(timeout=WAIT_S) for _ in m.ALL_TYPES]
    assert sorted((k, msg.SCHEMA_NAME) for k, msg in received) == sorted(
        (SAMPLES[t].key(), t.SCHEMA_NAME) for t in m.ALL_TYPES
    )
    for key, msg in received:
        assert msg == SAMPLES[type(msg)] and key == msg.key()

    seen = dict(encodings.get(timeout=WAIT_S) for _ in m.ALL_TYPES)
    for msg_type in m.ALL_TYPES:
        assert seen[SAMPLES[msg_type].key()] == f"application/json;{msg_type.SCHEMA_NAME}"
    raw.undeclare()
    assert a.counters["published"] == len(m.ALL_TYPES)
    assert b.counters["received"] == len(m.ALL_TYPES)
    assert b.counters["rejected"] == 0


def test_bad_payloads_are_counted_not_raised(clients):
    a, b = clients
    got, on_msg = collector()
    b.subscribe(keys.kind_wildcard("lab", "fix"), on_msg, msg_types=[m.TagFix])
    key = keys.fix_key("lab", "E")
    pub = a.publisher(key, m.TagFix)
    assert wait_until(pub.has_subscribers)

    tagfix_enc = encoding_for(m.TagFix)
    a.session.put(key, b"\x00\x01 garbage")  # zenoh/bytes
    a.session.put(key, b"{not json", encoding=tagfix_enc)
    a.session.put(key, b'{"site": "lab"}', encoding=tagfix_enc)
    a.session.put(key, SAMPLES[m.TagFix].to_json(), encoding="application/json;roadtwin.Nope")
    a.session.put(key, SAMPLES[m.MachinePose].to_json(), encoding=encoding_for(m.MachinePose))
    pub.put(SAMPLES[m.TagFix])

    assert got.get(timeout=WAIT_S) == (key, SAMPLES[m.TagFix])
    assert wait_until(lambda: b.counters["rejected"] == 5)
    counters = b.counters
    assert counters["rejected.encoding"] == 1
    assert counters["rejected.payload"] == 2
    assert counters["rejected.schema"] == 1
    assert counters["rejected.type"] == 1
    assert counters["received"] == 1
    assert got.empty()


def test_a_message_on_another_messages_key_is_refused_and_counted(clients):
    """Never trust the bus: a well-formed pose of machine RH2, or of another site, published on
    RH1's pose key is not RH1's pose (issue 13, point 4); the real one still passes."""
    a, b = clients
    got, on_msg = collector()
    b.subscribe(keys.kind_wildcard("lab", "pose"), on_msg, msg_types=[m.MachinePose])
    key = keys.pose_key("lab", "RH1")
    pub = a.publisher(key, m.MachinePose)
    assert wait_until(pub.has_subscribers)
    real = SAMPLES[m.MachinePose]
    assert real.key() == key
    enc = encoding_for(m.MachinePose)
    other_machine = dataclasses.replace(real, machine="RH2", x_m=999.0)
    other_site = dataclasses.replace(real, site="elsewhere", x_m=999.0)
    a.session.put(key, other_machine.to_json(), encoding=enc)
    a.session.put(key, other_site.to_json(), encoding=enc)
    pub.put(real)
    assert got.get(timeout=WAIT_S) == (key, real)
    assert wait_until(lambda: b.counters["rejected.key"] == 2)
    assert b.counters["received"] == 1
    assert got.empty()
    # the same check on a late joiner's get: a queryable answering with a foreign pose
    q = a.session.declare_queryable(
        keys.pose_key("lab", "RH3"),
        lambda query: query.reply(keys.pose_key("lab", "RH3"), other_machine.to_json(),
                                  encoding=enc),
    )  # fmt: skip
    replies: list = []
    try:  # until the queryable's declaration has reached b's session (a race, not a refusal)
        assert wait_until(lambda: replies.extend(b.get(keys.pose_key("lab", "RH3"),
                                                       msg_types=[m.MachinePose])) or replies,
                          WAIT_S)  # fmt: skip
    finally:
        q.undeclare()
    assert [r.msg for r in replies] == [None] and "key" in replies[0].error


def test_callback_errors_are_counted_and_delivery_goes_on(clients):
    a, b = clients
    got: queue.Queue[m.Message] = queue.Queue()
    calls = []

    def flaky(key: str, msg: m.Message) -> None:
        calls.append(key)
        got.put(msg)
        if len(calls) == 1:  # only the first call fails
            raise ValueError("boom")

    b.subscribe(keys.pose_key("lab", "RH1"), flaky)
    pub = a.publisher(keys.pose_key("lab", "RH1"), m.MachinePose)
    assert wait_until(pub.has_subscribers)
    pub.put(SAMPLES[m.MachinePose])
    pub.put(SAMPLES[m.MachinePose])
    assert got.get(timeout=WAIT_S) == SAMPLES[m.MachinePose]
    assert got.get(timeout=WAIT_S) == SAMPLES[m.MachinePose]
    assert wait_until(lambda: b.counters["callback_errors"] == 1)


def test_one_off_put_uses_the_message_key(clients):
    a, b = clients
    got, on_msg = collector()
    b.subscribe(keys.kind_wildcard("lab", "health"), on_msg, msg_types=[m.Health])
    probe = a.publisher(SAMPLES[m.Health].key(), m.Health)
    assert wait_until(probe.has_subscribers)
    a.put(SAMPLES[m.Health])
    assert got.get(timeout=WAIT_S) == ("roadtwin/lab/health/locator/E", SAMPLES[m.Health])


def test_publisher_refuses_wrong_type_or_key(clients):
    a, _ = clients
    with pytest.raises(InputError, match="does not carry"):
        a.publisher(keys.fix_key("lab", "E"), m.MachinePose)
    with pytest.raises(InputError, match="not a roadtwin key"):
        a.publisher("other/E", m.TagFix)
    pub = a.publisher(keys.fix_key("lab", "F"), m.TagFix)
    with pytest.raises(InputError, match="belongs on roadtwin/lab/tag/E/fix"):
        pub.put(SAMPLES[m.TagFix])
    with pytest.raises(InputError, match="expected TagFix"):
        pub.put(SAMPLES[m.MachinePose])  # type: ignore[arg-type]
    with pytest.raises(InputError, match="subscribe"):
        a.subscribe("roadtwin/lab/**/", lambda k, msg: None)


def test_close_is_idempotent_and_final(router_endpoint):
    bus = Bus(BusConfig(mode="client", connect=(router_endpoint,))).open()
    pub = bus.publisher(keys.fix_key("lab", "E"), m.TagFix)
    sub = bus.subscribe(keys.site_wildcard("lab"), lambda k, msg: None)
    session = bus.session
    bus.close()
    bus.close()
    sub.close()
    assert session.is_closed() and not bus.is_open
    with pytest.raises(BusError):
        pub.put(SAMPLES[m.TagFix])
    with pytest.raises(BusError):
        _ = bus.session
    with pytest.raises(BusError, match="closed"):
        bus.open()


# ---------------------------------------------------------------------------- process


SCRIPT = textwrap.dedent(
    """
    import faulthandler, signal, sys, threading
    from roadtwin.bus import Bus, BusConfig

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # the test's view of a hang
    # a program started with SIGINT ignored (from a shell's background job, as a CI runner
    # may start the suite) keeps ignoring it: this one wants its KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.default_int_handler)

    def main(endpoint):
        with Bus(BusConfig(mode="client", connect=(endpoint,))) as bus:
            bus.subscribe("roadtwin/lab/**", lambda key, msg: None)
            print("ready", flush=True)
            threading.Event().wait()

    if __name__ == "__main__":
        try:
            main(sys.argv[1])
        except KeyboardInterrupt:
            print("closed", flush=True)
    """
)


def test_process_using_bus_exits_on_sigint(router_endpoint, tmp_path):
    script = tmp_path / "sub.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script), router_endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()))
        reader.start()
        reader.join(WAIT_S)
        assert line == ["ready\n"], proc.stderr.read() if proc.poll() is not None else line
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=WAIT_S)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # every thread's stack to stderr, then fail with it
            time.sleep(1.0)
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"no exit {WAIT_S} s after SIGINT; stdout {out!r}; stderr:\n{err}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert out.strip() == "closed"


def _sigint_unblocked_threads() -> set[int]:
    """Thread ids of this process that may take a SIGINT (not blocked in their mask)."""
    out = set()
    for status in Path("/proc/self/task").glob("*/status"):
        fields = dict(ln.split(":\t", 1) for ln in status.read_text().splitlines() if ":\t" in ln)
        if not int(fields["SigBlk"], 16) & (1 << (signal.SIGINT - 1)):
            out.add(int(status.parent.name))
    return out


def test_zenoh_threads_never_take_the_stop_signals(router_endpoint):
    """Every thread zenoh starts (its runtime, one per Python callback) has SIGINT blocked, so
    a stop signal reaches a Python thread: one that a zenoh thread took woke nobody. (Threads
    that were there before, e.g. numpy's BLAS pool, are not zenoh's.)"""
    before = _sigint_unblocked_threads()
    with Bus(BusConfig(mode="client", connect=(router_endpoint,))) as bus:
        bus.subscribe("roadtwin/lab/**", lambda key, msg: None)
        bus.subscribe("roadtwin/lab/**", lambda key, msg: None, recover=True)
        bus.serve_latest("roadtwin/lab/machine/*/pose", LatestValues())
        assert wait_until(lambda: len(threading.enumerate()) > 1, WAIT_S)  # callback threads
        assert _sigint_unblocked_threads() <= before


def test_zenoh_version_is_1x():
    assert zenoh.Encoding.APPLICATION_JSON.with_schema("x") == "application/json;x"
