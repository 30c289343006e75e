"""Poisoned time (issue 10): a frame or fix dated far ahead of the host clock is refused and
counted, moves no watermark, and the real input of the same tag keeps flowing."""

from __future__ import annotations

import numpy as np

from helpers import LAB_4
from roadtwin.geometry.tdoa import ranges
from roadtwin.locator.service import LocatorCore, LocatorSettings
from roadtwin.messages import TagFix, TdoaFrame
from roadtwin.pose_fusion.service import MachineBody, PoseCore, PoseSettings

SITE = "lab"
NOW_NS = 1_765_620_000 * 10**9
HOUR_NS = 3600 * 10**9
IDS = ("A", "B", "C", "D")
BODY = np.array([[-0.75, 0.75, 0.35], [0.75, 0.75, 0.35], [-0.75, -0.75, 0.35]])


def clock() -> int:
    return NOW_NS


def frame(tag: str, seq: int, t_ns: int, p: np.ndarray) -> TdoaFrame:
    r = ranges(p, LAB_4)
    return TdoaFrame(site=SITE, tag=tag, seq=seq, t_ns=t_ns, anchor_a="A", anchor_b=["B", "C", "D"],
                     tdoa_m=[float(x) for x in r[1:] - r[0]], rx_count=4, source="test")  # fmt: skip


def test_locator_refuses_a_future_frame_and_keeps_tracking_the_tag() -> None:
    core = LocatorCore(LocatorSettings(site=SITE, anchor_ids=IDS, anchor_positions_m=LAB_4,
                                       max_ahead_s=5.0), clock_ns=clock)  # fmt: skip
    p = np.array([2.0, 1.5, 1.0])
    start = NOW_NS - 10 * 10**9
    assert len(core.process([frame("E", 0, start, p)])) == 1
    # one frame an hour ahead: refused before it can move the tag's watermark
    assert core.process([frame("E", 1, NOW_NS + HOUR_NS, p)]) == []
    assert core.counters()["rejected_future"] == 1
    fixes = [f for k in range(2, 12) for f in core.process([frame("E", k, start + k * 10**8, p)])]
    assert len(fixes) == 10  # every later real frame is located
    assert max(np.linalg.norm([f.x_m - p[0], f.y_m - p[1], f.z_m - p[2]]) for f in fixes) < 0.05
    # within the bound (4 s ahead) is accepted
    assert len(core.process([frame("E", 20, NOW_NS + 4 * 10**9, p)])) == 1
    assert core.unaccounted() == 0


def fix(tag: str, seq: int, t_ns: int, p: np.ndarray) -> TagFix:
    return TagFix(site=SITE, tag=tag, seq=seq, t_ns=t_ns, x_m=float(p[0]), y_m=float(p[1]),
                  z_m=float(p[2]), cov_m2=[1e-4, 0, 0, 1e-4, 0, 1e-4], solver="chan-taylor",
                  filter="kf", n_anchors=4, residual_m=0.0, flags=[])  # fmt: skip


def test_pose_fusion_refuses_a_future_fix_and_keeps_fusing() -> None:
    core = PoseCore(PoseSettings(site=SITE, machines=(MachineBody("RH1", ("E", "F", "G"), BODY),),
                                 max_ahead_s=5.0), clock_ns=clock)  # fmt: skip
    centre = np.array([2.0, 1.5, 0.7])
    t0 = NOW_NS - 10 * 10**9
    assert core.process([fix("E", 0, NOW_NS + HOUR_NS, centre + BODY[0])]) == []
    assert core.counters()["rejected_future"] == 1
    poses = []
    for k in range(5):
        t = t0 + k * 10**8
        poses += core.process([fix(tag, k, t, centre + BODY[i]) for i, tag in enumerate("EFG")])
    assert len(poses) == 5  # the refused fix held nothing back
    assert all(p.quality == "ok" for p in poses)
    assert np.allclose([poses[-1].x_m, poses[-1].y_m, poses[-1].z_m], centre, atol=1e-6)
