"""The simulated PLC of a local site, secured as a real one would be (what `roadtwin up` runs).

:func:`provision_sim_plc` takes a decoded site file without a PLC and gives it one: every
machine of the site read by ``plc-collector`` from ``plc-sim`` over Basic256Sha256
SignAndEncrypt, with a username and anonymous sessions refused. Below ``<var_dir>/opcua``:

    ca.pem ca.key.pem server.pem server.key.pem client.pem client.key.pem trusted/
        the site PKI (roadtwin.security.opcua_pki.create_site_pki), created once and kept
    users                 the simulator's users file (scrypt hashes, 0600)
    collector.password    the collector's password (0600), a new random one every run

The password is only in the 0600 file; the site file names the file, never the password.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.security.opcua_pki import SitePki

#: Below var_dir.
OPCUA_DIR = "opcua"
USERS_FILE = "users"
PASSWORD_FILE = "collector.password"
#: The collector's OPC UA user; operator, so the command path may write set-points.
COLLECTOR_USER = "plc-collector"
#: Policy and mode of the local site: the strongest pair every OPC UA stack offers.
POLICY, MODE = "Basic256Sha256", "SignAndEncrypt"
#: Random bytes of the collector's password (URL-safe base64 in the file).
PASSWORD_BYTES = 24


def site_pki(opc_dir: Path, site: str) -> SitePki:
    """The site PKI under ``opc_dir``: the one there, or a new one when there is none (a
    half-present one is refused by create_site_pki, loudly)."""
    from roadtwin.security.opcua_pki import (  # cryptography: only when needed
        SitePki,
        create_site_pki,
    )

    pki = SitePki(opc_dir / "ca.pem", opc_dir / "ca.key.pem", opc_dir / "server.pem",
                  opc_dir / "server.key.pem", opc_dir / "client.pem", opc_dir / "client.key.pem",
                  opc_dir / "trusted")  # fmt: skip
    files = (pki.ca, pki.ca_key, pki.server, pki.server_key, pki.client, pki.client_key)
    if all(p.exists() for p in files) and (pki.trusted_dir / "ca.pem").exists():
        return pki
    return create_site_pki(opc_dir, site)


def provision_sim_plc(data: dict[str, Any], site: str, var_dir: Path,
                      machine_ids: list[str]) -> None:  # fmt: skip
    """Give ``data`` (a decoded site file whose [plc] has no machine) a secured simulated PLC
    for each of ``machine_ids`` (see the module docstring). Other [plc] keys are kept."""
    from roadtwin.security.passwords import (  # no asyncua in `up`
        ROLE_OPERATOR,
        add_user,
        write_secret,
    )

    opc = var_dir / OPCUA_DIR
    pki = site_pki(opc, site)
    password = secrets.token_urlsafe(PASSWORD_BYTES)
    users, pw_file = opc / USERS_FILE, opc / PASSWORD_FILE
    add_user(users, COLLECTOR_USER, password, ROLE_OPERATOR)
    write_secret(pw_file, (password + "\n").encode("utf-8"))
    plc = data.setdefault("plc", {})
    sim = plc.setdefault("sim", {})
    endpoint = str(sim.get("endpoint") or "opc.tcp://127.0.0.1:4840")
    for k in ("endpoint", "machine", "nodes"):
        plc.pop(k, None)
    plc.update({
        "security_policy": POLICY, "security_mode": MODE,
        "username": COLLECTOR_USER, "password_file": str(pw_file),
        "certificate": str(pki.client), "private_key": str(pki.client_key),
        "trusted_dir": str(pki.trusted_dir),
        "machines": [{"machine": m, "endpoint": endpoint} for m in machine_ids],
    })  # fmt: skip
    sim.update({
        "endpoint": endpoint, "certificate": str(pki.server), "private_key": str(pki.server_key),
        "trusted_dir": str(pki.trusted_dir), "users_file": str(users), "allow_anonymous": False,
    })  # fmt: skip


def uses_sim(plc: Any) -> bool:
    """True when a machine of the site's [plc] (a PlcConfig) is read from its [plc.sim]."""
    return any(m.endpoint == plc.sim.endpoint for m in plc.machines)


def has_plc(data: Mapping[str, Any]) -> bool:
    """True when a decoded site file names a PLC ([plc] endpoint or [[plc.machines]])."""
    plc = data.get("plc") or {}
    return bool(plc.get("endpoint") or plc.get("machines"))
