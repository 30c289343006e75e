"""`roadtwin up`, provisioning: the secure defaults `up` gives a site that does not bring its
own (issue 13, 14, 22): a simulated PLC secured as a real one, the twin view's TLS, gateway
key and operator login, the bus's identities and access control, the anchors' MAC secrets.
Every key and secret goes through roadtwin.security.passwords.write_secret (0600)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from roadtwin.bus.anchor_keys import write_anchor_keys
from roadtwin.config import SiteConfig
from roadtwin.plc.local import has_plc, provision_sim_plc

#: The simulated anchors' MAC secrets `up` writes for a site that names none (var_dir-relative).
ANCHOR_KEYS = Path("up") / "anchor-keys"


#: The bus identities `up` issues for a site whose bus is not secured (var_dir-relative).
BUS_PKI = Path("up") / "bus-pki"


def secure_local_bus(data: dict[str, Any], base: SiteConfig) -> bool:
    """Secure the bus of a decoded site file whose bus has no TLS and no user/password
    (issue 13): a fresh bus CA and one certificate per identity under ``<var_dir>/up/bus-pki``
    (roadtwin.security.bus_pki, keys 0600; the CA's key apart, in ``<var_dir>/up/bus-pki-ca``, issue
    22), every tcp/ endpoint turned into tls/, mutual TLS, and the
    router's generated access control. False (nothing changed) when the site already secures
    its bus, or has an endpoint that is not tcp/."""
    from roadtwin.bus import acl
    from roadtwin.security import bus_pki

    bus = data.setdefault("bus", {})
    router = bus.setdefault("router", {})
    if bus.get("tls") or bus.get("auth") or router.get("users_file"):
        return False
    connect = list(bus.get("connect") or [])
    listen = list(router.get("listen") or connect)
    if not connect or not all(ep.startswith("tcp/") for ep in connect + listen):
        return False
    hosts = {"localhost", "127.0.0.1"}
    hosts.update(ep[4:].rsplit(":", 1)[0].strip("[]") for ep in connect + listen)
    pki = bus_pki.create_bus_pki(base.var_dir / BUS_PKI, base.name, acl.identities(base),
                                 router_hosts=sorted(hosts), force=True)  # fmt: skip
    bus["connect"] = ["tls/" + ep[4:] for ep in connect]
    router["listen"] = ["tls/" + ep[4:] for ep in listen]
    router["access_control"] = True
    bus["tls"] = {
        "root_ca_certificate": str(pki.ca),
        "listen_certificate": str(pki.router),
        "listen_private_key": str(pki.router_key),
        "connect_certificate": str(pki.dir / "{identity}.pem"),
        "connect_private_key": str(pki.dir / "{identity}.key.pem"),
        "enable_mtls": True,
    }
    return True


def provision_local(data: dict[str, Any], base: SiteConfig, *, secure_bus: bool = True) -> None:
    """Give the decoded site file ``data`` (of the loaded ``base``) the secure defaults of a
    site that does not bring its own, in place: a simulated PLC per machine when it has no PLC
    (roadtwin.plc.local), the twin view's TLS, gateway key and operator login (issue 14), with
    ``secure_bus`` the bus's identities and access control (:func:`secure_local_bus`), and a
    MAC secret per simulated anchor (issue 13). Says on stderr what it made and where."""
    if base.machines and not has_plc(data):
        provision_sim_plc(data, base.name, base.var_dir, [m.id for m in base.machines])
    # the dashboard's secure default (issue 14): TLS, the gateway key trusted by plc-collector,
    # one operator login whose password is only in a 0600 file
    from roadtwin.dashboard.provision import provision_dashboard

    pw_file = provision_dashboard(data, base.var_dir)
    if pw_file is not None:
        print(f"roadtwin up: dashboard login: user operator, password in {pw_file}",
              file=sys.stderr)  # fmt: skip
    if secure_bus and secure_local_bus(data, base):
        print(f"roadtwin up: bus secured: mutual TLS, one certificate per identity under "
              f"{base.var_dir / BUS_PKI}, access control generated from the site "
              "(`roadtwin acl`)", file=sys.stderr)  # fmt: skip
    elif base.bus.tls is None and base.bus.auth is None:
        print("roadtwin up: warning: the bus is NOT secured (plain endpoints, no TLS, no "
              "access control): anyone who reaches the router may publish", file=sys.stderr)  # fmt: skip
    ingest = data.setdefault("ingest", {})
    if not ingest.get("anchor_keys_file"):
        # authenticated anchors by default (issue 13): a fresh secret per simulated anchor,
        # 0600, known to sim-anchors and uwb-ingest only; unsigned datagrams are refused
        keys_path = base.var_dir / ANCHOR_KEYS
        write_anchor_keys(keys_path, list(base.anchor_ids))
        ingest["anchor_keys_file"] = str(keys_path)
        ingest.setdefault("require_mac", True)
