"""Foxglove 3D views of roadtwin messages: ``foxglove.FrameTransform`` and ``foxglove.SceneUpdate``.

Pure functions (and :class:`SceneBuilder`, which keeps the little state a view needs) building
the JSON objects the archiver writes and the live service serves on ``/tf`` and ``/scene``, so
an archive or a live connection opens in Foxglove's (or Lichtblick's) 3D panel.

Schemas: the official JSON Schemas of ``@foxglove/schemas`` 2.1.0 (the npm package pinned in
package.json), copied verbatim into ``roadtwin/data/foxglove.<Name>.schema.json`` so a service
needs no node_modules at run time; tests/test_foxglove_archive.py checks the copies against
node_modules. Every object built here fills every field those schemas require (a SceneEntity
has all eight primitive lists, empty when unused). Regenerate the copies with::

    node -e 'const s=require("./node_modules/@foxglove/schemas/dist/jsonschema");
      for (const n of ["FrameTransform","SceneUpdate"]) require("fs").writeFileSync(
      `services/roadtwin/data/foxglove.${n}.schema.json`, JSON.stringify(s[n],null,2)+"\\n")'

Rotation convention (DESIGN.md): world-from-body R = Rz(heading) Ry(-pitch) Rx(roll), so the
transform roadway -> machine/<id> maps body coordinates into the roadway frame, which is what a
FrameTransform from parent ``roadway`` to child ``machine/<id>`` means in Foxglove. Foxglove's
3D panel is right-handed with z up, like the roadway frame: no conversion anywhere.

The scene: the roadway (floor, walls, roof, the planned axis; ``roadway`` entity), the anchors
(``anchor/<id>``), per machine the body (``machine/<id>/body``) and the boom with its cutting
head at the PLC's swing and lift angles (``machine/<id>/boom``; both frame-locked to
``machine/<id>``, so they follow /tf), and the tag fixes (``tag/<id>``, expiring).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.constants import NS_PER_S
from roadtwin.geometry import roadway as rw
from roadtwin.messages import MachinePose, Message, PlcSample, TagFix

FloatArray = NDArray[np.float64]

#: Schema names of the two Foxglove messages (as in @foxglove/schemas).
FRAME_TRANSFORM_SCHEMA_NAME = "foxglove.FrameTransform"
SCENE_UPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"
SCHEMA_NAMES = (FRAME_TRANSFORM_SCHEMA_NAME, SCENE_UPDATE_SCHEMA_NAME)
#: Topics of the Foxglove channels.
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
#: Topic -> schema name of the Foxglove channels.
TOPIC_SCHEMAS = {TF_TOPIC: FRAME_TRANSFORM_SCHEMA_NAME, SCENE_TOPIC: SCENE_UPDATE_SCHEMA_NAME}
#: Version of @foxglove/schemas the stored copies come from.
SCHEMAS_VERSION = "2.1.0"

#: Default frame of the site (messages.py: positions are in the site frame, "roadway" by default).
DEFAULT_FRAME = "roadway"

#: Sphere diameter drawing an anchor, metres (a UWB anchor box is about 10 cm).
ANCHOR_DIAMETER_M = 0.15
#: Sphere diameter drawing a tag fix, metres.
FIX_DIAMETER_M = 0.10
#: A tag fix sphere disappears after this long without a newer fix, nanoseconds (2 s: several
#: blink periods, so a stale tag visibly vanishes).
FIX_LIFETIME_NS = 2_000_000_000
#: Default machine body box (length x, width y, height z), metres: the lab model of the paper's
#: 5 x 3 x 3 m test room.
DEFAULT_BODY_SIZE_M = (1.2, 0.6, 0.5)
#: Roadway drawn this far beyond the outermost anchors along the axis and sideways (m).
ROADWAY_MARGIN_M = 0.3
#: Thickness of the floor, wall and roof slabs (m) and of the axis line (m).
SLAB_M = 0.02
AXIS_LINE_M = 0.03
#: PLC variables of the boom angles (roadtwin.plc_variables), degrees.
BOOM_SWING_VAR = "boom_swing_deg"
BOOM_LIFT_VAR = "boom_lift_deg"


ANCHOR_COLOR = {"r": 0.95, "g": 0.75, "b": 0.1, "a": 1.0}
BODY_COLOR = {"r": 0.9, "g": 0.45, "b": 0.1, "a": 0.6}
BOOM_COLOR = {"r": 0.85, "g": 0.6, "b": 0.15, "a": 0.9}
HEAD_COLOR = {"r": 0.5, "g": 0.5, "b": 0.55, "a": 1.0}
FIX_COLOR = {"r": 0.2, "g": 0.6, "b": 1.0, "a": 0.9}
FLOOR_COLOR = {"r": 0.35, "g": 0.33, "b": 0.3, "a": 1.0}
WALL_COLOR = {"r": 0.55, "g": 0.55, "b": 0.5, "a": 0.25}
AXIS_COLOR = {"r": 0.1, "g": 0.8, "b": 0.3, "a": 1.0}
TEXT_COLOR = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
IDENTITY_ORIENTATION = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
#: Every primitive list of a foxglove.SceneEntity (all are required by the schema).
PRIMITIVE_LISTS = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                   "models")  # fmt: skip


@dataclass(frozen=True)
class MachineModel:
    """Simple solids of a roadheader in its body frame (x forward, y left, z up; metres).

    The boom turns about ``boom_pivot_m``: swing about z (positive to the left), lift about
    -y (positive up), i.e. R = Rz(swing) Ry(-lift), the pose convention with heading = swing
    and pitch = lift. The cutting head is a cylinder on the boom's end, its axis along the boom.
    """

    body_size_m: tuple[float, float, float] = DEFAULT_BODY_SIZE_M
    boom_pivot_m: tuple[float, float, float] = (0.5, 0.0, 0.2)
    boom_length_m: float = 0.9
    boom_width_m: float = 0.18
    head_length_m: float = 0.3
    head_diameter_m: float = 0.35


DEFAULT_MACHINE = MachineModel()


@functools.cache
def official_schema_bytes(schema_name: str) -> bytes:
    """The official JSON Schema text of ``foxglove.<Name>`` as stored (compact JSON)."""
    if schema_name not in SCHEMA_NAMES:
        raise KeyError(f"no stored Foxglove schema {schema_name!r}")
    short = schema_name.split(".", 1)[1]
    text = resources.files("roadtwin").joinpath(f"data/foxglove.{short}.schema.json").read_text()
    return json.dumps(json.loads(text), separators=(",", ":")).encode("utf-8")


def official_schema(schema_name: str) -> dict[str, Any]:
    """The official JSON Schema of ``foxglove.<Name>`` as a dict (a fresh copy)."""
    return dict(json.loads(official_schema_bytes(schema_name)))


def encode(obj: Mapping[str, Any]) -> bytes:
    """The JSON bytes of a Foxglove message (compact; NaN refused)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _time(t_ns: int) -> dict[str, int]:
    """Foxglove time {sec, nsec} of integer ns since the epoch (nsec in [0, 1e9))."""
    sec, nsec = divmod(int(t_ns), NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a * b of quaternions stored (..., 4) as (x, y, z, w)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    # (v_a, w_a)(v_b, w_b) = (w_a v_b + w_b v_a + v_a x v_b, w_a w_b - v_a . v_b)
    return np.stack(
        [
            aw * bx + bw * ax + (ay * bz - az * by),
            aw * by + bw * ay + (az * bx - ax * bz),
            aw * bz + bw * az + (ax * by - ay * bx),
            aw * bw - (ax * bx + ay * by + az * bz),
        ],
        axis=-1,
    )


def _axis_quat(angle_rad: FloatArray, axis: int) -> FloatArray:
    """Rotation by angle about coordinate axis 0/1/2: q = (sin(a/2) e_axis, cos(a/2))."""
    q = np.zeros((*angle_rad.shape, 4))
    q[..., axis] = np.sin(angle_rad / 2.0)
    q[..., 3] = np.cos(angle_rad / 2.0)
    return q


def quaternion_from_euler(
    heading_deg: ArrayLike, pitch_deg: ArrayLike, roll_deg: ArrayLike
) -> FloatArray:
    """Unit quaternion (x, y, z, w), (..., 4), of R = Rz(heading) Ry(-pitch) Rx(roll).

    q = qz(h) * qy(-p) * qx(r) (the quaternion of a product of rotations is the product of their
    quaternions, in the same order). Sign fixed to w >= 0 (q and -q are the same rotation).
    """
    h, p, r = np.broadcast_arrays(
        *(np.radians(np.asarray(a, dtype=float)) for a in (heading_deg, pitch_deg, roll_deg))
    )
    q = _quat_mul(_quat_mul(_axis_quat(h, 2), _axis_quat(-p, 1)), _axis_quat(r, 0))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)  # remove rounding drift from |q| = 1
    return np.where(q[..., 3:4] < 0.0, -q, q)


def _rotate(q: FloatArray, v: Sequence[float]) -> FloatArray:
    """v rotated by the unit quaternion q (x, y, z, w): q v q*."""
    qv = np.array([v[0], v[1], v[2], 0.0])
    conj = q * np.array([-1.0, -1.0, -1.0, 1.0])
    return _quat_mul(_quat_mul(q, qv), conj)[:3]


def machine_frame(machine: str) -> str:
    """Frame id of a machine body: ``machine/<id>``."""
    return f"machine/{machine}"


def frame_transform(pose: MachinePose, parent_frame: str = DEFAULT_FRAME) -> dict[str, Any]:
    """foxglove.FrameTransform parent_frame -> machine/<id> of a MachinePose (body -> roadway)."""
    qx, qy, qz, qw = (
        float(v) for v in quaternion_from_euler(pose.heading_deg, pose.pitch_deg, pose.roll_deg)
    )
    return {
        "timestamp": _time(pose.t_ns),
        "parent_frame_id": parent_frame,
        "child_frame_id": machine_frame(pose.machine),
        "translation": {"x": pose.x_m, "y": pose.y_m, "z": pose.z_m},
        "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }


def _vec(v: Sequence[float]) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q: Sequence[float]) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _pose(position: Sequence[float], orientation: Sequence[float] | None = None) -> dict[str, Any]:
    return {
        "position": _vec(position),
        "orientation": _quat(orientation) if orientation is not None else dict(
            IDENTITY_ORIENTATION),
    }  # fmt: skip


def _solid(
    position: Sequence[float],
    size: Sequence[float],
    color: Mapping[str, float],
    orientation: Sequence[float] | None = None,
) -> dict[str, Any]:
    """A foxglove.CubePrimitive / SpherePrimitive."""
    return {"pose": _pose(position, orientation), "size": _vec(size), "color": dict(color)}


def _cylinder(
    position: Sequence[float],
    size: Sequence[float],
    color: Mapping[str, float],
    orientation: Sequence[float] | None = None,
) -> dict[str, Any]:
    """A foxglove.CylinderPrimitive (axis along its z, straight sides)."""
    return {**_solid(position, size, color, orientation), "bottom_scale": 1.0, "top_scale": 1.0}


def _text(position: Sequence[float], text: str, size_m: float = 0.15) -> dict[str, Any]:
    """A foxglove.TextPrimitive facing the camera."""
    return {
        "pose": _pose(position),
        "billboard": True,
        "font_size": size_m,
        "scale_invariant": False,
        "color": dict(TEXT_COLOR),
        "text": text,
    }


def _line(points: Sequence[Sequence[float]], color: Mapping[str, float]) -> dict[str, Any]:
    """A foxglove.LinePrimitive strip through ``points`` (in the entity's frame)."""
    return {
        "type": 0,  # LINE_STRIP
        "pose": _pose((0.0, 0.0, 0.0)),
        "thickness": AXIS_LINE_M,
        "scale_invariant": False,
        "points": [_vec(p) for p in points],
        "color": dict(color),
        "colors": [],
        "indices": [],
    }


def _entity(
    t_ns: int,
    frame_id: str,
    ident: str,
    lifetime_ns: int,
    frame_locked: bool,
    metadata: Mapping[str, str] | None = None,
    **prims: list[dict[str, Any]],
) -> dict[str, Any]:
    """A foxglove.SceneEntity with every required field (unused primitive lists empty)."""
    unknown = set(prims) - set(PRIMITIVE_LISTS)
    if unknown:
        raise ValueError(f"not SceneEntity primitive lists: {sorted(unknown)}")
    entity: dict[str, Any] = {
        "timestamp": _time(t_ns),
        "frame_id": frame_id,
        "id": ident,
        "lifetime": _time(lifetime_ns),  # 0 = stays until replaced by the same id
        "frame_locked": frame_locked,
        "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
    }
    for name in PRIMITIVE_LISTS:
        entity[name] = list(prims.get(name, ()))
    return entity


def _update(*entities: dict[str, Any]) -> dict[str, Any]:
    return {"deletions": [], "entities": list(entities)}


def anchors_scene(
    anchors: Mapping[str, Sequence[float]], t_ns: int, frame: str = DEFAULT_FRAME
) -> dict[str, Any]:
    """SceneUpdate drawing every anchor as a labelled sphere in the site frame."""
    entities = [
        _entity(
            t_ns,
            frame,
            f"anchor/{aid}",
            0,
            False,
            {"anchor": aid},
            spheres=[_solid(pos, (ANCHOR_DIAMETER_M,) * 3, ANCHOR_COLOR)],
            texts=[_text((pos[0], pos[1], pos[2] + ANCHOR_DIAMETER_M), aid)],
        )
        for aid, pos in anchors.items()
    ]
    return _update(*entities)


@dataclass(frozen=True)
class Roadway:
    """The drawn roadway: a box along the planned axis (site frame, metres).

    ``start`` / ``end``: (x, y) of its two ends on the axis; ``left_m`` / ``right_m``: signed
    offsets of the left and right walls from the axis (left positive, so left_m > right_m; the
    axis need not run down the middle); ``floor_z`` / ``roof_z``: heights of floor and roof.
    """

    start: tuple[float, float]
    end: tuple[float, float]
    left_m: float
    right_m: float
    floor_z: float
    roof_z: float

    @property
    def width_m(self) -> float:
        return self.left_m - self.right_m


def roadway_of(
    anchors: Mapping[str, Sequence[float]],
    axis_start_m: Sequence[float] = (),
    axis_end_m: Sequence[float] = (),
) -> Roadway | None:
    """The roadway spanned by the anchors, along the site's planned axis ([site] axis_start_m
    -> axis_end_m; none: the site frame's x axis): from the first to the last anchor along the
    axis, from the rightmost to the leftmost anchor across it, floor at min(0, lowest anchor),
    roof at the highest anchor, all plus ROADWAY_MARGIN_M. None without anchors."""
    if not anchors:
        return None
    pts = np.array([tuple(p) for p in anchors.values()], dtype=float)
    if len(axis_start_m) == 3 and len(axis_end_m) == 3:
        a = np.array(axis_start_m[:2], dtype=float)
        d = np.array(axis_end_m[:2], dtype=float) - a
    else:
        a, d = np.zeros(2), np.array([1.0, 0.0])
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])  # left of the axis
    rel = pts[:, :2] - a
    along, across = rel @ d, rel @ n
    m = ROADWAY_MARGIN_M
    s0, s1 = float(along.min()) - m, float(along.max()) + m
    start, end = a + s0 * d, a + s1 * d
    return Roadway(
        start=(float(start[0]), float(start[1])),
        end=(float(end[0]), float(end[1])),
        left_m=float(across.max()) + m,
        right_m=float(across.min()) - m,
        floor_z=min(0.0, float(pts[:, 2].min())),
        roof_z=float(pts[:, 2].max()) + m,
    )


def roadway_scene(road: Roadway, t_ns: int, frame: str = DEFAULT_FRAME) -> dict[str, Any]:
    """SceneUpdate of the roadway: floor, left and right walls, roof (translucent) and the
    planned axis line on the floor, one entity ``roadway`` in the site frame."""
    (x0, y0), (x1, y1) = road.start, road.end
    length = math.hypot(x1 - x0, y1 - y0)
    yaw = math.degrees(math.atan2(y1 - y0, x1 - x0))
    q = quaternion_from_euler(yaw, 0.0, 0.0)
    height = road.roof_z - road.floor_z
    mid_z = (road.floor_z + road.roof_z) / 2
    width = road.width_m

    def at(across: float) -> tuple[float, float]:  # (x, y) mid-length, ``across`` left of the axis
        off = _rotate(q, (0.0, across, 0.0))
        return (x0 + x1) / 2 + float(off[0]), (y0 + y1) / 2 + float(off[1])

    mid = (road.left_m + road.right_m) / 2
    cubes = [
        _solid((*at(mid), road.floor_z - SLAB_M / 2), (length, width, SLAB_M), FLOOR_COLOR, q),
        _solid((*at(road.left_m), mid_z), (length, SLAB_M, height), WALL_COLOR, q),
        _solid((*at(road.right_m), mid_z), (length, SLAB_M, height), WALL_COLOR, q),
        _solid((*at(mid), road.roof_z + SLAB_M / 2), (length, width, SLAB_M), WALL_COLOR, q),
    ]
    z = road.floor_z + 0.01
    axis = _line([(x0, y0, z), (x1, y1, z)], AXIS_COLOR)
    entity = _entity(t_ns, frame, "roadway", 0, False, {"length_m": f"{length:.2f}"},
                     cubes=cubes, lines=[axis])  # fmt: skip
    return _update(entity)


def roadway_model_scene(road: rw.Roadway, t_ns: int,
                        frame: str = DEFAULT_FRAME) -> dict[str, Any]:
    """SceneUpdate of the site's roadway model ([site.roadway]): per axis segment a floor, two
    walls and a roof along the segment's heading and grade, and the centreline as a line on
    the floor; one entity ``roadway`` in the site frame (issue 20)."""
    a = road.axis_m
    cubes = []
    width, height = road.width_m, road.height_m
    for k in range(len(a) - 1):
        p0, p1 = a[k], a[k + 1]
        d = p1 - p0
        run = math.hypot(d[0], d[1])
        length = math.hypot(run, d[2])
        q = quaternion_from_euler(math.degrees(math.atan2(d[1], d[0])),
                                  math.degrees(math.atan2(d[2], run)), 0.0)  # fmt: skip
        mid = (p0 + p1) / 2

        def at(across: float, up: float, q: FloatArray = q, mid: FloatArray = mid) -> tuple[
                float, float, float]:  # fmt: skip
            off = _rotate(q, (0.0, across, up))
            return float(mid[0] + off[0]), float(mid[1] + off[1]), float(mid[2] + off[2])

        cubes += [
            _solid(at(0.0, -SLAB_M / 2), (length, width, SLAB_M), FLOOR_COLOR, q),
            _solid(at(width / 2, height / 2), (length, SLAB_M, height), WALL_COLOR, q),
            _solid(at(-width / 2, height / 2), (length, SLAB_M, height), WALL_COLOR, q),
            _solid(at(0.0, height + SLAB_M / 2), (length, width, SLAB_M), WALL_COLOR, q),
        ]
    axis = _line([(float(p[0]), float(p[1]), float(p[2]) + 0.01) for p in a], AXIS_COLOR)
    entity = _entity(t_ns, frame, "roadway", 0, False, {"length_m": f"{road.length_m:.2f}"},
                     cubes=cubes, lines=[axis])  # fmt: skip
    return _update(entity)


def body_scene(
    pose: MachinePose, body_size_m: Sequence[float] = DEFAULT_BODY_SIZE_M
) -> dict[str, Any]:
    """SceneUpdate drawing the machine body as a box centred on machine/<id> (follows /tf)."""
    top = (0.0, 0.0, float(body_size_m[2]) / 2 + 0.15)
    entity = _entity(
        pose.t_ns,
        machine_frame(pose.machine),
        f"machine/{pose.machine}/body",
        0,
        True,
        {"quality": pose.quality},
        cubes=[_solid((0.0, 0.0, 0.0), body_size_m, BODY_COLOR)],
        texts=[_text(top, pose.machine)],
    )
    return _update(entity)


def boom_scene(
    machine: str,
    t_ns: int,
    swing_deg: float,
    lift_deg: float,
    model: MachineModel = DEFAULT_MACHINE,
) -> dict[str, Any]:
    """SceneUpdate of the boom (a box from the pivot) and the cutting head (a cylinder on its
    end) of ``machine`` at the given swing and lift (degrees), in machine/<id> (follows /tf)."""
    q = quaternion_from_euler(swing_deg, lift_deg, 0.0)
    pivot = np.array(model.boom_pivot_m, dtype=float)
    length = model.boom_length_m
    boom_centre = pivot + _rotate(q, (length / 2, 0.0, 0.0))
    head_centre = pivot + _rotate(q, (length + model.head_length_m / 2, 0.0, 0.0))
    # A cylinder's axis is its z: turned +90 deg about y, z becomes the boom's x.
    q_head = _quat_mul(q, _axis_quat(np.array(math.pi / 2), 1))
    d = model.head_diameter_m
    entity = _entity(
        t_ns,
        machine_frame(machine),
        f"machine/{machine}/boom",
        0,
        True,
        {"swing_deg": f"{swing_deg:.2f}", "lift_deg": f"{lift_deg:.2f}"},
        cubes=[_solid(boom_centre, (length, model.boom_width_m, model.boom_width_m), BOOM_COLOR,
                      q)],
        cylinders=[_cylinder(head_centre, (d, d, model.head_length_m), HEAD_COLOR, q_head)],
    )  # fmt: skip
    return _update(entity)


def fix_scene(fix: TagFix, frame: str = DEFAULT_FRAME) -> dict[str, Any]:
    """SceneUpdate drawing a tag fix as a sphere in the site frame (expires after FIX_LIFETIME_NS)."""
    sphere = _solid((fix.x_m, fix.y_m, fix.z_m), (FIX_DIAMETER_M,) * 3, FIX_COLOR)
    entity = _entity(fix.t_ns, frame, f"tag/{fix.tag}", FIX_LIFETIME_NS, False, {"tag": fix.tag},
                     spheres=[sphere])  # fmt: skip
    return _update(entity)


def _angle(sample: PlcSample, name: str) -> float | None:
    v = sample.values.get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


class SceneBuilder:
    """The /tf and /scene views of a stream of roadtwin messages (archive and live alike).

    Keeps each machine's latest boom angles (from PlcSample ``boom_swing_deg`` /
    ``boom_lift_deg``; 0 until the PLC says otherwise) so that a pose redraws the boom too.
    Not thread-safe: one owner.
    """

    def __init__(
        self,
        anchors: Mapping[str, Sequence[float]] | None = None,
        *,
        frame: str = DEFAULT_FRAME,
        body_size_m: Sequence[float] = DEFAULT_BODY_SIZE_M,
        axis_start_m: Sequence[float] = (),
        axis_end_m: Sequence[float] = (),
        model: MachineModel | None = None,
        roadway_model: rw.Roadway | None = None,
    ) -> None:
        self.anchors = {str(k): tuple(float(c) for c in v) for k, v in (anchors or {}).items()}
        self.frame = frame
        self.body_size_m = tuple(float(c) for c in body_size_m)
        self.model = model or MachineModel(body_size_m=self.body_size_m)  # type: ignore[arg-type]
        self.roadway = roadway_of(self.anchors, axis_start_m, axis_end_m)
        #: The site's roadway model: drawn instead of the box spanned by the anchors.
        self.roadway_model = roadway_model
        self.boom: dict[str, tuple[float, float]] = {}

    def static(self, t_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """The /scene updates that never change: the anchors, then the roadway."""
        out: list[tuple[str, dict[str, Any]]] = []
        if self.anchors:
            out.append((SCENE_TOPIC, anchors_scene(self.anchors, t_ns, self.frame)))
        if self.roadway_model is not None:
            out.append((SCENE_TOPIC, roadway_model_scene(self.roadway_model, t_ns, self.frame)))
        elif self.roadway is not None:
            out.append((SCENE_TOPIC, roadway_scene(self.roadway, t_ns, self.frame)))
        return out

    def views(self, msg: Message) -> list[tuple[str, dict[str, Any]]]:
        """(topic, Foxglove object) views of one roadtwin message, in order."""
        if isinstance(msg, MachinePose):
            swing, lift = self.boom.get(msg.machine, (0.0, 0.0))
            return [
                (TF_TOPIC, frame_transform(msg, self.frame)),
                (SCENE_TOPIC, body_scene(msg, self.body_size_m)),
                (SCENE_TOPIC, boom_scene(msg.machine, msg.t_ns, swing, lift, self.model)),
            ]
        if isinstance(msg, TagFix):
            return [(SCENE_TOPIC, fix_scene(msg, self.frame))]
        if isinstance(msg, PlcSample):
            old = self.boom.get(msg.machine, (0.0, 0.0))
            swing = _angle(msg, BOOM_SWING_VAR)
            lift = _angle(msg, BOOM_LIFT_VAR)
            new = (old[0] if swing is None else swing, old[1] if lift is None else lift)
            self.boom[msg.machine] = new
            if new != old:  # a pose redraws it anyway; a PLC-only change is drawn now
                return [(SCENE_TOPIC, boom_scene(msg.machine, msg.t_ns, *new, self.model))]
        return []
