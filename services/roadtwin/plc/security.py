"""OPC UA security of the PLC link: policies and modes, users and their password hashes, trust.

Policies (``[plc] security_policy``): ``Basic256Sha256`` and ``Aes256_Sha256_RsaPss`` (the two
of OPC UA 1.04+ that are not deprecated), each in mode ``Sign`` or ``SignAndEncrypt``
(``[plc] security_mode``); ``None`` only where a site says so explicitly.

Users file (``[plc.sim] users_file``): one user per line, ``NAME ROLE HASH``, ``#`` comments;
ROLE is ``operator`` (read and write) or ``reader`` (read only); HASH is
``scrypt$N$r$p$SALT$KEY`` (salt and key base64, RFC 7914 scrypt via hashlib). A password is
only ever compared through its hash, in constant time; no plain-text password is written,
logged or published anywhere (the collector's own password lives in ``[plc] password_file``,
a 0600 secret, because a client must send it).

Trust: the collector trusts the server's certificate when it is the pinned one
(``[plc] server_certificate``), or when it chains to a certificate of ``[plc] trusted_dir``;
the simulator trusts a client certificate that chains to one of ``[plc.sim] trusted_dir``.
``roadtwin certs`` creates a site CA and certificates signed by it (:mod:`roadtwin.plc.certs`).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asyncua import ua
from asyncua.crypto import security_policies
from asyncua.crypto.permission_rules import (
    USER_TYPES,
    PermissionRuleset,
    User,
    UserRole,
)
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from cryptography import x509

from roadtwin.errors import ConfigError, RoadtwinError

_log = logging.getLogger(__name__)

POLICY_NONE = "None"
#: Site-file policy name -> asyncua client policy class.
POLICIES: dict[str, type[security_policies.SecurityPolicy]] = {
    "Basic256Sha256": security_policies.SecurityPolicyBasic256Sha256,
    "Aes256_Sha256_RsaPss": security_policies.SecurityPolicyAes256Sha256RsaPss,
}
MODES: dict[str, ua.MessageSecurityMode] = {
    "Sign": ua.MessageSecurityMode.Sign,
    "SignAndEncrypt": ua.MessageSecurityMode.SignAndEncrypt,
}
#: Every secure (policy, mode) pair.
ALL_SECURE: tuple[str, ...] = tuple(f"{p}:{m}" for p in POLICIES for m in MODES)

ROLE_OPERATOR, ROLE_READER = "operator", "reader"
ROLES = (ROLE_OPERATOR, ROLE_READER)

#: scrypt cost (RFC 7914): N = 2^14, r = 8, p = 1 takes ~50 ms and 16 MiB, per login.
SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
SCRYPT_SALT_BYTES, SCRYPT_KEY_BYTES = 16, 32
#: Largest accepted scrypt N (a hostile users file must not make logins eat the memory).
SCRYPT_MAX_N = 2**20


class SecurityError(RoadtwinError):
    """A bad users file, hash, certificate or policy."""


def server_policy_type(entry: str) -> ua.SecurityPolicyType:
    """``"Basic256Sha256:SignAndEncrypt"`` -> ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt."""
    if entry == POLICY_NONE:
        return ua.SecurityPolicyType.NoSecurity
    policy, _, mode = entry.partition(":")
    if policy not in POLICIES or mode not in MODES:
        raise ConfigError(
            f"security policy {entry!r}: expected None or POLICY:MODE with POLICY in "
            f"{', '.join(POLICIES)} and MODE in {', '.join(MODES)}"
        )
    return ua.SecurityPolicyType[f"{policy.replace('_', '')}_{mode}"]


# -------------------------------------------------------------------- passwords and users


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def hash_password(password: str, *, salt: bytes | None = None, n: int = SCRYPT_N) -> str:
    """``scrypt$N$r$p$SALT$KEY`` of a password (random 16-byte salt unless given)."""
    salt = os.urandom(SCRYPT_SALT_BYTES) if salt is None else salt
    key = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=SCRYPT_R, p=SCRYPT_P,
                         dklen=SCRYPT_KEY_BYTES, maxmem=128 * n * SCRYPT_R * 2)  # fmt: skip
    return f"scrypt${n}${SCRYPT_R}${SCRYPT_P}${_b64(salt)}${_b64(key)}"


def verify_password(password: str, encoded: str) -> bool:
    """True when ``password`` hashes to ``encoded`` (constant-time comparison)."""
    try:
        scheme, n_s, r_s, p_s, salt_s, key_s = encoded.split("$")
        n, r, p = int(n_s), int(r_s), int(p_s)
        salt, key = base64.b64decode(salt_s, validate=True), base64.b64decode(key_s, validate=True)
    except ValueError as exc:
        raise SecurityError(f"not a scrypt$N$r$p$SALT$KEY hash: {exc}") from None
    if scheme != "scrypt" or not 2 <= n <= SCRYPT_MAX_N or n & (n - 1) or r < 1 or p < 1:
        raise SecurityError("not a scrypt$N$r$p$SALT$KEY hash with a sane cost")
    got = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=len(key),
                         maxmem=128 * n * r * 2 + 1024 * 1024)  # fmt: skip
    return hmac.compare_digest(got, key)


@dataclass(frozen=True)
class UserEntry:
    name: str
    role: str
    password_hash: str


def parse_users(text: str, source: str = "<users>") -> dict[str, UserEntry]:
    """Parse a users file (``NAME ROLE HASH`` lines); SecurityError naming the line."""
    users: dict[str, UserEntry] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 3:
            raise SecurityError(f"{source}:{lineno}: expected NAME ROLE HASH")
        name, role, digest = parts
        if role not in ROLES:
            raise SecurityError(f"{source}:{lineno}: role {role!r} not one of {', '.join(ROLES)}")
        if not digest.startswith("scrypt$"):
            raise SecurityError(f"{source}:{lineno}: the password must be a scrypt$ hash")
        if name in users:
            raise SecurityError(f"{source}:{lineno}: user {name!r} twice")
        users[name] = UserEntry(name, role, digest)
    return users


def load_users(path: str | Path) -> dict[str, UserEntry]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise SecurityError(f"cannot read users file: {exc}") from None
    return parse_users(text, str(path))


def add_user(path: str | Path, name: str, password: str, role: str = ROLE_OPERATOR) -> None:
    """Add (or replace) a user in a users file, written 0600; only the hash is stored."""
    if role not in ROLES:
        raise SecurityError(f"role {role!r} not one of {', '.join(ROLES)}")
    if not name or any(c.isspace() for c in name):
        raise SecurityError(f"user name {name!r} must be non-empty without spaces")
    p = Path(path)
    lines = p.read_text(encoding="utf-8").splitlines() if p.exists() else []
    parse_users("\n".join(lines), str(p))  # refuse to extend a broken file
    kept = [ln for ln in lines if not (ln.split() and ln.split()[0] == name)]
    kept.append(f"{name} {role} {hash_password(password)}")
    write_secret(p, ("\n".join(kept) + "\n").encode("utf-8"))


def write_secret(path: Path, data: bytes) -> None:
    """Write a file readable by its owner only (0600), replacing it atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def read_password_file(path: str | Path) -> str:
    """The first line of a password file (the collector's own credential)."""
    try:
        return Path(path).read_text(encoding="utf-8").splitlines()[0]
    except (OSError, IndexError) as exc:
        raise SecurityError(f"cannot read password file {path}: {exc}") from None


class UsersManager:
    """asyncua user manager: users from a users file; anonymous only when allowed.

    Failed logins are counted in ``refused`` (by reason) and logged with the user name only.
    """

    def __init__(self, users: Mapping[str, UserEntry], allow_anonymous: bool = False) -> None:
        self._users = dict(users)
        self.allow_anonymous = allow_anonymous
        self.refused: dict[str, int] = {"anonymous": 0, "unknown_user": 0, "bad_password": 0}

    def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                 certificate: Any = None) -> User | None:  # fmt: skip
        if username is None:
            if self.allow_anonymous:
                return User(role=UserRole.Anonymous)
            self.refused["anonymous"] += 1
            _log.warning("plc-sim: anonymous session refused")
            return None
        entry = self._users.get(username)
        if entry is None:
            self.refused["unknown_user"] += 1
            _log.warning("plc-sim: unknown user %r refused", username)
            return None
        if not verify_password(password or "", entry.password_hash):
            self.refused["bad_password"] += 1
            _log.warning("plc-sim: wrong password for user %r", username)
            return None
        # asyncua's Admin role would bypass the nodes' access levels: every user is a User,
        # and RoleRuleset tells readers from operators by name
        return User(role=UserRole.User, name=username)


_WRITE_TYPES = frozenset(
    ua.NodeId(i)
    for i in (
        ua.ObjectIds.WriteRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CallRequest_Encoding_DefaultBinary,
    )
)


class RoleRuleset(PermissionRuleset):
    """operator: the user services incl. Write and Call (writes still obey each node's access
    level); reader: the user services without Write and Call; anonymous: those of a reader
    when allowed, none otherwise. Nobody may change the address space (AddNodes, ...).
    """

    def __init__(self, users: Mapping[str, UserEntry], allow_anonymous: bool = False) -> None:
        self._user_ids = frozenset(ua.NodeId(i) for i in USER_TYPES)
        self._read_ids = self._user_ids - _WRITE_TYPES
        self._operators = frozenset(n for n, u in users.items() if u.role == ROLE_OPERATOR)
        self.allow_anonymous = allow_anonymous

    def check_validity(self, user: Any, action_type_id: Any, body: Any) -> bool:
        if user.role == UserRole.User:
            allowed = self._user_ids if user.name in self._operators else self._read_ids
        elif user.role == UserRole.Anonymous and self.allow_anonymous:
            allowed = self._read_ids
        else:
            allowed = frozenset()
        return action_type_id in allowed


# -------------------------------------------------------------------- certificates


def application_uri(cert: x509.Certificate) -> str:
    """The first URI of a certificate's subjectAltName (the OPC UA ApplicationUri)."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        raise SecurityError("certificate has no subjectAltName with an application URI") from None
    uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
    if not uris:
        raise SecurityError("certificate has no application URI in its subjectAltName")
    return str(uris[0])


def load_cert(path: str | Path) -> x509.Certificate:
    data = Path(path).read_bytes()
    try:
        if data.lstrip().startswith(b"-----BEGIN"):
            return x509.load_pem_x509_certificate(data)
        return x509.load_der_x509_certificate(data)
    except ValueError as exc:
        raise SecurityError(f"{path}: not a PEM or DER certificate: {exc}") from None


async def trust_validator(trusted_dir: str | Path, peer: str) -> CertificateValidator:
    """Validator accepting certificates that chain to one of ``trusted_dir`` (peer: server or
    client), valid now, with the peer's application URI, key usages and extended key usage."""
    folder = Path(trusted_dir)
    if not folder.is_dir():
        raise SecurityError(f"trusted_dir {folder} is not a folder")
    store = TrustStore([folder], [])
    await store.load()
    role = (CertificateValidatorOptions.PEER_SERVER if peer == "server"
            else CertificateValidatorOptions.PEER_CLIENT)  # fmt: skip
    return CertificateValidator(CertificateValidatorOptions.TRUSTED_VALIDATION | role, store)
