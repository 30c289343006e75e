"""Alarms of the twin view (ISA-18.2 / IEC 62682 in spirit): evaluated on the server, from the
PLC's values and the machine's limits, acknowledged and shelved by logged-in operators.

Every alarm has a priority, a cause and an expected response (:data:`DEFINITIONS`); its state
follows ISA-18.2: normal -> active unacknowledged -> (ack) active acknowledged -> (clear)
normal; a clear before the ack leaves it "returned unacknowledged" until acknowledged. A
shelved alarm is left out of the summary until its shelve ends (at most
``[dashboard] alarm_shelve_max_s``). Every transition is an event (raise, clear, ack, shelve,
unshelve) with the operator and reason of an action: the audit, stored in ``alarm_event``
(migration 0009, :class:`AlarmStore`) and kept for the page's event log.

Sources, per machine:

- ``estop``, ``fault``, ``methane``, ``hydraulic``, ``oil``: a PlcSample's values against
  ``[plc.commands] methane_limit_pct`` and the variables' ``alarm_high``
  (:mod:`roadtwin.plc_variables`);
- ``plc_comm``: the PLC link is down (plc-collector's Health: ``<machine>.link_up`` 0) or the
  machine's PLC data are older than ``[dashboard] plc_stale_after_s`` (a machine with a PLC
  and no data yet: after that long from the start, not at the collector's first Health). It *suppresses* the
  PLC-value alarms: while the link is down their values are unknown, so they are neither
  raised nor cleared (one alarm for one cause, not twenty);
- ``pose_stale``: the machine's pose is older than ``[dashboard] stale_after_s`` (data time);
- ``off_course``: the guidance transverse offset is out of tolerance.

Thread-safe: the bus callbacks, the tick and the HTTP handlers call it; ``on_change`` is
called (outside the lock) with the new summary after any transition.
"""

from __future__ import annotations

import logging
import queue
import sqlite3
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from roadtwin import plc_variables as pv
from roadtwin.constants import NS_PER_S

_log = logging.getLogger(__name__)

PRIORITIES = ("high", "medium", "low")
#: Deadbands (ISA-18.2: no chattering alarm): a limit alarm clears only below (1 - this) x its
#: limit; off course only back within (1 - this) x the tolerance.
LIMIT_DEADBAND = 0.05
#: The flag of plc-collector's outage sample (roadtwin.plc.client.FLAG_NO_COMMUNICATION).
NO_COMMUNICATION_FLAG = "no_communication"
TOLERANCE_DEADBAND = 0.2
ACTIONS = ("ack", "shelve", "unshelve")


@dataclass(frozen=True)
class Definition:
    code: str
    priority: str
    title: str
    response: str
    #: Comes from the PLC's values (suppressed while the PLC link is down).
    plc_value: bool = False


DEFINITIONS: dict[str, Definition] = {d.code: d for d in (
    Definition("estop", "high", "Emergency stop engaged",
               "Find why it was pressed; clear the area before it is released.", True),
    Definition("methane", "high", "Methane above its limit",
               "Stop cutting, increase ventilation; withdraw if it keeps rising.", True),
    Definition("fault", "medium", "Machine fault",
               "Read the fault code on the machine, remove the cause, acknowledge it.", True),
    Definition("hydraulic", "medium", "Hydraulic pressure high",
               "Reduce the cutting load; check the relief valve.", True),
    Definition("oil", "medium", "Hydraulic oil temperature high",
               "Reduce the load; check the oil cooler and its water.", True),
    Definition("plc_comm", "medium", "PLC communication lost",
               "PLC values are unknown: check the PLC link and plc-collector."),
    Definition("pose_stale", "medium", "Position data stale",
               "Do not steer by the screen; check the positioning system."),
    Definition("off_course", "low", "Off course (transverse offset out of tolerance)",
               "Steer back towards the axis."),
)}  # fmt: skip


@dataclass
class Alarm:
    machine: str
    code: str
    active: bool = False
    acked: bool = True
    message: str = ""
    raised_ns: int = 0
    cleared_ns: int = 0
    acked_ns: int = 0
    acked_by: str = ""
    shelved_until_ns: int = 0
    shelved_by: str = ""
    shelve_reason: str = ""

    @property
    def definition(self) -> Definition:
        return DEFINITIONS[self.code]

    def in_summary(self) -> bool:
        return self.active or not self.acked

    def to_dict(self, now_ns: int) -> dict[str, Any]:
        d = self.definition
        return {"machine": self.machine, "alarm": self.code, "priority": d.priority,
                "title": d.title, "response": d.response, "message": self.message,
                "active": self.active, "acked": self.acked,
                "state": ("active" if self.active else "returned") + ("" if self.acked else "_unacked"),
                "raised_ns": self.raised_ns, "cleared_ns": self.cleared_ns or None,
                "acked_ns": self.acked_ns or None, "acked_by": self.acked_by or None,
                "shelved": self.shelved_until_ns > now_ns,
                "shelved_until_ns": self.shelved_until_ns or None,
                "shelved_by": self.shelved_by or None, "shelve_reason": self.shelve_reason}  # fmt: skip


@dataclass
class _Machine:
    plc_t_ns: int = 0
    link_up: bool | None = None
    pose_t_ns: int = 0


class AlarmError(ValueError):
    """An operator action that cannot apply (no such alarm, bad shelve time)."""


@dataclass
class AlarmEngine:
    site: str
    machines: tuple[str, ...]
    methane_limit_pct: float
    pose_stale_s: float
    plc_stale_s: float
    shelve_max_s: float = 3600.0
    log_events: int = 200
    #: Machines that have a PLC (plc_comm is only raised for them).
    plc_machines: tuple[str, ...] = ()
    on_event: Callable[[dict[str, Any]], None] | None = None
    on_change: Callable[[dict[str, Any]], None] | None = None
    clock_ns: Callable[[], int] = field(default=lambda: 0)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._alarms: dict[tuple[str, str], Alarm] = {
            (m, c): Alarm(m, c) for m in self.machines for c in DEFINITIONS}  # fmt: skip
        self._state = {m: _Machine() for m in self.machines}
        self._events: deque[dict[str, Any]] = deque(maxlen=self.log_events)
        self._pending: list[dict[str, Any]] = []
        #: Start of the engine: a PLC link not up yet is given plc_stale_s to come up (the
        #: collector's first Health, before it connected, is not an alarm at every start).
        self._t0_ns = self.clock_ns()

    # ------------------------------------------------------------ transitions (lock held)

    def _event(self, a: Alarm, event: str, t_ns: int, operator: str = "", reason: str = "") -> None:
        ev = {"site": self.site, "machine": a.machine, "alarm": a.code, "t_ns": t_ns,
              "event": event, "priority": a.definition.priority,
              "message": a.message or a.definition.title, "operator": operator, "reason": reason}  # fmt: skip
        self._events.append(ev)
        self._pending.append(ev)

    def _over(self, machine: str, code: str, value: float, limit: float, deadband: float) -> bool:
        """value above limit, or still above (1 - deadband) x limit while the alarm is on."""
        if self._alarms[(machine, code)].active:
            return value > limit * (1.0 - deadband)
        return value > limit

    def _set(self, machine: str, code: str, active: bool, message: str, t_ns: int) -> None:
        a = self._alarms[(machine, code)]
        if active and not a.active:
            a.active, a.acked, a.message = True, False, message
            a.raised_ns, a.cleared_ns, a.acked_ns, a.acked_by = t_ns, 0, 0, ""
            self._event(a, "raise", t_ns)
            _log.warning("alarm %s %s raised: %s", machine, code, message)
        elif active:
            a.message = message
        elif a.active:
            a.active, a.cleared_ns = False, t_ns
            self._event(a, "clear", t_ns)
            _log.info("alarm %s %s cleared", machine, code)

    def _flush(self) -> None:
        """Hand the new events to the store and the new summary to the page (lock released)."""
        with self._lock:
            events, self._pending = self._pending, []
        if not events:
            return
        for ev in events:
            if self.on_event is not None:
                self.on_event(ev)
        if self.on_change is not None:
            self.on_change(self.snapshot())

    # ------------------------------------------------------------ sources

    def on_plc(self, machine: str, t_ns: int, values: dict[str, Any], flags: list[str]) -> None:
        if machine not in self._state:
            return
        now = self.clock_ns()
        with self._lock:
            st = self._state[machine]
            if NO_COMMUNICATION_FLAG in flags:  # plc-collector's outage sample: no values
                st.link_up = False
                self._set(machine, "plc_comm", True, "no communication (plc-collector)", now)
            else:
                st.link_up = True  # a sample is a link
                st.plc_t_ns = max(st.plc_t_ns, t_ns)
            if not self._plc_down(machine, now):
                self._set(machine, "plc_comm", False, "", now)
                self._plc_values(machine, values, flags, now)
        self._flush()

    def _plc_values(self, machine: str, v: dict[str, Any], flags: list[str], now: int) -> None:
        bad = {f.split(":")[1] for f in flags if f.count(":") >= 2 and f.startswith("bad")}

        def num(name: str) -> float | None:
            x = v.get(name)
            return float(x) if isinstance(x, int | float) and not isinstance(x, bool) \
                and name not in bad else None  # fmt: skip

        if "emergency_stop" in v and "emergency_stop" not in bad:
            self._set(machine, "estop", v["emergency_stop"] is True, "emergency stop engaged", now)
        code = num("fault_code")
        if code is not None:
            self._set(machine, "fault", code != 0, f"fault code {int(code)}", now)
        ch4 = num("methane_pct")
        if ch4 is not None:
            self._set(machine, "methane", self._over(machine, "methane", ch4,
                                                     self.methane_limit_pct, LIMIT_DEADBAND),
                      f"methane {ch4:.2f} % (limit {self.methane_limit_pct:g} %)", now)  # fmt: skip
        for code_, name in (("hydraulic", "hydraulic_pressure_mpa"), ("oil", "oil_temperature_c")):
            x, var = num(name), pv.BY_NAME[name]
            if x is not None and var.alarm_high is not None:
                unit = var.unit.display if var.unit else ""
                self._set(machine, code_, self._over(machine, code_, x, var.alarm_high,
                                                     LIMIT_DEADBAND),
                          f"{var.label} {x:.1f} {unit} (limit {var.alarm_high:g} {unit})", now)  # fmt: skip

    def on_link(self, machine: str, up: bool) -> None:
        """plc-collector's Health says the machine's PLC link is up / down."""
        if machine not in self._state:
            return
        with self._lock:
            self._state[machine].link_up = up
            self._check_comm(machine, self.clock_ns())
        self._flush()

    def on_pose(self, machine: str, t_ns: int, guidance: dict[str, Any] | None) -> None:
        if machine not in self._state:
            return
        now = self.clock_ns()
        with self._lock:
            st = self._state[machine]
            if t_ns < st.pose_t_ns:
                return
            st.pose_t_ns = t_ns
            fresh = now - t_ns <= self.pose_stale_s * NS_PER_S
            self._set(machine, "pose_stale", not fresh,
                      f"pose {(now - t_ns) / NS_PER_S:.1f} s old", now)  # fmt: skip
            if guidance is not None and fresh:
                e, tol = guidance["transverse_m"], guidance["transverse_tol_m"]
                self._set(machine, "off_course",
                          self._over(machine, "off_course", abs(e), tol, TOLERANCE_DEADBAND),
                          f"transverse {e:+.2f} m (tolerance ±{tol:g} m)", now)  # fmt: skip
        self._flush()

    def _plc_down(self, machine: str, now: int) -> bool:
        st = self._state[machine]
        limit = self.plc_stale_s * NS_PER_S
        if st.plc_t_ns == 0:  # no PLC data yet: down once the start-up grace is over
            return machine in self.plc_machines and now - self._t0_ns > limit
        return st.link_up is False or now - st.plc_t_ns > limit

    def _check_comm(self, machine: str, now: int) -> None:
        if machine not in self.plc_machines and self._state[machine].plc_t_ns == 0:
            return
        st = self._state[machine]
        down = self._plc_down(machine, now)
        why = ("link down (plc-collector)" if st.link_up is False
               else "no PLC data since the start" if st.plc_t_ns == 0
               else f"no PLC data for {(now - st.plc_t_ns) / NS_PER_S:.0f} s")  # fmt: skip
        self._set(machine, "plc_comm", down, why, now)

    def tick(self) -> None:
        """Time-driven alarms (data stale) and shelves that ended."""
        now = self.clock_ns()
        with self._lock:
            for m, st in self._state.items():
                self._check_comm(m, now)
                if st.pose_t_ns and now - st.pose_t_ns > self.pose_stale_s * NS_PER_S:
                    self._set(m, "pose_stale", True,
                              f"no pose for {(now - st.pose_t_ns) / NS_PER_S:.0f} s", now)  # fmt: skip
            for a in self._alarms.values():
                if a.shelved_until_ns and a.shelved_until_ns <= now:
                    a.shelved_until_ns, a.shelved_by, a.shelve_reason = 0, "", ""
                    self._event(a, "unshelve", now, "", "shelve ended")
        self._flush()

    # ------------------------------------------------------------ operator actions

    def act(self, machine: str, code: str, action: str, operator: str, reason: str = "",
            shelve_s: float = 0.0) -> dict[str, Any]:  # fmt: skip
        """Acknowledge, shelve (for shelve_s, with a reason) or unshelve; audited."""
        a = self._alarms.get((machine, code))
        if a is None or action not in ACTIONS:
            raise AlarmError(f"no alarm {machine}:{code} or action {action!r}")
        now = self.clock_ns()
        with self._lock:
            if action == "ack":
                if a.acked:
                    raise AlarmError(f"{machine}:{code} is not waiting for an acknowledgement")
                a.acked, a.acked_ns, a.acked_by = True, now, operator
                self._event(a, "ack", now, operator, reason)
            elif action == "shelve":
                if not (0 < shelve_s <= self.shelve_max_s) or not reason.strip():
                    raise AlarmError(f"a shelve needs a reason and 0 < shelve_s <= "
                                     f"{self.shelve_max_s:g}")  # fmt: skip
                a.shelved_until_ns = now + int(shelve_s * NS_PER_S)
                a.shelved_by, a.shelve_reason = operator, reason
                self._event(a, "shelve", now, operator, f"{reason} ({shelve_s:g} s)")
            else:
                if not a.shelved_until_ns:
                    raise AlarmError(f"{machine}:{code} is not shelved")
                a.shelved_until_ns, a.shelved_by, a.shelve_reason = 0, "", ""
                self._event(a, "unshelve", now, operator, reason)
            out = a.to_dict(now)
        _log.info("alarm %s %s %s by %s (%s)", machine, code, action, operator, reason)
        self._flush()
        return out

    # ------------------------------------------------------------ views

    def snapshot(self) -> dict[str, Any]:
        """{summary: active/unacked, not shelved, by priority then newest; shelved; events}."""
        now = self.clock_ns()
        with self._lock:
            shown = [a for a in self._alarms.values() if a.in_summary()]
            summary = [a.to_dict(now) for a in shown if a.shelved_until_ns <= now]
            shelved = [a.to_dict(now) for a in self._alarms.values() if a.shelved_until_ns > now]
            events = list(self._events)
        summary.sort(key=lambda d: (PRIORITIES.index(d["priority"]), -d["raised_ns"]))
        return {"summary": summary, "shelved": shelved, "events": events[::-1], "now_ns": now}


class AlarmStore:
    """Writes alarm events to the store's ``alarm_event`` table (migration 0009) on its own
    thread: a slow or absent database never holds up the bus. Counted: ``alarms.stored``,
    ``alarms.store_errors`` (the event stays in the page's log)."""

    COLUMNS = ("site", "machine", "alarm", "t_ns", "event", "t_utc", "priority", "message",
               "operator", "reason")  # fmt: skip

    def __init__(self, count: Callable[[str], None], *, sqlite_path: str = "",
                 mysql_url: str = "") -> None:  # fmt: skip
        self.count = count
        self.sqlite_path = sqlite_path
        self.mysql_url = mysql_url
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=10_000)
        self._thread = threading.Thread(target=self._run, name="alarm-store", daemon=True)
        self._thread.start()

    def put(self, event: dict[str, Any]) -> None:
        try:
            self._queue.put_nowait(event)
        except queue.Full:
            self.count("alarms.store_errors")

    def close(self, timeout_s: float = 5.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout_s)

    @staticmethod
    def row(ev: dict[str, Any]) -> tuple[Any, ...]:
        from roadtwin.store.common import t_utc_text

        return (ev["site"], ev["machine"], ev["alarm"], ev["t_ns"], ev["event"],
                t_utc_text(ev["t_ns"]), ev["priority"], ev["message"][:1024],
                ev["operator"][:64], ev["reason"][:1024])  # fmt: skip

    def _run(self) -> None:
        while True:
            ev = self._queue.get()
            if ev is None:
                return
            batch = [ev]
            while not self._queue.empty() and len(batch) < 500:
                nxt = self._queue.get_nowait()
                if nxt is None:
                    self._write(batch)
                    return
                batch.append(nxt)
            self._write(batch)

    def _write(self, batch: list[dict[str, Any]]) -> None:
        rows = [self.row(ev) for ev in batch]
        try:
            if self.mysql_url:
                self._mysql(rows)
            elif self.sqlite_path:
                self._sqlite(rows)
            else:
                return
        except Exception as exc:  # a database error of any driver: counted, logged
            for _ in rows:
                self.count("alarms.store_errors")
            _log.warning("dashboard: alarm events not stored: %s", exc)
        else:
            for _ in rows:
                self.count("alarms.stored")

    def _sqlite(self, rows: list[tuple[Any, ...]]) -> None:
        if not Path(self.sqlite_path).exists():
            raise OSError(f"{self.sqlite_path} does not exist (no twin-store yet)")
        conn = sqlite3.connect(self.sqlite_path, timeout=10.0)
        try:
            with conn:
                conn.executemany(f"INSERT OR IGNORE INTO alarm_event ({', '.join(self.COLUMNS)})"
                                 f" VALUES ({', '.join('?' * len(self.COLUMNS))})", rows)  # fmt: skip
        finally:
            conn.close()

    def _mysql(self, rows: list[tuple[Any, ...]]) -> None:
        import pymysql

        from roadtwin.store.common import parse_mysql_url

        conn = pymysql.connect(**parse_mysql_url(self.mysql_url), charset="utf8mb4",  # type: ignore[arg-type]
                               connect_timeout=5, write_timeout=10, autocommit=True)  # fmt: skip
        try:
            with conn.cursor() as cur:
                cur.executemany(f"INSERT IGNORE INTO alarm_event ({', '.join(self.COLUMNS)})"
                                f" VALUES ({', '.join(['%s'] * len(self.COLUMNS))})", rows)  # fmt: skip
        finally:
            conn.close()


def read_events(sqlite_path: str) -> list[dict[str, Any]]:
    """Every stored alarm event of a SQLite store, oldest first (tests, tools)."""
    conn = sqlite3.connect(f"file:{sqlite_path}?mode=ro", uri=True)
    try:
        cur = conn.execute(f"SELECT {', '.join(AlarmStore.COLUMNS)} FROM alarm_event ORDER BY t_ns")
        return [dict(zip(AlarmStore.COLUMNS, r, strict=True)) for r in cur.fetchall()]
    finally:
        conn.close()


__all__ = ["DEFINITIONS", "Alarm", "AlarmEngine", "AlarmError", "AlarmStore", "read_events"]
