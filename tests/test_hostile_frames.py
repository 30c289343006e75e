"""Hostile frames (issue 10): random anchor layouts with coplanar and collinear subsets, random
drop patterns, NaN and huge TDOAs. `roadtwin locate` (locate_table), the locator service's core
and pose-fusion's core never raise, give only finite estimates, and account for every frame.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roadtwin.errors import InputError
from roadtwin.formats import AnchorSet, TdoaTable
from roadtwin.geometry.tdoa import ranges
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.locator.service import LocatorCore, LocatorSettings
from roadtwin.messages import TagFix, TdoaFrame
from roadtwin.pose_fusion.service import MachineBody, PoseCore, PoseSettings

SITE = "hostile"
#: Simulated times sit in the past (the future bound refuses times ahead of the clock).
T0_NS = 1_700_000_000 * 10**9
HUGE_M = 1.0e6

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])  # fmt: skip


@st.composite
def layouts(draw: st.DrawFn) -> np.ndarray:
    """4-8 anchors in a 40 x 5 x 3.5 m roadway; some layouts put a subset on one line or one
    plane (walls at repeating heights), the case that failed whole files before."""
    m = draw(st.integers(4, 8))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    pos = rng.uniform([0, 0, 0.2], [40, 5, 3.5], size=(m, 3))
    kind = draw(st.sampled_from(["general", "collinear3", "coplanar4", "two_walls"]))
    if kind == "collinear3":
        pos[1:4, 1] = pos[1, 1]
        pos[1:4, 2] = pos[1, 2]  # anchors 1-3 on one line along x
    elif kind == "coplanar4" and m >= 5:
        pos[:4, 2] = 1.5  # anchors 0-3 at one height
    elif kind == "two_walls":
        pos[:, 1] = np.where(np.arange(m) % 2 == 0, 0.1, 4.9)
        pos[:, 2] = np.where(np.arange(m) % 4 < 2, 2.6, 1.4)  # repeating heights
    return pos


@st.composite
def streams(draw: st.DrawFn) -> tuple[np.ndarray, list[tuple[float, str, list[int], list[float]]]]:
    """A layout and frames (t_s, tag, heard anchors ref first, tdoa_m) with hostile values."""
    pos = draw(layouts())
    m = pos.shape[0]
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    n = draw(st.integers(5, 60))
    frames = []
    t = 0.0
    for _ in range(n):
        t += float(rng.choice([0.1, 0.1, 0.1, 0.0, 3.0, 400.0]))  # repeats and silences
        tag = str(rng.choice(["E", "F", "G"]))
        p = rng.uniform([-5, -2, -1], [45, 7, 5])
        k = int(rng.integers(2, m + 1))
        heard = [int(a) for a in rng.permutation(m)[:k]]
        r = ranges(p, pos[heard])
        d = r[1:] - r[0] + rng.normal(0, 0.05, k - 1)
        hostile = rng.random(k - 1)
        d = np.where(hostile < 0.1, HUGE_M * np.sign(rng.normal(size=k - 1)), d)
        d = np.where((hostile >= 0.1) & (hostile < 0.15), rng.uniform(-50, 50, k - 1), d)
        frames.append((t, tag, heard, [float(x) for x in d]))
    return pos, frames


def _ids(m: int) -> tuple[str, ...]:
    return tuple(f"A{i}" for i in range(m))


@pytest.mark.parametrize("filt", ["none", "kf", "mckf"])
@SETTINGS
@given(data=streams(), cut=st.integers(1, 7))
def test_locator_core_never_raises_and_accounts(filt: str, data, cut: int) -> None:
    pos, frames = data
    ids = _ids(pos.shape[0])
    core = LocatorCore(LocatorSettings(site=SITE, anchor_ids=ids, anchor_positions_m=pos,
                                       filter=filt))  # fmt: skip
    msgs = [
        TdoaFrame(site=SITE, tag=tag, seq=i, t_ns=T0_NS + round(t * 1e9), anchor_a=ids[h[0]],
                  anchor_b=[ids[a] for a in h[1:]], tdoa_m=d, rx_count=len(h), source="test")
        for i, (t, tag, h, d) in enumerate(frames)
    ]  # fmt: skip
    fixes = []
    for i in range(0, len(msgs), cut):  # micro-batches of `cut` frames
        fixes += core.process(msgs[i : i + cut])
    for f in fixes:
        assert np.all(np.isfinite([f.x_m, f.y_m, f.z_m, *f.cov_m2, f.residual_m]))
    c = core.counters()
    assert c["frames_received"] == len(msgs)
    assert core.unaccounted() == 0, c
    assert core.fixes_emitted() == len(fixes)


@pytest.mark.parametrize("filt", ["none", "kf", "mckf"])
@SETTINGS
@given(data=streams(), nan_share=st.floats(0.0, 0.3))
def test_locate_table_never_raises(filt: str, data, nan_share: float) -> None:
    pos, frames = data
    rng = np.random.default_rng(len(frames))
    t, tag, a, b, d = [], [], [], [], []
    for ts, tg, h, dd in frames:
        for j, x in enumerate(dd):
            t.append(ts)
            tag.append(tg)
            a.append(h[0])
            b.append(h[1 + j])
            d.append(np.nan if rng.random() < nan_share else x)
    table = TdoaTable(np.array(t), np.array(tag), np.array(a), np.array(b), np.array(d))
    aset = AnchorSet("roadway", _ids(pos.shape[0]), pos)
    try:
        fixes = locate_table(table, aset, LocateOptions(filter=filt, sigma_toa_m=0.05))
    except InputError as exc:  # the documented bad-input answer: nothing plausible, no fix
        assert "no plausible" in str(exc) or "no fix" in str(exc)
        return
    assert np.all(np.isfinite(fixes.pos_m))
    assert len(fixes) <= len({(ts, tg) for ts, tg, _, _ in frames})


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 80),
    degenerate=st.booleans(),
)
def test_pose_core_never_raises(seed: int, n: int, degenerate: bool) -> None:
    """Fixes anywhere (huge, coincident tags, duplicates, out of order, unknown tags)."""
    rng = np.random.default_rng(seed)
    body = np.array([[-0.75, 0.75, 0.35], [0.75, 0.75, 0.35], [-0.75, -0.75, 0.35]])
    core = PoseCore(PoseSettings(site=SITE, machines=(MachineBody("RH1", ("E", "F", "G"), body),)))
    fixes = []
    for i in range(n):
        p = rng.uniform(-1e4, 1e4, 3) if rng.random() < 0.1 else rng.uniform(0, 5, 3)
        if degenerate:
            p = np.zeros(3)  # every tag on one point: the fit is not determined
        fixes.append(TagFix(
            site=SITE, tag=str(rng.choice(["E", "F", "G", "X"])), seq=i,
            t_ns=T0_NS + int(rng.integers(0, 50)) * 10**8, x_m=float(p[0]), y_m=float(p[1]),
            z_m=float(p[2]), cov_m2=[1e-4, 0, 0, 1e-4, 0, 1e-4], solver="chan-taylor",
            filter="mckf", n_anchors=4, residual_m=0.01, flags=[],
        ))  # fmt: skip
    poses = []
    for i in range(0, n, 5):
        poses += core.process(fixes[i : i + 5])
    for p in poses:
        assert np.all(np.isfinite([p.x_m, p.y_m, p.z_m, p.heading_deg, p.pitch_deg, p.roll_deg]))
        assert p.quality in ("ok", "degraded", "bad")
