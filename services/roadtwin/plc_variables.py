"""The variables of a roadheader controller: PlcSample names, units, ranges, where they live.

The name of a variable is the key in ``PlcSample.values`` and the ``MachineCommand.target`` of
a writable one; its unit is in the name (``*_a`` ampere, ``*_kw``, ``*_rpm``, ``*_deg``,
``*_mps`` metre per second, ``*_mpa``, ``*_c`` degree Celsius, ``*_pct`` percent by volume).

Two address-space layouts of the simulator (``[plc.sim] layout``), so that the collector is
tested against a layout it was not written for:

- ``default``: namespace ``urn:roadtwin:plc-sim`` (index 2), one object per machine
  ``Objects/<machine>`` with folders (Cutter, Boom, ...), string NodeIds
  ``ns=2;s=<machine>.<Folder>.<Leaf>`` (what :func:`default_nodes` maps).
- ``vendor``: a vendor namespace registered after another one (index 3), flat objects
  ``Objects/Controller_<machine>`` whose variables carry the vendor tags as browse names and
  numeric NodeIds ``ns=3;i=10000 + 1000 * machine_index + variable_index``.

Engineering units follow OPC UA Part 8: ``EUInformation`` with the UNECE Recommendation 20
common code as UnitId (:func:`unece_unit_id`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

#: Namespace URI of the EUInformation unit ids (OPC UA Part 8, 5.6.3).
UNECE_NAMESPACE_URI = "http://www.opcfoundation.org/UA/units/un/cefact"

#: Namespace of the default layout; of the vendor layout (and the namespace registered before it).
DEFAULT_NAMESPACE_URI = "urn:roadtwin:plc-sim"
VENDOR_NAMESPACE_URI = "urn:vendor:roadheader-controller"
VENDOR_PRELUDE_NAMESPACE_URI = "urn:vendor:diagnostics"
#: First numeric NodeId of the vendor layout; machines are VENDOR_MACHINE_STRIDE apart.
VENDOR_FIRST_ID = 10_000
VENDOR_MACHINE_STRIDE = 1_000

Layout = Literal["default", "vendor"]
LAYOUTS: tuple[str, ...] = ("default", "vendor")
Kind = Literal["double", "int32", "boolean"]


@dataclass(frozen=True)
class Unit:
    """Display name and UNECE common code of an engineering unit."""

    display: str
    code: str
    description: str


AMPERE = Unit("A", "AMP", "ampere")
KILOWATT = Unit("kW", "KWT", "kilowatt")
RPM = Unit("r/min", "RPM", "revolutions per minute")
DEGREE = Unit("°", "DD", "degree (plane angle)")
METRE_PER_SECOND = Unit("m/s", "MTS", "metre per second")
MEGAPASCAL = Unit("MPa", "MPA", "megapascal")
CELSIUS = Unit("°C", "CEL", "degree Celsius")
PERCENT = Unit("%", "P1", "percent (methane by volume)")


def unece_unit_id(code: str) -> int:
    """UnitId of a UNECE common code: its ASCII bytes as a big-endian integer (Part 8, 5.6.3).

    ``unece_unit_id("AMP") == 0x414D50 == 4279632``.
    """
    if not 1 <= len(code) <= 3 or not code.isascii():
        raise ValueError(f"UNECE common code must be 1-3 ASCII characters, got {code!r}")
    out = 0
    for ch in code:
        out = (out << 8) | ord(ch)
    return out


@dataclass(frozen=True)
class Variable:
    """One PLC variable: its PlcSample name, where it lives, type, unit and EURange."""

    name: str
    folder: str
    leaf: str
    vendor_tag: str
    kind: Kind
    unit: Unit | None
    low: float
    high: float
    writable: bool
    description: str
    #: Alarm limit (high) of the value, in its unit (None: no limit alarm on it).
    alarm_high: float | None = None

    @property
    def group(self) -> str:
        """Subsystem the operator's screen groups it under (:data:`GROUPS`)."""
        return FOLDER_GROUPS[self.folder]

    @property
    def label(self) -> str:
        """Human label: :data:`LABELS`, else the description up to its first comma, capitalised."""
        if self.name in LABELS:
            return LABELS[self.name]
        text = self.description.split(",")[0]
        return text[:1].upper() + text[1:]

    @property
    def path(self) -> str:
        """``Folder.Leaf``, the tail of the default layout's string NodeId."""
        return f"{self.folder}.{self.leaf}"


def _v(name: str, path: str, tag: str, kind: Kind, unit: Unit | None, low: float, high: float,
       description: str, writable: bool = False, alarm_high: float | None = None) -> Variable:  # fmt: skip
    folder, leaf = path.split(".")
    return Variable(name, folder, leaf, tag, kind, unit, low, high, writable, description,
                    alarm_high)  # fmt: skip


#: Subsystems of the operator's screen (ISA-101 level 3), in display order.
GROUPS: tuple[str, ...] = ("cutting", "travel", "hydraulics", "environment", "state", "commands")
#: The group of each address-space folder.
FOLDER_GROUPS: dict[str, str] = {
    "Cutter": "cutting", "Boom": "cutting", "Tracks": "travel", "Inclinometer": "travel",
    "Hydraulics": "hydraulics", "Sensors": "environment", "State": "state",
    "Commands": "commands",
}  # fmt: skip
#: Human labels where the description does not make one.
LABELS: dict[str, str] = {
    "mode": "Operating mode", "emergency_stop": "Emergency stop", "fault_code": "Active fault code",
    "stop_cutting": "Stop-cutting request", "fault_ack": "Fault acknowledge request",
}  # fmt: skip
#: Alarm limits of the simulated machine (normal running stays below: pressure <= 20.3 MPa,
#: oil <= 52.5 degC in roadtwin.sim.machine_dynamics).
HYDRAULIC_PRESSURE_HIGH_MPA = 28.0
OIL_TEMPERATURE_HIGH_C = 65.0


#: Operating modes (``mode``).
MODE_STOPPED, MODE_STANDBY, MODE_CUTTING, MODE_TRAMMING = 0, 1, 2, 3
MODE_NAMES = {0: "stopped", 1: "standby", 2: "cutting", 3: "tramming"}

#: Every variable, in a fixed order (the vendor layout's numeric ids follow it).
VARIABLES: tuple[Variable, ...] = (
    _v("cutter_current_a", "Cutter.Current", "CUT_MOT_I", "double", AMPERE, 0, 400,
       "cutting motor current"),
    _v("cutter_power_kw", "Cutter.Power", "CUT_MOT_P", "double", KILOWATT, 0, 300,
       "cutting motor active power"),
    _v("cutter_speed_rpm", "Cutter.Speed", "CUT_HEAD_N", "double", RPM, 0, 80,
       "cutting head speed"),
    _v("cutter_speed_setpoint_rpm", "Cutter.SpeedSetpoint", "CUT_HEAD_N_SP", "double", RPM,
       20, 60, "cutting head speed set-point", writable=True),
    _v("boom_swing_deg", "Boom.Swing", "BOOM_H_ANG", "double", DEGREE, -40, 40,
       "boom horizontal swing angle, positive to the left"),
    _v("boom_lift_deg", "Boom.Lift", "BOOM_V_ANG", "double", DEGREE, -20, 45,
       "boom vertical swing angle, positive up"),
    _v("track_left_speed_mps", "Tracks.LeftSpeed", "TRK_L_V", "double", METRE_PER_SECOND,
       -0.25, 0.25, "left crawler track speed, positive forward"),
    _v("track_right_speed_mps", "Tracks.RightSpeed", "TRK_R_V", "double", METRE_PER_SECOND,
       -0.25, 0.25, "right crawler track speed, positive forward"),
    _v("travel_speed_setpoint_mps", "Tracks.SpeedSetpoint", "TRK_V_SP", "double",
       METRE_PER_SECOND, 0, 0.15, "travel speed set-point", writable=True),
    _v("hydraulic_pressure_mpa", "Hydraulics.Pressure", "HYD_P", "double", MEGAPASCAL, 0, 35,
       "main hydraulic pressure", alarm_high=HYDRAULIC_PRESSURE_HIGH_MPA),
    _v("oil_temperature_c", "Hydraulics.OilTemperature", "HYD_OIL_T", "double", CELSIUS,
       -10, 100, "hydraulic oil temperature", alarm_high=OIL_TEMPERATURE_HIGH_C),
    _v("methane_pct", "Sensors.Methane", "CH4", "double", PERCENT, 0, 5,
       "methane concentration at the machine"),
    _v("water_spray_pressure_mpa", "Sensors.WaterSprayPressure", "SPRAY_P", "double",
       MEGAPASCAL, 0, 10, "dust suppression water spray pressure"),
    _v("inclinometer_pitch_deg", "Inclinometer.Pitch", "INCL_X", "double", DEGREE, -30, 30,
       "body inclinometer pitch, positive nose up"),
    _v("inclinometer_roll_deg", "Inclinometer.Roll", "INCL_Y", "double", DEGREE, -30, 30,
       "body inclinometer roll, positive about the body +x axis"),
    _v("mode", "State.Mode", "OP_MODE", "int32", None, 0, 3,
       "operating mode: 0 stopped, 1 standby, 2 cutting, 3 tramming"),
    _v("emergency_stop", "State.EmergencyStop", "ESTOP", "boolean", None, 0, 1,
       "emergency stop engaged"),
    _v("fault_code", "State.FaultCode", "FAULT", "int32", None, 0, 9999,
       "active fault code, 0 = none"),
    _v("stop_cutting", "Commands.StopCutting", "CMD_CUT_STOP", "boolean", None, 0, 1,
       "request: stop the cutting head (true) / allow cutting (false)", writable=True),
    _v("fault_ack", "Commands.FaultAck", "CMD_FAULT_ACK", "boolean", None, 0, 1,
       "request: acknowledge the active fault (write true; the PLC resets it)", writable=True),
)  # fmt: skip

BY_NAME: dict[str, Variable] = {v.name: v for v in VARIABLES}
#: Names of the writable set-points (the command path's targets).
WRITABLE: tuple[str, ...] = tuple(v.name for v in VARIABLES if v.writable)


def default_node_id(machine: str, var: Variable) -> str:
    """NodeId string of a variable in the default layout, by namespace URI (index-free)."""
    return f"nsu={DEFAULT_NAMESPACE_URI};s={machine}.{var.path}"


def default_nodes(machine: str) -> dict[str, str]:
    """``[plc.nodes]`` of the simulator's default layout: every variable of ``machine``."""
    return {v.name: default_node_id(machine, v) for v in VARIABLES}


def vendor_numeric_id(machine_index: int, var_index: int) -> int:
    """Numeric NodeId identifier of variable ``var_index`` of machine ``machine_index``."""
    return VENDOR_FIRST_ID + VENDOR_MACHINE_STRIDE * machine_index + var_index
