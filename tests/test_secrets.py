"""The one 0600 secret writer (roadtwin.security.passwords.write_secret) and the one X.509 builder
(roadtwin.security.pki.issue) that every key, password and certificate of a site goes through."""

from __future__ import annotations

import datetime as dt
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID

from roadtwin.security.passwords import write_secret
from roadtwin.security.pki import host_names, issue, key_usage, subject

NOW = dt.datetime(2026, 12, 21, tzinfo=dt.UTC)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_a_secret_is_0600_replaced_whole_or_refused_when_exclusive(tmp_path: Path) -> None:
    p = tmp_path / "deep" / "key.pem"
    write_secret(p, b"one")
    assert (p.read_bytes(), _mode(p)) == (b"one", 0o600)
    p.chmod(0o644)  # a replacement is a new file, 0600 again
    write_secret(p, b"two")
    assert (p.read_bytes(), _mode(p)) == (b"two", 0o600)
    assert not list(p.parent.glob("*.tmp"))
    with pytest.raises(FileExistsError):
        write_secret(p, b"three", exclusive=True)
    assert p.read_bytes() == b"two"
    q = tmp_path / "new.pem"
    write_secret(q, b"four", exclusive=True)
    assert (q.read_bytes(), _mode(q)) == (b"four", 0o600)


def test_a_ca_and_a_leaf_it_signs() -> None:
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = issue(name=subject("test CA", "roadtwin test"), public_key=ca_key.public_key(),
               signer_key=ca_key, now=NOW, days=10, usage=key_usage(cert_sign=True))  # fmt: skip
    key = ec.generate_private_key(ec.SECP256R1())
    leaf = issue(name=subject("router", "roadtwin test"), public_key=key.public_key(),
                 signer_key=ca_key, issuer=ca, now=NOW, days=5,
                 usage=key_usage(digital_signature=True, key_agreement=True),
                 alt_names=host_names(["127.0.0.1", "mine-host"]), tls_auth=True)  # fmt: skip
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    assert (bc.ca, bc.path_length) == (True, 0)
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.crl_sign
    assert leaf.issuer == ca.subject
    leaf.verify_directly_issued_by(ca)
    assert not leaf.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    eku = leaf.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    san = leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(v) for v in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert san.get_values_for_type(x509.DNSName) == ["mine-host"]
    aki = leaf.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
    ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    assert aki.key_identifier == ski.digest
    assert leaf.not_valid_before_utc == NOW - dt.timedelta(minutes=10)
    assert leaf.not_valid_after_utc == NOW + dt.timedelta(days=5)
