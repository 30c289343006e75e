"""What the dashboard needs to run secured: a TLS certificate, the gateway key, operator logins.

Used by ``roadtwin up`` (a self-signed certificate, a gateway key and one operator login under
``<var_dir>/up/dashboard``) and by ``roadtwin dashboard user|gateway-key``.

The command model: the dashboard signs every MachineCommand with one Ed25519 *gateway* key, on
behalf of the logged-in operator (the ``operator`` field is the login name). plc-collector
verifies the signature with the key_id ``<operator>-<16 hex of sha256(gateway public key)>``,
so the operators file gets one line per dashboard operator, all with the gateway's public key
(:func:`operator_line`): the collector still authorises each operator by name
(``[plc.commands.operators]``), and revoking an operator's commands from the dashboard is
deleting their line. The private key never leaves the dashboard host (0600), no secret ever
goes to a browser.
"""

from __future__ import annotations

import datetime as dt
import secrets
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from roadtwin import keys
from roadtwin.commands.signing import OperatorKey, key_id_for, load_private_key
from roadtwin.security.passwords import write_secret
from roadtwin.security.pki import host_names, issue, key_pem, subject

#: Random bytes of a generated operator password (URL-safe base64).
PASSWORD_BYTES = 18
#: Validity of a self-signed certificate (days).
SELF_SIGNED_DAYS = 825


def self_signed_certificate(cert_path: Path, key_path: Path, hosts: list[str]) -> None:
    """A self-signed ECDSA P-256 server certificate for ``hosts`` (names or IP addresses);
    the key 0600. Kept when both files exist."""
    if cert_path.exists() and key_path.exists():
        return
    key = ec.generate_private_key(ec.SECP256R1())
    cert = issue(name=subject(hosts[0] if hosts else "roadtwin", "roadtwin dashboard"),
                 public_key=key.public_key(), signer_key=key, now=dt.datetime.now(dt.UTC),
                 days=SELF_SIGNED_DAYS, alt_names=host_names(hosts))  # fmt: skip
    cert_path.unlink(missing_ok=True)
    write_secret(key_path, key_pem(key))
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def gateway_key(path: Path) -> Ed25519PrivateKey:
    """The gateway key at ``path``: the one there, or a new one (PEM, 0600)."""
    if path.exists():
        return load_private_key(path)
    key = Ed25519PrivateKey.generate()
    write_secret(path, key_pem(key))
    return key


def operator_line(operator: str, key: Ed25519PrivateKey) -> str:
    """The operators-file line that lets plc-collector verify ``operator``'s commands signed
    by the gateway ``key``."""
    keys.validate_id(operator, "operator")
    pub = key.public_key()
    return OperatorKey(operator, key_id_for(operator, pub), pub).line()


def add_operator_line(operators_file: Path, line: str) -> None:
    """Append ``line`` to an operators file unless it is there (0600 when created)."""
    text = operators_file.read_text("utf-8") if operators_file.exists() else ""
    if line in text.splitlines():
        return
    body = text + ("" if not text or text.endswith("\n") else "\n") + line + "\n"
    write_secret(operators_file, body.encode("utf-8"))


def new_password() -> str:
    return secrets.token_urlsafe(PASSWORD_BYTES)


#: Below var_dir: what `roadtwin up` provisions for the dashboard.
UP_DIR = Path("up") / "dashboard"
#: The operator login `roadtwin up` creates.
UP_OPERATOR = "operator"
OPERATOR_PASSWORD_FILE = "operator.password"


def provision_dashboard(data: dict[str, Any], var_dir: Path,
                        operator: str = UP_OPERATOR) -> Path | None:  # fmt: skip
    """Give a decoded site file the dashboard's secure default, for what it leaves empty:

    - ``[dashboard] tls_certificate`` / ``tls_private_key``: a self-signed certificate for the
      dashboard host (kept across runs);
    - ``gateway_key``: an Ed25519 gateway key (kept), and, unless the site names its own
      ``[plc.commands] operators_file``, an operators file with the gateway line of
      ``operator``, who gets the role operator on every machine
      (``[plc.commands.operators]``, unless the site grants them something already);
    - ``users_file``: a users file with ``operator`` and a fresh random password every run,
      written only to ``<var_dir>/up/dashboard/operator.password`` (0600).

    Returns the password file's path (None when the site has a users file of its own).
    """
    from roadtwin.security.passwords import ROLE_OPERATOR, add_user

    root = var_dir / UP_DIR
    d = data.setdefault("dashboard", {})
    if not d.get("tls_certificate"):
        host = str(d.get("host") or "127.0.0.1")
        hosts = list(dict.fromkeys([host, "127.0.0.1", "localhost"]))
        hosts = [h for h in hosts if h not in ("0.0.0.0", "::")] or ["127.0.0.1"]
        self_signed_certificate(root / "tls.pem", root / "tls.key.pem", hosts)
        d["tls_certificate"], d["tls_private_key"] = (
            str(root / "tls.pem"),
            str(root / "tls.key.pem"),
        )
    own_gateway = bool(d.get("gateway_key"))
    if not own_gateway:
        d["gateway_key"] = str(root / "gateway.pem")
    key = gateway_key(Path(d["gateway_key"]))
    commands = data.setdefault("plc", {}).setdefault("commands", {})
    if not commands.get("operators_file") and not own_gateway:
        commands["operators_file"] = str(root / "plc-operators.keys")
        add_operator_line(Path(commands["operators_file"]), operator_line(operator, key))
        commands.setdefault("operators", {}).setdefault(
            operator, {"roles": ["operator"], "machines": ["*"]}
        )
    if d.get("users_file"):
        return None
    d["users_file"] = str(root / "users")
    password = new_password()
    add_user(d["users_file"], operator, password, ROLE_OPERATOR)
    pw_file = root / OPERATOR_PASSWORD_FILE
    write_secret(pw_file, (password + "\n").encode("utf-8"))
    return pw_file
