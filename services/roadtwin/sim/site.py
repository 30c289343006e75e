"""Site model (anchors, machines with a body-frame tag layout, trajectories) and scenarios."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import ConfigError
from roadtwin.geometry.roadway import Roadway, point_at, station
from roadtwin.sim.trajectory import (
    DEFAULT_WOBBLE,
    NO_WOBBLE,
    Trajectory,
    continuous,
    stop_and_go,
)

FloatArray = NDArray[np.float64]

#: Blink rate of the paper's experiment: one sample every 100 ms.
PAPER_BLINK_RATE_HZ = 10.0

#: Table 1 of the paper: the true attitude (heading, pitch, roll in degrees) measured by the IMU
#: at each sampling station x = 1.0, 1.5, ... 4.5 m (groups 1 and 2 interleaved).
PAPER_STATION_X_M = (1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5)
PAPER_STATION_ANGLES_DEG = (
    (-3.12, 2.13, -0.88),
    (2.98, -1.21, 0.00),
    (-1.23, 1.84, 1.58),
    (2.99, 3.72, 0.00),
    (1.78, 1.31, 0.00),
    (0.55, 1.08, -0.19),
    (-3.87, -0.48, -0.79),
    (-3.12, 1.21, -0.48),
)

#: Stop-and-go timing of paper_lab: 5 s at each station (50 blinks at 10 Hz), 0.1 m/s between.
PAPER_DWELL_S = 5.0
PAPER_SPEED_MPS = 0.1


@dataclass(frozen=True)
class Anchor:
    id: str
    position: tuple[float, float, float]


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned box (metal cabinet, shelf, pillar) that obstructs every tag-anchor link
    whose straight path crosses it. The first arriving path then goes around or through it:
    each reception gets a positive excess path excess_m + |N(0, spread_m^2)| and is lost with
    probability p_block. Static: a link stays biased as long as the geometry crosses the box,
    which is what makes obstacle NLOS hard for a filter (it is not an impulsive outlier).
    """

    name: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    excess_m: float
    spread_m: float = 0.05
    p_block: float = 0.0

    def __post_init__(self) -> None:
        if any(h <= lo for lo, h in zip(self.lo, self.hi, strict=True)):
            raise ConfigError(f"obstacle {self.name}: hi must exceed lo on every axis")
        if self.excess_m < 0 or self.spread_m < 0 or not 0.0 <= self.p_block <= 1.0:
            raise ConfigError(f"obstacle {self.name}: excess/spread >= 0, p_block in [0, 1]")


@dataclass(frozen=True, eq=False)
class Machine:
    """A machine: tag layout in its body frame (origin = centre, x forward, y left, z up)."""

    id: str
    tags: dict[str, tuple[float, float, float]]
    trajectory: Trajectory
    blink_rate_hz: float = PAPER_BLINK_RATE_HZ
    #: Height of the body origin over the floor when the machine stands level (BODY.json
    #: origin_height_m); None = not a floor-standing machine (a flying tag, a person's tag).
    origin_height_m: float | None = None

    def __post_init__(self) -> None:
        if not self.tags:
            raise ConfigError(f"machine {self.id} has no tags")
        if self.blink_rate_hz <= 0:
            raise ConfigError(f"machine {self.id}: blink_rate_hz must be > 0")

    @property
    def tag_ids(self) -> tuple[str, ...]:
        return tuple(self.tags)

    @property
    def body(self) -> FloatArray:
        """(K, 3) body-frame tag positions in tag_ids order."""
        return np.array([self.tags[k] for k in self.tags], dtype=float)


@dataclass(frozen=True, eq=False)
class Scenario:
    """Anchors and machines of one site. tdma_slot_s: tag number k (over the whole scenario)
    blinks k * tdma_slot_s after its machine's cycle instant; 0 = the tags of a cycle blink at
    the same instant (collisions are not modelled). obstacles: boxes that bias the links crossing
    them while the channel's NLOS is on."""

    name: str
    anchors: tuple[Anchor, ...]
    machines: tuple[Machine, ...]
    frame: str = "roadway"
    tdma_slot_s: float = 0.0
    default_duration_s: float = 60.0
    extra: dict[str, float] = field(default_factory=dict)
    obstacles: tuple[Obstacle, ...] = ()
    #: The roadway (anchors.json "roadway"); None = none described (the lab, the hall).
    roadway: Roadway | None = None

    def __post_init__(self) -> None:
        ids = [a.id for a in self.anchors]
        if len(ids) < 2 or len(set(ids)) != len(ids):
            raise ConfigError("a scenario needs >= 2 anchors with unique ids")
        tags = self.tag_ids
        if len(set(tags)) != len(tags):
            raise ConfigError("tag ids must be unique over all machines")
        mids = [m.id for m in self.machines]
        if not mids or len(set(mids)) != len(mids):
            raise ConfigError("a scenario needs >= 1 machine with unique ids")

    @property
    def anchor_ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.anchors)

    @property
    def anchor_positions(self) -> FloatArray:
        return np.array([a.position for a in self.anchors], dtype=float)

    @property
    def tag_ids(self) -> tuple[str, ...]:
        return tuple(t for m in self.machines for t in m.tag_ids)

    def machine(self, machine_id: str) -> Machine:
        for m in self.machines:
            if m.id == machine_id:
                return m
        raise ConfigError(f"scenario {self.name} has no machine {machine_id!r}")


#: The paper's tag triangle (isosceles right triangle, 1.5 m legs), tags 0.35 m above the centre.
PAPER_BODY = {"E": (-0.75, 0.75, 0.35), "F": (0.75, 0.75, 0.35), "G": (-0.75, -0.75, 0.35)}

#: The paper's lab anchors (5 m x 3 m x 3 m), alternating high and low for vertical geometry.
PAPER_ANCHORS = (
    Anchor("A", (0.0, 0.0, 2.8)),
    Anchor("B", (5.0, 0.0, 0.3)),
    Anchor("C", (5.0, 3.0, 2.8)),
    Anchor("D", (0.0, 3.0, 0.3)),
)

#: The machine centre of the paper's experiment is at y = 1 m, z = 0.7 m.
PAPER_CENTRE_YZ_M = (1.0, 0.7)
#: The lab room as a roadway (the embedded default site's [site.roadway]): floor z = 0, walls
#: y = 0 and y = 3, 3 m high, chainage = x, to x = 6 m as the front tags pass x = 5 m.
PAPER_ROADWAY = Roadway.straight([0.0, 1.5, 0.0], [6.0, 1.5, 0.0], 3.0, 3.0)


def paper_lab(
    motion: str = "stop_and_go", dwell_s: float = PAPER_DWELL_S, speed_mps: float = PAPER_SPEED_MPS
) -> Scenario:
    """The paper's lab (sec. 4.2): anchors A-D, machine RH1 with tags E, F, G moving along +x from
    (1, 1, 0.7) to (4.5, 1, 0.7) at 10 Hz blinks, holding the Table 1 attitudes at the stations.

    motion: "stop_and_go" (dwell at x = 1, 1.5, ... 4.5 m, as in the paper) or "continuous".
    """
    y, z = PAPER_CENTRE_YZ_M
    stations = np.array([[x, y, z] for x in PAPER_STATION_X_M])
    angles = np.array(PAPER_STATION_ANGLES_DEG)
    if motion == "stop_and_go":
        traj = stop_and_go(stations, angles, dwell_s, speed_mps)
    elif motion == "continuous":
        traj = continuous(stations, angles, speed_mps)
    else:
        raise ConfigError(f"motion must be 'stop_and_go' or 'continuous', got {motion!r}")
    rh1 = Machine("RH1", dict(PAPER_BODY), traj, PAPER_BLINK_RATE_HZ)
    # the room is the lab's roadway, as in the embedded default site ([site.roadway]): the
    # offline chain (roadtwin simulate / locate / evaluate) gates fixes by it as the live one does
    return Scenario("paper_lab", PAPER_ANCHORS, (rh1,), default_duration_s=traj.end_s,
                    roadway=PAPER_ROADWAY)


#: Roadway cross-section and anchor layout (metres).
ROADWAY_WIDTH_M = 5.0
ROADWAY_HEIGHT_M = 3.5
ROADWAY_LENGTH_M = 80.0
ROADWAY_WALL_SPACING_M = 16.0  # anchors on each wall every 16 m, the two walls staggered by 8 m
ROADWAY_ROOF_SPACING_M = 8.0  # roof anchors every 8 m, offset 4 m from the wall anchors
ROADWAY_WALL_INSET_M = 0.1  # anchors are bolted 10 cm off the rib
ROADWAY_LEFT_Z_M = 2.6
ROADWAY_RIGHT_Z_M = 1.4
ROADWAY_ROOF_INSET_M = 0.05

#: A roadheader: ~8 m long body; tags E, F on the left (y = +1) 6 m apart, G 2 m to the right of E.
ROADHEADER_BODY = {"E": (-3.0, 1.0, 1.3), "F": (3.0, 1.0, 1.3), "G": (-3.0, -1.0, 1.3)}
ROADHEADER_CENTRE_Z_M = 1.0
ROADHEADER_START_X_M = 10.0
ROADHEADER_SPEED_MPS = 0.05  # advance while cutting


def roadway_anchors() -> tuple[Anchor, ...]:
    """Left wall high, right wall low, roof centre; staggered along x."""
    out: list[Anchor] = []
    w, h, length = ROADWAY_WIDTH_M, ROADWAY_HEIGHT_M, ROADWAY_LENGTH_M
    for i, x in enumerate(np.arange(0.0, length + 1e-9, ROADWAY_WALL_SPACING_M)):
        out.append(Anchor(f"L{i + 1:02d}", (float(x), w - ROADWAY_WALL_INSET_M, ROADWAY_LEFT_Z_M)))
    half = ROADWAY_WALL_SPACING_M / 2
    for i, x in enumerate(np.arange(half, length, ROADWAY_WALL_SPACING_M)):
        out.append(Anchor(f"R{i + 1:02d}", (float(x), ROADWAY_WALL_INSET_M, ROADWAY_RIGHT_Z_M)))
    quarter = ROADWAY_ROOF_SPACING_M / 2
    for i, x in enumerate(np.arange(quarter, length, ROADWAY_ROOF_SPACING_M)):
        out.append(Anchor(f"T{i + 1:02d}", (float(x), w / 2, h - ROADWAY_ROOF_INSET_M)))
    return tuple(out)


def _advance(start_x: float, y: float, length_m: float, speed_mps: float) -> Trajectory:
    """Advance along +x by length_m with a slow heading/pitch drift of a few tenths of a degree."""
    stations = np.array(
        [
            [start_x, y, ROADHEADER_CENTRE_Z_M],
            [start_x + length_m / 2, y, ROADHEADER_CENTRE_Z_M],
            [start_x + length_m, y, ROADHEADER_CENTRE_Z_M],
        ]
    )
    angles = np.array([[0.0, 0.5, 0.0], [0.6, -0.3, 0.4], [-0.4, 0.2, -0.2]])
    return continuous(stations, angles, speed_mps, DEFAULT_WOBBLE)


def roadway(length_advance_m: float = 50.0, speed_mps: float = ROADHEADER_SPEED_MPS) -> Scenario:
    """An 80 m x 5 m x 3.5 m roadway with 21 staggered anchors; roadheader RH1 advances along x."""
    traj = _advance(ROADHEADER_START_X_M, ROADWAY_WIDTH_M / 2, length_advance_m, speed_mps)
    rh1 = Machine("RH1", dict(ROADHEADER_BODY), traj, PAPER_BLINK_RATE_HZ,
                  origin_height_m=ROADHEADER_CENTRE_Z_M)
    road = Roadway.straight([0.0, ROADWAY_WIDTH_M / 2, 0.0],
                            [ROADWAY_LENGTH_M, ROADWAY_WIDTH_M / 2, 0.0], ROADWAY_WIDTH_M,
                            ROADWAY_HEIGHT_M)  # fmt: skip
    return Scenario("roadway", roadway_anchors(), (rh1,), default_duration_s=traj.end_s,
                    roadway=road)


# ---------------------------------------------------------------------------------------------
# Roadway layouts of issue 20: the roadway model in the scenario (and in anchors.json), the
# machines on its floor. Site frame: x along the roadway, y = 0 its centreline, z = 0 the floor.

#: Cross-section of the issue-20 roadways (m).
RW_WIDTH_M = 5.0
RW_HEIGHT_M = 3.5
#: Roof anchors hang this far under the roof (3.45 m), staggered this far either side of the
#: centreline (roof bolts across the section).
RW_ROOF_Z_M = 3.45
RW_ROOF_STAGGER_M = 1.5
#: Wall anchors: left rib high, right rib low, 10 cm off the rib; roof ones at 3.4 m. So the
#: anchors hang at 1.8 - 3.4 m, as mines install them.
RW_LEFT_Z_M = 2.6
RW_RIGHT_Z_M = 1.8
RW_ROOF_MIXED_Z_M = 3.4
RW_RIB_INSET_M = 0.1
#: The roadheaders' advance in these scenarios (m/s while cutting) and the default run (s).
RW_SPEED_MPS = 0.05
RW_DURATION_S = 60.0


def _rw(length_m: float) -> Roadway:
    return Roadway.straight([0.0, 0.0, 0.0], [length_m, 0.0, 0.0], RW_WIDTH_M, RW_HEIGHT_M)


def on_floor(road: Roadway, chainage_m: FloatArray, origin_height_m: float,
             transverse_m: float = 0.0) -> tuple[FloatArray, FloatArray]:
    """Stations of a machine standing level on the roadway's floor: centre points (N, 3) at
    ``origin_height_m`` over the floor at the given chainages, and (N, 3) attitudes (heading,
    pitch, roll in degrees) along the axis's design heading and grade."""
    c = np.asarray(chainage_m, dtype=float)
    pos = point_at(road, c, transverse_m, origin_height_m)
    st = station(road, pos)
    angles = np.column_stack([np.degrees(st.design_heading_rad),
                              np.degrees(st.design_grade_rad), np.zeros_like(c)])  # fmt: skip
    return pos, angles


def _roadheader(mid: str, road: Roadway, start_m: float, duration_s: float,
                tags: dict[str, tuple[float, float, float]] | None = None) -> Machine:
    """A roadheader (ROADHEADER_BODY) advancing along the axis from chainage start_m at
    RW_SPEED_MPS, standing on the floor (origin ROADHEADER_CENTRE_Z_M over it), with a few
    tenths of a degree of heading / pitch / roll drift over the design heading and grade."""
    travel = RW_SPEED_MPS * duration_s
    c = start_m + np.linspace(0.0, travel, 3)
    pos, angles = on_floor(road, c, ROADHEADER_CENTRE_Z_M)
    angles = angles + np.array([[0.0, 0.3, 0.0], [0.4, -0.2, 0.3], [-0.3, 0.1, -0.2]])
    traj = continuous(pos, angles, RW_SPEED_MPS, DEFAULT_WOBBLE)
    return Machine(mid, dict(tags or ROADHEADER_BODY), traj, PAPER_BLINK_RATE_HZ,
                   origin_height_m=ROADHEADER_CENTRE_Z_M)


def roof_only_anchors(length_m: float = 40.0, n: int = 10) -> tuple[Anchor, ...]:
    """n anchors over length_m, all on the roof at one height (RW_ROOF_Z_M), alternately
    RW_ROOF_STAGGER_M left and right of the centreline: one plane."""
    xs = np.linspace(0.0, length_m, n)
    return tuple(Anchor(f"T{i + 1:02d}", (float(x), RW_ROOF_STAGGER_M * (1 if i % 2 == 0 else -1),
                                          RW_ROOF_Z_M)) for i, x in enumerate(xs))  # fmt: skip


def walls_roof_anchors(length_m: float, n: int) -> tuple[Anchor, ...]:
    """n anchors over length_m (every length_m / (n - 1)), cycling left rib high, roof, right
    rib low: anchors at 1.8 - 3.4 m on the walls and the roof."""
    half = RW_WIDTH_M / 2 - RW_RIB_INSET_M
    place = ((half, RW_LEFT_Z_M), (0.0, RW_ROOF_MIXED_Z_M), (-half, RW_RIGHT_Z_M))
    out = []
    for i, x in enumerate(np.linspace(0.0, length_m, n)):
        y, z = place[i % 3]
        out.append(Anchor(f"W{i + 1:02d}", (float(x), y, z)))
    return tuple(out)


def roof_only(duration_s: float = RW_DURATION_S) -> Scenario:
    """A 40 m x 5 m x 3.5 m roadway, 10 anchors all on the roof at 3.45 m (coplanar: the
    mirror solution above the roof is refused by the roadway); roadheader RH1 advances from
    chainage 18 m."""
    road = _rw(40.0)
    rh1 = _roadheader("RH1", road, 18.0, duration_s)
    return Scenario("roof_only", roof_only_anchors(), (rh1,), default_duration_s=duration_s,
                    roadway=road)


def walls_roof(duration_s: float = RW_DURATION_S) -> Scenario:
    """A 40 m x 5 m x 3.5 m roadway, 8 anchors on the walls and the roof every 5.7 m (1.8 -
    3.4 m high); roadheader RH1 advances from chainage 18 m."""
    road = _rw(40.0)
    rh1 = _roadheader("RH1", road, 18.0, duration_s)
    return Scenario("walls_roof", walls_roof_anchors(40.0, 8), (rh1,),
                    default_duration_s=duration_s, roadway=road)  # fmt: skip


def roadway_100(duration_s: float = RW_DURATION_S) -> Scenario:
    """A 100 m x 5 m x 3.5 m roadway, 21 anchors staggered on the walls and the roof every 5 m
    (1.8 - 3.4 m high), three roadheaders RH1-RH3 at chainage 15, 45 and 75 m."""
    road = _rw(100.0)
    machines = tuple(
        _roadheader(f"RH{j + 1}", road, start, duration_s,
                    {f"{k}{j + 1}": v for k, v in ROADHEADER_BODY.items()})
        for j, start in enumerate((15.0, 45.0, 75.0)))  # fmt: skip
    return Scenario("roadway_100", walls_roof_anchors(100.0, 21), machines,
                    default_duration_s=duration_s, roadway=road)  # fmt: skip


#: roadway_tags: tag heights over the floor (a person's boots to a machine's top) and speed.
RW_TAG_Z_RANGE_M = (0.3, 2.5)
RW_TAG_SPEED_MPS = 0.5
RW_TAG_BLINK_RATE_HZ = 2.0


def roadway_tags(n_tags: int = 300, duration_s: float = 20.0) -> Scenario:
    """The 100 m roadway of roadway_100 with n_tags single tags (people, vehicles, low
    machines) at heights 0.3 - 2.5 m over the floor, spread along and across it (within 1.5 m
    of the walls' inside), each walking along the axis at 0.5 m/s, blinking at 2 Hz."""
    if n_tags < 1:
        raise ConfigError("n_tags must be >= 1")
    road = _rw(100.0)
    k = np.arange(n_tags)
    # deterministic spread: golden-ratio sequences over chainage, offset and height
    g = (np.sqrt(5.0) - 1) / 2
    chain = 5.0 + 85.0 * ((k * g) % 1.0)
    across = (RW_WIDTH_M / 2 - 0.3) * (2 * ((k * g * g + 0.5) % 1.0) - 1)
    lo, hi = RW_TAG_Z_RANGE_M
    height = lo + (hi - lo) * ((k * 0.7548776662 + 0.1) % 1.0)
    machines = []
    travel = RW_TAG_SPEED_MPS * duration_s
    for j in range(n_tags):
        c = np.array([chain[j], chain[j] + travel])
        pos = point_at(road, c, across[j], height[j])
        traj = continuous(pos, np.zeros((2, 3)), RW_TAG_SPEED_MPS, NO_WOBBLE)
        machines.append(Machine(f"P{j + 1:04d}", {f"P{j + 1:04d}": (0.0, 0.0, 0.0)}, traj,
                                RW_TAG_BLINK_RATE_HZ))
    return Scenario(f"roadway_tags_{n_tags}", walls_roof_anchors(100.0, 21), tuple(machines),
                    tdma_slot_s=0.0, default_duration_s=duration_s, roadway=road)


#: many_tags: machines of 3 tags each, 1.5 m apart along x starting at x = 2 m, in the roadway.
MANY_TAGS_SPACING_M = 1.5
MANY_TAGS_START_X_M = 2.0


def many_tags(n_tags: int, site: str = "roadway", speed_mps: float = 0.1) -> Scenario:
    """Load-test scenario with n_tags tags: ceil(n/3) machines M0001.. carrying tags M0001E/F/G
    (the last machine may carry fewer), staggered along x, all advancing along +x.

    site: "roadway" (21 anchors) or "paper_lab" (4 anchors, machines stacked in the lab).
    """
    if n_tags < 1:
        raise ConfigError("n_tags must be >= 1")
    if site == "roadway":
        anchors, y = roadway_anchors(), ROADWAY_WIDTH_M / 2
        x0_m, x_span, advance_m = MANY_TAGS_START_X_M, ROADWAY_LENGTH_M - 10.0, 5.0
    elif site == "paper_lab":
        anchors, y = PAPER_ANCHORS, PAPER_CENTRE_YZ_M[0]
        x0_m, x_span, advance_m = 1.0, 1.5, 1.5  # start in [1, 2.5) m, end before x = 4 m
    else:
        raise ConfigError(f"site must be 'roadway' or 'paper_lab', got {site!r}")
    body_src = PAPER_BODY
    names = list(body_src)
    n_machines = -(-n_tags // 3)
    machines = []
    for j in range(n_machines):
        k = min(3, n_tags - 3 * j)
        mid = f"M{j + 1:04d}"
        tags = {f"{mid}{names[i]}": body_src[names[i]] for i in range(k)}
        x0 = x0_m + (j * MANY_TAGS_SPACING_M) % x_span
        traj = _advance(x0, y, advance_m, speed_mps)
        machines.append(Machine(mid, tags, traj, PAPER_BLINK_RATE_HZ))
    return Scenario(f"many_tags_{n_tags}", anchors, tuple(machines), default_duration_s=60.0)


#: indoor: a cluttered 7 m x 8 m x 3.2 m test hall with 8 anchors, modelled on public UWB TDOA
#: flight datasets (Zhao et al., "UTIL", IJRR 2022: 8 anchors around the flight area, metal and
#: wooden obstacles). Anchors alternate low and high for vertical geometry, not quite symmetric.
INDOOR_ANCHORS = (
    Anchor("A0", (-0.2, -0.3, 0.25)),
    Anchor("A1", (7.1, -0.2, 2.95)),
    Anchor("A2", (7.3, 8.2, 0.30)),
    Anchor("A3", (-0.3, 8.1, 3.00)),
    Anchor("A4", (-0.1, -0.4, 3.05)),
    Anchor("A5", (7.2, -0.3, 0.20)),
    Anchor("A6", (7.2, 8.3, 2.90)),
    Anchor("A7", (-0.2, 8.2, 0.35)),
)
#: Obstacles of the hall. Excess paths follow the magnitudes measured for DW1000 links behind
#: such objects in UTIL's static NLOS tests: metal ~0.3-0.5 m (often lost), wood ~0.1-0.2 m,
#: plastic a few cm.
INDOOR_OBSTACLES = (
    Obstacle("metal_cabinet", (1.8, 2.8, 0.0), (2.6, 4.4, 1.9), 0.40, 0.08, 0.2),
    Obstacle("wood_shelf", (4.6, 5.0, 0.0), (5.1, 7.0, 2.1), 0.15, 0.04, 0.0),
    Obstacle("metal_pillar", (5.4, 1.4, 0.0), (5.8, 1.8, 3.2), 0.50, 0.10, 0.3),
    Obstacle("plastic_bins", (0.8, 6.0, 0.0), (1.8, 6.8, 0.9), 0.06, 0.02, 0.0),
)
#: A quadrotor-like tag flying a figure-eight over the hall (mean speed ~0.9 m/s, peak ~1.6 m/s,
#: accelerations up to ~1 m/s^2), 100 blinks per second.
INDOOR_BLINK_RATE_HZ = 100.0
INDOOR_LOOP_S = 40.0
INDOOR_CENTRE_M = (3.5, 4.0, 1.5)
INDOOR_AMPLITUDE_M = (2.4, 2.8, 0.6)


def _figure_eight(duration_s: float, period_s: float = INDOOR_LOOP_S) -> Trajectory:
    """p(t) = c + (A_x sin wt, A_y sin 2wt, A_z sin 3wt), w = 2 pi / period, sampled every 20 ms
    (linear between samples, well below the TDOA noise)."""
    t = np.arange(0.0, duration_s + 0.02, 0.02)
    w = 2 * np.pi / period_s
    c, a = np.array(INDOOR_CENTRE_M), np.array(INDOOR_AMPLITUDE_M)
    pos = c + a * np.stack([np.sin(w * t), np.sin(2 * w * t), np.sin(3 * w * t)], axis=1)
    heading = np.degrees(np.unwrap(np.arctan2(np.gradient(pos[:, 1]), np.gradient(pos[:, 0]))))
    angles = np.stack([heading, np.zeros_like(t), np.zeros_like(t)], axis=1)
    return Trajectory(t, pos, angles, ease=False, wobble=NO_WOBBLE)


def indoor(duration_s: float = 120.0) -> Scenario:
    """Cluttered test hall (INDOOR_*): 8 anchors, 4 obstacles, one flying tag T1 at 100 Hz."""
    traj = _figure_eight(duration_s)
    d1 = Machine("D1", {"T1": (0.0, 0.0, 0.0)}, traj, INDOOR_BLINK_RATE_HZ)
    return Scenario("indoor", INDOOR_ANCHORS, (d1,), frame="hall",
                    default_duration_s=duration_s, obstacles=INDOOR_OBSTACLES)  # fmt: skip


#: indoor_walk: a person carries the tag through the cluttered hall (INDOOR_*), walking
#: 0.6-1.9 m/s between stands of 2-4 s, around and between the obstacles; 50 blinks per second
#: (a real log of this kind: 8 anchors, metal/wood/plastic obstacles, up to ~2 m/s).
INDOOR_WALK_BLINK_RATE_HZ = 50.0
INDOOR_WALK_WAYPOINTS = (
    (0.8, 0.8, 1.2), (6.2, 0.9, 1.2), (6.3, 3.2, 1.2), (3.5, 4.8, 1.2), (1.2, 5.2, 1.2),
    (1.0, 7.4, 1.2), (6.0, 7.5, 1.2), (6.4, 4.6, 1.2), (4.0, 2.2, 1.2), (0.8, 2.0, 1.2),
    (0.8, 0.8, 1.2),
)  # fmt: skip
#: (time s, speed m/s) knots: accelerate, walk, slow down, stand, walk faster, ...
INDOOR_WALK_KNOTS = (
    (0, 0.0), (1.5, 1.2), (5, 1.3), (6.5, 0.0), (9, 0.0), (10, 1.8), (15, 1.9), (16.5, 0.6),
    (20, 0.7), (21, 0.0), (24, 0.0), (25.5, 1.5), (31, 1.4), (32, 0.0), (34, 0.0), (35, 1.0),
    (42, 1.1), (43, 1.9), (47, 1.8), (48, 0.0), (51, 0.0), (52, 1.3), (60, 1.2),
)  # fmt: skip


def indoor_walk(duration_s: float = 60.0) -> Scenario:
    """The indoor hall (8 anchors, 4 obstacles) with a walking person's tag P1 at 50 Hz."""
    from roadtwin.sim.trajectory import speed_profile

    kt, kv = np.array(INDOOR_WALK_KNOTS, dtype=float).T
    traj = speed_profile(INDOOR_WALK_WAYPOINTS, kt, kv, duration_s)
    p1 = Machine("W1", {"P1": (0.0, 0.0, 0.0)}, traj, INDOOR_WALK_BLINK_RATE_HZ)
    return Scenario("indoor_walk", INDOOR_ANCHORS, (p1,), frame="hall",
                    default_duration_s=duration_s, obstacles=INDOOR_OBSTACLES)  # fmt: skip


#: roadway_vehicle: a shuttle car in the 21-anchor roadway, one tag on its roof, driving
#: 0-4 m/s (pulling away, cruising, braking to a stop, reversing is not modelled) at 20 Hz.
VEHICLE_BLINK_RATE_HZ = 20.0
VEHICLE_KNOTS = (
    (0, 0.0), (4, 3.0), (10, 3.2), (13, 0.0), (16, 0.0), (19, 4.0), (24, 3.8), (27, 1.0),
    (32, 1.2), (34, 0.0), (40, 0.0),
)  # fmt: skip


def roadway_vehicle(duration_s: float = 40.0) -> Scenario:
    """A shuttle car (tag V1 at 2.2 m height) driving along the roadway, stop and go."""
    from roadtwin.sim.trajectory import speed_profile

    kt, kv = np.array(VEHICLE_KNOTS, dtype=float).T
    wp = ((4.0, 3.2, 2.2), (76.0, 3.2, 2.2))
    traj = speed_profile(wp, kt, kv, duration_s)
    car = Machine("SC1", {"V1": (0.0, 0.0, 0.0)}, traj, VEHICLE_BLINK_RATE_HZ)
    return Scenario("roadway_vehicle", roadway_anchors(), (car,), default_duration_s=duration_s)


#: roadway8: a 40 m roadway with 8 anchors (4 per rib, staggered, high and low), the
#: roadheader's three tags cutting (0.05 m/s), standing and tramming (0.3 m/s) at 10 Hz.
ROADWAY8_LENGTH_M = 40.0
ROADHEADER_KNOTS = (
    (0, 0.0), (5, 0.05), (60, 0.05), (62, 0.0), (90, 0.0), (93, 0.3), (110, 0.3), (113, 0.0),
    (140, 0.0), (142, 0.05), (300, 0.05),
)  # fmt: skip


def roadway8_anchors() -> tuple[Anchor, ...]:
    w = ROADWAY_WIDTH_M
    out = [Anchor(f"L{i + 1:02d}", (x, w - ROADWAY_WALL_INSET_M, ROADWAY_LEFT_Z_M if i % 2 == 0
                                    else ROADWAY_RIGHT_Z_M)) for i, x in enumerate((0.0, 13.0, 26.0, 39.0))]
    out += [Anchor(f"R{i + 1:02d}", (x, ROADWAY_WALL_INSET_M, ROADWAY_RIGHT_Z_M if i % 2 == 0
                                     else ROADWAY_LEFT_Z_M)) for i, x in enumerate((6.5, 19.5, 32.5, 40.0))]
    return tuple(out)  # fmt: skip


def roadway8(duration_s: float = 300.0) -> Scenario:
    """40 m roadway, 8 anchors; roadheader RH1 (tags E, F, G) cutting, standing and tramming."""
    from roadtwin.sim.trajectory import DEFAULT_WOBBLE, speed_profile

    kt, kv = np.array(ROADHEADER_KNOTS, dtype=float).T
    y = ROADWAY_WIDTH_M / 2
    wp = ((8.0, y, ROADHEADER_CENTRE_Z_M), (34.0, y, ROADHEADER_CENTRE_Z_M))
    traj = speed_profile(wp, kt, kv, duration_s, wobble=DEFAULT_WOBBLE)
    rh1 = Machine("RH1", dict(ROADHEADER_BODY), traj, PAPER_BLINK_RATE_HZ)
    return Scenario("roadway8", roadway8_anchors(), (rh1,), default_duration_s=duration_s)
