"""Screening of a machine's PLC feed before the pose filter uses it (stateful, time passed in).

The PLC is never trusted blindly. Each sample's two channel groups are screened separately:

- inclinometer (``inclinometer_pitch_deg``, ``inclinometer_roll_deg``);
- tracks (``track_left_speed_mps``, ``track_right_speed_mps``).

A group of a sample is refused, with a reason (a flag of the pose), when

- ``plc_out_of_range``: a value is not a finite number, or |pitch|, |roll| > INCLINOMETER_RANGE_DEG
  (a roadheader works on grades of at most ~25 deg; beyond, the sensor is broken or unmounted),
  or |track speed| > TRACK_SPEED_RANGE_MPS;
- ``plc_jump``: it changed faster than a roadheader can (|d angle / dt| > INCLINOMETER_MAX_RATE_DEG_S,
  |d speed / dt| > TRACK_MAX_ACCEL_MPS2) since the last accepted value; the group then stays
  refused for JUMP_HOLD_S and until two consecutive samples agree again (a feed that jumped
  once is suspect until it is steady);
- ``plc_out_of_order``: the sample is not newer than the last one;
- ``plc_bad_quality``: the PLC or OPC UA marked the sample bad.

A feed whose last accepted sample is older than STALE_S at the time of a pose is
``plc_stale`` (`stale`): the pose is computed without it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

#: PLC variable names (DESIGN.md, PLC.csv).
PITCH = "inclinometer_pitch_deg"
ROLL = "inclinometer_roll_deg"
LEFT = "track_left_speed_mps"
RIGHT = "track_right_speed_mps"

INCLINOMETER_RANGE_DEG = 30.0
TRACK_SPEED_RANGE_MPS = 1.0
#: The body tilts by a few degrees per second at most (tramming over a step).
INCLINOMETER_MAX_RATE_DEG_S = 5.0
#: A crawler reaches its tramming speed (~0.15 m/s) in no less than ~0.3 s.
TRACK_MAX_ACCEL_MPS2 = 0.5
JUMP_HOLD_S = 2.0
#: Two samples agree when the rate between them is within the bounds above.
STALE_S = 1.0

REASONS = ("plc_out_of_range", "plc_jump", "plc_out_of_order", "plc_bad_quality")


@dataclass
class _Group:
    names: tuple[str, str]
    value_range: float
    max_rate: float
    last_t_s: float = float("nan")
    last: tuple[float, float] | None = None
    hold_until_s: float = float("-inf")
    steady: bool = True
    accepted_t_s: float = float("nan")


@dataclass
class ScreenResult:
    """inclinometer (pitch, roll) deg or None; tracks (left, right) m/s or None; flags."""

    inclinometer: tuple[float, float] | None
    tracks: tuple[float, float] | None
    flags: list[str] = field(default_factory=list)


class PlcScreen:
    """Screens the samples of one machine's PLC (module docstring). Counters per reason."""

    def __init__(self) -> None:
        self.groups = {
            "inclinometer": _Group((PITCH, ROLL), INCLINOMETER_RANGE_DEG,
                                   INCLINOMETER_MAX_RATE_DEG_S),
            "tracks": _Group((LEFT, RIGHT), TRACK_SPEED_RANGE_MPS, TRACK_MAX_ACCEL_MPS2),
        }  # fmt: skip
        self.counters: dict[str, int] = {r: 0 for r in REASONS}
        self.counters["accepted"] = 0
        self.last_t_s = float("nan")

    def _screen(self, g: _Group, t_s: float, values: Mapping[str, object]) -> tuple[
            tuple[float, float] | None, str | None]:  # fmt: skip
        if g.names[0] not in values and g.names[1] not in values:
            return None, None
        raw = [values.get(n) for n in g.names]
        vals: list[float] = []
        for v in raw:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                return None, "plc_out_of_range"
            vals.append(float(v))
        if any(abs(v) > g.value_range for v in vals):
            return None, "plc_out_of_range"
        pair = (vals[0], vals[1])
        prev, prev_t = g.last, g.last_t_s
        g.last, g.last_t_s = pair, t_s
        if prev is not None and t_s > prev_t:
            rate = max(abs(a - b) for a, b in zip(pair, prev, strict=True)) / (t_s - prev_t)
            if rate > g.max_rate:
                g.hold_until_s = t_s + JUMP_HOLD_S
                g.steady = False
                return None, "plc_jump"
            g.steady = True
        if t_s < g.hold_until_s or not g.steady:
            return None, "plc_jump"
        g.accepted_t_s = t_s
        return pair, None

    def take(self, t_s: float, values: Mapping[str, object], bad: bool = False) -> ScreenResult:
        """Screen one sample at t_s (s) with its variable values."""
        flags: list[str] = []
        if math.isfinite(self.last_t_s) and t_s <= self.last_t_s:
            self.counters["plc_out_of_order"] += 1
            return ScreenResult(None, None, ["plc_out_of_order"])
        self.last_t_s = t_s
        if bad:
            self.counters["plc_bad_quality"] += 1
            return ScreenResult(None, None, ["plc_bad_quality"])
        out: dict[str, tuple[float, float] | None] = {}
        for name, g in self.groups.items():
            pair, why = self._screen(g, t_s, values)
            out[name] = pair
            if why is not None:
                self.counters[why] += 1
                if why not in flags:
                    flags.append(why)
        if out["inclinometer"] is not None or out["tracks"] is not None:
            self.counters["accepted"] += 1
        return ScreenResult(out["inclinometer"], out["tracks"], flags)

    def stale(self, group: str, t_s: float) -> bool:
        """True when ``group`` was accepted once but not within STALE_S before t_s."""
        acc = self.groups[group].accepted_t_s
        return math.isfinite(acc) and t_s - acc > STALE_S

    def seen(self, group: str) -> bool:
        return math.isfinite(self.groups[group].accepted_t_s)
