"""The systemd units of ``deploy/systemd``, generated from the one list of services.

Every entry of :data:`roadtwin.registry.REGISTRY` with a ``unit`` gets one file: its name, its
``ExecStart=`` (``roadtwin service NAME``), its bus identity's group, its ordering and the same
hardening. Only the prose (what the service does, what it keeps where) is per unit, in
:data:`TEXTS`; a registered unit without a text is an error.

Ordering: ``After=`` the first of `up`'s start order (the router: every other service needs the
bus). The rest of `up`'s order (consumers before producers) is not made systemd ordering: the
units of one site run on several hosts (deploy/MULTI-HOST.md), where ``After=`` does not reach.

Regenerate after changing the registry or a text::

    roadtwin units --out deploy/systemd            # writes deploy/systemd/*.service
    roadtwin units --out deploy/systemd --check    # exit 1 if the committed files drift

(tests/test_registry.py checks the committed files equal the generated ones, byte for byte.)

Pure text (imports only roadtwin.registry).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from roadtwin import registry

#: The site file every unit runs with (deploy/site.example.toml copied there).
SITE_FILE = "/etc/roadtwin/site.toml"
#: Where roadtwin is installed.
VENV = "/opt/roadtwin/venv"


@dataclass(frozen=True)
class UnitText:
    """The prose of one unit.

    ``summary``: the first comment line's; ``description``: in ``Description=``'s parentheses;
    ``notes``: comment lines on what the service keeps where (none: a blank line);
    ``why_group``: the end of the sentence "Only this unit has that group" (why); ``credentials``: what
    ``/etc/roadtwin`` holds for it; ``after``: units it also starts after on its host (its
    database).
    """

    summary: str
    description: str
    notes: tuple[str, ...] = ()
    why_group: str = ": another service on the same host cannot read its key."
    credentials: str = "DB password file, the CA"
    after: tuple[str, ...] = ()


#: Service name -> the prose of its unit.
TEXTS: dict[str, UnitText] = {
    "router": UnitText("zenoh router of the site.", "zenoh router of the site"),
    "uwb-ingest": UnitText("UWB anchor reports (UDP) to TdoaFrame.",
                           "UWB anchor reports (UDP) to TdoaFrame"),
    "locator": UnitText("TDOA to tag fixes (Chan-Taylor + MCKF).",
                        "TDOA to tag fixes (Chan-Taylor + MCKF)"),
    "pose-fusion": UnitText("tag fixes to machine pose.", "tag fixes to machine pose"),
    "plc-collector": UnitText(
        "the machine PLC (OPC UA) to PlcSample, and the command path to the PLC.",
        "OPC UA PLC samples and commands"),
    "twin-store": UnitText(
        "bus to MySQL/MariaDB writer (spools while the database is away).",
        "bus to MySQL/MariaDB writer (spools while the database is away)",
        notes=("# Spool (rows waiting while MySQL is away) and the SQLite fallback live under "
               "var_dir.",),
        after=("mariadb.service",)),
    "archiver": UnitText(
        "bus to rotating MCAP archives.", "bus to rotating MCAP archives",
        notes=("# MCAP archives are written under [archive] dir (default var_dir/archive).",)),
    "foxglove": UnitText(
        "the live Foxglove WebSocket view of the bus (/tf, /scene, every key).",
        "the live Foxglove WebSocket view",
        notes=("# Serves [foxglove] host:port (loopback by default; docs/foxglove.md before "
               "binding it to the",
               "# mine network), wss:// only with [foxglove] tls_certificate / tls_private_key "
               "in /etc/roadtwin."),
        why_group=" (a reader of the site: it publishes nothing but its Health).",
        credentials="DB password file, TLS keys"),
    "dashboard": UnitText(
        "the web twin view (HTTPS + WebSocket, commands behind an operator login).",
        "the web twin view",
        notes=("# Reads the store read-only (SQLite under var_dir, or [store] url: a SELECT-only "
               "MySQL user);",
               "# three.js from [dashboard] node_modules (npm ci in /opt/roadtwin: "
               "/opt/roadtwin/node_modules).",
               "# The TLS key, users file and gateway key ([dashboard]) in /etc/roadtwin, mode "
               "0600 or 0640."),
        why_group=": the only identity allowed to publish commands.",
        credentials="DB password file, TLS keys"),
}  # fmt: skip

_HEAD = """\
# roadtwin {name}: {summary}
# Install: copy to /etc/systemd/system/, then
#   systemctl daemon-reload && systemctl enable --now {unit}
# Needs: user/group roadtwin (useradd --system --home-dir /var/lib/roadtwin --shell /usr/sbin/nologin roadtwin),
#        the site file {site} (deploy/site.example.toml), roadtwin installed in
#        {venv}. See deploy/MULTI-HOST.md for which host runs which unit.
[Unit]
Description=roadtwin {name} ({description})
Documentation=file:///opt/roadtwin/deploy/MULTI-HOST.md
Wants=network-online.target
After={after}

# Give up after 10 failed starts in 5 minutes (a bad site file must not loop forever).
StartLimitIntervalSec=300
StartLimitBurst=10

[Service]
Type=simple
User=roadtwin
Group=roadtwin
ExecStart={venv}/bin/roadtwin service {name} --config {site}
# SIGINT is the clean stop of every roadtwin service (flush, final Health, close the session).
KillSignal=SIGINT
TimeoutStopSec=10
# Started again after any non-zero exit or a signal: e.g. no router within the bus's
# CONNECT_GIVE_UP_S (exit 2), a worker that kept crashing (exit 70, EXIT_WORKER_FAILED).
Restart=on-failure
RestartSec=2
WorkingDirectory=/var/lib/roadtwin
StateDirectory=roadtwin
StateDirectoryMode=0750
"""

_TAIL = """\
SupplementaryGroups={group}
# Credentials ({credentials}) readable by the roadtwin group only.
ReadOnlyPaths=/etc/roadtwin

# Hardening: no privileges, read-only system, private /tmp and devices, no kernel access.
NoNewPrivileges=yes
CapabilityBoundingSet=
AmbientCapabilities=
ProtectSystem=strict
ProtectHome=yes
PrivateTmp=yes
PrivateDevices=yes
ProtectKernelTunables=yes
ProtectKernelModules=yes
ProtectKernelLogs=yes
ProtectControlGroups=yes
ProtectClock=yes
ProtectHostname=yes
ProtectProc=invisible
ProcSubset=pid
RestrictAddressFamilies=AF_INET AF_INET6 AF_UNIX
RestrictNamespaces=yes
RestrictRealtime=yes
RestrictSUIDSGID=yes
LockPersonality=yes
MemoryDenyWriteExecute=yes
RemoveIPC=yes
SystemCallArchitectures=native
SystemCallFilter=@system-service
# @privileged and @resources stay denied (no priority, rlimit, scheduler, affinity or NUMA
# policy changes) except mbind: numpy's OpenBLAS calls mbind(MPOL_PREFERRED) on its buffers at
# the first matrix product (seen with strace), and every service imports numpy; denied, the call
# killed the process with SIGSYS. The first SystemCallFilter= (@system-service) makes this an
# allow list; a later line without "~" adds calls back to it (systemd.exec(5)).
SystemCallFilter=~@privileged @resources
SystemCallFilter=mbind
# A call that is still denied fails with EPERM instead of killing the service.
SystemCallErrorNumber=EPERM
UMask=0027

[Install]
WantedBy=multi-user.target
"""


def identity(spec: registry.ServiceSpec) -> str:
    """The bus identity a unit runs as: ``<service>.main`` (the instance of the example site);
    the router's is ``router`` (roadtwin.bus.acl.ROUTER)."""
    return spec.name if not spec.bus else f"{spec.name}.main"


def group(spec: registry.ServiceSpec) -> str:
    """The group that reads the unit's identity key (only this unit has it, issue 13)."""
    return f"roadtwin-{spec.name}"


def after(spec: registry.ServiceSpec) -> tuple[str, ...]:
    """What the unit starts after on its host: the network, the first service of `up`'s start
    order (the router) unless it is that one, and its own extras (its database)."""
    first = registry.BY_NAME[registry.start_order()[0]]
    bus = () if spec.name == first.name or first.unit is None else (first.unit,)
    return ("network-online.target", *bus, *TEXTS[spec.name].after)


def render(spec: registry.ServiceSpec) -> str:
    """The unit file of one registered service."""
    if spec.unit is None:
        raise ValueError(f"{spec.name} has no systemd unit in the registry")
    if spec.name not in TEXTS:
        raise KeyError(f"no unit text for {spec.name} (roadtwin.systemd_units.TEXTS)")
    text = TEXTS[spec.name]
    ident = identity(spec)
    about_key = (  # one line per sentence: what the identity is, where its key is, why
        f"# Bus identity {ident} ([bus.tls] {{identity}} of the one site file): its certificate "
        "and key",
        f"# /etc/roadtwin/tls/{ident}.pem, {ident}.key.pem, owned root:{group(spec)}, mode 0640.",
        f"# Only this unit has that group{text.why_group}",
    )
    head = _HEAD.format(name=spec.name, summary=text.summary, unit=spec.unit,
                        description=text.description, after=" ".join(after(spec)),
                        site=SITE_FILE, venv=VENV)  # fmt: skip
    notes = "\n".join(text.notes) if text.notes else ""
    return f"{head}{notes}\n" + "\n".join(about_key) + "\n" + _TAIL.format(
        group=group(spec), credentials=text.credentials)  # fmt: skip


def generate() -> dict[str, str]:
    """Unit file name -> file text, for every registered unit."""
    return {s.unit: render(s) for s in registry.REGISTRY if s.unit is not None}


def write_units(out_dir: Path) -> list[Path]:
    """Write every unit into ``out_dir``; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in generate().items():
        path = out_dir / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def drift(out_dir: Path) -> list[str]:
    """Unit files of ``out_dir`` that are missing, differ from the generated text, or are not
    registered (a ``roadtwin-*.service`` no entry of the registry generates)."""
    units = generate()
    stale = [name for name, text in units.items()
             if not (out_dir / name).is_file()
             or (out_dir / name).read_text(encoding="utf-8") != text]  # fmt: skip
    stale += sorted(p.name for p in out_dir.glob("roadtwin-*.service") if p.name not in units)
    return stale
