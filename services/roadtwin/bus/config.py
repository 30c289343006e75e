"""How a process joins the bus: BusConfig and TlsConfig, without importing zenoh.

The site file ([bus], [bus.tls], [bus.router]) is read into these; only ``BusConfig.to_zenoh``
needs zenoh, and imports it when called, so ``roadtwin.config`` (and every offline command)
works where zenoh is not installed. ``roadtwin.bus`` re-exports both classes.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from roadtwin.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

#: zenoh session modes.
MODES = ("router", "peer", "client")
#: Link protocols zenoh accepts in an endpoint "<proto>/<address>".
PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe"})
#: Protocols that need TLS files.
TLS_PROTOCOLS = frozenset({"tls", "quic"})
#: Placeholder in [bus.tls] connect_* and [bus.auth] paths and user: replaced by the identity of
#: the process that joins the bus (``<service>.<instance>``, e.g. ``locator.main``; clients:
#: ``viewer.<name>``), so one site file serves every service of a site (issue 13).
IDENTITY_PLACEHOLDER = "{identity}"


def _endpoints(value: Iterable[str], what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        raise ConfigError(f"bus.{what}: expected a list of endpoints, got the string {value!r}")
    out = tuple(value)
    for ep in out:
        if not isinstance(ep, str) or "/" not in ep:
            raise ConfigError(f"bus.{what}: endpoint {ep!r} is not <proto>/<address>")
        proto, address = ep.split("/", 1)
        if proto not in PROTOCOLS or not address:
            raise ConfigError(
                f"bus.{what}: endpoint {ep!r}: unknown protocol {proto!r} "
                f"(known: {', '.join(sorted(PROTOCOLS))})"
            )
    return out


@dataclass(frozen=True)
class TlsConfig:
    """Paths of the TLS files (zenoh ``transport/link/tls``); empty string = not set.

    A node listening on ``tls/...`` needs listen_certificate and listen_private_key; a node
    connecting to ``tls/...`` needs root_ca_certificate (and, with mTLS, its own
    connect_certificate / connect_private_key).
    """

    root_ca_certificate: str = ""
    listen_certificate: str = ""
    listen_private_key: str = ""
    connect_certificate: str = ""
    connect_private_key: str = ""
    enable_mtls: bool = False
    verify_name_on_connect: bool = True

    def json5_items(self) -> list[tuple[str, str]]:
        """(zenoh config key, JSON5 value) pairs for the fields that are set."""
        items = [
            (f"transport/link/tls/{name}", json.dumps(getattr(self, name)))
            for name in (
                "root_ca_certificate",
                "listen_certificate",
                "listen_private_key",
                "connect_certificate",
                "connect_private_key",
            )
            if getattr(self, name)
        ]
        items.append(("transport/link/tls/enable_mtls", json.dumps(self.enable_mtls)))
        items.append(
            ("transport/link/tls/verify_name_on_connect", json.dumps(self.verify_name_on_connect))
        )
        return items


@dataclass(frozen=True)
class AuthConfig:
    """zenoh user/password authentication (``transport/auth/usrpwd``); empty = not set.

    A client sets ``user`` and ``password_file`` (a 0600 file holding the password on its
    first line: never the password in the site file); the router sets ``users_file``, the
    ``user:password`` dictionary of every identity (``roadtwin certs bus --passwords``).
    """

    user: str = ""
    password_file: str = ""
    users_file: str = ""

    def json5_items(self) -> list[tuple[str, str]]:
        items = []
        if self.user:
            items.append(("transport/auth/usrpwd/user", json.dumps(self.user)))
        if self.password_file:
            items.append(("transport/auth/usrpwd/password", json.dumps(_read_password(self))))
        if self.users_file:
            items.append(("transport/auth/usrpwd/dictionary_file", json.dumps(self.users_file)))
        return items


def _read_password(auth: AuthConfig) -> str:
    _check_identity(auth.password_file, "bus.auth.password_file")
    try:
        with open(auth.password_file, encoding="utf-8") as f:
            password = f.readline().rstrip("\r\n")
    except OSError as exc:
        raise ConfigError(f"bus.auth.password_file: cannot read: {exc}") from None
    if not password:
        raise ConfigError(f"bus.auth.password_file: {auth.password_file} is empty")
    return password


def _check_identity(value: str, what: str) -> None:
    if IDENTITY_PLACEHOLDER in value:
        raise ConfigError(
            f"{what}: {value!r} names {IDENTITY_PLACEHOLDER} but this process has no identity "
            "(services get <service>.<instance>; clients pass --identity)"
        )


@dataclass(frozen=True)
class BusConfig:
    """How one process joins the bus. Validated on construction (ConfigError).

    mode: "client" (services: connect to a router), "router" (the router), or "peer".
    connect / listen: zenoh endpoints "<proto>/<address>", e.g. "tcp/127.0.0.1:7447".
    multicast_scouting: off by default, so nothing is discovered that is not configured.
    tls: TLS file paths, required when an endpoint is tls/ or quic/.
    extra_json5: (key, JSON5 value) inserted last into the zenoh config, for any other zenoh
      setting (e.g. ("connect/timeout_ms", "-1") to wait for the router forever).
    auth: user/password authentication (see AuthConfig).
    config_file: a zenoh JSON5 config file read first; every setting above goes on top of it
      (the router's ``[bus.router] config_file``: anything zenoh knows, e.g. its own
      access_control, transport limits, a REST plugin).
    """

    mode: Literal["router", "peer", "client"] = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls: TlsConfig | None = None
    extra_json5: tuple[tuple[str, str], ...] = field(default=())
    auth: AuthConfig | None = None
    config_file: str = ""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"bus.mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        object.__setattr__(self, "connect", _endpoints(self.connect, "connect"))
        object.__setattr__(self, "listen", _endpoints(self.listen, "listen"))
        if not isinstance(self.multicast_scouting, bool):
            raise ConfigError("bus.multicast_scouting: expected true or false")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise ConfigError("bus.connect: a client needs a router endpoint to connect to")
        if self.mode == "router" and not self.listen:
            raise ConfigError("bus.listen: a router needs at least one endpoint to listen on")
        tls = self.tls or TlsConfig()
        for ep in self.listen:
            if ep.split("/", 1)[0] in TLS_PROTOCOLS and not (
                tls.listen_certificate and tls.listen_private_key
            ):
                raise ConfigError(
                    f"bus.tls: listening on {ep} needs listen_certificate and listen_private_key"
                )
        for ep in self.connect:
            if ep.split("/", 1)[0] in TLS_PROTOCOLS and not tls.root_ca_certificate:
                raise ConfigError(f"bus.tls: connecting to {ep} needs root_ca_certificate")
        extra = tuple((str(k), str(v)) for k, v in self.extra_json5)
        object.__setattr__(self, "extra_json5", extra)

    def json5_items(self) -> list[tuple[str, str]]:
        """Every (zenoh config key, JSON5 value) this config sets, in insertion order."""
        items = [
            ("mode", json.dumps(self.mode)),
            ("connect/endpoints", json.dumps(list(self.connect))),
            ("scouting/multicast/enabled", json.dumps(self.multicast_scouting)),
        ]
        if self.listen:
            items.append(("listen/endpoints", json.dumps(list(self.listen))))
        if self.tls is not None:
            items.extend(self.tls.json5_items())
        if self.auth is not None:
            items.extend(self.auth.json5_items())
        items.extend(self.extra_json5)
        for key, value in items:
            _check_identity(value, f"bus ({key})")
        return items

    def for_identity(self, identity: str) -> BusConfig:
        """This config for the process ``identity`` (``{identity}`` replaced in the TLS
        connect certificate / key and in the user/password settings)."""

        def sub(value: str) -> str:
            return value.replace(IDENTITY_PLACEHOLDER, identity)

        tls, auth = self.tls, self.auth
        if tls is not None:
            tls = dataclasses.replace(tls, connect_certificate=sub(tls.connect_certificate),
                                      connect_private_key=sub(tls.connect_private_key))  # fmt: skip
        if auth is not None:
            auth = dataclasses.replace(auth, user=sub(auth.user),
                                       password_file=sub(auth.password_file))  # fmt: skip
        return dataclasses.replace(self, tls=tls, auth=auth)

    @property
    def identity_bound(self) -> bool:
        """True when nothing in this config still waits for ``{identity}``."""
        fields = []
        if self.tls is not None:
            fields += [self.tls.connect_certificate, self.tls.connect_private_key]
        if self.auth is not None:
            fields += [self.auth.user, self.auth.password_file]
        return not any(IDENTITY_PLACEHOLDER in f for f in fields)

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh.Config of this bus configuration (the one place that needs zenoh)."""
        import zenoh  # here: reading a site file must not need the transport

        if self.config_file:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except (zenoh.ZError, OSError) as exc:
                raise ConfigError(f"bus: zenoh config file {self.config_file}: {exc}") from None
        else:
            conf = zenoh.Config()
        for key, value in self.json5_items():
            try:
                conf.insert_json5(key, value)
            except zenoh.ZError as exc:
                raise ConfigError(f"bus: zenoh refused {key} = {value}: {exc}") from None
        return conf
