"""Seeded simulation: per-blink, per-anchor receive times on the synchronised anchor clock, and
the TDOA streams derived from them.

The record level is what an anchor reports: (tag, seq, anchor, rx_time_s, heard). TDOAs are
computed from those receive times only, tdoa_ab = c (rx_b - rx_a), exactly as a server would.
Everything is vectorised over blinks x anchors; the same seed gives bit-identical arrays.

Time resolution: rx_time_s is float64 seconds, so at time T a receive time is resolved to about
T * 2.2e-16 s, i.e. a TDOA floor of ~4 um at T = 60 s and ~0.2 mm after one hour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import ConfigError
from roadtwin.geometry.pose import rotation_from_euler
from roadtwin.geometry.tdoa import ranges
from roadtwin.sim.channel import (
    SPEED_OF_LIGHT_MPS,
    ChannelConfig,
    link_errors,
    obstacle_errors,
    realistic_errors,
)
from roadtwin.sim.site import Scenario

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class ReceiveRecords:
    """What the anchors saw. Blink axis B (sorted by time, then tag), anchor axis M.

    tag (B,) index into tag_ids; seq (B,) per-tag blink counter; t_s (B,) emission instant;
    rx_time_s (B, M) arrival on the common anchor clock, NaN where not heard; heard (B, M);
    nlos (B, M) the link was obstructed. Truth for analysis: range_m (B, M) true distance,
    error_m (B, M) total range error, nlos_bias_m (B, M) the NLOS bias part (0 when clear),
    outlier (B, M).
    """

    tag_ids: tuple[str, ...]
    anchor_ids: tuple[str, ...]
    tag: IntArray
    seq: IntArray
    t_s: FloatArray
    rx_time_s: FloatArray
    heard: BoolArray
    nlos: BoolArray
    range_m: FloatArray
    error_m: FloatArray
    nlos_bias_m: FloatArray
    outlier: BoolArray

    def flat(self) -> dict[str, NDArray]:
        """One record per (blink, anchor): keys tag, seq, t_s, anchor, rx_time_s, heard, nlos,
        each (B * M,), blink-major."""
        B, M = self.heard.shape
        return {
            "tag": np.repeat(self.tag, M),
            "seq": np.repeat(self.seq, M),
            "t_s": np.repeat(self.t_s, M),
            "anchor": np.tile(np.arange(M), B),
            "rx_time_s": self.rx_time_s.ravel(),
            "heard": self.heard.ravel(),
            "nlos": self.nlos.ravel(),
        }


@dataclass(frozen=True, eq=False)
class Truth:
    """tag_pos_m (B, 3): each blink's tag position (rows aligned with ReceiveRecords).
    Poses per machine id: pose_t_s (N,), pose_pos_m (N, 3), pose_angles_deg (N, 3) heading,
    pitch, roll, one row per blink cycle of that machine."""

    tag_pos_m: FloatArray
    pose_t_s: dict[str, FloatArray]
    pose_pos_m: dict[str, FloatArray]
    pose_angles_deg: dict[str, FloatArray]


@dataclass(frozen=True, eq=False)
class Simulation:
    scenario: Scenario
    duration_s: float
    seed: int
    channel: ChannelConfig
    records: ReceiveRecords
    truth: Truth


@dataclass(frozen=True, eq=False)
class TdoaRows:
    """TDOA measurements, one per row: t_s, tag (index), anchor_a, anchor_b (indices),
    tdoa_m = dist(tag, b) - dist(tag, a) + errors, tdoa_true_m (truth), blink (row of records)."""

    tag_ids: tuple[str, ...]
    anchor_ids: tuple[str, ...]
    t_s: FloatArray
    tag: IntArray
    anchor_a: IntArray
    anchor_b: IntArray
    tdoa_m: FloatArray
    tdoa_true_m: FloatArray
    blink: IntArray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def _blinks(
    scenario: Scenario, duration_s: float
) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
    """(tag, seq, t_s, tag position (B, 3)) of all blinks in [0, duration_s), sorted by t, tag.

    A tag's world position at its blink instant is p = R(t) b + c(t) from its machine's trajectory.
    """
    tags, seqs, times, poss = [], [], [], []
    k = 0
    for m in scenario.machines:
        n = int(np.ceil(duration_s * m.blink_rate_hz - 1e-9))
        cycle_t = np.arange(n) / m.blink_rate_hz  # t_c = seq / f
        kk = np.arange(k, k + len(m.tag_ids))
        t = cycle_t[None, :] + kk[:, None] * scenario.tdma_slot_s  # TDMA slot of tag k, (K, n)
        centre, ang = m.trajectory.evaluate(t)
        R = rotation_from_euler(ang[..., 0], ang[..., 1], ang[..., 2])  # (K, n, 3, 3)
        poss.append((np.einsum("knij,kj->kni", R, m.body) + centre).reshape(-1, 3))  # R b + c
        tags.append(np.repeat(kk, n))
        seqs.append(np.tile(np.arange(n), kk.size))
        times.append(t.ravel())
        k += kk.size
    tag = np.concatenate(tags)
    seq = np.concatenate(seqs)
    t = np.concatenate(times)
    pos = np.concatenate(poss)
    keep = t < duration_s
    tag, seq, t, pos = tag[keep], seq[keep], t[keep], pos[keep]
    order = np.lexsort((tag, t))
    return tag[order], seq[order], t[order], pos[order]


def simulate(
    scenario: Scenario,
    duration_s: float | None = None,
    seed: int = 0,
    channel: ChannelConfig | None = None,
) -> Simulation:
    """Simulate every blink of every tag for duration_s (default: the scenario's) and its
    reception at every anchor. Deterministic in (scenario, duration_s, seed, channel)."""
    cfg = ChannelConfig() if channel is None else channel
    dur = scenario.default_duration_s if duration_s is None else float(duration_s)
    if dur <= 0:
        raise ConfigError("duration_s must be > 0")
    tag, seq, t, pos = _blinks(scenario, dur)
    anchors = scenario.anchor_positions
    M = anchors.shape[0]
    rng_r = ranges(pos, anchors)  # R_i = |p - a_i|, (B, M)
    B = t.shape[0]
    link = (tag[:, None] * M + np.arange(M)[None, :]).ravel()  # link id of (tag, anchor)
    seeds = np.random.SeedSequence(seed)
    err = link_errors(
        seeds,
        np.repeat(t, M),
        link,
        len(scenario.tag_ids) * M,
        rng_r.ravel(),
        cfg,
    )
    shape = (B, M)
    heard = err.heard.reshape(shape)
    error = err.error_m.reshape(shape)
    nlos = err.nlos.reshape(shape)
    bias = err.nlos_bias_m.reshape(shape)
    if cfg.nlos and scenario.obstacles:
        # static obstacles: a separate random stream (spawned after link_errors' four), so the
        # other components draw the same numbers with or without obstacles
        obs = scenario.obstacles
        excess, crossed, lost = obstacle_errors(
            np.random.default_rng(seeds.spawn(1)[0]), pos, anchors,
            np.array([o.lo for o in obs]), np.array([o.hi for o in obs]),
            np.array([o.excess_m for o in obs]), np.array([o.spread_m for o in obs]),
            np.array([o.p_block for o in obs]),
        )  # fmt: skip
        error = error + excess
        bias = bias + excess
        nlos = nlos | crossed
        heard = heard & ~lost
    if cfg.pattern_bias_m > 0 or cfg.clock_offset_sigma_m > 0 or cfg.clock_wander_sigma_m > 0 \
            or cfg.p_miss_burst > 0:  # fmt: skip
        # the realistic channel (issue 23): antenna pattern, anchor clocks, burst losses; the
        # clock residual moves the anchor's time stamp, counted in error_m as range-equivalent
        pattern, clock, burst = realistic_errors(seed, t, tag, pos, anchors, cfg)
        error = error + pattern + clock
        heard = heard & ~burst
    rx = t[:, None] + (rng_r + error) / SPEED_OF_LIGHT_MPS  # rx = t_tx + (R + e) / c
    rx = np.where(heard, rx, np.nan)
    rec = ReceiveRecords(
        tag_ids=scenario.tag_ids,
        anchor_ids=scenario.anchor_ids,
        tag=tag,
        seq=seq,
        t_s=t,
        rx_time_s=rx,
        heard=heard,
        nlos=nlos,
        range_m=rng_r,
        error_m=error,
        nlos_bias_m=bias,
        outlier=err.outlier.reshape(shape),
    )
    return Simulation(scenario, dur, seed, cfg, rec, _truth(scenario, dur, pos))


def _truth(scenario: Scenario, duration_s: float, tag_pos: FloatArray) -> Truth:
    pt, pp, pa = {}, {}, {}
    for m in scenario.machines:
        n = int(np.ceil(duration_s * m.blink_rate_hz - 1e-9))
        t = np.arange(n) / m.blink_rate_hz
        t = t[t < duration_s]
        pos, ang = m.trajectory.evaluate(t)
        pt[m.id], pp[m.id], pa[m.id] = t, pos, ang
    return Truth(tag_pos, pt, pp, pa)


def sync_frames(
    records: ReceiveRecords, reference: str = "first", min_anchors: int = 2
) -> TdoaRows:
    """Synchronous TDOA frames: per blink heard by >= min_anchors anchors, one row per other
    heard anchor b against the reference a: tdoa = c (rx_b - rx_a)  (paper eq. 1, D_i = R_i - R_1).

    reference: "first" = the first anchor in anchor order that heard the blink;
    "earliest" = the earliest arrival (the shortest measured path, usually the best-heard one).
    Rows are ordered by blink, then anchor; t_s is the blink instant.
    """
    heard = records.heard
    M = heard.shape[1]
    if reference == "first":
        ref = np.argmax(heard, axis=1)  # first True in anchor order
    elif reference == "earliest":
        ref = np.argmin(np.where(heard, records.rx_time_s, np.inf), axis=1)
    else:
        raise ConfigError(f"reference must be 'first' or 'earliest', got {reference!r}")
    ok = heard.sum(axis=1) >= max(min_anchors, 2)
    sel = heard & ok[:, None] & (np.arange(M)[None, :] != ref[:, None])
    b_idx, a_b = np.nonzero(sel)  # row-major: by blink then anchor
    a_a = ref[b_idx]
    rx = records.rx_time_s
    tdoa = SPEED_OF_LIGHT_MPS * (rx[b_idx, a_b] - rx[b_idx, a_a])  # d_ab = c (t_b - t_a)
    true = records.range_m[b_idx, a_b] - records.range_m[b_idx, a_a]  # |p - b| - |p - a|
    return TdoaRows(
        records.tag_ids,
        records.anchor_ids,
        records.t_s[b_idx],
        records.tag[b_idx],
        a_a,
        a_b,
        tdoa,
        true,
        b_idx,
    )


def async_pairs(records: ReceiveRecords, ring: tuple[int, ...] | None = None) -> TdoaRows:
    """Asynchronous pair stream (TDOA2/TDOA3 style): blink number seq of a tag is measured by one
    pair only, the (seq mod n)-th pair of the ring (A-B, B-C, ..., last-A), so each pair has its
    own instants. A pair whose two anchors did not both hear the blink gives no row.

    ring: anchor indices in ring order (default all anchors in scenario order).
    """
    M = records.heard.shape[1]
    ring_a = np.arange(M) if ring is None else np.asarray(ring, dtype=int)
    if ring_a.size < 2 or np.unique(ring_a).size != ring_a.size or ring_a.max() >= M:
        raise ConfigError("ring must list >= 2 distinct anchor indices")
    k = records.seq % ring_a.size
    a = ring_a[k]
    b = ring_a[(k + 1) % ring_a.size]
    rows = np.arange(records.t_s.shape[0])
    ok = records.heard[rows, a] & records.heard[rows, b]
    bi, a, b = rows[ok], a[ok], b[ok]
    rx = records.rx_time_s
    tdoa = SPEED_OF_LIGHT_MPS * (rx[bi, b] - rx[bi, a])  # d_ab = c (t_b - t_a)
    true = records.range_m[bi, b] - records.range_m[bi, a]
    return TdoaRows(
        records.tag_ids, records.anchor_ids, records.t_s[bi], records.tag[bi], a, b, tdoa, true, bi
    )
