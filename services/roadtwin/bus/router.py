"""The zenoh router of a site: ``roadtwin service router``.

A zenoh session in router mode listening on ``[bus.router] listen`` (SiteConfig.router); every
service connects to it as a client. Its zenoh configuration is the site's (issue 13):
``[bus.router] config_file`` (any zenoh JSON5 config) first, then the listen endpoints,
``[bus.tls]`` (TLS, mutual TLS), ``[bus.router] users_file`` (user/password) and, with
``[bus.router] access_control = true``, the access-control policy generated from the site
(:func:`roadtwin.bus.acl.router_config`; ``roadtwin acl`` prints it). It publishes its own Health on
``roadtwin/<site>/health/router/main`` every ``health_interval_s`` and stops cleanly on
SIGINT/SIGTERM (final "stopping" heartbeat, session closed).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from roadtwin.bus.session import Bus
from roadtwin.constants import DEFAULT_HEALTH_INTERVAL_S
from roadtwin.errors import ConfigError
from roadtwin.services import Heartbeat, bus_counters, stop_on_signals

_log = logging.getLogger(__name__)

SERVICE = "router"
INSTANCE = "main"


def main(
    site_config: Any,
    *,
    stop: threading.Event | None = None,
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S,
    ready: Callable[[Bus], None] | None = None,
) -> int:
    """Run the router until SIGINT/SIGTERM (or ``stop``); returns 0.

    ready: called with the open router Bus once it listens (tests).
    """
    from roadtwin.bus.acl import router_config

    cfg = router_config(site_config)
    if not health_interval_s > 0:
        raise ConfigError("router: health_interval_s must be > 0")
    stop = stop if stop is not None else threading.Event()
    with stop_on_signals(stop, SERVICE), Bus(cfg) as bus:
        beat = Heartbeat(site_config.name, SERVICE, INSTANCE, bus.put, lambda: bus_counters(bus))
        _log.info("%s: listening on %s (access control %s)", SERVICE, ", ".join(cfg.listen),
                  "generated from the site" if site_config.acl.enabled else "from the config "
                  "file" if cfg.config_file else "off")  # fmt: skip
        beat.emit("starting")
        if ready is not None:
            ready(bus)
        while not stop.wait(health_interval_s):
            beat.emit("ok")
        beat.emit("stopping")
        _log.info("%s: stopped", SERVICE)
    return 0


if __name__ == "__main__":  # python -m roadtwin.bus.router [SITE.toml]
    import sys

    from roadtwin.services import run_service

    sys.exit(run_service(SERVICE, sys.argv[1] if len(sys.argv) > 1 else None))
