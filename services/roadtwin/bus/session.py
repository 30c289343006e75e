"""Typed publish/subscribe over zenoh 1.x.

Every payload is the JSON of a :mod:`roadtwin.messages` class, and its zenoh encoding is
``application/json;<SCHEMA_NAME>`` (``zenoh.Encoding.APPLICATION_JSON.with_schema(...)``), so a
subscriber in any language can tell what it received. A subscriber decodes by that schema name;
anything it cannot decode is counted and logged (once per ``reject_log_every``), never raised
into zenoh's threads.

Usage::

    with Bus(BusConfig(mode="client", connect=("tcp/127.0.0.1:7447",))) as bus:
        pub = bus.publisher(keys.fix_key("lab", "E"), TagFix)
        bus.subscribe(keys.site_wildcard("lab"), on_message)   # on_message(key, msg)
        pub.put(fix)

Lifetimes follow zenoh's examples: the session is scoped by ``with``, ``close()`` undeclares
every publisher and subscriber and closes the session, and is idempotent.

Connecting (issue 10): a client keeps trying to reach its router for at most
``connect_give_up_s`` (default CONNECT_GIVE_UP_S), logging each failed attempt, then raises
BusError naming the endpoints. zenoh's own ``connect/timeout_ms`` is bounded by what is left of
that time (``-1``, "wait forever", included), and each attempt runs in a helper thread while the
calling thread waits, so SIGINT/SIGTERM (or the ``stop`` event) end the wait at once: ``open``
then raises BusError saying it was stopped while connecting.

At-least-once (issue 22): zenoh's advanced publishers and subscribers (``zenoh.ext``), not a
protocol of our own. ``publisher(..., recover=True)`` (what every service's outputs use) keeps
the last RECOVERY_CACHE_SAMPLES samples of its key in a cache answering queries, numbers its
samples and sends a heartbeat of the last number every RECOVERY_HEARTBEAT_S; it declares a
liveliness token so late subscribers find it. ``subscribe(..., recover=True)`` (twin-store,
archiver) asks every such publisher for its cache when it (re)starts (samples at most
RECOVERY_HISTORY_S old), notices missed numbers (by the heartbeat or the next sample) and
fetches them from the cache; what the cache no longer holds is a miss: counted
(``missed``, ``miss_events``), logged, and handed to ``on_miss``. Its keys are
``<key>/@adv/pub/<zid>/<eid>/<meta>`` (:data:`ADV_CHUNK`; the router's policy allows them per
identity, roadtwin.bus.acl). A recovered sample may already have been received: the subscriber's
owner de-duplicates by its keys (the store's primary keys, the archiver's (key, t_ns)).
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType
from typing import Any, Generic, Self, TypeVar

import zenoh
import zenoh.ext as zext

from roadtwin import keys
from roadtwin.bus.config import MODES, PROTOCOLS, TLS_PROTOCOLS, BusConfig, TlsConfig  # noqa: F401 (re-exported)
from roadtwin.errors import ConfigError, InputError, RoadtwinError
from roadtwin.messages import REGISTRY, Health, Message

_log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

#: MIME type of every roadtwin payload; the encoding's schema part is the message SCHEMA_NAME.
MIME_JSON = "application/json"
#: Log one warning per this many rejected payloads (the first is always logged).
DEFAULT_REJECT_LOG_EVERY = 1000
#: Longest a client tries to reach its router before ``open`` gives up (s). Under the 20 s a
#: supervisor (systemd, `roadtwin up`) reasonably waits for a start, over a router restart.
CONNECT_GIVE_UP_S = 10.0
#: First pause between two connection attempts (s); it doubles up to CONNECT_RETRY_MAX_S.
CONNECT_RETRY_INITIAL_S = 0.25
CONNECT_RETRY_MAX_S = 2.0
#: Longest one attempt may wait for its endpoints (s), so the retries show in the log.
CONNECT_ATTEMPT_MAX_S = 2.0
#: How often the wait for one attempt looks at ``stop`` and signals (s).
CONNECT_POLL_S = 0.05
#: zenoh config key of the time one open may wait for its connect endpoints (ms, -1 = forever).
ZENOH_CONNECT_TIMEOUT = "connect/timeout_ms"

#: At-least-once (issue 22, see the module docstring): samples a recovering publisher keeps per
#: key (10 Hz poses: 100 s, more than a restart of the store or the archiver takes).
RECOVERY_CACHE_SAMPLES = 1000
#: Period of a recovering publisher's heartbeat (its last sample number), s.
RECOVERY_HEARTBEAT_S = 0.5
#: Oldest sample a recovering subscriber asks for when it (re)starts, s.
RECOVERY_HISTORY_S = 60.0
#: A recorder's catch-up queries of the publishers' caches, s after it subscribed (see
#: :meth:`Bus.subscribe`), and how long each waits for the replies.
CATCH_UP_AFTER_S = (3.0, 10.0)
CATCH_UP_TIMEOUT_S = 5.0
#: The key chunk of zenoh's advanced pub/sub (publisher caches, heartbeats, tokens).
ADV_CHUNK = "@adv"

#: Counter names (see :attr:`Bus.counters`).
C_PUBLISHED = "published"
C_RECEIVED = "received"
C_REJECTED = "rejected"
C_CALLBACK_ERRORS = "callback_errors"
#: Samples a recovering subscriber missed and could not recover, and how many misses.
C_MISSED = "missed"
C_MISS_EVENTS = "miss_events"
#: Samples a recorder's catch-up queries fetched from the publishers' caches.
C_CAUGHT_UP = "caught_up"
#: Reasons of a rejection, each also counted as ``rejected.<reason>``.
R_ENCODING = "encoding"  # not application/json
R_SCHEMA = "schema"  # no or unknown schema name
R_TYPE = "type"  # a roadtwin message, but not one this subscriber accepts
R_PAYLOAD = "payload"  # the JSON does not decode into the named message
R_KEY = "key"  # the message's site / machine / tag / service do not match the key it came on


class BusError(RoadtwinError):
    """The zenoh session could not be opened, or was used after close."""


def encoding_for(msg_type: type[Message]) -> zenoh.Encoding:
    """``application/json;<SCHEMA_NAME>``."""
    return zenoh.Encoding.APPLICATION_JSON.with_schema(msg_type.SCHEMA_NAME)


def _key_mismatch(key: str, msg: Message) -> str:
    """Why ``msg`` may not arrive on ``key`` ("" if it may).

    A message belongs on its own key (`Message.key`: site, kind and ids from its fields);
    the simulator's truth pose on `keys.truth_key` of its site and machine. Never trust the
    bus: a pose of machine RH2 on RH1's key, or of another site, would otherwise be taken for
    RH1's (issue 13).
    """
    try:
        own = msg.key()
    except RoadtwinError as exc:
        return f"no key for the message: {exc}"
    if key == own:
        return ""
    site, machine = getattr(msg, "site", None), getattr(msg, "machine", None)
    if key.startswith(keys.SIM_ROOT + "/") and isinstance(site, str) and isinstance(machine, str):
        with contextlib.suppress(RoadtwinError):
            if key == keys.truth_key(site, machine):
                return ""
    return f"a {msg.SCHEMA_NAME} of this content belongs on {own!r}"


def _classify(
    encoding: str, payload: bytes, accept: frozenset[type[Message]] | None, key: str | None = None
) -> tuple[Message | None, str, str]:
    """Decode one sample: (message, "", "") or (None, reason, detail). With ``key``, the
    message must also belong on the key it arrived on (R_KEY)."""
    mime, _, schema = encoding.partition(";")
    if mime != MIME_JSON:
        return None, R_ENCODING, f"encoding {encoding!r} is not {MIME_JSON}"
    if not schema and accept is not None and len(accept) == 1:
        # JSON without a schema (e.g. from a tool that cannot set one): the only accepted type.
        (msg_type,) = accept
    else:
        msg_type = REGISTRY.get(schema)  # type: ignore[assignment]
        if msg_type is None:
            return None, R_SCHEMA, f"unknown schema {schema!r}"
    if accept is not None and msg_type not in accept:
        return None, R_TYPE, f"{msg_type.SCHEMA_NAME} is not accepted here"
    try:
        msg = msg_type.from_json(payload)
    except InputError as exc:
        return None, R_PAYLOAD, str(exc)
    if key is not None:
        why = _key_mismatch(key, msg)
        if why:
            return None, R_KEY, why
    return msg, "", ""


def decode_payload(
    encoding: str, payload: bytes, msg_types: Iterable[type[Message]] | None = None
) -> Message:
    """Decode what a subscriber receives (encoding string, payload bytes); InputError if not."""
    accept = None if msg_types is None else frozenset(msg_types)
    msg, reason, detail = _classify(encoding, payload, accept)
    if msg is None:
        raise InputError(f"payload ({reason})", detail)
    return msg


def _put_options(urgent: bool, block: bool) -> dict[str, Any]:
    """zenoh's options of a put or a publisher: urgent is priority INTERACTIVE_HIGH and
    express (overtakes data-priority traffic), block is congestion control BLOCK."""
    opts: dict[str, Any] = {}
    if urgent:
        opts.update(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True)
    if block:
        opts["congestion_control"] = zenoh.CongestionControl.BLOCK
    return opts


class TypedPublisher(Generic[M]):
    """Publisher of one message type on one key; made by :meth:`Bus.publisher`."""

    def __init__(self, bus: Bus, key: str, msg_type: type[M],
                 publisher: zenoh.Publisher | zext.AdvancedPublisher):  # fmt: skip
        self._bus = bus
        self.key = key
        self.msg_type = msg_type
        self._pub = publisher
        self._closed = False
        # a recovering publisher stamps its samples: the subscribers' history asks by age
        self._stamp = bus.session.new_timestamp if isinstance(
            publisher, zext.AdvancedPublisher) else None  # fmt: skip

    def put(self, msg: M) -> None:
        """Publish ``msg`` (its type and key must match this publisher: InputError if not)."""
        if type(msg) is not self.msg_type:
            raise InputError(
                f"publisher {self.key}", f"expected {self.msg_type.__name__}, got {type(msg)}"
            )
        if msg.key() != self.key:
            raise InputError(f"publisher {self.key}", f"message belongs on {msg.key()}")
        if self._closed or not self._bus.is_open:
            raise BusError(f"publisher {self.key} is closed")
        try:
            if self._stamp is not None:
                self._pub.put(msg.to_json(), timestamp=self._stamp())
            else:
                self._pub.put(msg.to_json())
        except zenoh.ZError as exc:
            raise BusError(f"publish on {self.key} failed: {exc}") from None
        self._bus._count(C_PUBLISHED)

    def has_subscribers(self) -> bool:
        """True when zenoh knows of a subscriber matching this key (a recovering publisher
        cannot tell: True, its cache serves late subscribers)."""
        status = getattr(self._pub, "matching_status", None)
        return True if status is None else bool(status.matching)

    def close(self) -> None:
        """Undeclare (idempotent; the bus does it on close)."""
        if not self._closed:
            self._closed = True
            _undeclare(self._pub, self.key)


class Declared:
    """A declared zenoh entity (subscriber, queryable, liveliness token) with a scoped
    lifetime: ``with bus.subscribe(...) as sub:`` undeclares it on leaving the block."""

    def __init__(self, key_expr: str, entity: Any):
        self.key_expr = key_expr
        self._entity = entity
        self._closed = False

    def close(self) -> None:
        """Undeclare (idempotent; the bus does it on close)."""
        if not self._closed:
            self._closed = True
            _undeclare(self._entity, self.key_expr)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class Subscription(Declared):
    """A live subscription; made by :meth:`Bus.subscribe`."""


class LatestValues:
    """The latest message published on each key (thread-safe): what a queryable answers."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_key: dict[str, Message] = {}

    def remember(self, key: str, msg: Message) -> None:
        with self._lock:
            self._by_key[key] = msg

    def matching(self, key_expr: str | zenoh.KeyExpr) -> list[tuple[str, Message]]:
        """(key, message) of every remembered key inside ``key_expr`` (wildcards allowed)."""
        want = key_expr if isinstance(key_expr, zenoh.KeyExpr) else zenoh.KeyExpr(key_expr)
        with self._lock:
            items = list(self._by_key.items())
        return [(k, m) for k, m in items if want.intersects(k)]


class BusPublisher:
    """``publish(msg)`` over a Bus: one declared publisher per key, reused; each message is
    remembered in ``latest`` (when given) so the service's queryable can answer with it.

    :meth:`put` publishes on an explicit key (replay re-publishes on the recorded keys).
    """

    def __init__(self, bus: Bus, latest: LatestValues | None = None, *,
                 recover: bool = False) -> None:  # fmt: skip
        """recover: recovering publishers (:meth:`Bus.publisher`), except for Health (a
        heartbeat: the next one replaces it)."""
        self._bus = bus
        self._latest = latest
        self._recover = recover
        self._pubs: dict[str, TypedPublisher[Any]] = {}

    def __call__(self, msg: Message) -> None:
        self.put(msg.key(), msg)

    def put(self, key: str, msg: Message) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            recover = self._recover and not isinstance(msg, Health)
            pub = self._pubs[key] = self._bus.publisher(key, type(msg), recover=recover)
        pub.put(msg)
        if self._latest is not None:
            self._latest.remember(key, msg)


@dataclass(frozen=True)
class Reply:
    """One answer to :meth:`Bus.get`: its key and the decoded message (or why not)."""

    key: str
    msg: Message | None
    error: str = ""


class _Recovering:
    """An advanced subscriber and its miss listener, undeclared together."""

    def __init__(self, sub: Any, listener: Any, done: threading.Event | None = None) -> None:
        self._sub, self._listener = sub, listener
        self._done = done

    def undeclare(self) -> None:
        if self._done is not None:
            self._done.set()  # the catch-up thread, if any, ends
        try:
            self._listener.undeclare()
        finally:
            self._sub.undeclare()


def _undeclare(entity: Any, what: str) -> None:
    try:
        entity.undeclare()
    except zenoh.ZError as exc:  # already gone with its session: nothing left to release
        _log.debug("undeclare %s: %s", what, exc)


def _wait_aborted(abort: threading.Event, stop: threading.Event | None, wait_s: float) -> bool:
    """Wait up to ``wait_s``; True as soon as ``abort`` or ``stop`` is set."""
    end = time.monotonic() + wait_s
    while True:
        if abort.is_set() or (stop is not None and stop.is_set()):
            return True
        left = end - time.monotonic()
        if left <= 0:
            return False
        abort.wait(min(left, CONNECT_POLL_S))


#: What stops a process: a zenoh thread must never be the one to take them.
_STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


@contextmanager
def _stop_signals_stay_with_python() -> Iterator[None]:
    """Inside, SIGINT and SIGTERM are blocked in this thread, so every thread zenoh starts
    meanwhile (its runtime at zenoh.open, one per Python callback of a declaration) is born
    with them blocked and the kernel gives them to a Python thread. A signal that a zenoh
    thread took woke no Python code: a main thread in an untimed wait never got its
    KeyboardInterrupt (tests/test_bus.py, on a loaded host). A signal that comes meanwhile is
    delivered when this thread unblocks it."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _open_interruptibly(
    conf: zenoh.Config, abort: threading.Event, stop: threading.Event | None
) -> tuple[zenoh.Session | None, zenoh.ZError | None]:
    """zenoh.open in a helper thread: (session, None), (None, error), or (None, None) when
    ``abort``/``stop`` came first (a session opened later by the helper is closed by it)."""
    done = threading.Event()
    lock = threading.Lock()
    box: dict[str, Any] = {}

    def attempt() -> None:
        try:
            with _stop_signals_stay_with_python():
                session = zenoh.open(conf)
        except zenoh.ZError as exc:
            box["error"] = exc
            done.set()
            return
        with lock:
            if box.get("abandoned"):
                session.close()
                return
            box["session"] = session
        done.set()

    threading.Thread(target=attempt, name="zenoh-connect", daemon=True).start()
    while not done.wait(CONNECT_POLL_S):
        if abort.is_set() or (stop is not None and stop.is_set()):
            with lock:
                if "session" not in box:
                    box["abandoned"] = True
                    return None, None
            break
    return box.get("session"), box.get("error")


@contextmanager
def _abort_on_signals(abort: threading.Event) -> Iterator[None]:
    """While inside (main thread only), SIGINT/SIGTERM also set ``abort``; the handler that was
    there still runs (a service's stop handler, or Python's KeyboardInterrupt)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old: dict[int, Any] = {}

    def handler(signum: int, frame: FrameType | None) -> None:
        prev = old.get(signum)
        if prev == signal.SIG_IGN:
            return
        abort.set()
        if callable(prev):
            prev(signum, frame)

    for s in (signal.SIGINT, signal.SIGTERM):
        old[s] = signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            if h is not None:
                signal.signal(s, h)


class Bus:
    """One zenoh session with typed publishers and subscribers, and counters.

    ``with Bus(cfg) as bus:`` opens the session; leaving the block closes it.
    """

    def __init__(
        self,
        config: BusConfig,
        *,
        reject_log_every: int = DEFAULT_REJECT_LOG_EVERY,
        connect_give_up_s: float = CONNECT_GIVE_UP_S,
        stop: threading.Event | None = None,
    ) -> None:
        if reject_log_every < 1:
            raise ConfigError("reject_log_every must be >= 1")
        if not connect_give_up_s >= 0:
            raise ConfigError("connect_give_up_s must be >= 0")
        self.config = config
        self.reject_log_every = reject_log_every
        self.connect_give_up_s = float(connect_give_up_s)
        self._stop = stop
        #: Connection attempts made by the last ``open``.
        self.connect_attempts = 0
        self._session: zenoh.Session | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._counters: dict[str, int] = {
            C_PUBLISHED: 0,
            C_RECEIVED: 0,
            C_REJECTED: 0,
            C_CALLBACK_ERRORS: 0,
            C_MISSED: 0,
            C_MISS_EVENTS: 0,
            C_CAUGHT_UP: 0,
            **{f"{C_REJECTED}.{r}": 0 for r in (R_ENCODING, R_SCHEMA, R_TYPE, R_PAYLOAD, R_KEY)},
        }
        self._publishers: list[TypedPublisher[Any]] = []
        self._subscriptions: list[Declared] = []

    # ---------------------------------------------------------------- lifetime

    def open(self) -> Self:
        """Open the session (BusError if zenoh cannot, e.g. no router reachable)."""
        if self._closed:
            raise BusError("bus was closed; make a new Bus")
        if self._session is None:
            self._session = self._connect()
            _log.info(
                "zenoh session open: mode=%s connect=%s listen=%s",
                self.config.mode,
                list(self.config.connect),
                list(self.config.listen),
            )
        return self

    def _connect(self) -> zenoh.Session:
        """Open the session: attempts with backoff (client mode) until CONNECT_GIVE_UP_S,
        each interruptible by SIGINT/SIGTERM or ``stop`` (see the module docstring)."""
        mode = self.config.mode
        where = ", ".join(self.config.connect) or "(scouting)"
        started = time.monotonic()
        deadline = started + self.connect_give_up_s
        delay = CONNECT_RETRY_INITIAL_S
        abort = threading.Event()
        self.connect_attempts = 0
        with _abort_on_signals(abort):
            while True:
                self.connect_attempts += 1
                remaining_s = max(deadline - time.monotonic(), 0.0)
                conf = self._attempt_config(remaining_s)
                session, exc = _open_interruptibly(conf, abort, self._stop)
                elapsed = time.monotonic() - started
                if session is not None:
                    if self.connect_attempts > 1:
                        _log.info("bus: connected to %s at attempt %d after %.1f s", where,
                                  self.connect_attempts, elapsed)  # fmt: skip
                    return session
                if exc is None:  # stopped while connecting
                    raise self._stopped(where, elapsed)
                retry = mode == "client" and time.monotonic() + delay < deadline
                if not retry:
                    n = self.connect_attempts
                    tried = f" after {n} attempt{'s' if n != 1 else ''} in {elapsed:.1f} s"
                    raise BusError(
                        f"cannot open zenoh session ({mode}): no connection to {where}{tried}: {exc}"
                    ) from None
                _log.warning("bus: %s not reachable (attempt %d, %.1f s of %.0f s); retrying in %.2f s",
                             where, self.connect_attempts, elapsed, self.connect_give_up_s,
                             delay)  # fmt: skip
                if _wait_aborted(abort, self._stop, delay):
                    raise self._stopped(where, time.monotonic() - started)
                delay = min(delay * 2, CONNECT_RETRY_MAX_S)

    def _stopped(self, where: str, elapsed_s: float) -> BusError:
        n = self.connect_attempts
        return BusError(
            f"cannot open zenoh session ({self.config.mode}): stopped while connecting to "
            f"{where} ({n} attempt{'s' if n != 1 else ''} in {elapsed_s:.1f} s)"
        )

    def _attempt_config(self, remaining_s: float) -> zenoh.Config:
        """The zenoh config of one attempt: a client's connect/timeout_ms bounded by
        ``remaining_s`` and CONNECT_ATTEMPT_MAX_S (a negative one, "forever", included)."""
        conf = self.config.to_zenoh()
        if self.config.mode != "client":
            return conf
        configured = dict(self.config.extra_json5).get(ZENOH_CONNECT_TIMEOUT)
        bound_ms = int(min(remaining_s, CONNECT_ATTEMPT_MAX_S) * 1000)
        try:
            value = int(json.loads(configured)) if configured is not None else 0
        except (ValueError, TypeError):  # a per-mode table: the wait is still bounded above
            return conf
        if value < 0 or value > bound_ms:
            conf.insert_json5(ZENOH_CONNECT_TIMEOUT, str(bound_ms))
        return conf

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None and not self._closed

    @property
    def session(self) -> zenoh.Session:
        """The underlying zenoh session (for what this wrapper does not cover)."""
        if not self.is_open:
            raise BusError("bus is not open")
        assert self._session is not None
        return self._session

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent; never leaves it open."""
        if self._closed:
            return
        self._closed = True
        session, self._session = self._session, None
        try:
            for sub in self._subscriptions:
                sub.close()
            for pub in self._publishers:
                pub.close()
        finally:
            self._subscriptions.clear()
            self._publishers.clear()
            if session is not None:
                session.close()
                _log.info("zenoh session closed; counters %s", self.counters)

    # ---------------------------------------------------------------- counters

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot: published, received, rejected (+ rejected.<reason>), callback_errors."""
        with self._lock:
            return dict(self._counters)

    def _count(self, name: str, n: int = 1) -> int:
        with self._lock:
            value = self._counters.get(name, 0) + n
            self._counters[name] = value
            return value

    # ---------------------------------------------------------------- publish

    def publisher(self, key: str, msg_type: type[M], *, recover: bool = False,
                  urgent: bool = False, block: bool = False) -> TypedPublisher[M]:  # fmt: skip
        """A publisher of ``msg_type`` on the concrete roadtwin key ``key``.

        The key must be of the kind that carries ``msg_type`` (InputError otherwise).
        recover: a zenoh advanced publisher with a cache, sample numbers, a heartbeat and
        publisher detection (see the module docstring). urgent / block: as for :meth:`put`.
        """
        kind = keys.parse_key(key).kind
        if kind != keys.kind_for_type(msg_type):
            raise InputError(
                f"publisher {key}", f"a {kind} key does not carry {msg_type.SCHEMA_NAME}"
            )
        opts = _put_options(urgent, block)
        try:
            if recover:
                zpub: zenoh.Publisher | zext.AdvancedPublisher = zext.declare_advanced_publisher(
                    self.session, key, encoding=encoding_for(msg_type),
                    cache=zext.CacheConfig(RECOVERY_CACHE_SAMPLES),
                    sample_miss_detection=zext.MissDetectionConfig(
                        heartbeat=RECOVERY_HEARTBEAT_S, sporadic_heartbeat=None),
                    publisher_detection=True, **opts,
                )  # fmt: skip
            else:
                zpub = self.session.declare_publisher(key, encoding=encoding_for(msg_type), **opts)
        except zenoh.ZError as exc:
            raise BusError(f"declare publisher {key}: {exc}") from None
        pub = TypedPublisher(self, key, msg_type, zpub)
        self._publishers.append(pub)
        return pub

    def put(self, msg: Message, *, urgent: bool = False, block: bool = False) -> None:
        """One-off publish of ``msg`` on ``msg.key()`` (use a publisher for streams).

        urgent: zenoh priority INTERACTIVE_HIGH, express (a stop and its answer overtake
        the data-priority traffic queued in the router and the links); block: congestion
        control BLOCK (wait for room rather than be dropped under congestion)."""
        opts = _put_options(urgent, block)
        try:
            self.session.put(msg.key(), msg.to_json(), encoding=encoding_for(type(msg)), **opts)
        except zenoh.ZError as exc:
            raise BusError(f"publish on {msg.key()} failed: {exc}") from None
        self._count(C_PUBLISHED)

    # ---------------------------------------------------------------- subscribe

    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[str, Message], None],
        msg_types: Iterable[type[Message]] | None = None,
        *,
        recover: bool = False,
        on_miss: Callable[[str, int], None] | None = None,
        history_s: float = RECOVERY_HISTORY_S,
        catch_up: bool = False,
    ) -> Subscription:
        """Call ``callback(key, msg)`` for every decodable message on ``key_expr``.

        msg_types: the accepted classes (None = any roadtwin message); others are rejected.
        recover: a zenoh advanced subscriber (see the module docstring): the caches of the
        recovering publishers are asked for what was missed; what they no longer hold is
        counted (``missed``, ``miss_events``), logged, and given to ``on_miss(key, n)`` (the
        key last received from that publisher, "" if none, and how many samples were lost);
        history_s: the oldest sample asked for at the start (s). catch_up (a recorder that
        de-duplicates by its keys: twin-store, the archiver): the publishers' caches are also
        queried CATCH_UP_AFTER_S after the start and every sample handed over again. A new
        subscriber takes the first number it hears from a publisher as its start, so what the
        first history query did not bring (it came back late, under load) would be lost
        unnoticed: 2.2 s of poses after a kill -9 of twin-store.
        The callback runs on a zenoh worker thread; keep it short (hand work to a queue).
        Undecodable payloads and exceptions raised by the callback are counted and logged.
        """
        accept = None if msg_types is None else frozenset(msg_types)
        if accept is not None and not accept <= set(REGISTRY.values()):
            raise InputError("subscribe msg_types", f"not all roadtwin messages: {accept}")

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            msg, reason, detail = _classify(
                str(sample.encoding), sample.payload.to_bytes(), accept, key
            )
            if msg is None:
                self._reject(key, reason, detail)
                return
            self._count(C_RECEIVED)
            try:
                callback(key, msg)
            except Exception:  # zenoh's thread would only print it: count and log instead
                n = self._count(C_CALLBACK_ERRORS)
                if n % self.reject_log_every == 1 or self.reject_log_every == 1:
                    _log.exception("subscriber callback failed on %s (%d failures)", key, n)

        if recover:
            return self._subscribe_recovering(key_expr, on_sample, on_miss, history_s,
                                              CATCH_UP_AFTER_S if catch_up else ())  # fmt: skip
        try:
            with _stop_signals_stay_with_python():
                zsub = self.session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise InputError(f"subscribe {key_expr!r}", str(exc)) from None
        sub = Subscription(key_expr, zsub)
        self._subscriptions.append(sub)
        return sub

    def _subscribe_recovering(self, key_expr: str, on_sample: Callable[[zenoh.Sample], None],
                              on_miss: Callable[[str, int], None] | None,
                              history_s: float, catch_up_s: tuple[float, ...] = ()
                              ) -> Subscription:  # fmt: skip
        """An advanced subscriber with history and recovery; misses counted and reported."""
        last_key: dict[str, str] = {}  # publisher id -> the key it last sent (for on_miss)

        def on_recovering_sample(sample: zenoh.Sample) -> None:
            info = sample.source_info
            if info is not None and info.source_id is not None:
                last_key[str(info.source_id)] = str(sample.key_expr)
            on_sample(sample)

        def on_missed(miss: zext.Miss) -> None:
            key = last_key.get(str(miss.source), "")
            self._count(C_MISS_EVENTS)
            total = self._count(C_MISSED, int(miss.nb))
            _log.warning("bus: %d sample(s) of %s missed and not recoverable (publisher %s; "
                         "%d missed so far)", miss.nb, key or key_expr, miss.source, total)  # fmt: skip
            if on_miss is not None:
                try:
                    on_miss(key, int(miss.nb))
                except Exception:  # zenoh's thread would only print it
                    self._count(C_CALLBACK_ERRORS)
                    _log.exception("on_miss callback failed on %s", key)

        try:
            with _stop_signals_stay_with_python():
                zsub = zext.declare_advanced_subscriber(
                    self.session, key_expr, on_recovering_sample,
                    history=zext.HistoryConfig(detect_late_publishers=True,
                                               max_age=float(history_s)),
                    recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                )  # fmt: skip
                listener = zsub.sample_miss_listener(on_missed)
        except zenoh.ZError as exc:
            raise InputError(f"subscribe {key_expr!r}", str(exc)) from None
        done = threading.Event()
        sub = Subscription(key_expr, _Recovering(zsub, listener, done))
        self._subscriptions.append(sub)
        if catch_up_s:
            oldest_s = time.time() - history_s  # what the first history query asked for
            threading.Thread(target=self._catch_up, args=(key_expr, on_sample, catch_up_s, done,
                                                          oldest_s),
                             name=f"catch-up {key_expr}", daemon=True).start()  # fmt: skip
        return sub

    def _catch_up(self, key_expr: str, on_sample: Callable[[zenoh.Sample], None],
                  after_s: tuple[float, ...], done: threading.Event, oldest_s: float) -> None:
        """Query the recovering publishers' caches (``<key_expr>/@adv/**``, the query the
        advanced subscriber starts with) ``after_s`` after the start; each sample stamped no
        earlier than ``oldest_s`` (Unix s: no older than the first history asked for, which a
        recorder's previous run may have stored) to ``on_sample`` (the owner de-duplicates).
        Ends when the subscription is undeclared."""
        start = time.monotonic()
        for at in after_s:
            if done.wait(max(at - (time.monotonic() - start), 0.0)) or not self.is_open:
                return
            try:
                # every cached sample (no consolidation: they share their key), as zenoh.ext
                replies = self.session.get(f"{key_expr}/{ADV_CHUNK}/**", timeout=CATCH_UP_TIMEOUT_S,
                                           accept_replies=zenoh.ReplyKeyExpr.ANY,
                                           consolidation=zenoh.ConsolidationMode.NONE)  # fmt: skip
                n = 0
                for r in replies:
                    if done.is_set():
                        return
                    ts = None if r.ok is None else r.ok.timestamp
                    if r.ok is not None and (ts is None or ts.get_time().timestamp() >= oldest_s):
                        n += 1
                        on_sample(r.ok)
            except (zenoh.ZError, BusError) as exc:  # the session is closing
                _log.debug("catch-up of %s: %s", key_expr, exc)
                return
            self._count(C_CAUGHT_UP, n)
            _log.info("bus: catch-up of %s: %d cached samples (%.0f s after the start)",
                      key_expr, n, at)  # fmt: skip

    # ---------------------------------------------------------------- late joiners, liveliness

    def serve_latest(self, key_expr: str, latest: LatestValues) -> Declared:
        """A queryable on ``key_expr`` answering a ``get`` with the latest message of every
        matching key in ``latest``, on its own key, with the payload and encoding it was
        published with (a query with wildcards gets every match)."""

        def on_query(query: zenoh.Query) -> None:
            try:
                for key, msg in latest.matching(query.key_expr):
                    query.reply(key, msg.to_json(), encoding=encoding_for(type(msg)))
            except zenoh.ZError as exc:  # the querier left, or the session is closing
                _log.debug("reply to %s: %s", query.key_expr, exc)

        try:
            with _stop_signals_stay_with_python():
                zq = self.session.declare_queryable(key_expr, on_query)
        except zenoh.ZError as exc:
            raise BusError(f"declare queryable {key_expr}: {exc}") from None
        q = Declared(key_expr, zq)
        self._subscriptions.append(q)
        return q

    def declare_token(self, key: str) -> Declared:
        """A liveliness token on ``key``: alive while this session is (or until closed)."""
        try:
            token = self.session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise BusError(f"declare liveliness token {key}: {exc}") from None
        t = Declared(key, token)
        self._subscriptions.append(t)
        return t

    def alive(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        """The keys of the liveliness tokens alive now that match ``key_expr`` (sorted)."""
        try:
            replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
            return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})
        except zenoh.ZError as exc:
            raise BusError(f"liveliness get {key_expr}: {exc}") from None

    def get(
        self,
        selector: str,
        timeout_s: float = 2.0,
        msg_types: Iterable[type[Message]] | None = None,
    ) -> list[Reply]:
        """``session.get(selector)``, every reply decoded (a reply that does not decode comes
        back with ``msg`` None and the reason in ``error``)."""
        accept = None if msg_types is None else frozenset(msg_types)
        out: list[Reply] = []
        try:
            for r in self.session.get(selector, timeout=timeout_s):
                if r.ok is None:
                    out.append(Reply("", None, f"error reply: {r.err}"))
                    continue
                s = r.ok
                msg, reason, detail = _classify(
                    str(s.encoding), s.payload.to_bytes(), accept, str(s.key_expr)
                )
                out.append(Reply(str(s.key_expr), msg, f"{reason}: {detail}" if msg is None else ""))
        except zenoh.ZError as exc:
            raise BusError(f"get {selector}: {exc}") from None
        return out

    def _reject(self, key: str, reason: str, detail: str) -> None:
        self._count(f"{C_REJECTED}.{reason}")
        n = self._count(C_REJECTED)
        if n % self.reject_log_every == 1 or self.reject_log_every == 1:
            _log.warning(
                "rejected payload on %s (%s): %s [%d rejected so far]", key, reason, detail, n
            )
