"""Foxglove 3D views of roadtwin messages: ``foxglove.FrameTransform`` and ``foxglove.SceneUpdate``.

Pure functions building the JSON objects the archiver writes on ``/tf`` and ``/scene``, so an
archive opens in Foxglove's 3D panel. The field names follow Foxglove's published JSON Schemas
(``timestamp {sec, nsec}``, ``parent_frame_id``, ``child_frame_id``, ``translation {x, y, z}``,
``rotation {x, y, z, w}``; a SceneUpdate holds ``deletions`` and ``entities``, each entity a
``frame_id``, ``id``, ``timestamp``, ``lifetime``, ``frame_locked`` and primitive lists such as
``cubes`` / ``spheres`` with ``pose {position, orientation}``, ``size`` and ``color {r, g, b, a}``).
The schemas below are our own, restricted to the fields we emit.

Rotation convention (DESIGN.md): world-from-body R = Rz(heading) Ry(-pitch) Rx(roll), so the
transform roadway -> machine/<id> maps body coordinates into the roadway frame, which is what a
FrameTransform from parent ``roadway`` to child ``machine/<id>`` means in Foxglove.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.messages import MachinePose, TagFix

FloatArray = NDArray[np.float64]

#: Schema names Foxglove recognises (the JSON Schema content is informative only).
FRAME_TRANSFORM_SCHEMA_NAME = "foxglove.FrameTransform"
SCENE_UPDATE_SCHEMA_NAME = "foxglove.SceneUpdate"
#: Topics of the Foxglove channels.
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"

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
#: 5 x 3 x 3 m test room. Real sites give theirs in the site file.
DEFAULT_BODY_SIZE_M = (1.2, 0.6, 0.5)

NS_PER_S = 1_000_000_000

ANCHOR_COLOR = {"r": 0.95, "g": 0.75, "b": 0.1, "a": 1.0}
BODY_COLOR = {"r": 0.9, "g": 0.45, "b": 0.1, "a": 0.6}
FIX_COLOR = {"r": 0.2, "g": 0.6, "b": 1.0, "a": 0.9}
IDENTITY_ORIENTATION = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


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


def _entity(
    t_ns: int, frame_id: str, ident: str, lifetime_ns: int, frame_locked: bool, **prims: Any
) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": _time(t_ns),
        "frame_id": frame_id,
        "id": ident,
        "lifetime": _time(lifetime_ns),  # 0 = stays until replaced by the same id
        "frame_locked": frame_locked,
        "metadata": [],
    }
    entity.update(prims)
    return entity


def anchors_scene(
    anchors: Mapping[str, Sequence[float]], t_ns: int, frame: str = DEFAULT_FRAME
) -> dict[str, Any]:
    """SceneUpdate drawing every anchor as a sphere in the site frame (one entity per anchor)."""
    entities = [
        _entity(
            t_ns,
            frame,
            f"anchor/{aid}",
            0,
            False,
            spheres=[
                {
                    "pose": {"position": _vec(pos), "orientation": dict(IDENTITY_ORIENTATION)},
                    "size": _vec((ANCHOR_DIAMETER_M,) * 3),
                    "color": dict(ANCHOR_COLOR),
                }
            ],
            metadata=[{"key": "anchor", "value": aid}],
        )
        for aid, pos in anchors.items()
    ]
    return {"deletions": [], "entities": entities}


def body_scene(
    pose: MachinePose, body_size_m: Sequence[float] = DEFAULT_BODY_SIZE_M
) -> dict[str, Any]:
    """SceneUpdate drawing the machine body as a box centred on machine/<id> (follows /tf)."""
    cube = {
        "pose": {"position": _vec((0.0, 0.0, 0.0)), "orientation": dict(IDENTITY_ORIENTATION)},
        "size": _vec(body_size_m),
        "color": dict(BODY_COLOR),
    }
    entity = _entity(
        pose.t_ns,
        machine_frame(pose.machine),
        f"machine/{pose.machine}/body",
        0,
        True,
        cubes=[cube],
    )
    entity["metadata"] = [{"key": "quality", "value": pose.quality}]
    return {"deletions": [], "entities": [entity]}


def fix_scene(fix: TagFix, frame: str = DEFAULT_FRAME) -> dict[str, Any]:
    """SceneUpdate drawing a tag fix as a sphere in the site frame (expires after FIX_LIFETIME_NS)."""
    sphere = {
        "pose": {
            "position": _vec((fix.x_m, fix.y_m, fix.z_m)),
            "orientation": dict(IDENTITY_ORIENTATION),
        },
        "size": _vec((FIX_DIAMETER_M,) * 3),
        "color": dict(FIX_COLOR),
    }
    entity = _entity(fix.t_ns, frame, f"tag/{fix.tag}", FIX_LIFETIME_NS, False, spheres=[sphere])
    entity["metadata"] = [{"key": "tag", "value": fix.tag}]
    return {"deletions": [], "entities": [entity]}


# ---------------------------------------------------------------------------------------------
# JSON Schemas of the two Foxglove messages, restricted to the fields emitted above.

_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def _obj(props: Mapping[str, Any], description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": dict(props)}
    if description:
        out["description"] = description
    return out


_NUM = {"type": "number"}
_TIME = _obj(
    {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "Time since the Unix epoch",
)
_DURATION = _obj(
    {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "Duration; zero means forever",
)
_VECTOR3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_QUATERNION = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, "RGBA in [0, 1]")
_POSE = _obj({"position": _VECTOR3, "orientation": _QUATERNION})
_PRIMITIVE = _obj({"pose": _POSE, "size": _VECTOR3, "color": _COLOR})

FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "$schema": _DIALECT,
    "title": FRAME_TRANSFORM_SCHEMA_NAME,
    "description": "A transform between two named coordinate frames in 3D space",
    **_obj(
        {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VECTOR3,
            "rotation": _QUATERNION,
        }
    ),
}

SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "$schema": _DIALECT,
    "title": SCENE_UPDATE_SCHEMA_NAME,
    "description": "An update to the entities displayed in a 3D scene",
    **_obj(
        {
            "deletions": {
                "type": "array",
                "items": _obj(
                    {
                        "timestamp": _TIME,
                        "type": {"type": "integer", "enum": [0, 1]},
                        "id": {"type": "string"},
                    }
                ),
            },
            "entities": {
                "type": "array",
                "items": _obj(
                    {
                        "timestamp": _TIME,
                        "frame_id": {"type": "string"},
                        "id": {"type": "string"},
                        "lifetime": _DURATION,
                        "frame_locked": {"type": "boolean"},
                        "metadata": {
                            "type": "array",
                            "items": _obj({"key": {"type": "string"}, "value": {"type": "string"}}),
                        },
                        "cubes": {"type": "array", "items": _PRIMITIVE},
                        "spheres": {"type": "array", "items": _PRIMITIVE},
                    }
                ),
            },
        }
    ),
}
