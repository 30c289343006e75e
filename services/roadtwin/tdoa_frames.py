"""TDOA rows grouped into frames: the one grouping of TDOA.csv rows that the offline locator
(`roadtwin locate`) and the offline machine pose filter (`roadtwin pose --tdoa`) share.

A synchronous blink is the rows of one (tag, t) with one reference anchor; an asynchronous pair
is a frame of two anchors. Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roadtwin.formats import AnchorSet, TdoaTable

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]


@dataclass(frozen=True)
class Frames:
    """Blinks as padded arrays: anchors (E, M, 3) ref first, d (E, M-1), valid (E, M-1);
    anchor_idx (E, M) the site index of each column (padding repeats the reference)."""

    tag: IntArray
    t_s: FloatArray
    anchors: FloatArray
    d: FloatArray
    valid: NDArray[np.bool_]
    n_tdoa: IntArray
    anchor_idx: IntArray



def group_frames(
    tag_idx: IntArray, table: TdoaTable, anchors: AnchorSet
) -> tuple[Frames, int, int]:
    """Group rows by (tag, t) into reference-anchor frames.

    Returns the frames, the number of rows in groups that are not a frame (several reference
    anchors, or an anchor twice) and the number of rows in valid frames.
    """
    order = np.lexsort((table.anchor_b, table.t_s, tag_idx))
    tg, t, a, b, d = (tag_idx[order], table.t_s[order], table.anchor_a[order],
                      table.anchor_b[order], table.tdoa_m[order])  # fmt: skip
    new = np.ones(t.size, dtype=bool)
    new[1:] = (tg[1:] != tg[:-1]) | (t[1:] != t[:-1])
    gid = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    size = np.diff(np.append(starts, t.size))
    # a frame: one reference anchor, each other anchor once, not the reference itself
    a_min = np.minimum.reduceat(a, starts)
    a_max = np.maximum.reduceat(a, starts)
    dup = np.zeros(t.size, dtype=bool)
    dup[1:] = (~new[1:]) & (b[1:] == b[:-1])
    bad = (a_min != a_max) | (np.add.reduceat(dup.astype(int), starts) > 0)
    bad |= np.add.reduceat((b == a).astype(int), starts) > 0
    good = ~bad
    m_max = int(size[good].max()) + 1 if np.any(good) else 2
    E = int(good.sum())
    pos = anchors.positions_m
    dd = np.zeros((E, m_max - 1))
    valid = np.zeros((E, m_max - 1), dtype=bool)
    frame_of_group = np.full(starts.size, -1)
    frame_of_group[good] = np.arange(E)
    rows = np.flatnonzero(good[gid])
    f = frame_of_group[gid[rows]]
    slot = rows - starts[gid[rows]]
    aidx = np.repeat(a[starts[good]][:, None], m_max, axis=1)  # padding: the reference
    aidx[f, slot + 1] = b[rows]
    anc = pos[aidx]
    dd[f, slot] = d[rows]
    valid[f, slot] = True
    frames = Frames(
        tag=tg[starts[good]],
        t_s=t[starts[good]],
        anchors=anc,
        d=dd,
        valid=valid,
        n_tdoa=size[good],
        anchor_idx=aidx,
    )
    return frames, int(size[bad].sum()), int(size[good].sum())
