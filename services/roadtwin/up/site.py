"""`roadtwin up`, site resolution: the resolved site file ``<var_dir>/up/site.toml`` (the given
or embedded site with what this run adds: its store, its clock zero, the secure defaults of
:mod:`roadtwin.up.provision`), the local copies tests and benchmarks run on, and what `up`
runs for a site (its services, their shards, where each listens)."""

from __future__ import annotations

import json
import math
import socket
import sys
import time
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from roadtwin import registry
from roadtwin.config import DEFAULT_SITE_RESOURCE, SiteConfig, check_site_paths, load_site
from roadtwin.errors import ConfigError
from roadtwin.plc.local import has_plc, uses_sim
from roadtwin.up.provision import provision_local

#: Services in start order (consumers first); they stop in the reverse order. plc-collector
#: runs when the site has a PLC ([plc] machines; `up` gives a site without one the simulator).
SERVICES = registry.start_order()  # roadtwin.registry
PLC_COLLECTOR = "plc-collector"
#: The live Foxglove WebSocket server: runs when [foxglove] enabled; nothing waits for it.
FOXGLOVE = "foxglove"
#: The web twin view; started only when three.js is installed (npm ci), else `up` says so.
DASHBOARD = "dashboard"
#: The simulated anchors, started last, stopped first.
SIM_ANCHORS = "sim-anchors"
#: The simulated PLC (hardware, not on the bus), started just before the collector when a
#: machine's PLC endpoint is [plc.sim] endpoint.
SIM_PLC = "plc-sim"
#: Resolved site file, below var_dir.
RESOLVED_SITE = Path("up") / "site.toml"


# --------------------------------------------------------------------------------------------
# The resolved site file.


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"site file: cannot write non-finite number {value!r}")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
        )
    raise ConfigError(f"site file: cannot write {type(value).__name__} value")


def dump_toml(data: Mapping[str, Any]) -> str:
    """TOML text of a decoded site file (what tomllib gives): scalars first, then tables and
    arrays of tables, sub-tables as dotted headers. ``tomllib.loads(dump_toml(d)) == d``."""
    lines: list[str] = []

    def is_table_array(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    def emit(prefix: str, table: Mapping[str, Any]) -> None:
        subs = []
        for k, v in table.items():
            if isinstance(v, dict) or is_table_array(v):
                subs.append((k, v))
            else:
                lines.append(f"{json.dumps(k)} = {_toml_value(v)}")
        for k, v in subs:
            name = f"{prefix}.{json.dumps(k)}" if prefix else json.dumps(k)
            if isinstance(v, dict):
                lines.append("")
                lines.append(f"[{name}]")
                emit(name, v)
            else:
                for item in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    emit(name, item)

    emit("", data)
    return "\n".join(lines) + "\n"


def _raw_site(config: Path | None) -> tuple[dict[str, Any], str]:
    if config is None:
        text = resources.files("roadtwin").joinpath(DEFAULT_SITE_RESOURCE).read_text("utf-8")
    else:
        try:
            text = Path(config).read_text("utf-8")
        except OSError as exc:
            raise ConfigError(f"{config}: cannot read site file: {exc}") from None
    return tomllib.loads(text), str(config) if config else "<default site>"


def check_plc_alarms(specs: tuple[str, ...], site: SiteConfig) -> list[str]:
    """``ALARM`` or ``MACHINE:ALARM`` (roadtwin.plc.sim_server.SIM_ALARMS), checked."""
    from roadtwin.plc.sim_server import SIM_ALARMS

    machines = {m.id for m in site.machines}
    for spec in specs:
        machine, _, alarm = spec.rpartition(":")
        if alarm not in SIM_ALARMS or (machine and machine not in machines):
            raise ConfigError(f"--plc-alarm {spec!r}: expected ALARM or MACHINE:ALARM, ALARM one "
                              f"of {', '.join(SIM_ALARMS)}, MACHINE one of "
                              f"{', '.join(sorted(machines))}")  # fmt: skip
    return list(specs)


def resolve_site(
    config: Path | None,
    mysql_url: str | None = None,
    *,
    epoch_unix_ns: int | None = None,
    secure_bus: bool = True,
    plc_alarms: tuple[str, ...] = (),
) -> tuple[SiteConfig, Path]:
    """Write ``<var_dir>/up/site.toml`` and return (its SiteConfig, its path).

    mysql_url: sets [store] url. epoch_unix_ns: sets [ingest] clock_epoch_unix_ns when the site
    leaves it 0 (default: now). What the site does not bring, it gets from
    :func:`roadtwin.up.provision.provision_local` (a simulated PLC, the twin view's secrets,
    with secure_bus the bus's identities and access control, the anchors' MAC secrets).
    Relative paths stay relative to the working directory.
    """
    base = load_site(config)  # validates the original first: its errors name its own file
    data, _source = _raw_site(config)
    if mysql_url:
        data.setdefault("store", {})["url"] = mysql_url
    provision_local(data, base, secure_bus=secure_bus)
    if plc_alarms:  # roadtwin up --plc-alarm: the simulator raises them from its start
        sim = data.setdefault("plc", {}).setdefault("sim", {})
        sim["alarms"] = [*sim.get("alarms", []), *check_plc_alarms(plc_alarms, base)]
    ingest = data.setdefault("ingest", {})
    if not ingest.get("clock_epoch_unix_ns"):  # unset (0): the simulated anchors' clock starts now
        epoch = int(epoch_unix_ns if epoch_unix_ns else time.time_ns())
        ingest["clock_epoch_unix_ns"] = epoch
        print(
            f"roadtwin up: simulated anchors' clock zero [ingest] clock_epoch_unix_ns = {epoch}"
            f" ({time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(epoch // 10**9))}, UTC)",
            file=sys.stderr,
        )
    path = base.var_dir / RESOLVED_SITE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        f"# Written by `roadtwin up` from {base.source}; edit the original, not this file.\n"
        + dump_toml(data),
        encoding="utf-8",
    )
    site = load_site(path)
    check_site_paths(site)  # a store path that cannot be written fails now, naming its key
    return site, path


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port the kernel has just handed out on 127.0.0.1 (TCP by default, SOCK_DGRAM: UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_local_site(
    path: Path,
    var_dir: Path,
    *,
    base: Path | None = None,
    router_port: int | None = None,
    udp_port: int | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Copy of site ``base`` (None: the embedded one) on 127.0.0.1 with its own var_dir and
    router / UDP ports (None: free ones), and free ports for the Foxglove server and the
    simulated PLC of a site without a PLC, so several stacks can run on one host.

    overrides: section -> {key: value} merged in (e.g. {"ingest": {"health_interval_s": 1.0}}).
    """
    load_site(base)  # validate the original
    data, _ = _raw_site(base)
    rport = router_port if router_port is not None else free_port()
    uport = udp_port if udp_port is not None else free_port(socket.SOCK_DGRAM)
    data["var_dir"] = str(var_dir)
    bus = data.setdefault("bus", {})
    bus["mode"] = "client"
    bus["connect"] = [f"tcp/127.0.0.1:{rport}"]
    bus.pop("tls", None)
    bus["router"] = {"listen": [f"tcp/127.0.0.1:{rport}"]}
    ingest = data.setdefault("ingest", {})
    ingest["udp_host"] = "127.0.0.1"
    ingest["udp_port"] = uport
    data.setdefault("foxglove", {})["port"] = free_port()
    dash = data.setdefault("dashboard", {})
    dash["host"] = "127.0.0.1"
    dash["port"] = free_port()
    plc = data.setdefault("plc", {})
    if not has_plc(data):  # the simulated PLC `up` adds listens on a port of its own
        plc.setdefault("sim", {})["endpoint"] = f"opc.tcp://127.0.0.1:{free_port()}"
    for section, values in (overrides or {}).items():
        data.setdefault(section, {}).update(values)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_toml(data), encoding="utf-8")
    load_site(path)  # what was written must load
    return path


def redact_url(url: str) -> str:
    """The URL without its password (``mysql://user@host:port/db``)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = (parts.username or "") + "@" + (parts.hostname or "")
    if parts.port:
        netloc += f":{parts.port}"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def endpoint_of(name: str, site: SiteConfig) -> str:
    """What a service listens on / writes to, for the table."""
    name = name.partition(INSTANCE_SEP)[0]  # a shard: its service's endpoint
    bus = ",".join(site.bus.connect) or "-"
    if name == "router":
        return ",".join(site.router.listen) if site.router else "-"
    if name == "uwb-ingest":
        return f"udp/{site.ingest.udp_host}:{site.ingest.udp_port} -> {bus}"
    if name == "twin-store":
        target = (
            redact_url(site.store.url) if site.store.url else f"sqlite {site.store.sqlite_path}"
        )
        return f"{bus} -> {target}"
    if name == "archiver":
        return f"{bus} -> {site.archive.dir}"
    if name == FOXGLOVE:
        from roadtwin.foxglove_live.service import url_of

        fox = site.foxglove
        return f"{bus} -> {url_of(fox.host, fox.port, bool(fox.tls_certificate))}"
    if name == DASHBOARD:
        d = site.dashboard
        scheme = "https" if d.tls_certificate else "http"
        host = "127.0.0.1" if d.host in ("0.0.0.0", "::") else d.host
        return f"{scheme}://{host}:{d.port}/ (users {d.users_file or '-'}) <- {bus}"
    if name == SIM_ANCHORS:
        return f"-> udp/{site.ingest.udp_host}:{site.ingest.udp_port}"
    if name == SIM_PLC:
        p = site.plc
        return f"{p.sim.endpoint} ({p.security_policy} {p.security_mode}, users {p.sim.users_file})"
    if name == PLC_COLLECTOR:
        return f"{','.join(sorted({m.endpoint for m in site.plc.machines}))} -> {bus}"
    return bus


#: ``<service>@<instance>``: one of several instances `up` runs of a service (shards).
INSTANCE_SEP = "@"


def service_instances(name: str, site: SiteConfig) -> list[str]:
    """The processes of ``name``: itself, or one per shard (``locator@shard0`` ...) when the
    site asks for several locators (``[locator] shards``) or ingest processes
    (``[ingest] processes``; 0: from the cores)."""
    from roadtwin.sharding import ingest_processes, locator_shards, shard_instance

    n = 1
    if name == "locator" and site.locator.shard_index < 0 and not site.locator.shard_tags:
        n = locator_shards(site)
    elif name == "uwb-ingest":
        n = ingest_processes(site)
    if n <= 1:
        return [name]
    return [f"{name}{INSTANCE_SEP}{shard_instance(i)}" for i in range(n)]


def instance_site_file(site_path: Path, name: str) -> Path:
    """The site file of one shard ``<service>@shard<i>``: the site's, with its instance and
    index set ([locator] instance / shard_index, or [ingest] instance / process_index), written
    beside it (relative paths in it stay valid)."""
    service, _, instance = name.partition(INSTANCE_SEP)
    index = int(instance.removeprefix("shard"))
    data = tomllib.loads(Path(site_path).read_text(encoding="utf-8"))
    if service == "locator":
        data.setdefault("locator", {}).update(instance=instance, shard_index=index)
    else:
        data.setdefault("ingest", {}).update(instance=instance, process_index=index)
    out = Path(site_path).with_name(f"{Path(site_path).stem}.{service}-{instance}.toml")
    out.write_text(dump_toml(data), encoding="utf-8")
    return out


def site_services(site: SiteConfig) -> tuple[str, ...]:
    """What `up` runs for ``site``, in start order: SERVICES (plc-collector only with a PLC),
    plc-sim right after the router when a machine's PLC is the simulator (it is off the bus:
    its start-up overlaps the others'; plc-collector waits until it listens)."""
    out: list[str] = []
    for name in SERVICES:
        if name == PLC_COLLECTOR and not site.plc.machines:
            continue
        if name == FOXGLOVE and not site.foxglove.enabled:
            continue
        if name == DASHBOARD and not _three_installed(site):
            print("roadtwin up: dashboard not started: three.js is not installed "
                  "(run `npm ci` at the repository root)", file=sys.stderr)  # fmt: skip
            continue
        out.extend(service_instances(name, site))
        if name == "router" and site.plc.machines and uses_sim(site.plc):
            out.append(SIM_PLC)
    return tuple(out)


def _three_installed(site: SiteConfig) -> bool:
    from roadtwin.dashboard.app import three_dir

    return (three_dir(site) / "build" / "three.module.js").exists()
