"""`roadtwin status`: who is up on a site's bus, their Health counters and the data rates.

Read from the bus only, as any client can: the liveliness tokens
(``roadtwin/<site>/@live/<service>/<instance>``, :func:`roadtwin.keys.live_key`), a ``get`` of
every service's latest Health (each service's queryable answers it), and a subscription to
``roadtwin/<site>/**`` for ``window_s`` that counts messages per key kind (the live data
rates) and catches the heartbeats of what answers no ``get`` (`roadtwin up` itself).
Everything is bounded by the timeouts; no router within ``timeout_s``: BusError.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from roadtwin import keys
from roadtwin.constants import NS_PER_S
from roadtwin.errors import InputError
from roadtwin.messages import Health, Message

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.config import SiteConfig

#: Default time the live rates are measured over (s).
DEFAULT_WINDOW_S = 1.0
#: Default bound of the router connection and of each query (s).
DEFAULT_TIMEOUT_S = 3.0
#: Counters shown in the table (all of them are in the JSON).
TABLE_COUNTERS = ("bus.published", "bus.received", "bus.rejected", "dropped", "publish_errors")


@dataclass
class ServiceState:
    """One service instance as the bus shows it."""

    service: str
    instance: str
    alive: bool = False
    status: str = ""
    uptime_s: float | None = None
    #: Age of its latest Health (s, by this host's clock).
    health_age_s: float | None = None
    #: Messages it published per second since its start (bus.published / uptime).
    published_per_s: float | None = None
    counters: dict[str, int] = field(default_factory=dict)


@dataclass
class SiteStatus:
    site: str
    window_s: float
    services: list[ServiceState]
    #: Messages per second seen on the bus during the window, by key kind.
    rates_hz: dict[str, float]


#: The read-only client identity `roadtwin status` joins the bus as (``viewer.<name>``).
DEFAULT_IDENTITY = "viewer.main"


def collect(site: SiteConfig, *, window_s: float = DEFAULT_WINDOW_S,
            timeout_s: float = DEFAULT_TIMEOUT_S,
            identity: str = DEFAULT_IDENTITY) -> SiteStatus:  # fmt: skip
    """Ask the site's bus (see the module docstring), as client ``identity`` (its
    certificate / user when the site file names ``{identity}``)."""
    from roadtwin.bus import Bus

    if not window_s >= 0 or not timeout_s > 0:
        raise InputError("status", "need window_s >= 0 and timeout_s > 0")
    name = site.name
    seen: dict[str, int] = {}
    late: list[Health] = []
    lock = threading.Lock()

    def on_message(key: str, msg: Message) -> None:
        kind = keys.parse_key(key).kind
        with lock:
            seen[kind] = seen.get(kind, 0) + 1
            if isinstance(msg, Health):
                late.append(msg)

    with Bus(site.bus.for_identity(identity), connect_give_up_s=timeout_s) as bus:
        with bus.subscribe(keys.site_wildcard(name), on_message):
            started = time.monotonic()
            alive = bus.alive(keys.live_wildcard(name), timeout_s)
            replies = bus.get(keys.kind_wildcard(name, keys.KIND_HEALTH), timeout_s, [Health])
            time.sleep(max(0.0, window_s - (time.monotonic() - started)))
            elapsed = max(time.monotonic() - started, 1e-9)
        with lock:
            healths = [r.msg for r in replies if isinstance(r.msg, Health)] + late
            rates = {k: n / elapsed for k, n in sorted(seen.items())}

    states: dict[tuple[str, str], ServiceState] = {}
    for key in alive:
        _site, service, instance = keys.parse_live_key(key)
        states[(service, instance)] = ServiceState(service, instance, alive=True)
    latest: dict[tuple[str, str], Health] = {}
    for h in healths:
        k = (h.service, h.instance)
        if k not in latest or h.t_ns > latest[k].t_ns:
            latest[k] = h
    now_ns = time.time_ns()
    for k, h in latest.items():
        st = states.setdefault(k, ServiceState(*k))
        st.status, st.uptime_s, st.counters = h.status, h.uptime_s, dict(h.counters)
        st.health_age_s = (now_ns - h.t_ns) / NS_PER_S
        if h.uptime_s > 0 and "bus.published" in h.counters:
            st.published_per_s = h.counters["bus.published"] / h.uptime_s
    services = [states[k] for k in sorted(states)]
    return SiteStatus(name, elapsed, services, rates)


def to_json(status: SiteStatus) -> str:
    return json.dumps(asdict(status), indent=2, sort_keys=True)


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def to_table(status: SiteStatus) -> str:
    """The status for a terminal: one row per service instance, then the live rates."""
    head = ["service", "instance", "alive", "status", "uptime_s", "health_age_s", "pub/s",
            *TABLE_COUNTERS]  # fmt: skip
    rows = [head]
    for s in status.services:
        rows.append([s.service, s.instance, "yes" if s.alive else "NO", s.status or "-",
                     _fmt(s.uptime_s, ".0f"), _fmt(s.health_age_s, ".1f"),
                     _fmt(s.published_per_s, ".1f"),
                     *(str(s.counters[c]) if c in s.counters else "-" for c in TABLE_COUNTERS)])  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = [f"site {status.site}: {len(status.services)} service instance(s)"]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    rates = ", ".join(f"{k} {v:.1f}/s" for k, v in status.rates_hz.items()) or "none"
    lines.append(f"on the bus over {status.window_s:.1f} s: {rates}")
    return "\n".join(lines)


def summary(status: SiteStatus) -> dict[str, Any]:
    """{service/instance: status} (for logs and tests)."""
    return {f"{s.service}/{s.instance}": s.status for s in status.services}
