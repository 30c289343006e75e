"""Grafana's MySQL data-source query expansion, for testing dashboard SQL on a real server.

Two steps, as in Grafana:
1. the frontend interpolates template variables (``$name``, ``${name}``, ``[[name]]``) and
   ``$__interval`` / ``$__interval_ms``: a single-valued variable is inserted as is with ``'``
   doubled; a multi-value or include-all variable as ``'v1','v2'`` (SQL data sources'
   interpolateVariable / quoteLiteral);
2. the backend expands the macros, grafana/grafana pkg/tsdb/mysql/macros.go: the regex
   ``\\$([_a-zA-Z0-9]+)\\(([^\\)]*)\\)``, arguments split on ``,`` and trimmed of spaces;
   ``$__timeFilter(c)`` -> ``c BETWEEN FROM_UNIXTIME(from) AND FROM_UNIXTIME(to)``,
   ``$__timeFrom()`` / ``$__timeTo()`` -> ``FROM_UNIXTIME(s)``, ``$__timeGroup(c, '5m')`` ->
   ``UNIX_TIMESTAMP(c) DIV 300 * 300``, ``$__timeGroupAlias`` adds ``AS "time"``,
   ``$__unixEpochFilter``, ``$__unixEpochNanoFilter``/``From``/``To``, ``$__unixEpochGroup``.
   Times are whole seconds (Go's Unix()); FROM_UNIXTIME is evaluated in the session time zone,
   which the provisioned data source sets to +00:00.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

_MACRO = re.compile(r"\$([_a-zA-Z0-9]+)\(([^\)]*)\)")
_UNITS = {"ms": 0.001, "s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800, "y": 31536000}


def parse_interval(text: str) -> float:
    """Seconds of a Grafana interval ('10s', '5m', '1h', '1d'; gtime.ParseInterval)."""
    m = re.fullmatch(r"(\d+)(ms|s|m|h|d|w|y)", text.strip().strip("'\""))
    if not m:
        raise ValueError(f"error parsing interval {text}")
    return int(m.group(1)) * _UNITS[m.group(2)]


def _quote(v: str) -> str:
    return "'" + v.replace("'", "''") + "'"


def interpolate_variables(
    sql: str, variables: Mapping[str, str | Sequence[str]], interval: str = "1s"
) -> str:
    sql = sql.replace("$__interval_ms", str(int(parse_interval(interval) * 1000)))
    sql = sql.replace("$__interval", interval)

    def value(name: str) -> str:
        v = variables[name]
        if isinstance(v, str):
            return v.replace("'", "''")
        return ",".join(_quote(x) for x in v)

    for name in sorted(variables, key=len, reverse=True):
        sql = sql.replace("${" + name + "}", value(name)).replace(f"[[{name}]]", value(name))
        sql = re.sub(r"\$" + re.escape(name) + r"\b", lambda _m, n=name: value(n), sql)
    return sql


def expand_macros(sql: str, t_from_s: int, t_to_s: int) -> str:
    def macro(m: re.Match[str]) -> str:
        name = m.group(1)
        args = [a.strip(" ") for a in m.group(2).split(",")]
        if name in ("__time", "__timeEpoch"):
            return f"UNIX_TIMESTAMP({args[0]}) as time_sec"
        if name == "__timeFilter":
            return f"{args[0]} BETWEEN FROM_UNIXTIME({t_from_s}) AND FROM_UNIXTIME({t_to_s})"
        if name == "__timeFrom":
            return f"FROM_UNIXTIME({t_from_s})"
        if name == "__timeTo":
            return f"FROM_UNIXTIME({t_to_s})"
        if name in ("__timeGroup", "__timeGroupAlias"):
            if len(args) < 2:
                raise ValueError(f"macro {name} needs time column and interval")
            s = parse_interval(args[1])
            out = f"UNIX_TIMESTAMP({args[0]}) DIV {s:.0f} * {s:.0f}"
            return out + ' AS "time"' if name.endswith("Alias") else out
        if name == "__unixEpochFilter":
            return f"{args[0]} >= {t_from_s} AND {args[0]} <= {t_to_s}"
        if name == "__unixEpochNanoFilter":
            return f"{args[0]} >= {t_from_s * 10**9} AND {args[0]} <= {t_to_s * 10**9}"
        if name == "__unixEpochNanoFrom":
            return str(t_from_s * 10**9)
        if name == "__unixEpochNanoTo":
            return str(t_to_s * 10**9)
        if name in ("__unixEpochGroup", "__unixEpochGroupAlias"):
            s = parse_interval(args[1])
            out = f"{args[0]} DIV {s:g} * {s:g}"
            return out + ' AS "time"' if name.endswith("Alias") else out
        raise ValueError(f"unknown macro {name}")

    return _MACRO.sub(macro, sql)


def expand(
    sql: str, variables: Mapping[str, str | Sequence[str]], t_from_s: int, t_to_s: int,
    interval: str = "1s",
) -> str:  # fmt: skip
    """The SQL Grafana's MySQL data source sends for a panel target."""
    out = expand_macros(interpolate_variables(sql, variables, interval), t_from_s, t_to_s)
    if "$" in out.replace("'$", ""):
        raise ValueError(f"unexpanded $ in {out!r}")
    return out
