"""A site's OPC UA certificates: a site CA, and a server and a client certificate it signs.

``roadtwin certs create --dir DIR --site NAME`` writes (PEM; private keys 0600)::

    DIR/ca.pem  DIR/ca.key.pem            the site CA (keep ca.key.pem offline once issued)
    DIR/server.pem  DIR/server.key.pem    PLC / plc-sim: URI urn:roadtwin:<site>:plc-sim
    DIR/client.pem  DIR/client.key.pem    plc-collector: URI urn:roadtwin:<site>:plc-collector
    DIR/trusted/ca.pem                    the folder both sides trust ([plc] trusted_dir)

Certificates carry what OPC UA Part 6 asks of an application instance certificate: the
application URI and the host names in subjectAltName, keyUsage digitalSignature,
nonRepudiation, keyEncipherment and dataEncipherment, extendedKeyUsage serverAuth and
clientAuth, RSA keys (2048 bits, within the 2048-4096 of Basic256Sha256 and
Aes256_Sha256_RsaPss), SHA-256 signatures.
"""

from __future__ import annotations

import datetime as dt
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import rsa

from roadtwin.security.passwords import SecurityError, write_secret  # no asyncua in `up`
from roadtwin.security.pki import host_names, issue, key_pem, key_usage, subject

RSA_BITS = 2048
CA_DAYS = 3650
LEAF_DAYS = 825


def server_uri(site: str) -> str:
    return f"urn:roadtwin:{site}:plc-sim"


def client_uri(site: str) -> str:
    return f"urn:roadtwin:{site}:plc-collector"


@dataclass(frozen=True)
class SitePki:
    """Paths written by :func:`create_site_pki`."""

    ca: Path
    ca_key: Path
    server: Path
    server_key: Path
    client: Path
    client_key: Path
    trusted_dir: Path


def _key() -> rsa.RSAPrivateKey:
    return rsa.generate_private_key(public_exponent=65537, key_size=RSA_BITS)


def make_ca(site: str, now: dt.datetime | None = None) -> tuple[x509.Certificate, rsa.RSAPrivateKey]:
    """A self-signed CA (basicConstraints CA, path length 0, keyCertSign and cRLSign)."""
    now = now or dt.datetime.now(dt.UTC)
    key = _key()
    cert = issue(name=subject(f"roadtwin {site} OPC UA CA", f"roadtwin {site}"),
                 public_key=key.public_key(), signer_key=key, now=now, days=CA_DAYS,
                 usage=key_usage(cert_sign=True))
    return cert, key


def make_leaf(
    ca: x509.Certificate,
    ca_key: rsa.RSAPrivateKey,
    common_name: str,
    uri: str,
    hosts: Sequence[str],
    site: str,
    now: dt.datetime | None = None,
) -> tuple[x509.Certificate, rsa.RSAPrivateKey]:
    """An application instance certificate signed by ``ca`` for ``uri`` and ``hosts`` (the
    profile of OPC UA Part 6, see the module docstring)."""
    now = now or dt.datetime.now(dt.UTC)
    key = _key()
    alt: list[x509.GeneralName] = [x509.UniformResourceIdentifier(uri), *host_names(hosts)]
    usage = key_usage(digital_signature=True, content_commitment=True, key_encipherment=True,
                      data_encipherment=True)  # fmt: skip
    cert = issue(name=subject(common_name, f"roadtwin {site}"), public_key=key.public_key(),
                 signer_key=ca_key, issuer=ca, now=now, days=LEAF_DAYS, usage=usage,
                 alt_names=alt, tls_auth=True)  # fmt: skip
    return cert, key


def default_hosts() -> list[str]:
    return sorted({"localhost", "127.0.0.1", socket.gethostname()})


def create_site_pki(
    out_dir: str | Path,
    site: str,
    *,
    server_hosts: Sequence[str] | None = None,
    client_hosts: Sequence[str] | None = None,
    force: bool = False,
) -> SitePki:
    """Write a site CA, a server and a client certificate into ``out_dir`` (see the module doc).

    Existing files are kept (SecurityError) unless ``force``: re-issuing a CA silently would
    lock every deployed PLC out.
    """
    d = Path(out_dir)
    pki = SitePki(d / "ca.pem", d / "ca.key.pem", d / "server.pem", d / "server.key.pem",
                  d / "client.pem", d / "client.key.pem", d / "trusted")  # fmt: skip
    existing = [p for p in (pki.ca, pki.ca_key, pki.server, pki.server_key, pki.client,
                            pki.client_key) if p.exists()]  # fmt: skip
    if existing and not force:
        raise SecurityError(f"{existing[0]} exists; pass --force to replace the site's certificates")
    d.mkdir(parents=True, exist_ok=True)
    pki.trusted_dir.mkdir(exist_ok=True)
    ca, ca_key = make_ca(site)
    hosts_s = list(server_hosts) if server_hosts else default_hosts()
    hosts_c = list(client_hosts) if client_hosts else default_hosts()
    srv, srv_key = make_leaf(ca, ca_key, f"{site} plc-sim", server_uri(site), hosts_s, site)
    cli, cli_key = make_leaf(ca, ca_key, f"{site} plc-collector", client_uri(site), hosts_c, site)
    pem = serialization.Encoding.PEM
    write_secret(pki.ca_key, key_pem(ca_key))
    write_secret(pki.server_key, key_pem(srv_key))
    write_secret(pki.client_key, key_pem(cli_key))
    pki.ca.write_bytes(ca.public_bytes(pem))
    (pki.trusted_dir / "ca.pem").write_bytes(ca.public_bytes(pem))
    pki.server.write_bytes(srv.public_bytes(pem))
    pki.client.write_bytes(cli.public_bytes(pem))
    return pki
