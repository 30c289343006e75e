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
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from roadtwin.passwords import SecurityError, write_secret
from roadtwin.pki import host_names

RSA_BITS = 2048
CA_DAYS = 3650
LEAF_DAYS = 825
#: Certificates are valid from a little before now (clocks of mine hosts drift).
BACKDATE = dt.timedelta(minutes=10)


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


def _key_pem(key: rsa.RSAPrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())  # fmt: skip


def _name(common_name: str, site: str) -> x509.Name:
    return x509.Name([
        x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"roadtwin {site}"),
    ])  # fmt: skip


def make_ca(site: str, now: dt.datetime | None = None) -> tuple[x509.Certificate, rsa.RSAPrivateKey]:
    """A self-signed CA (basicConstraints CA, path length 0, keyCertSign and cRLSign)."""
    now = now or dt.datetime.now(dt.UTC)
    key = _key()
    name = _name(f"roadtwin {site} OPC UA CA", site)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )  # fmt: skip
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
    """An application instance certificate signed by ``ca`` for ``uri`` and ``hosts``."""
    now = now or dt.datetime.now(dt.UTC)
    key = _key()
    alt: list[x509.GeneralName] = [x509.UniformResourceIdentifier(uri), *host_names(hosts)]
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name, site)).issuer_name(ca.subject)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=LEAF_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=True,
                                     key_encipherment=True, data_encipherment=True,
                                     key_agreement=False, key_cert_sign=False, crl_sign=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski),
                       critical=False)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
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
    write_secret(pki.ca_key, _key_pem(ca_key))
    write_secret(pki.server_key, _key_pem(srv_key))
    write_secret(pki.client_key, _key_pem(cli_key))
    pki.ca.write_bytes(ca.public_bytes(pem))
    (pki.trusted_dir / "ca.pem").write_bytes(ca.public_bytes(pem))
    pki.server.write_bytes(srv.public_bytes(pem))
    pki.client.write_bytes(cli.public_bytes(pem))
    return pki
