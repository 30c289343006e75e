"""The one list of roadtwin's services: what each runs, where its metrics are, when `up` starts
it, what the bus lets it say and hear, and its systemd unit.

Everything that lists services is derived from :data:`REGISTRY`: ``roadtwin.services.SERVICES``
(the entry points of ``roadtwin service NAME``) and ``METRICS_PORT_OFFSET``, ``roadtwin.up``'s
start order, the router's generated access control (``roadtwin.bus.acl.grants``), and the units in
``deploy/systemd`` (checked by tests/test_registry.py: one unit per entry with a unit, running
``roadtwin service NAME``).

Pure data (imports only roadtwin.keys): the config, the CLI and every service may import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from roadtwin import keys

#: Which of a site's ids a service's output keys are per.
TAGS, MACHINES, PLC_MACHINES = "tags", "machines", "plc_machines"


@dataclass(frozen=True)
class ServiceSpec:
    """One service.

    ``entry``: "module:function" of its ``main(site, *, stop=None) -> int``.
    ``metrics_offset``: its Prometheus port is ``[metrics] port`` + this (None: no endpoint).
    ``start``: its place in `up`'s start order (consumers first; stopped in reverse); None:
    `up` does not start it by this order (plc-sim: right after the router, when simulated).
    Bus grants (roadtwin.bus.acl): ``publishes`` the key kinds of its outputs, one key per id of
    ``per`` (tags, machines or the PLC machines); ``reads`` the kinds it subscribes to (their
    wildcards); ``reads_own`` kinds it reads only for its own ids (``per``); ``reads_site``
    everything of the site (and liveliness); None for ``bus``: not on the bus.
    ``recovers``: subscribes with recovery (zenoh advanced subscriber, issue 22): may read the
    ``@adv`` keys of what it reads (roadtwin.bus.acl).
    ``section``: the site section whose ``instance`` names its identity (None: "main").
    ``unit``: its systemd unit in deploy/systemd (None: none).
    """

    name: str
    entry: str
    metrics_offset: int | None = None
    start: int | None = None
    bus: bool = True
    publishes: tuple[str, ...] = ()
    per: str = MACHINES
    reads: tuple[str, ...] = ()
    reads_own: tuple[str, ...] = ()
    reads_site: bool = False
    recovers: bool = False
    section: str | None = None
    unit: str | None = None


def _unit(name: str) -> str:
    return f"roadtwin-{name}.service"


#: Every service, in pipeline order (the order of the access-control policy).
REGISTRY: tuple[ServiceSpec, ...] = (
    ServiceSpec("router", "roadtwin.bus.router:main", start=0, bus=False, unit=_unit("router")),
    ServiceSpec("uwb-ingest", "roadtwin.uwb_ingest.service:main", 0, 8,
                publishes=(keys.KIND_TDOA,), per=TAGS, section="ingest",
                unit=_unit("uwb-ingest")),
    ServiceSpec("locator", "roadtwin.locator.service:main", 1, 7,
                publishes=(keys.KIND_FIX,), per=TAGS, reads=(keys.KIND_TDOA,), recovers=True,
                section="locator", unit=_unit("locator")),
    ServiceSpec("pose-fusion", "roadtwin.pose_fusion.service:main", 2, 5,
                publishes=(keys.KIND_POSE,), per=MACHINES,
                reads=(keys.KIND_FIX, keys.KIND_PLC, keys.KIND_TDOA),  # the machine pose filter
                recovers=True, section="pose", unit=_unit("pose-fusion")),
    ServiceSpec("plc-collector", "roadtwin.plc.collector:main", 5, 6,
                publishes=(keys.KIND_PLC, keys.KIND_CMD_RESULT), per=PLC_MACHINES,
                reads_own=(keys.KIND_CMD,), section="plc", unit=_unit("plc-collector")),
    ServiceSpec("twin-store", "roadtwin.twin_store.service:main", 3, 1, reads_site=True,
                recovers=True, section="store", unit=_unit("twin-store")),
    ServiceSpec("archiver", "roadtwin.archive.service:main", 4, 2, reads_site=True,
                recovers=True, unit=_unit("archiver")),
    ServiceSpec("foxglove", "roadtwin.foxglove_live.service:main", 6, 3, reads_site=True,
                section="foxglove", unit=_unit("foxglove")),
    ServiceSpec("dashboard", "roadtwin.dashboard.service:main", 7, 4,
                publishes=(keys.KIND_CMD,), per=MACHINES, reads_site=True, section="dashboard",
                unit=_unit("dashboard")),
    ServiceSpec("plc-sim", "roadtwin.plc.sim_server:main", bus=False),
)  # fmt: skip

BY_NAME: dict[str, ServiceSpec] = {s.name: s for s in REGISTRY}


def entry_points() -> dict[str, str]:
    """Service name -> "module:function" (``roadtwin service NAME``)."""
    return {s.name: s.entry for s in REGISTRY}


def metrics_offsets() -> dict[str, int]:
    """Service name -> its metrics port offset, for the services that serve metrics."""
    return {s.name: s.metrics_offset for s in REGISTRY if s.metrics_offset is not None}


def start_order() -> tuple[str, ...]:
    """The services `up` starts by its order (consumers first)."""
    return tuple(s.name for s in sorted(REGISTRY, key=lambda s: s.start if s.start is not None
                                        else -1) if s.start is not None)  # fmt: skip


def bus_services() -> tuple[ServiceSpec, ...]:
    """The services with a bus identity, in pipeline order."""
    return tuple(s for s in REGISTRY if s.bus)


def units() -> dict[str, str]:
    """systemd unit file name -> the service it runs."""
    return {s.unit: s.name for s in REGISTRY if s.unit is not None}
