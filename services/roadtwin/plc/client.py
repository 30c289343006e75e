"""PlcClient: one machine's PLC over OPC UA (asyncua client), independent of the bus.

:meth:`PlcClient.run` connects (security policy, mode, user; the server certificate pinned or
trusted from a folder), resolves the node map, creates a data-change subscription at
``sample_interval_ms`` and turns notifications into :class:`~roadtwin.messages.PlcSample`
handed to ``on_sample``; when the server goes away it reconnects with exponential backoff
(``reconnect_min_s`` doubling to ``reconnect_max_s``), re-creates the subscription and flags
the first sample after the gap ``gap_ms:<ms>`` (ms between the last sample before and the first
after, by source time), counting ``gaps``. It never raises out of :meth:`run` for a server
problem; it only returns once ``stop`` is set.

Samples. The notifications of one publish response are grouped by source timestamp (the first
response of a subscription, the initial values, is one group at its newest time); each group
gives one sample carrying the latest value of every mapped variable (``values``), at
t_ns = the group's SourceTimestamp (ServerTimestamp, flagged ``no_source_timestamp``, if the
server sent none). A sample dated at or before the last one published is a duplicate (what a
re-created subscription repeats) and is dropped and counted (``duplicates``); one dated more than
``[site] max_ahead_s`` ahead of this host's clock is refused (``rejected_future``, AheadGuard).

Quality: each node's OPC UA StatusCode severity (good / uncertain / bad); the sample's
``quality`` is the worst over the nodes; every node that is not good is reported in ``flags``
as ``<severity>:<name>:<StatusCodeName>`` (a node that cannot be resolved or monitored, e.g.
``bad:methane_pct:BadNodeIdUnknown``, on every sample), so a bad node is reported, not dropped.
A bad node whose value is null is absent from ``values``.

Outages on the record (issue 22): when the link is lost, or the PLC cannot be reached (at the
start too), one sample of quality "bad" without values is emitted at once, flagged
``bad:<name>:BadNoCommunication`` for each mapped node and ``no_communication`` (counted in
``outages``), so the store says the values were unknown from then on; the first sample after
the reconnection (the new subscription's initial values, dated no earlier than the moment of
the reconnection) ends it with its own quality and ``gap_ms:<ms>``.

Node map: a NodeId string (``ns=2;s=...``, ``ns=3;i=...``, ``nsu=URI;s=...``) or a browse path
from the Objects folder, ``/2:RH1/2:Cutter/2:Current`` (each element ``NS:Name``).

Writes: :meth:`PlcClient.write_read_back` writes one mapped node (the value converted to the
node's data type), reads it back and returns a :class:`WriteOutcome` carrying the OPC UA status.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from asyncua import Client, Node, ua

from roadtwin.config import PlcConfig, SiteSection
from roadtwin.errors import RoadtwinError
from roadtwin.messages import PlcSample
from roadtwin.plc import security as sec
from roadtwin.plc.sim_server import datetime_to_ns
from roadtwin.services import AheadGuard

_log = logging.getLogger(__name__)

NS_PER_MS = 1_000_000
#: Node flags kept in one sample (the rest are counted in one more_not_good:<n> flag), so
#: the flags stay within the store's 1024-character column.
MAX_NODE_FLAGS = 16
#: Longest wait between checks of stop while connected (s).
POLL_S = 0.1

COUNTERS = (
    "connects", "connect_failures", "disconnects", "gaps", "gap_ms_total", "notifications",
    "samples", "duplicates", "rejected_future", "nodes_unresolved", "values_invalid",
    "writes", "write_failures", "callback_errors", "outages",
)  # fmt: skip
#: The OPC UA status of every node while the PLC cannot be reached (issue 22).
NO_COMMUNICATION = "BadNoCommunication"
#: Flag of the sample that starts an outage.
FLAG_NO_COMMUNICATION = "no_communication"


class PlcError(RoadtwinError):
    """A PLC link problem (connection refused, security, bad node map)."""


#: The [plc] defaults, for settings built without a site file (tests, tools).
_PLC = PlcConfig()


@dataclass(frozen=True)
class ClientSettings:
    """One machine's PLC link (built from the site's [plc] by the collector); every default is
    [plc]'s (roadtwin.config.PlcConfig)."""

    site: str
    machine: str
    endpoint: str
    nodes: Mapping[str, str]
    security_policy: str = _PLC.security_policy
    security_mode: str = _PLC.security_mode
    username: str = _PLC.username
    password: str = field(default="", repr=False)
    certificate: str = _PLC.certificate
    private_key: str = _PLC.private_key
    server_certificate: str = _PLC.server_certificate
    trusted_dir: str = _PLC.trusted_dir
    sample_interval_ms: float = _PLC.sample_interval_ms
    reconnect_min_s: float = _PLC.reconnect_min_s
    reconnect_max_s: float = _PLC.reconnect_max_s
    request_timeout_s: float = _PLC.request_timeout_s
    max_ahead_s: float = SiteSection.max_ahead_s


@dataclass(frozen=True)
class WriteOutcome:
    """What a write did: ok (write and read-back good), the OPC UA status, the value read back."""

    ok: bool
    status: str
    status_code: int
    value: Any = None


def severity(code: int) -> str:
    """"good", "uncertain" or "bad" from the two top bits of an OPC UA StatusCode."""
    top = (code >> 30) & 0b11
    return "good" if top == 0 else "uncertain" if top == 1 else "bad"


_SEVERITY_RANK = {"good": 0, "uncertain": 1, "bad": 2}


def status_name(code: int) -> str:
    return ua.StatusCode(code).name


def parse_node(text: str) -> tuple[str, Any]:
    """("path", [qualified names]) or ("nodeid", NodeId / ExpandedNodeId) of a node map entry."""
    text = text.strip()
    if text.startswith("/"):
        parts = [p for p in text.split("/") if p]
        if not parts:
            raise PlcError(f"empty browse path {text!r}")
        return "path", parts
    try:
        return "nodeid", ua.NodeId.from_string(text)
    except (ValueError, ua.UaStringParsingError) as exc:
        raise PlcError(f"not a NodeId or browse path: {text!r} ({exc})") from None


def plc_value(value: Any) -> Any:
    """An OPC UA value as a PlcSample value (bool, int, float, str), None if it has none."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, ua.LocalizedText):
        return value.Text
    return str(value)


class _Handler:
    """asyncua subscription handler: collects a publish response's items, flushes once."""

    def __init__(self, owner: PlcClient) -> None:
        self.owner = owner

    def datachange_notification(self, node: Node, val: Any, data: Any) -> None:
        self.owner._on_item(node, data.monitored_item.Value)

    def status_change_notification(self, status: ua.StatusChangeNotification) -> None:
        _log.warning("plc %s: subscription status %s", self.owner.settings.machine,
                     status.Status.name)  # fmt: skip
        self.owner._lost.set()


class PlcClient:
    """One machine's PLC link; see the module docstring. Runs on one asyncio event loop."""

    def __init__(
        self,
        settings: ClientSettings,
        on_sample: Callable[[PlcSample], None],
        *,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.settings = settings
        self._on_sample = on_sample
        self._clock_ns = clock_ns
        self._ahead = AheadGuard(settings.max_ahead_s, clock_ns)
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.connected = False
        self.last_error = ""
        self._client: Client | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lost = asyncio.Event()
        self._nodes: dict[str, Node] = {}
        self._vtypes: dict[str, ua.VariantType] = {}
        self._name_of: dict[ua.NodeId, str] = {}
        #: name -> (value, status code) of the latest notification.
        self._state: dict[str, tuple[Any, int]] = {}
        #: name -> status name of nodes that could not be resolved or monitored.
        self._unresolved: dict[str, str] = {}
        self._pending: list[tuple[str, ua.DataValue]] = []
        self._flush_scheduled = False
        #: The next flush holds the initial values of a new subscription.
        self._initial = True
        self.last_t_ns = -1
        self._gap_from_ns: int | None = None
        #: An outage sample was emitted and no sample has ended it yet.
        self._in_outage = False
        for text in settings.nodes.values():
            parse_node(text)  # a bad entry is a configuration error, at once

    # ---------------------------------------------------------------- connection

    async def _make_client(self) -> Client:
        s = self.settings
        client = Client(s.endpoint, timeout=s.request_timeout_s)
        client.name = client.description = f"roadtwin plc-collector {s.machine}"
        if s.security_policy != sec.POLICY_NONE:
            cert = sec.load_cert(s.certificate)
            client.application_uri = sec.application_uri(cert)
            await client.set_security(
                sec.POLICIES[s.security_policy], s.certificate, s.private_key,
                server_certificate=s.server_certificate or None, mode=sec.MODES[s.security_mode],
            )  # fmt: skip
            if s.trusted_dir:
                client.certificate_validator = await sec.trust_validator(s.trusted_dir, "server")
        if s.username:
            client.set_user(s.username)
            client.set_password(s.password)
        return client

    async def connect(self) -> None:
        """Connect, resolve the node map, subscribe. PlcError (with the OPC UA reason) if not."""
        self._lost = asyncio.Event()
        client: Client | None = None
        try:
            client = await self._make_client()  # may ask the server for its endpoints
            await client.connect()
        except (TimeoutError, OSError, ua.UaError, RoadtwinError) as exc:
            if client is not None:
                await _quiet_disconnect(client)
            if isinstance(exc, ua.UaStatusCodeError):
                raise PlcError(status_name(exc.code)) from None
            raise PlcError(f"{type(exc).__name__}: {exc}") from None

        async def lost(exc: Exception) -> None:
            self._lost.set()

        client.connection_lost_callback = lost
        self._client = client
        try:
            await self._resolve(client)
            self._initial, self._pending = True, []
            sub = await client.create_subscription(self.settings.sample_interval_ms, _Handler(self))
            names = [n for n in self.settings.nodes if n in self._nodes]
            results = await sub.subscribe_data_change(
                [self._nodes[n] for n in names], queuesize=1,
                sampling_interval=self.settings.sample_interval_ms,
            ) if names else []  # fmt: skip
            for name, res in zip(names, results, strict=True):
                if isinstance(res, ua.StatusCode):
                    self._unresolved[name] = res.name
            self.counters["nodes_unresolved"] = len(self._unresolved)
            for name, why in self._unresolved.items():
                _log.warning("plc %s: node %s (%s) not monitored: %s", self.settings.machine,
                             name, self.settings.nodes[name], why)  # fmt: skip
        except (TimeoutError, OSError, ua.UaError) as exc:
            await self.disconnect()
            raise PlcError(f"subscription: {type(exc).__name__}: {exc}") from None
        self.connected = True
        self.counters["connects"] += 1

    async def _resolve(self, client: Client) -> None:
        self._nodes, self._vtypes, self._name_of, self._unresolved = {}, {}, {}, {}
        ns_cache: dict[str, int] = {}
        for name, text in self.settings.nodes.items():
            kind, ref = parse_node(text)
            try:
                if kind == "path":
                    node = await client.nodes.objects.get_child(ref)
                else:
                    nid = ref
                    if getattr(ref, "NamespaceUri", None):
                        uri = ref.NamespaceUri
                        if uri not in ns_cache:
                            ns_cache[uri] = await client.get_namespace_index(uri)
                        nid = ua.NodeId(ref.Identifier, ns_cache[uri], ref.NodeIdType)
                    node = client.get_node(nid)
                self._vtypes[name] = await node.read_data_type_as_variant_type()
            except ua.UaStatusCodeError as exc:
                self._unresolved[name] = status_name(exc.code)
                continue
            except ValueError:  # a namespace URI the server does not have
                self._unresolved[name] = "BadNodeIdUnknown"
                continue
            self._nodes[name] = node
            self._name_of[node.nodeid] = name

    async def disconnect(self) -> None:
        client, self._client = self._client, None
        self.connected = False
        if client is not None:
            await _quiet_disconnect(client)

    async def run(self, stop: threading.Event) -> None:
        """Keep the link up until ``stop``: connect, collect, reconnect with backoff."""
        self._loop = asyncio.get_running_loop()
        delay = self.settings.reconnect_min_s
        m = self.settings.machine
        while not stop.is_set():
            try:
                await self.connect()
            except PlcError as exc:
                self.counters["connect_failures"] += 1
                self._outage()
                if str(exc) != self.last_error:
                    _log.warning("plc %s: cannot connect to %s: %s (retrying every <= %.1f s)",
                                 m, self.settings.endpoint, exc, self.settings.reconnect_max_s)  # fmt: skip
                self.last_error = str(exc)
                await _wait(stop, delay)
                delay = min(delay * 2, self.settings.reconnect_max_s)
                continue
            delay = self.settings.reconnect_min_s
            self.last_error = ""
            _log.info("plc %s: connected to %s (%s %s), %d nodes monitored", m,
                      self.settings.endpoint, self.settings.security_policy,
                      self.settings.security_mode, len(self._nodes) - len(self._unresolved))  # fmt: skip
            while not stop.is_set() and not self._lost.is_set():
                try:
                    await asyncio.wait_for(self._lost.wait(), POLL_S)
                except TimeoutError:
                    pass
            if self._lost.is_set() and not stop.is_set():
                self.counters["disconnects"] += 1
                self._gap_from_ns = self.last_t_ns if self.last_t_ns >= 0 else None
                _log.warning("plc %s: connection to %s lost; reconnecting", m, self.settings.endpoint)
                self._outage()
            await self.disconnect()
            if not stop.is_set():
                await _wait(stop, delay)

    # ---------------------------------------------------------------- samples

    def _outage(self) -> None:
        """The start of an outage on the record: one "bad" sample without values, now (once
        per outage; the next real sample ends it)."""
        if self._in_outage:
            return
        t_ns = max(self._clock_ns(), self.last_t_ns + 1)
        names = list(self.settings.nodes)
        flags = [f"bad:{n}:{NO_COMMUNICATION}" for n in names[:MAX_NODE_FLAGS]]
        if len(names) > MAX_NODE_FLAGS:
            flags.append(f"more_not_good:{len(names) - MAX_NODE_FLAGS}")
        flags.append(FLAG_NO_COMMUNICATION)
        if self._gap_from_ns is None and self.last_t_ns >= 0:
            self._gap_from_ns = self.last_t_ns
        self._in_outage = True
        self.counters["outages"] += 1
        sample = PlcSample(site=self.settings.site, machine=self.settings.machine, t_ns=t_ns,
                           values={}, quality="bad", flags=flags)  # fmt: skip
        self.last_t_ns = t_ns
        self.counters["samples"] += 1
        _log.warning("plc %s: values unknown from now on (%s)", self.settings.machine,
                     NO_COMMUNICATION)  # fmt: skip
        try:
            self._on_sample(sample)
        except Exception:
            self.counters["callback_errors"] += 1
            _log.exception("plc %s: sample callback failed", self.settings.machine)

    def _on_item(self, node: Node, dv: ua.DataValue) -> None:
        name = self._name_of.get(node.nodeid)
        if name is None:
            return
        self.counters["notifications"] += 1
        self._pending.append((name, dv))
        if not self._flush_scheduled:
            self._flush_scheduled = True
            asyncio.get_running_loop().call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_scheduled = False
        items, self._pending = self._pending, []
        groups: dict[int, list[tuple[str, ua.DataValue]]] = {}
        no_source: set[int] = set()
        for name, dv in items:
            if dv.SourceTimestamp is not None:
                t_ns = datetime_to_ns(dv.SourceTimestamp)
            elif dv.ServerTimestamp is not None:
                t_ns = datetime_to_ns(dv.ServerTimestamp)
                no_source.add(t_ns)
            else:
                t_ns = self._clock_ns()
                no_source.add(t_ns)
            groups.setdefault(t_ns, []).append((name, dv))
        if self._initial and groups:
            # the initial values of a new subscription: one snapshot at the newest time (each
            # node keeps the time it last changed, e.g. a set-point written long ago)
            self._initial = False
            newest = max(groups)
            if self._in_outage:  # the values as they are now: they end the outage
                newest = max(newest, self.last_t_ns + 1, self._clock_ns())
            groups = {newest: [item for g in groups.values() for item in g]}
        for t_ns in sorted(groups):
            for name, dv in groups[t_ns]:
                code = dv.StatusCode.value if dv.StatusCode is not None else 0
                raw = dv.Value.Value if dv.Value is not None else None
                value = plc_value(raw)
                if raw is not None and value is None:
                    self.counters["values_invalid"] += 1
                    code = ua.StatusCodes.BadOutOfRange if code == 0 else code
                self._state[name] = (value, code)
            self._emit(t_ns, t_ns in no_source)

    def _emit(self, t_ns: int, no_source: bool) -> None:
        if self._ahead.refuses(t_ns):
            self.counters["rejected_future"] += 1
            return
        if t_ns <= self.last_t_ns:
            self.counters["duplicates"] += 1
            return
        values: dict[str, Any] = {}
        flags: list[str] = []
        worst = "good"
        for name in self.settings.nodes:
            if name in self._unresolved:
                sev, why = "bad", self._unresolved[name]
            elif name in self._state:
                value, code = self._state[name]
                if value is not None:
                    values[name] = value
                sev, why = severity(code), status_name(code) if code else ""
            else:
                continue  # not reported yet (the first notification of it is on its way)
            if sev != "good":
                flags.append(f"{sev}:{name}:{why}")
            if _SEVERITY_RANK[sev] > _SEVERITY_RANK[worst]:
                worst = sev
        if len(flags) > MAX_NODE_FLAGS:  # the stored flags stay within their column
            flags = [*flags[:MAX_NODE_FLAGS], f"more_not_good:{len(flags) - MAX_NODE_FLAGS}"]
        if no_source:
            flags.append("no_source_timestamp")
        if self._gap_from_ns is not None:
            gap_ms = (t_ns - self._gap_from_ns) // NS_PER_MS
            flags.append(f"gap_ms:{gap_ms}")
            self.counters["gaps"] += 1
            self.counters["gap_ms_total"] += int(gap_ms)
            self._gap_from_ns = None
        sample = PlcSample(site=self.settings.site, machine=self.settings.machine, t_ns=t_ns,
                           values=values, quality=worst, flags=flags)  # fmt: skip
        self.last_t_ns = t_ns
        self._in_outage = False
        self.counters["samples"] += 1
        try:
            self._on_sample(sample)
        except Exception:
            self.counters["callback_errors"] += 1
            _log.exception("plc %s: sample callback failed", self.settings.machine)

    # ---------------------------------------------------------------- writes

    async def write_read_back(self, name: str, value: bool | int | float) -> WriteOutcome:
        """Write mapped node ``name``, read it back; the outcome carries the OPC UA status."""
        self.counters["writes"] += 1
        node, vtype = self._nodes.get(name), self._vtypes.get(name)
        if not self.connected or self._client is None:
            return self._write_failed(ua.StatusCodes.BadNotConnected)
        if node is None or vtype is None or name in self._unresolved:
            return self._write_failed(ua.StatusCodes.BadNodeIdUnknown)
        try:
            variant = ua.Variant(_convert(value, vtype), vtype)
        except (TypeError, ValueError):
            return self._write_failed(ua.StatusCodes.BadTypeMismatch)
        try:
            await node.write_attribute(ua.AttributeIds.Value, ua.DataValue(variant))
            dv = await node.read_data_value(raise_on_bad_status=False)
        except ua.UaStatusCodeError as exc:
            return self._write_failed(exc.code)
        except (TimeoutError, OSError, ua.UaError):
            return self._write_failed(ua.StatusCodes.BadCommunicationError)
        code = dv.StatusCode.value if dv.StatusCode is not None else 0
        read = plc_value(dv.Value.Value if dv.Value is not None else None)
        if severity(code) != "good":
            self.counters["write_failures"] += 1
        return WriteOutcome(severity(code) == "good", status_name(code), code, read)

    def _write_failed(self, code: int) -> WriteOutcome:
        self.counters["write_failures"] += 1
        return WriteOutcome(False, status_name(code), code)

    def write_blocking(self, name: str, value: bool | int | float, timeout_s: float = 10.0) -> WriteOutcome:
        """:meth:`write_read_back` from another thread (the command path); waits timeout_s."""
        loop = self._loop
        if loop is None or not loop.is_running():
            return self._write_failed(ua.StatusCodes.BadNotConnected)
        fut = asyncio.run_coroutine_threadsafe(self.write_read_back(name, value), loop)
        try:
            return fut.result(timeout_s)
        except TimeoutError:
            fut.cancel()
            return self._write_failed(ua.StatusCodes.BadTimeout)


    async def read_values(self, names: Iterable[str]) -> dict[str, tuple[Any, int]]:
        """name -> (value, status code) read from the server now (the command path's
        interlocks); a name that is unmapped, unresolved or unreadable is absent."""
        out: dict[str, tuple[Any, int]] = {}
        if not self.connected or self._client is None:
            return out
        for name in names:
            node = self._nodes.get(name)
            if node is None or name in self._unresolved:
                continue
            try:
                dv = await node.read_data_value(raise_on_bad_status=False)
            except (TimeoutError, OSError, ua.UaError):
                continue
            code = dv.StatusCode.value if dv.StatusCode is not None else 0
            out[name] = (plc_value(dv.Value.Value if dv.Value is not None else None), code)
        return out

    def read_blocking(self, names: Iterable[str],
                      timeout_s: float = 10.0) -> dict[str, tuple[Any, int]]:  # fmt: skip
        """:meth:`read_values` from another thread; {} when the PLC is away or slow."""
        loop = self._loop
        if loop is None or not loop.is_running():
            return {}
        fut = asyncio.run_coroutine_threadsafe(self.read_values(list(names)), loop)
        try:
            return fut.result(timeout_s)
        except TimeoutError:
            fut.cancel()
            return {}


def _convert(value: bool | int | float, vtype: ua.VariantType) -> Any:
    """A command value in the node's type; ValueError when it does not fit (no silent cast)."""
    if vtype == ua.VariantType.Boolean:
        if not isinstance(value, bool):
            raise TypeError("expected a boolean")
        return value
    if vtype in (ua.VariantType.Float, ua.VariantType.Double):
        if isinstance(value, bool):
            raise TypeError("expected a number")
        return float(value)
    if vtype.name.startswith(("Int", "UInt", "SByte", "Byte")):
        if isinstance(value, bool) or float(value) != int(value):
            raise ValueError("expected an integer")
        return int(value)
    raise TypeError(f"cannot write a {vtype.name} node")


async def _wait(stop: threading.Event, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not stop.is_set() and time.monotonic() < deadline:
        await asyncio.sleep(min(POLL_S, max(0.0, deadline - time.monotonic())))


#: Longest wait for a polite disconnect before the socket is just closed (s).
DISCONNECT_WAIT_S = 2.0


async def _quiet_disconnect(client: Client) -> None:
    """Disconnect without hanging on a broken link (asyncua may not give up by itself)."""
    task = asyncio.ensure_future(client.disconnect())
    done, _ = await asyncio.wait({task}, timeout=DISCONNECT_WAIT_S)
    if not done:
        task.cancel()
        _log.debug("disconnect did not finish; closing the socket")
    elif task.exception() is not None:  # the link is already broken: nothing more to do
        _log.debug("disconnect: %s", task.exception())
    try:
        client.disconnect_socket()
    except Exception as exc:  # already closed
        _log.debug("disconnect_socket: %s", exc)
