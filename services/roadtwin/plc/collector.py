"""plc-collector: the site's PLCs over OPC UA -> PlcSample on ``roadtwin/<site>/machine/<id>/plc``.

:class:`PlcCollector` runs one :class:`~roadtwin.plc.client.PlcClient` per ``[plc]`` machine
(``[[plc.machines]]``, or the one-machine ``[plc] endpoint``) concurrently on one asyncio loop
in a WorkerGuard thread: a PLC that is away or slow never holds up another one nor the bus.
The bus side is only the ``publish`` callable, so the OPC UA part is reusable as is.

Health (``health/plc-collector/<instance>``): counters per machine, prefixed ``<machine>.``
(connects, disconnects, gaps, gap_ms_total, samples, duplicates, rejected_future, ...), and
``connected`` (machines linked now), ``<machine>.link_up`` (1 linked now, 0 not); status
"ok" when every machine is connected, "degraded"
otherwise (or after a worker crash), "failed" when the worker gave up.

The command path (:mod:`roadtwin.plc.command_service`): MachineCommand on
``machine/<id>/cmd`` of each served machine (raw samples, decoded by the command path's intake
thread round robin by claimed key, issue 22) -> the checks -> :meth:`PlcCollector.write`
(thread-safe: write a mapped node, read it back) -> CommandResult on ``machine/<id>/cmd/result``;
every command audited in ``[plc.commands] audit_file``; counters ``commands.*`` in Health.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable
from typing import Any

from roadtwin import keys
from roadtwin.config import SiteConfig
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import CommandResult, MachineCommand, PlcSample
from roadtwin.plc import security as sec
from roadtwin.plc.client import ClientSettings, PlcClient, WriteOutcome
from roadtwin.plc.command_service import make_processor
from roadtwin.plc_variables import default_nodes
from roadtwin.services import FINAL_JOIN_S, Clock, Counters, ServiceLoop

_log = logging.getLogger(__name__)

SERVICE = "plc-collector"


def client_settings(site: SiteConfig) -> list[ClientSettings]:
    """One ClientSettings per PLC machine of the site (the password read from its file)."""
    p = site.plc
    password = sec.read_password_file(p.password_file) if p.username else ""
    out = []
    for m in p.machines:
        out.append(ClientSettings(
            site=site.name, machine=m.machine, endpoint=m.endpoint,
            nodes=dict(m.nodes) if m.nodes else default_nodes(m.machine),
            security_policy=p.security_policy, security_mode=p.security_mode,
            username=p.username, password=password, certificate=p.certificate,
            private_key=p.private_key, server_certificate=p.server_certificate,
            trusted_dir=p.trusted_dir, sample_interval_ms=p.sample_interval_ms,
            reconnect_min_s=p.reconnect_min_s, reconnect_max_s=p.reconnect_max_s,
            request_timeout_s=p.request_timeout_s, max_ahead_s=site.site.max_ahead_s,
        ))  # fmt: skip
    return out


class PlcCollector:
    """Every PLC of a site; publish(sample) is called on the collector's loop thread."""

    def __init__(self, settings: list[ClientSettings], publish: Callable[[PlcSample], None]) -> None:
        if not settings:
            raise ConfigError("plc-collector: no PLC in [plc] (endpoint or [[plc.machines]])")
        self.clients = {s.machine: PlcClient(s, publish) for s in settings}
        self.loop: asyncio.AbstractEventLoop | None = None

    def run(self, stop: threading.Event,
            beside: Callable[[threading.Event], None] | None = None) -> None:  # fmt: skip
        """The worker: all clients until ``stop`` (WorkerGuard target); ``beside(stop)`` (the
        command path) on a thread of the same worker, so a crash of either is the worker's."""

        async def main() -> None:
            self.loop = asyncio.get_running_loop()
            extra = [] if beside is None else [asyncio.to_thread(beside, stop)]
            await asyncio.gather(*(c.run(stop) for c in self.clients.values()), *extra)

        asyncio.run(main())

    def read(self, machine: str, names: list[str], timeout_s: float = 10.0) -> dict[str, tuple]:
        """(value, status code) of ``names`` on ``machine``'s PLC now (from any thread)."""
        client = self.clients.get(machine)
        if client is None:
            raise ConfigError(f"plc-collector: no PLC for machine {machine!r}")
        return client.read_blocking(names, timeout_s)

    def write(self, machine: str, name: str, value: bool | int | float,
              timeout_s: float = 10.0) -> WriteOutcome:  # fmt: skip
        """Write ``name`` on ``machine``'s PLC and read it back (from any thread)."""
        client = self.clients.get(machine)
        if client is None:
            raise ConfigError(f"plc-collector: no PLC for machine {machine!r}")
        return client.write_blocking(name, value, timeout_s)

    def counters(self) -> dict[str, int]:
        out: dict[str, int] = {"connected": sum(c.connected for c in self.clients.values())}
        for m, c in self.clients.items():
            out.update({f"{m}.{k}": v for k, v in c.counters.items()})
            out[f"{m}.link_up"] = int(c.connected)  # now, not a count (the twin view reads it)
        return out

    def all_connected(self) -> bool:
        return all(c.connected for c in self.clients.values())


def main(site: SiteConfig, *, stop: threading.Event | None = None,
         ready: Callable[[PlcCollector], None] | None = None,
         clock: Clock | None = None) -> int:  # fmt: skip
    """Run plc-collector until SIGINT/SIGTERM (or ``stop``); returns 0 (70: worker failed).

    A ``get`` on ``roadtwin/<site>/machine/*/plc`` answers the latest sample of each machine.
    """
    for noisy in ("asyncua", "asyncua.client", "asyncua.common"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    settings = client_settings(site)
    counts = Counters(("published", "publish_errors"))
    loop = ServiceLoop(SERVICE, site.name, site.plc.instance, clock=clock, stop=stop,
                       counters=lambda: {**collector.counters(), **counts.snapshot()},
                       health_interval_s=site.plc.health_interval_s, metrics=site.metrics)  # fmt: skip
    collector = PlcCollector(settings, lambda s: loop.publish_all([s], counts.count, "published"))

    # each machine's answers on a publisher declared at the start (one declared at the first
    # result could miss the operator's subscriber), recovering: the answers are numbered, so
    # twin-store notices one it did not get (under a flood of refusals) and fetches it again
    result_pubs: dict[str, Any] = {}

    def publish_result(result: CommandResult) -> None:
        try:
            pub = result_pubs.get(result.machine)
            if pub is None:
                loop.publish(result)
            else:
                pub.put(result)
                if loop.latest is not None:
                    loop.latest.remember(result.key(), result)
        except RoadtwinError as exc:
            counts.count("publish_errors")
            _log.warning("%s: result publish failed: %s", SERVICE, exc)
        else:
            counts.count("results_published")

    commands = make_processor(site, collector, publish_result, loop.clock.time_ns,
                              [s.machine for s in settings], counts)  # fmt: skip
    with commands.audit, loop.connect(site.bus):
        loop.serve_latest(keys.kind_wildcard(site.name, keys.KIND_PLC))
        loop.serve_latest(keys.kind_wildcard(site.name, keys.KIND_CMD_RESULT))
        from roadtwin.bus import Declared  # zenoh: only where the bus runs

        raw = []
        for s in settings:  # only the machines served here: another collector owns the rest
            if loop.bus is not None:
                # ahead of the samples (urgent); BLOCK: under a flood of refusals an answer
                # dropped by congestion left the next operator's command unanswered (waits
                # for room in the link's queue, not for the reader)
                result_pubs[s.machine] = loop.bus.publisher(
                    keys.cmd_result_key(site.name, s.machine), CommandResult,
                    recover=True, urgent=True, block=True)  # fmt: skip
            # raw samples: the command path decodes them on a thread of its own, round robin
            # by the key they claim, so a flood queued ahead of a stop is not decoded first
            key = keys.cmd_key(site.name, s.machine)
            if loop.bus is None:
                loop.subscribe(key, commands.submit, [MachineCommand])
            else:
                raw.append(Declared(key, loop.bus.session.declare_subscriber(
                    key, commands.intake.on_sample)))  # fmt: skip
        _log.info("%s: %s", SERVICE, ", ".join(f"{s.machine} <- {s.endpoint} "
                  f"({s.security_policy} {s.security_mode}, {len(s.nodes)} nodes)"
                  for s in settings))  # fmt: skip
        try:
            return loop.run(
                lambda st: collector.run(st, beside=commands.run),
                status=lambda _now, _last: "ok" if collector.all_connected() else "degraded",
                ready=None if ready is None else lambda: ready(collector),
                join_s=FINAL_JOIN_S,
            )
        finally:
            for sub in raw:
                sub.close()


if __name__ == "__main__":  # python -m roadtwin.plc.collector [SITE.toml]
    import sys

    from roadtwin.services import run_service

    sys.exit(run_service(SERVICE, sys.argv[1] if len(sys.argv) > 1 else None))
