"""What the twin store, the archiver, the statistics and the twin view share about the database.

Pure functions, standard library only (no driver): the UTC text of a ``t_ns`` (the ``t_utc``
column), the planned-axis columns of ``site_info``, the ``mysql://`` store URL parsed into
driver arguments, and :class:`BusGap` (a span lost on the bus, table bus_gap).
``roadtwin.twin_store.rows`` / ``.backend`` re-export them (their former home).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from urllib.parse import parse_qs, unquote, urlsplit

from roadtwin.errors import ConfigError

_EPOCH = _dt.datetime(1970, 1, 1)


@dataclass(frozen=True)
class BusGap:
    """Samples a recovering subscriber missed and the publisher's cache no longer held (issue
    22; roadtwin.bus ``on_miss``): a row of bus_gap (migration 0012), and the archiver's MCAP
    metadata record ``roadtwin.bus_gap``. Not a bus message: who lost them records it."""

    site: str
    service: str
    instance: str
    #: The key last received from that publisher (the subscription's wildcard if none yet).
    key_expr: str
    #: When the loss was noticed (ns since the epoch, this host's clock).
    t_ns: int
    samples: int

    def metadata(self) -> dict[str, str]:
        """The record as MCAP metadata (string values)."""
        return {"site": self.site, "service": self.service, "instance": self.instance,
                "key_expr": self.key_expr, "t_ns": str(self.t_ns), "samples": str(self.samples)}


def t_utc_text(t_ns: int) -> str:
    """UTC 'YYYY-MM-DD HH:MM:SS.ffffff' of ns since the epoch (floored to the microsecond).

    Integer arithmetic (no float): the microsecond is exact for any int64 t_ns.
    """
    return (_EPOCH + _dt.timedelta(microseconds=t_ns // 1000)).strftime("%Y-%m-%d %H:%M:%S.%f")


def axis_of_site(site_section: object, roadway: object = None) -> dict[str, object]:
    """Planned-axis columns of site_info: the site's roadway ([site.roadway]) from its first
    to its last centreline point (exact for a straight roadway; the chord of a bent one, whose
    points are in site_axis_point), else [site] axis_start_m / axis_end_m.

    u = plan-view unit vector (b - a)_xy / |(b - a)_xy|, grade = (b_z - a_z) / |(b - a)_xy|,
    heading = atan2(u_y, u_x). No axis configured: the site frame's x axis through the origin.
    The roadway's width, height and length (NULL without one).
    """
    import math

    a = tuple(getattr(site_section, "axis_start_m", ()) or ())
    b = tuple(getattr(site_section, "axis_end_m", ()) or ())
    axis_m = getattr(roadway, "axis_m", None)
    extra: dict[str, object] = {"roadway_width_m": None, "roadway_height_m": None,
                                "roadway_length_m": None}  # fmt: skip
    if axis_m is not None:
        a, b = tuple(map(float, axis_m[0])), tuple(map(float, axis_m[-1]))
        extra = {"roadway_width_m": float(roadway.width_m),  # type: ignore[attr-defined]
                 "roadway_height_m": float(roadway.height_m),  # type: ignore[attr-defined]
                 "roadway_length_m": float(roadway.length_m)}  # type: ignore[attr-defined]
        source = "site file" if len(axis_m) == 2 else f"site file chord ({len(axis_m)} pts)"
    elif not a:
        a, b, source = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), "site x axis"
    else:
        source = "site file"
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    h = math.hypot(dx, dy)
    return {
        "axis_x0_m": float(a[0]), "axis_y0_m": float(a[1]), "axis_z0_m": float(a[2]),
        "axis_ux": dx / h, "axis_uy": dy / h, "axis_grade": dz / h,
        "axis_heading_deg": math.degrees(math.atan2(dy, dx)), "axis_source": source, **extra,
    }  # fmt: skip


#: TLS options of a store URL's query (pymysql.connect keywords of the same name): file paths,
#: and ssl_verify_identity (true/false: the server certificate must name the URL's host).
MYSQL_TLS_PATHS = ("ssl_ca", "ssl_cert", "ssl_key")
MYSQL_TLS_FLAGS = ("ssl_verify_identity",)


def parse_mysql_url(url: str) -> dict[str, object]:
    """``mysql://user:pass@host:port/db[?ssl_ca=...]`` -> pymysql.connect keyword arguments.

    User and password are percent-decoded (a password with ``@`` is written ``%40``). TLS
    (for an account created ``REQUIRE SSL``, deploy/mysql/README.md): ``ssl_ca`` (the CA
    that signed the server's certificate; the connection is then TLS with the certificate
    verified), ``ssl_cert`` / ``ssl_key`` (a client certificate, for ``REQUIRE X509``),
    ``ssl_verify_identity=true`` (also check the host name). Any other query key: ConfigError.
    """
    parts = urlsplit(url)
    if parts.scheme not in ("mysql", "mysql+pymysql", "mariadb"):
        raise ConfigError(f"store URL {url!r}: scheme must be mysql://")
    db = parts.path.lstrip("/")
    if not parts.hostname or not db or "/" in db:
        raise ConfigError("store URL: expected mysql://user:pass@host:port/database")
    out: dict[str, object] = {
        "host": parts.hostname,
        "port": parts.port or 3306,
        "user": unquote(parts.username or ""),
        "password": unquote(parts.password or ""),
        "database": db,
    }
    for key, values in parse_qs(parts.query, keep_blank_values=True).items():
        value = values[-1]
        if key in MYSQL_TLS_PATHS and value:
            out[key] = value
        elif key in MYSQL_TLS_FLAGS and value in ("true", "false"):
            out[key] = value == "true"
        else:
            known = ", ".join(MYSQL_TLS_PATHS + MYSQL_TLS_FLAGS)
            raise ConfigError(f"store URL: query {key}={value!r} not understood (known: {known})")
    if ("ssl_cert" in out) != ("ssl_key" in out):
        raise ConfigError("store URL: ssl_cert and ssl_key go together")
    if "ssl_verify_identity" in out and "ssl_ca" not in out:
        raise ConfigError("store URL: ssl_verify_identity needs ssl_ca")
    return out
