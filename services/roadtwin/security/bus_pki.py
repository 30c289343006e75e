"""Bus identities of a site: a site bus CA, one certificate per identity, and user/passwords.

``roadtwin certs bus --dir DIR [--config SITE]`` writes (PEM; private keys and secrets 0600)::

    DIR/ca.pem                              the site's bus CA ([bus.tls] root_ca_certificate)
    DIR-ca/ca.key.pem                       its private key, in a folder of its own (0700, the
                                            key 0600; ``--ca-key-dir`` to put it elsewhere):
                                            never in DIR, the folder services and clients are
                                            given; keep it offline once the site is issued
    DIR/router.pem  DIR/router.key.pem      the router's listening certificate (its host names)
    DIR/<identity>.pem  .key.pem            one per service instance and client, common name =
                                            the identity (``locator.main``, ``viewer.main``):
                                            what the access-control policy names
    DIR/users.txt                           the router's user/password dictionary
                                            (``<identity>:<password>`` lines; with --passwords)
    DIR/<identity>.password                 each identity's password (with --passwords)

The identities are :func:`roadtwin.bus.acl.identities` of the site, so the certificates and the
policy cannot disagree. Keys are ECDSA P-256 (a site's worth is made in well under a second,
which is what lets ``roadtwin up`` issue a fresh set on every run); signatures SHA-256.
Nothing secret is logged or printed: the command prints paths only.
"""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from roadtwin.errors import ConfigError
from roadtwin.security.passwords import write_secret
from roadtwin.security.pki import host_names, issue, key_pem, key_usage, subject

CA_DAYS = 3650
LEAF_DAYS = 825
#: Identity of the router's listening certificate.
ROUTER_IDENTITY = "router"
#: Length of a generated password (URL-safe characters; ~190 bits).
PASSWORD_BYTES = 24
USERS_FILE = "users.txt"
#: The CA key's file name, and the suffix of its default folder (``DIR`` -> ``DIR-ca``).
CA_KEY_FILE = "ca.key.pem"
CA_KEY_DIR_SUFFIX = "-ca"


def default_ca_key_dir(out_dir: str | Path) -> Path:
    """Where the CA key of the identities in ``out_dir`` goes: its sibling ``<out_dir>-ca``."""
    d = Path(out_dir)
    return d.parent / f"{d.name}{CA_KEY_DIR_SUFFIX}"


@dataclass(frozen=True)
class BusPki:
    """Paths written by :func:`create_bus_pki`."""

    dir: Path
    ca: Path
    ca_key: Path
    router: Path
    router_key: Path
    identities: tuple[str, ...]
    users_file: Path | None

    def certificate(self, identity: str) -> Path:
        return self.dir / f"{identity}.pem"

    def private_key(self, identity: str) -> Path:
        return self.dir / f"{identity}.key.pem"

    def password_file(self, identity: str) -> Path:
        return self.dir / f"{identity}.password"


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def make_ca(site: str, now: dt.datetime) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A self-signed CA (basicConstraints CA, path length 0, keyCertSign and cRLSign)."""
    key = _key()
    cert = issue(name=subject(f"roadtwin {site} bus CA", f"roadtwin {site}"),
                 public_key=key.public_key(), signer_key=key, now=now, days=CA_DAYS,
                 usage=key_usage(digital_signature=True, cert_sign=True))
    return cert, key


def make_leaf(
    ca: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    common_name: str,
    hosts: Sequence[str],
    site: str,
    now: dt.datetime,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """A TLS certificate (server and client auth) for ``common_name`` signed by ``ca``.

    hosts: DNS names / IP addresses for subjectAltName (the router's; a client needs none, but
    a SAN is required by TLS libraries, so the common name goes in as a DNS name when it is one).
    keyUsage digitalSignature and keyAgreement (ECDSA signatures, ECDHE).
    """
    key = _key()
    alt = host_names(hosts) or [x509.DNSName(common_name)]
    cert = issue(name=subject(common_name, f"roadtwin {site}"), public_key=key.public_key(),
                 signer_key=ca_key, issuer=ca, now=now, days=LEAF_DAYS,
                 usage=key_usage(digital_signature=True, key_agreement=True),
                 alt_names=alt, tls_auth=True)
    return cert, key


def common_name(cert_path: str | Path) -> str:
    """The subject common name of a PEM certificate file."""
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


def create_bus_pki(
    out_dir: str | Path,
    site: str,
    identities: Iterable[str],
    *,
    router_hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    passwords: bool = False,
    force: bool = False,
    now: dt.datetime | None = None,
    ca_key_dir: str | Path | None = None,
) -> BusPki:
    """Write the site's bus CA, the router's certificate and one per identity (module doc).

    ca_key_dir: the CA key's own folder (default :func:`default_ca_key_dir`); it must not be
    ``out_dir``. Existing files are kept (ConfigError) unless ``force``: re-issuing the CA
    silently would lock every deployed service out.
    """
    d = Path(out_dir)
    key_dir = Path(ca_key_dir) if ca_key_dir is not None else default_ca_key_dir(d)
    if key_dir.resolve() == d.resolve():
        raise ConfigError(f"the bus CA key must not go into {d}, the folder clients are given")
    ids = tuple(dict.fromkeys(identities))
    for ident in ids:
        if not ident or "/" in ident or ident.startswith(".") or ident == ROUTER_IDENTITY:
            raise ConfigError(f"bus identity {ident!r}: not usable as a certificate name")
    pki = BusPki(d, d / "ca.pem", key_dir / CA_KEY_FILE, d / "router.pem", d / "router.key.pem", ids,
                 d / USERS_FILE if passwords else None)  # fmt: skip
    if pki.ca.exists() and not force:
        raise ConfigError(f"{pki.ca} exists; pass --force to replace the site's bus certificates")
    d.mkdir(parents=True, exist_ok=True)
    key_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    key_dir.chmod(0o700)
    (d / CA_KEY_FILE).unlink(missing_ok=True)  # where an older roadtwin put it
    now = now or dt.datetime.now(dt.UTC)
    ca, ca_key = make_ca(site, now)
    pem = serialization.Encoding.PEM
    write_secret(pki.ca_key, key_pem(ca_key))
    pki.ca.write_bytes(ca.public_bytes(pem))
    cert, key = make_leaf(ca, ca_key, ROUTER_IDENTITY, router_hosts, site, now)
    write_secret(pki.router_key, key_pem(key))
    pki.router.write_bytes(cert.public_bytes(pem))
    users: list[str] = []
    for ident in ids:
        cert, key = make_leaf(ca, ca_key, ident, (), site, now)
        write_secret(pki.private_key(ident), key_pem(key))
        pki.certificate(ident).write_bytes(cert.public_bytes(pem))
        if passwords:
            password = secrets.token_urlsafe(PASSWORD_BYTES)
            write_secret(pki.password_file(ident), (password + "\n").encode("ascii"))
            users.append(f"{ident}:{password}\n")
    if pki.users_file is not None:
        write_secret(pki.users_file, "".join(users).encode("ascii"))
    return pki
