"""deploy/: the example site, MULTI-HOST.md, the MySQL init script and the units agree
(issue 13: host names, account names, password files, units named but missing)."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import urlsplit

from roadtwin.config import load_site

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_example_site_page_and_init_sql_name_the_same_hosts_accounts_and_files():
    site = load_site(DEPLOY / "site.example.toml")
    page = (DEPLOY / "MULTI-HOST.md").read_text()
    init = (DEPLOY / "mysql" / "init.sql").read_text()
    mysql_readme = (DEPLOY / "mysql" / "README.md").read_text()
    router_host = site.bus.connect[0].split("/", 1)[1].rsplit(":", 1)[0]
    assert router_host in page
    for url, password_file in ((site.store.url, site.store.password_file),
                               (site.store.admin_url, site.store.admin_password_file)):  # fmt: skip
        parts = urlsplit(url)
        assert f"CREATE USER IF NOT EXISTS '{parts.username}'" in init
        assert parts.hostname in page and parts.hostname in mysql_readme
        assert password_file in page and password_file in mysql_readme
        assert "ssl_ca=" in parts.query
    assert site.ingest.udp_host not in ("0.0.0.0", "::")
    assert not any(ep.split("/", 1)[1].startswith("0.0.0.0") for ep in site.router.listen)


def test_every_unit_the_page_names_exists():
    page = (DEPLOY / "MULTI-HOST.md").read_text()
    named = set(re.findall(r"\broadtwin-([a-z]+(?:-[a-z]+)*)", page))
    units = {p.stem.removeprefix("roadtwin-") for p in (DEPLOY / "systemd").glob("*.service")}
    assert "plc-collector" in named
    assert named <= units
    assert "zenohd" not in page or "not on PyPI" in page
