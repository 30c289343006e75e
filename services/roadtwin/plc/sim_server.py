"""plc-sim: the site's roadheader PLCs simulated as one OPC UA server (asyncua).

``roadtwin service plc-sim`` serves, at ``[plc.sim] endpoint``, one object per machine of the
site with the variables of :mod:`roadtwin.plc_variables` (engineering units as
``EUInformation`` and ``EURange`` properties, OPC UA Part 8), in the ``default`` or the
``vendor`` layout. Every ``update_interval_ms`` (the PLC scan) it evaluates
:func:`roadtwin.sim.machine_dynamics.working_data` at the scan time t (Unix ns, a multiple of the
interval) for each machine, on the trajectory of the live UWB simulator
(``roadtwin.sim.live.scenario_for_site``) with lap time ``(t - start) mod lap``, and writes the
values with SourceTimestamp = t. ``start`` is ``[plc.sim] start_unix_ns``, else
``[ingest] clock_epoch_unix_ns`` (what ``roadtwin up`` sets for the anchors), else the
simulator's own start.

Writable set-points (the command path): ``cutter_speed_setpoint_rpm`` and
``travel_speed_setpoint_mps`` (clamped to their EURange, as a PLC does), ``stop_cutting``
(true: the cutter stops and the boom holds), ``fault_ack`` (true: the active fault is cleared
and the request reset to false). Only users of role ``operator`` may write.

Fault tests: :meth:`PlcSim.drop_out` / :meth:`PlcSim.come_back` (SIGUSR1 to the service: out
for ``[plc.sim] dropout_s``), :meth:`PlcSim.override` (force a value, e.g. methane),
:meth:`PlcSim.set_status` (a node goes bad), :meth:`PlcSim.inject_fault`,
:meth:`PlcSim.set_emergency_stop`; :meth:`PlcSim.raise_alarm` / :meth:`PlcSim.clear_alarm`
raise each alarm of :data:`SIM_ALARMS` on demand (``[plc.sim] alarms`` raises some from the
start, ``roadtwin up --plc-alarm``).

The simulator stands in for hardware: it is not on the bus (a PLC is not); it logs its
counters every ``[plc] health_interval_s``.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from asyncua import Node, Server, ua
from asyncua.server.address_space import NodeData

from roadtwin import plc_variables as pv
from roadtwin.config import SiteConfig
from roadtwin.errors import ConfigError
from roadtwin.plc.security import (
    RoleRuleset,
    UsersManager,
    application_uri,
    load_cert,
    load_users,
    server_policy_type,
    trust_validator,
)
from roadtwin.services import WorkerGuard, stop_on_signals
from roadtwin.sim.machine_dynamics import DEFAULT_PARAMS, DynamicsParams, working_data
from roadtwin.sim.trajectory import Trajectory

_log = logging.getLogger(__name__)

SERVICE = "plc-sim"
NS_PER_MS = 1_000_000
#: Unix epoch as an aware datetime (OPC UA DateTime <-> Unix ns).
EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
#: Longest single wait, so stop and SIGUSR1 are seen promptly (s).
POLL_S = 0.1
#: Default set-points at power-up.
DEFAULT_SETPOINTS: dict[str, float | bool] = {
    "cutter_speed_setpoint_rpm": 46.0,
    "travel_speed_setpoint_mps": 0.05,
    "stop_cutting": False,
    "fault_ack": False,
}
#: Alarms the simulator raises on demand: name -> (variable forced, value). ``estop`` and
#: ``fault`` set the emergency stop and a fault code as the PLC's own logic does.
SIM_ALARMS: dict[str, tuple[str, float | bool | int]] = {
    "methane": ("methane_pct", 1.6),
    "estop": ("emergency_stop", True),
    "fault": ("fault_code", 417),
    "hydraulic": ("hydraulic_pressure_mpa", pv.HYDRAULIC_PRESSURE_HIGH_MPA + 3.0),
    "oil": ("oil_temperature_c", pv.OIL_TEMPERATURE_HIGH_C + 12.0),
}
_VTYPE = {"double": ua.VariantType.Double, "int32": ua.VariantType.Int32,
          "boolean": ua.VariantType.Boolean}  # fmt: skip


def ns_to_datetime(t_ns: int) -> dt.datetime:
    """Unix ns -> aware UTC datetime (microsecond resolution: t_ns is floored to the us)."""
    return EPOCH + dt.timedelta(microseconds=t_ns // 1000)


def datetime_to_ns(value: dt.datetime) -> int:
    """Aware or naive-UTC datetime -> Unix ns (exact to the microsecond)."""
    if value.tzinfo is None:
        value = value.replace(tzinfo=dt.UTC)
    return (value - EPOCH) // dt.timedelta(microseconds=1) * 1000


@dataclass
class MachineState:
    """What the simulated PLC of one machine remembers across scans and restarts."""

    machine: str
    index: int
    trajectory: Trajectory
    setpoints: dict[str, float | bool] = field(default_factory=lambda: dict(DEFAULT_SETPOINTS))
    fault_code: int = 0
    emergency_stop: bool = False
    #: Boom pattern time while the cutter is stopped (the boom holds); None = follows t.
    boom_hold_s: float | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    statuses: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class SimOptions:
    """What the simulator serves (from the site's [plc.sim], overridable for tests)."""

    endpoint: str
    layout: str = "default"
    certificate: str = ""
    private_key: str = ""
    trusted_dir: str = ""
    users_file: str = ""
    allow_anonymous: bool = False
    policies: tuple[str, ...] = ()
    update_interval_ms: float = 100.0
    seed: int = 0
    start_unix_ns: int = 0
    application_uri: str = ""


def options_from_site(site: SiteConfig) -> SimOptions:
    s = site.plc.sim
    start = s.start_unix_ns or site.ingest.clock_epoch_unix_ns
    return SimOptions(endpoint=s.endpoint, layout=s.layout, certificate=s.certificate,
                      private_key=s.private_key, trusted_dir=s.trusted_dir,
                      users_file=s.users_file, allow_anonymous=s.allow_anonymous,
                      policies=s.policies, update_interval_ms=s.update_interval_ms,
                      seed=s.seed, start_unix_ns=start,
                      application_uri=f"urn:roadtwin:{site.name}:plc-sim")  # fmt: skip


class PlcSim:
    """The simulated PLCs of a site as one asyncua server. Methods run on one event loop.

    clock_ns: the wall clock (Unix ns) the scans are timed and stamped by.
    """

    def __init__(
        self,
        site: SiteConfig,
        options: SimOptions | None = None,
        *,
        params: DynamicsParams = DEFAULT_PARAMS,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        from roadtwin.sim.live import scenario_for_site

        self.site = site
        self.options = options or options_from_site(site)
        if self.options.layout not in pv.LAYOUTS:
            raise ConfigError(f"plc.sim.layout: {self.options.layout!r} not in {pv.LAYOUTS}")
        self.params = params
        self._clock_ns = clock_ns
        scenario = scenario_for_site(site)
        self.lap_s = float(scenario.default_duration_s)
        by_id = {m.id: m for m in scenario.machines}
        self.machines: dict[str, MachineState] = {}
        for i, m in enumerate(site.machines or ()):
            traj = by_id[m.id].trajectory if m.id in by_id else scenario.machines[0].trajectory
            self.machines[m.id] = MachineState(m.id, i, traj)
        if not self.machines:
            raise ConfigError(f"{site.source}: plc-sim needs [[machines]]")
        self.start_ns = self.options.start_unix_ns or clock_ns()
        self.tick_ns = round(self.options.update_interval_ms * NS_PER_MS)
        self.server: Server | None = None
        self.users: UsersManager | None = None
        #: (machine, variable name) -> NodeId of the running layout.
        self.node_ids: dict[tuple[str, str], ua.NodeId] = {}
        self.counters: dict[str, int] = {"scans": 0, "starts": 0, "dropouts": 0, "writes_applied": 0}
        self.last_scan_ns = 0
        self._task: asyncio.Task[None] | None = None
        #: The event loop the server runs on (tests schedule drop_out / come_back on it).
        self.loop: asyncio.AbstractEventLoop | None = None
        self.raise_configured_alarms(site.plc.sim.alarms)

    # ---------------------------------------------------------------- lifecycle

    @property
    def running(self) -> bool:
        return self.server is not None

    async def start(self) -> None:
        """Build the address space and listen (again, after a drop-out)."""
        if self.server is not None:
            return
        o = self.options
        users = load_users(o.users_file) if o.users_file else {}
        self.users = UsersManager(users, allow_anonymous=o.allow_anonymous)
        server = Server(user_manager=self.users)
        await server.init()
        server.set_endpoint(o.endpoint)
        server.set_server_name(f"roadtwin {self.site.name} plc-sim")
        uri = o.application_uri or "urn:roadtwin:plc-sim"
        if o.certificate:
            await server.load_certificate(o.certificate)
            await server.load_private_key(o.private_key)
            uri = application_uri(load_cert(o.certificate))
        await server.set_application_uri(uri)
        policies = [server_policy_type(p) for p in o.policies]
        server.set_security_policy(policies, permission_ruleset=RoleRuleset(users, o.allow_anonymous))
        tokens: list[type] = [ua.UserNameIdentityToken]
        if o.allow_anonymous:
            tokens.append(ua.AnonymousIdentityToken)
        server.set_identity_tokens(tokens)
        if o.trusted_dir:
            server.set_certificate_validator(await trust_validator(o.trusted_dir, "client"))
        elif any(p != ua.SecurityPolicyType.NoSecurity for p in policies):
            _log.warning("%s: no [plc.sim] trusted_dir: every client certificate is accepted",
                         SERVICE)  # fmt: skip
        self.loop = asyncio.get_running_loop()
        await self._build(server)
        self._scan_now(server)
        await server.start()
        self.server = server
        self.counters["starts"] += 1
        self._task = asyncio.create_task(self._scan_loop(server))
        _log.info("%s: serving %d machine(s) at %s (layout %s, policies %s, anonymous %s)",
                  SERVICE, len(self.machines), o.endpoint, o.layout, ",".join(o.policies),
                  o.allow_anonymous)  # fmt: skip

    async def stop(self) -> None:
        """Stop listening; every session and subscription is dropped."""
        server, self.server = self.server, None
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        if server is not None:
            self._read_commands(server)
            await server.stop()

    async def drop_out(self) -> None:
        """The PLC goes away (fault tests): the same as :meth:`stop`, counted."""
        if self.server is not None:
            self.counters["dropouts"] += 1
            _log.warning("%s: dropping out", SERVICE)
            await self.stop()

    async def come_back(self) -> None:
        _log.warning("%s: coming back", SERVICE)
        await self.start()

    # ---------------------------------------------------------------- fault injection

    def override(self, machine: str, name: str, value: Any | None) -> None:
        """Force ``name`` of ``machine`` to ``value`` from the next scan on (None: release)."""
        pv.BY_NAME[name]
        st = self.machines[machine]
        if value is None:
            st.overrides.pop(name, None)
        else:
            st.overrides[name] = value

    def set_status(self, machine: str, name: str, status: int | None) -> None:
        """Report ``name`` with OPC UA status ``status`` (e.g. BadSensorFailure); None: Good."""
        pv.BY_NAME[name]
        st = self.machines[machine]
        if status is None:
            st.statuses.pop(name, None)
        else:
            st.statuses[name] = status

    def inject_fault(self, machine: str, code: int) -> None:
        self.machines[machine].fault_code = int(code)

    def set_emergency_stop(self, machine: str, engaged: bool) -> None:
        self.machines[machine].emergency_stop = bool(engaged)

    def raise_alarm(self, machine: str, alarm: str) -> None:
        """Raise ``alarm`` (a :data:`SIM_ALARMS` name) on ``machine`` from the next scan on."""
        if alarm not in SIM_ALARMS:
            raise ConfigError(f"plc-sim: no alarm {alarm!r} (one of {', '.join(SIM_ALARMS)})")
        name, value = SIM_ALARMS[alarm]
        if name == "emergency_stop":
            self.set_emergency_stop(machine, True)
        elif name == "fault_code":
            self.inject_fault(machine, int(value))
        else:
            self.override(machine, name, value)
        _log.warning("%s: %s alarm %s raised on demand", SERVICE, machine, alarm)

    def clear_alarm(self, machine: str, alarm: str) -> None:
        """Release what :meth:`raise_alarm` forced (``fault``: the fault goes, as a fault_ack
        would clear it)."""
        name, _ = SIM_ALARMS[alarm]
        if name == "emergency_stop":
            self.set_emergency_stop(machine, False)
        elif name == "fault_code":
            self.inject_fault(machine, 0)
        else:
            self.override(machine, name, None)

    def raise_configured_alarms(self, specs: tuple[str, ...]) -> None:
        """``[plc.sim] alarms``: ``ALARM`` (every machine) or ``MACHINE:ALARM``."""
        for spec in specs:
            machine, _, alarm = spec.rpartition(":")
            for m in ([machine] if machine else list(self.machines)):
                if m not in self.machines:
                    raise ConfigError(f"plc.sim.alarms: no machine {m!r} in {spec!r}")
                self.raise_alarm(m, alarm)

    def value(self, machine: str, name: str) -> Any:
        """The value the server holds now for ``name`` of ``machine`` (what a client reads)."""
        if self.server is None:
            raise ConfigError("plc-sim is not running")
        dv = self.server.read_attribute_value(self.node_ids[(machine, name)])
        return None if dv.Value is None else dv.Value.Value

    # ---------------------------------------------------------------- address space

    async def _build(self, server: Server) -> None:
        o = self.options
        objects = server.nodes.objects
        if o.layout == "vendor":
            await server.register_namespace(pv.VENDOR_PRELUDE_NAMESPACE_URI)
            idx = await server.register_namespace(pv.VENDOR_NAMESPACE_URI)
        else:
            idx = await server.register_namespace(pv.DEFAULT_NAMESPACE_URI)
        self.node_ids = {}
        for st in self.machines.values():
            m = st.machine
            if o.layout == "vendor":
                base = pv.vendor_numeric_id(st.index, 0)
                obj = await objects.add_object(ua.NodeId(base + pv.VENDOR_MACHINE_STRIDE - 1, idx),
                                               ua.QualifiedName(f"Controller_{m}", idx))  # fmt: skip
                parents: dict[str, Node] = {}
            else:
                obj = await objects.add_object(ua.NodeId(m, idx), ua.QualifiedName(m, idx))
                parents = {}
            for vi, var in enumerate(pv.VARIABLES):
                if o.layout == "vendor":
                    parent = obj
                    nid = ua.NodeId(pv.vendor_numeric_id(st.index, vi), idx)
                    bname = ua.QualifiedName(var.vendor_tag, idx)
                else:
                    if var.folder not in parents:
                        parents[var.folder] = await obj.add_folder(
                            ua.NodeId(f"{m}.{var.folder}", idx), ua.QualifiedName(var.folder, idx))
                    parent = parents[var.folder]
                    nid = ua.NodeId(f"{m}.{var.path}", idx)
                    bname = ua.QualifiedName(var.leaf, idx)
                initial = self._initial(st, var)
                node = await parent.add_variable(nid, bname, initial, _VTYPE[var.kind])
                await node.write_attribute(ua.AttributeIds.Description, ua.DataValue(
                    ua.Variant(ua.LocalizedText(var.description), ua.VariantType.LocalizedText)))
                if var.unit is not None:
                    eu = ua.EUInformation(NamespaceUri=pv.UNECE_NAMESPACE_URI,
                                          UnitId=pv.unece_unit_id(var.unit.code),
                                          DisplayName=ua.LocalizedText(var.unit.display),
                                          Description=ua.LocalizedText(var.unit.description))
                    await node.add_property(ua.NodeId(f"{m}.{var.path}.EngineeringUnits", idx),
                                            ua.QualifiedName("EngineeringUnits", 0), eu)
                    await node.add_property(ua.NodeId(f"{m}.{var.path}.EURange", idx),
                                            ua.QualifiedName("EURange", 0),
                                            ua.Range(Low=var.low, High=var.high))
                if var.writable:
                    await node.set_writable()
                    server.set_attribute_value_setter(node.nodeid, self._setpoint_setter(var))
                self.node_ids[(m, var.name)] = node.nodeid
        _log.debug("%s: %d nodes in namespace %d", SERVICE, len(self.node_ids), idx)

    def _initial(self, st: MachineState, var: pv.Variable) -> Any:
        if var.name in st.setpoints:
            return st.setpoints[var.name]
        return {"double": 0.0, "int32": 0, "boolean": False}[var.kind]

    def _setpoint_setter(
        self, var: pv.Variable
    ) -> Callable[[NodeData, ua.AttributeIds, ua.DataValue], None]:
        """A PLC clamps a set-point to its range (the client reads back what was applied) and
        stamps it with the time it took it (SourceTimestamp, when the writer sent none)."""

        def setter(node: NodeData, attr: ua.AttributeIds, value: ua.DataValue) -> None:
            variant = value.Value
            if variant is not None and isinstance(variant.Value, float):
                x = min(max(variant.Value, var.low), var.high)
                variant = ua.Variant(x, ua.VariantType.Double)
            stamp = value.SourceTimestamp or ns_to_datetime(self._clock_ns())
            value = ua.DataValue(variant, value.StatusCode, SourceTimestamp=stamp,
                                 ServerTimestamp=value.ServerTimestamp or stamp)  # fmt: skip
            node.attributes[attr].value = value
            node.attributes[attr].value_callback = None

        return setter

    # ---------------------------------------------------------------- scans

    async def _scan_loop(self, server: Server) -> None:
        while True:
            now = self._clock_ns()
            next_t = (now // self.tick_ns + 1) * self.tick_ns
            await asyncio.sleep(max(0.0, (next_t - self._clock_ns()) / 1e9))
            self._read_commands(server)
            await self._write_scan(server, next_t)

    def _read_commands(self, server: Server) -> None:
        """Pick up what clients wrote into the set-points and commands."""
        for st in self.machines.values():
            for name in DEFAULT_SETPOINTS:
                dv = server.read_attribute_value(self.node_ids[(st.machine, name)])
                value = None if dv.Value is None else dv.Value.Value
                if value is not None and value != st.setpoints[name]:
                    st.setpoints[name] = value
                    self.counters["writes_applied"] += 1
                    _log.info("%s: %s %s = %r", SERVICE, st.machine, name, value)

    def _scan_now(self, server: Server) -> None:
        """Synchronous first scan before listening, so no client reads a power-up zero. The
        set-points carry its time too (their power-up value, until a client writes one): a
        set-point stamped when its node was made, after that scan, dated a client's first
        sample off the scan grid."""
        t = self._clock_ns() // self.tick_ns * self.tick_ns
        for st in self.machines.values():
            for name, value, status in self._scan_values(st, t):
                nid = self.node_ids[(st.machine, name)]
                dv = server.read_attribute_value(nid)
                dv.Value = ua.Variant(value, _VTYPE[pv.BY_NAME[name].kind])
                dv.StatusCode = ua.StatusCode(status)
                dv.SourceTimestamp = dv.ServerTimestamp = ns_to_datetime(t)
            for name in DEFAULT_SETPOINTS:
                dv = server.read_attribute_value(self.node_ids[(st.machine, name)])
                dv.SourceTimestamp = dv.ServerTimestamp = ns_to_datetime(t)

    async def _write_scan(self, server: Server, t_ns: int) -> None:
        stamp = ns_to_datetime(t_ns)
        server_stamp = ns_to_datetime(self._clock_ns())
        for st in self.machines.values():
            for name, value, status in self._scan_values(st, t_ns):
                var = pv.BY_NAME[name]
                sc = ua.StatusCode(status)
                variant = (ua.Variant(None, ua.VariantType.Null) if sc.is_bad()
                           else ua.Variant(value, _VTYPE[var.kind]))  # fmt: skip
                await server.write_attribute_value(
                    self.node_ids[(st.machine, name)],
                    ua.DataValue(variant, sc, SourceTimestamp=stamp, ServerTimestamp=server_stamp),
                )
        self.counters["scans"] += 1
        self.last_scan_ns = t_ns

    def _scan_values(self, st: MachineState, t_ns: int) -> list[tuple[str, Any, int]]:
        """(name, value, status) of every non-set-point variable of ``st`` at scan time t_ns."""
        t_s = (t_ns - self.start_ns) / 1e9
        if st.setpoints.get("fault_ack"):
            if st.fault_code:
                _log.info("%s: %s fault %d acknowledged", SERVICE, st.machine, st.fault_code)
            st.fault_code = 0
            st.setpoints["fault_ack"] = False
        enabled = not (st.setpoints["stop_cutting"] or st.emergency_stop or st.fault_code)
        if enabled:
            st.boom_hold_s = None
        elif st.boom_hold_s is None:
            st.boom_hold_s = t_s
        data = working_data(
            np.array([t_ns]), self.start_ns, self.lap_s, st.trajectory, seed=self.options.seed,
            cutting_enabled=enabled, speed_setpoint_rpm=float(st.setpoints["cutter_speed_setpoint_rpm"]),
            boom_t_s=st.boom_hold_s, p=self.params,
        )  # fmt: skip
        values: dict[str, Any] = {k: v[0].item() for k, v in data.items()}
        if st.emergency_stop:
            values["mode"] = pv.MODE_STOPPED
        values["emergency_stop"] = st.emergency_stop
        values["fault_code"] = st.fault_code
        values["fault_ack"] = False
        values.update(st.overrides)
        out = []
        for name, value in values.items():
            var = pv.BY_NAME[name]
            if var.writable and name != "fault_ack":
                continue  # set-points belong to the clients
            if name == "fault_ack" and not self._fault_ack_needs_reset(st):
                continue
            if var.kind == "double":
                value = float(value)
            elif var.kind == "int32":
                value = int(value)
            else:
                value = bool(value)
            out.append((name, value, st.statuses.get(name, ua.StatusCodes.Good)))
        return out

    def _fault_ack_needs_reset(self, st: MachineState) -> bool:
        server = self.server
        if server is None or (st.machine, "fault_ack") not in self.node_ids:
            return True
        dv = server.read_attribute_value(self.node_ids[(st.machine, "fault_ack")])
        return bool(dv.Value is not None and dv.Value.Value)


# -------------------------------------------------------------------- service


def main(site_config: SiteConfig, *, stop: threading.Event | None = None,
         ready: Callable[[PlcSim], None] | None = None) -> int:  # fmt: skip
    """Run plc-sim until SIGINT/SIGTERM (or ``stop``); SIGUSR1: drop out for dropout_s."""
    stop = stop if stop is not None else threading.Event()
    dropout = threading.Event()
    sim = PlcSim(site_config)
    for noisy in ("asyncua", "asyncua.server", "asyncua.common"):
        logging.getLogger(noisy).setLevel(logging.WARNING)

    def serve(stop_event: threading.Event) -> None:
        async def run() -> None:
            await sim.start()
            if ready is not None:
                ready(sim)
            next_log = time.monotonic() + site_config.plc.health_interval_s
            try:
                while not stop_event.is_set():
                    await asyncio.sleep(POLL_S)
                    if dropout.is_set():
                        dropout.clear()
                        await sim.drop_out()
                        deadline = time.monotonic() + site_config.plc.sim.dropout_s
                        while time.monotonic() < deadline and not stop_event.is_set():
                            await asyncio.sleep(POLL_S)
                        if not stop_event.is_set():
                            await sim.come_back()
                    if time.monotonic() >= next_log:
                        next_log = time.monotonic() + site_config.plc.health_interval_s
                        refused = sim.users.refused if sim.users else {}
                        _log.info("%s: counters %s refused %s", SERVICE, sim.counters, refused)
            finally:
                await sim.stop()

        asyncio.run(run())

    old_usr1 = None
    if threading.current_thread() is threading.main_thread():
        old_usr1 = signal.signal(signal.SIGUSR1, lambda s, f: dropout.set())
    try:
        with stop_on_signals(stop, SERVICE):
            guard = WorkerGuard(SERVICE, serve, stop).start()
            while not stop.is_set():
                stop.wait(POLL_S)
            guard.join(10.0)
    finally:
        if old_usr1 is not None:
            signal.signal(signal.SIGUSR1, old_usr1)
    _log.info("%s: stopped; counters %s", SERVICE, sim.counters)
    return guard.exit_code()


if __name__ == "__main__":  # python -m roadtwin.plc.sim_server [SITE.toml]
    import sys

    from roadtwin.services import run_service

    sys.exit(run_service(SERVICE, sys.argv[1] if len(sys.argv) > 1 else None))
