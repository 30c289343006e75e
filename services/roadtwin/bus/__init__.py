"""The bus: zenoh sessions with typed publish/subscribe, and what configures and guards them.

- :mod:`~roadtwin.bus.session`: :class:`Bus`, the typed publishers and subscribers, recovery
  (zenoh); its names are this package's (``from roadtwin.bus import Bus``), imported on first
  use, so that :mod:`~roadtwin.bus.config` loads without zenoh;
- :mod:`~roadtwin.bus.config`: ``BusConfig``, ``TlsConfig``, ``AuthConfig`` (the site file's
  ``[bus]``; no zenoh);
- :mod:`~roadtwin.bus.anchor_keys`: the UDP anchors' keys files;
- :mod:`~roadtwin.bus.acl`: the router's identities and access control, from the site file;
- :mod:`~roadtwin.bus.router`: ``roadtwin service router``;
- :mod:`~roadtwin.bus.status`: ``roadtwin status`` (who is on the bus, their Health).
"""

from __future__ import annotations

import importlib
from typing import Any

#: The modules of this package: never looked up in the session (``from roadtwin.bus import
#: config`` must not import zenoh).
_SUBMODULES = frozenset({"session", "config", "anchor_keys", "acl", "router", "status"})


def __getattr__(name: str) -> Any:
    """A name of :mod:`roadtwin.bus.session` (zenoh is imported here, on first use)."""
    if name.startswith("__") or name in _SUBMODULES:
        raise AttributeError(f"module 'roadtwin.bus' has no attribute {name!r}")
    session = importlib.import_module("roadtwin.bus.session")
    try:
        return getattr(session, name)
    except AttributeError:
        raise AttributeError(f"module 'roadtwin.bus' has no attribute {name!r}") from None
