"""The router service on a real loopback port: clients meet through it, it sends Health."""

from __future__ import annotations

import threading
import tomllib
from importlib import resources

import pytest

from netutil import free_port, until, until_matched
from roadtwin.bus import Bus, BusConfig
from roadtwin.bus.router import main
from roadtwin.config import SiteConfig, parse_site
from roadtwin.errors import ConfigError
from roadtwin.messages import Health, Message, TagFix

pytestmark = pytest.mark.integration

LIVENESS_S = 20.0  # bound for things to happen at all, not a speed assertion


def site_on(port: int) -> SiteConfig:
    text = resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")
    data = tomllib.loads(text)
    data["bus"]["connect"] = [f"tcp/127.0.0.1:{port}"]
    data["bus"]["router"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    return parse_site(data, "test-site")



def test_router_links_clients_and_publishes_health(main_thread):
    site = site_on(free_port())
    router = main_thread(main, site, health_interval_s=0.2).start()
    try:
        assert router.ready.wait(LIVENESS_S)
        got: list[Message] = []
        with Bus(site.bus) as a, Bus(site.bus) as b:
            b.subscribe(f"roadtwin/{site.name}/**", lambda k, m: got.append(m))
            fix = TagFix(site=site.name, tag="E", seq=1, t_ns=5, x_m=1.0, y_m=2.0, z_m=0.5,
                         cov_m2=[1e-4, 0, 0, 1e-4, 0, 1e-4], solver="chan", filter="none",
                         n_anchors=4, residual_m=0.0)  # fmt: skip
            pub = a.publisher(fix.key(), TagFix)
            until_matched([pub])  # the subscription has reached the router
            pub.put(fix)
            until(lambda: fix in got, "fix did not cross the router")
            until(lambda: any(isinstance(m, Health) and m.service == "router" for m in got),
                  "no router heartbeat")  # fmt: skip
            beat = next(m for m in got if isinstance(m, Health))
            assert beat.key() == f"roadtwin/{site.name}/health/router/main"
            assert beat.status in ("ok", "starting")
    finally:
        router.close(LIVENESS_S)
    assert router.rc == 0


def test_router_needs_listen_endpoints():
    site = site_on(free_port())
    no_router = SiteConfig(**{**site.__dict__, "router": None})
    with pytest.raises(ConfigError, match=r"bus\.router"):
        main(no_router, stop=threading.Event())


def test_client_without_router_is_a_bus_error():
    from roadtwin.bus import BusError

    site = site_on(free_port())
    with pytest.raises(BusError):
        Bus(BusConfig(mode="client", connect=site.bus.connect)).open()
