"""The one X.509 certificate builder of a site's certificate makers (bus: roadtwin.security.bus_pki;
OPC UA: roadtwin.security.opcua_pki; the twin view's TLS: roadtwin.dashboard.provision).

Each maker chooses its key type and its profile (key usage, extended key usage, the names in
subjectAltName); :func:`issue` writes the X.509 v3 certificate that profile describes (RFC
5280: basicConstraints, keyUsage, extendedKeyUsage, subjectAltName, subject and authority key
identifiers), signed with SHA-256.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Sequence
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: Certificates are valid from a little before now (clocks of mine hosts drift).
BACKDATE = dt.timedelta(minutes=10)


def host_names(hosts: Sequence[str]) -> list[x509.GeneralName]:
    """subjectAltName entries for ``hosts``: an IP address where the text is one, else a DNS
    name (TLS clients match an address only against an IP entry, RFC 6125 sec. 6.2)."""
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def subject(common_name: str, organization: str) -> x509.Name:
    """CN=<common_name>, O=<organization>."""
    return x509.Name([
        x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, organization),
    ])  # fmt: skip


def key_pem(key: Any) -> bytes:
    """A private key as unencrypted PKCS#8 PEM (the file is what protects it: 0600)."""
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())  # fmt: skip


def key_usage(*, digital_signature: bool = False, content_commitment: bool = False,
              key_encipherment: bool = False, data_encipherment: bool = False,
              key_agreement: bool = False, cert_sign: bool = False) -> x509.KeyUsage:  # fmt: skip
    """keyUsage with the named bits set (a CA's ``cert_sign`` also sets cRLSign)."""
    return x509.KeyUsage(digital_signature=digital_signature,
                         content_commitment=content_commitment,
                         key_encipherment=key_encipherment, data_encipherment=data_encipherment,
                         key_agreement=key_agreement, key_cert_sign=cert_sign, crl_sign=cert_sign,
                         encipher_only=False, decipher_only=False)  # fmt: skip


def issue(*, name: x509.Name, public_key: Any, signer_key: Any, now: dt.datetime, days: int,
          issuer: x509.Certificate | None = None, usage: x509.KeyUsage | None = None,
          alt_names: Sequence[x509.GeneralName] = (), tls_auth: bool = False,
          backdate: dt.timedelta = BACKDATE) -> x509.Certificate:  # fmt: skip
    """A certificate for ``name`` and ``public_key``, valid from ``now - backdate`` for
    ``days``, signed by ``signer_key``: the key of ``issuer``, or, without issuer, the
    certificate's own (self-signed). A usage with keyCertSign makes a CA (basicConstraints
    CA, path length 0: it signs leaves only); else an end entity. tls_auth: extendedKeyUsage
    serverAuth and clientAuth. alt_names: subjectAltName (left out when empty)."""
    ca = usage is not None and usage.key_cert_sign
    b = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name if issuer is None else issuer.subject)
        .public_key(public_key).serial_number(x509.random_serial_number())
        .not_valid_before(now - backdate).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None),
                       critical=True)
    )  # fmt: skip
    if usage is not None:
        b = b.add_extension(usage, critical=True)
    if tls_auth:
        b = b.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                   ExtendedKeyUsageOID.CLIENT_AUTH]),
                            critical=False)  # fmt: skip
    if alt_names:
        b = b.add_extension(x509.SubjectAlternativeName(list(alt_names)), critical=False)
    b = b.add_extension(x509.SubjectKeyIdentifier.from_public_key(public_key), critical=False)
    if issuer is not None:
        ski = issuer.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
        b = b.add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski),
                            critical=False)  # fmt: skip
    return b.sign(signer_key, hashes.SHA256())
