"""Offline `roadtwin pose`: FIXES.csv (or .mcap) of the body tags -> POSE.csv."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import InputError
from roadtwin.formats import POSE_COLUMNS, FixTable, read_body, read_fixes_csv, write_csv
from roadtwin.geometry.pose import RigidFit, pose_small_angle, rigid_fit
from roadtwin.pose_fusion.align import align_tags

METHODS = ("rigid", "small-angle")


@dataclass(frozen=True)
class PoseTable:
    t_s: NDArray[np.float64]
    fit: RigidFit
    skipped: int  # base epochs with too few tags to form a pose


def poses_from_fixes(
    fixes: FixTable,
    body: dict[str, NDArray[np.float64]],
    method: str = "rigid",
    max_gap_s: float = 0.5,
) -> PoseTable:
    """Align the body tags' fixes on one time base and solve the pose of every epoch at once."""
    if method not in METHODS:
        raise InputError("--method", f"unknown method {method!r}; use one of {', '.join(METHODS)}")
    names = list(body)
    present = [n for n in names if np.any(fixes.tag == n)]
    missing = [n for n in names if n not in present]
    if len(present) < 3:
        raise InputError(
            "fixes", f"need fixes of at least 3 body tags; missing {', '.join(missing)}"
        )
    if method == "small-angle" and missing:
        raise InputError("fixes", f"small-angle pose needs tags E, F, G; missing {missing}")
    t_base, world = align_tags(fixes.t_s, fixes.tag, fixes.pos_m, names, max_gap_s)
    layout = np.stack([body[n] for n in names])
    if method == "rigid":
        fit = rigid_fit(world, layout)
    else:
        fit = pose_small_angle(world[:, 0], world[:, 1], world[:, 2], layout)
    keep = fit.valid
    kept = RigidFit(*(getattr(fit, f)[keep] for f in RigidFit.__dataclass_fields__))
    return PoseTable(t_s=t_base[keep], fit=kept, skipped=int(np.count_nonzero(~keep)))


def pose_files(
    body_path: Path, input_path: Path, output_path: Path, method: str, max_gap_s: float
) -> tuple[PoseTable, int]:
    """POSE.csv from FIXES.csv (or .mcap): (the poses, with the epochs skipped, rows written)."""
    body = read_body(body_path)
    if input_path.suffix == ".mcap":
        from roadtwin.archive_format.reader import fix_rows_from_mcap

        fixes = _fixes_from_columns(fix_rows_from_mcap(input_path), input_path)
    else:
        fixes = read_fixes_csv(input_path)
    table = poses_from_fixes(fixes, body, method=method, max_gap_s=max_gap_s)
    f = table.fit
    return table, write_csv(
        output_path,
        POSE_COLUMNS,
        [
            table.t_s.tolist(),
            f.t[:, 0].tolist(),
            f.t[:, 1].tolist(),
            f.t[:, 2].tolist(),
            f.heading_deg.tolist(),
            f.pitch_deg.tolist(),
            f.roll_deg.tolist(),
        ],
    )


def _fixes_from_columns(cols: object, path: Path) -> FixTable:
    t_s, tag, x, y, z = cols  # type: ignore[misc]
    if len(t_s) == 0:
        raise InputError(str(path), "archive holds no tag fixes")
    return FixTable(
        t_s=np.asarray(t_s, dtype=float),
        tag=np.asarray(tag),
        pos_m=np.stack([np.asarray(x), np.asarray(y), np.asarray(z)], axis=1).astype(float),
        extra={},
    )
