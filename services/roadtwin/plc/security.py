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
``roadtwin certs`` creates a site CA and certificates signed by it
(:mod:`roadtwin.security.opcua_pki`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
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

from roadtwin.errors import ConfigError
from roadtwin.security.passwords import (  # noqa: F401  (re-exported: the names' former home)
    ROLE_OPERATOR,
    ROLE_READER,
    ROLES,
    SCRYPT_KEY_BYTES,
    SCRYPT_MAX_N,
    SCRYPT_N,
    SCRYPT_P,
    SCRYPT_R,
    SCRYPT_SALT_BYTES,
    SecurityError,
    UserEntry,
    add_user,
    hash_password,
    load_users,
    parse_users,
    read_password_file,
    verify_password,
    write_secret,
)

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
