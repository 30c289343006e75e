"""Red team, issue 22 item 5 (the site's files): the bus CA's private key is kept apart from
what services and clients are given; the site check tries the store's SQLite path."""

from __future__ import annotations

import io
import os
import stat
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest

from helpers import up_site
from roadtwin import cli
from roadtwin.bus import acl
from roadtwin.config import check_site_paths, load_site
from roadtwin.errors import ConfigError
from roadtwin.security import bus_pki
from roadtwin.up import BUS_PKI, resolve_site


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def _holders(root: Path, secret: bytes, skip: Path) -> list[Path]:
    """Files under ``root`` (but ``skip``) that contain ``secret``."""
    return [p for p in root.rglob("*") if p.is_file() and p != skip
            and secret in p.read_bytes()]  # fmt: skip


def test_certs_bus_keeps_the_ca_key_in_a_folder_of_its_own(tmp_path: Path) -> None:
    site = load_site(None)
    pki = bus_pki.create_bus_pki(tmp_path / "bus", site.name, acl.identities(site))
    assert pki.ca_key == tmp_path / "bus-ca" / "ca.key.pem"
    assert _mode(pki.ca_key) == 0o600 and _mode(pki.ca_key.parent) == 0o700
    assert not (pki.dir / "ca.key.pem").exists()
    assert pki.ca.parent == pki.dir  # the certificate (public) is what clients get
    assert _holders(tmp_path, pki.ca_key.read_bytes(), pki.ca_key) == []
    with pytest.raises(ConfigError, match="must not go into"):
        bus_pki.create_bus_pki(tmp_path / "b2", site.name, ["viewer.main"],
                               ca_key_dir=tmp_path / "b2")  # fmt: skip
    # the CLI: --ca-key-dir, printed paths without the key
    out = io.StringIO()
    with redirect_stdout(out):
        rc = cli.main(["certs", "bus", "--dir", str(tmp_path / "b3"),
                       "--ca-key-dir", str(tmp_path / "offline")])  # fmt: skip
    assert rc == 0 and "ca.key.pem" not in out.getvalue()
    assert _mode(tmp_path / "offline" / "ca.key.pem") == 0o600
    assert not (tmp_path / "b3" / "ca.key.pem").exists()


def test_up_keeps_the_ca_key_out_of_the_clients_folder(tmp_path: Path) -> None:
    site, _ = resolve_site(up_site(tmp_path, 0.5), secure_bus=True)
    clients = site.var_dir / BUS_PKI  # where README points clients to
    key = site.var_dir / "up" / "bus-pki-ca" / "ca.key.pem"
    assert key.exists() and _mode(key) == 0o600 and _mode(key.parent) == 0o700
    assert not (clients / "ca.key.pem").exists()
    assert site.bus.tls is not None and Path(site.bus.tls.root_ca_certificate).parent == clients
    # nowhere else: not in a service's folder, not in the resolved site file
    assert _holders(tmp_path, key.read_bytes(), key) == []
    assert str(key) not in (site.var_dir / "up" / "site.toml").read_text()


def _site_with_sqlite(tmp_path: Path, sqlite_path: str) -> Path:
    text = up_site(tmp_path, 0.5).read_text()
    path = tmp_path / "bad-site.toml"
    assert '["store"]\n' in text
    path.write_text(text.replace('["store"]\n', f'["store"]\nsqlite_path = "{sqlite_path}"\n', 1))
    return path


@pytest.mark.parametrize("make", ["parent_is_a_file", "is_a_directory", "proc"])
def test_the_site_check_tries_the_store_path(tmp_path: Path, make: str) -> None:
    if make == "parent_is_a_file":
        (tmp_path / "afile").write_text("x")
        bad = str(tmp_path / "afile" / "sub" / "roadtwin.sqlite3")
    elif make == "is_a_directory":
        (tmp_path / "adir").mkdir()
        bad = str(tmp_path / "adir")
    else:  # a filesystem nobody (root included) creates files on
        bad = "/proc/roadtwin-test.sqlite3"
    site_path = _site_with_sqlite(tmp_path, bad)
    with pytest.raises(ConfigError, match=r"\[store\] sqlite_path"):
        check_site_paths(load_site(site_path))
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        rc = cli.main(["check", "--config", str(site_path)])
    assert rc == 2 and "[store] sqlite_path" in err.getvalue() and bad in err.getvalue()
    # and `up` refuses before it starts anything
    with pytest.raises(ConfigError, match=r"\[store\] sqlite_path"):
        resolve_site(site_path, secure_bus=False)


def test_the_site_check_passes_a_good_site(tmp_path: Path) -> None:
    site_path = _site_with_sqlite(tmp_path, str(tmp_path / "new" / "dir" / "db.sqlite3"))
    out = io.StringIO()
    with redirect_stdout(out):
        assert cli.main(["check", "--config", str(site_path)]) == 0
    assert "OK" in out.getvalue()
    assert not (tmp_path / "new").exists()  # the check creates nothing
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".roadtwin-check")]
    os.sync()
