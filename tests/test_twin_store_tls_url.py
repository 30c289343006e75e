"""The store's MySQL URL takes TLS options (issue 13: accounts created REQUIRE SSL)."""

from __future__ import annotations

import pytest

from roadtwin.errors import ConfigError
from roadtwin.twin_store.backend import BackendUnavailableError, MySQLBackend, parse_mysql_url

HOST, PORT = "127.0.0.1", 3306


def test_tls_options_become_pymysql_arguments():
    args = parse_mysql_url(
        "mysql://roadtwin_store:p%40ss@rt-db:3306/roadtwin?ssl_ca=/etc/roadtwin/tls/mysql-ca.pem"
        "&ssl_verify_identity=true"
    )
    assert args["ssl_ca"] == "/etc/roadtwin/tls/mysql-ca.pem"
    assert args["ssl_verify_identity"] is True
    assert args["password"] == "p@ss"
    assert "ssl_ca" not in parse_mysql_url("mysql://u@h/db")


@pytest.mark.parametrize("query, what", [
    ("sslmode=require", "not understood"),
    ("ssl_ca=", "not understood"),
    ("ssl_verify_identity=yes", "not understood"),
    ("ssl_cert=/c.pem", "go together"),
    ("ssl_verify_identity=true", "needs ssl_ca"),
])  # fmt: skip
def test_bad_tls_options_are_config_errors(query, what):
    with pytest.raises(ConfigError, match=what):
        parse_mysql_url(f"mysql://u@h:3306/db?{query}")


@pytest.mark.integration
def test_with_ssl_ca_a_server_without_tls_is_refused(tmp_path):
    """The local MariaDB runs without TLS: a URL asking for it must not fall back to plain."""
    pymysql = pytest.importorskip("pymysql")
    try:
        pymysql.connect(host=HOST, port=PORT, user="root", connect_timeout=2).close()
    except pymysql.err.OperationalError:
        pytest.skip("no MariaDB on 127.0.0.1:3306")
    import datetime as dt

    from cryptography.hazmat.primitives.serialization import Encoding

    from roadtwin.security.bus_pki import make_ca

    ca = tmp_path / "ca.pem"
    ca.write_bytes(make_ca("test", dt.datetime.now(dt.UTC))[0].public_bytes(Encoding.PEM))
    plain = MySQLBackend(f"mysql://root@{HOST}:{PORT}/mysql")
    plain.open()
    plain.close()
    tls = MySQLBackend(f"mysql://root@{HOST}:{PORT}/mysql?ssl_ca={ca}")
    with pytest.raises(BackendUnavailableError, match="SSL"):
        tls.open()
