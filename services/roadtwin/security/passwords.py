"""Password hashes, users files and 0600 secrets: shared by the PLC link and the twin view.

Users file: one user per line, ``NAME ROLE HASH``, ``#`` comments; ROLE is ``operator`` (read
and write) or ``reader`` (read only); HASH is ``scrypt$N$r$p$SALT$KEY`` (salt and key base64,
RFC 7914 scrypt via hashlib). A password is only ever compared through its hash, in constant
time; no plain-text password is written, logged or published anywhere.

Standard library only (no asyncua, no zenoh): ``roadtwin.config``, the dashboard and the PLC
link all import it. ``roadtwin.plc.security`` re-exports every name, as before issue 25.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
from dataclasses import dataclass
from pathlib import Path

from roadtwin.errors import RoadtwinError

ROLE_OPERATOR, ROLE_READER = "operator", "reader"
ROLES = (ROLE_OPERATOR, ROLE_READER)

#: scrypt cost (RFC 7914): N = 2^14, r = 8, p = 1 takes ~50 ms and 16 MiB, per login.
SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
SCRYPT_SALT_BYTES, SCRYPT_KEY_BYTES = 16, 32
#: Largest accepted scrypt N (a hostile users file must not make logins eat the memory).
SCRYPT_MAX_N = 2**20


class SecurityError(RoadtwinError):
    """A bad users file, hash, certificate or policy."""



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


def write_secret(path: Path, data: bytes, *, exclusive: bool = False) -> None:
    """Write a file readable by its owner only (0600 from its first byte), replacing it
    atomically; ``exclusive``: create it, never replace one that exists (FileExistsError)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if exclusive:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)
        return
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
