"""X.509 pieces shared by the site's certificate makers (bus: roadtwin.bus_pki; OPC UA:
roadtwin.plc.certs; the twin view's TLS: roadtwin.dashboard.provision)."""

from __future__ import annotations

import ipaddress
from collections.abc import Sequence

from cryptography import x509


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
