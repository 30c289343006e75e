"""pose-fusion with ``[pose] method = "filter"`` (the default): TdoaFrame + PlcSample -> MachinePose.

Per machine of the site a `geometry.machine_filter.MachinePoseFilter` (the body from
[[machines]], the roadway from [site.roadway], origin_height_m and track_gauge_m from the
machine) and a `geometry.plc_screen.PlcScreen`. Frames of the machine's body tags are collected
into an epoch: it closes when every body tag has a frame in it, or when a frame comes that is
later than EPOCH_WINDOW_S after its first frame or of a tag already in it (then a tag is
missing: ``stale_tag:<tag>``). The PlcSamples taken since the last epoch, screened, are fed
first (in time order; a sample older than the filter's time is applied at that time, one
older than plc_late_s is dropped and counted), then the epoch; each epoch gives one
MachinePose with t_ns = its newest frame, inputs = what the filter used, sigma from its
covariance and the quality of docs/quality.md.

The PLC is never trusted blindly and never stops the pose: a sample of another site or machine
is counted and ignored; an out-of-range, jumping, bad-quality or out-of-order sample is refused
by the screen (flag ``plc_out_of_range`` / ``plc_jump`` / ...); a feed silent for more than
plc_screen.STALE_S is ``plc_stale:<group>`` and the filter runs on without it (standstill then
comes from the data); an inclinometer or odometry sample the filter's chi^2 gate refuses is
``inclinometer_rejected`` / ``odometry_rejected``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from roadtwin.constants import NS_PER_S
from roadtwin.geometry.machine_filter import FilterParams, MachinePoseFilter, UwbFrames
from roadtwin.geometry.plc_screen import PlcScreen
from roadtwin.geometry.roadway import Roadway
from roadtwin.messages import MachinePose, PlcSample, TdoaFrame
from roadtwin.pose_fusion.filter_batch import EPOCH_WINDOW_S, quality_of, uwb_flags
from roadtwin.services import AheadGuard, Counters

#: A PLC sample this much older than the filter's time is dropped (s).
PLC_LATE_S = 1.0
#: Overloaded, a batch holds more of a machine's frames than the filter can work in time
#: (each epoch costs milliseconds). A machine whose frames in a batch span more than this
#: (s) is behind: only its newest epoch (the frames within EPOCH_WINDOW_S of its newest) is
#: worked, the older frames shed and counted (``shed_stale``). The filter predicts across the
#: gap, the twin gets the freshest pose, and the next batch is small again, so the gaps stay
#: under the filter's restart time however many machines there are (issue 24). A host
#: hiccup shorter than this loses nothing.
BACKLOG_KEEP_S = 0.5

FILTER_COUNTERS = (
    "frames_received",
    "poses_published",
    "dropped",
    "shed_stale",
    "rejected_site",
    "rejected_unknown_tag",
    "rejected_unknown_anchor",
    "rejected_out_of_order",
    "rejected_future",
    "batch_errors",
    "publish_errors",
    "epochs",
    "uwb_contradicts",
    "reinit",
    "outside_roadway",
    "plc_samples_received",
    "plc_samples_kept",
    "plc_rejected_unknown",
    "plc_rejected_future",
    "plc_late",
    "plc_refused",
    "plc_stale",
    "inclinometer_rejected",
    "odometry_rejected",
    "unprocessed_at_stop",
)


@dataclass(frozen=True, eq=False)
class FilterMachine:
    """A machine of the filter: id, tags in order, body (K, 3), floor height, gauge."""

    id: str
    tags: tuple[str, ...]
    body_m: np.ndarray
    origin_height_m: float | None = None
    track_gauge_m: float | None = None


@dataclass
class _State:
    m: FilterMachine
    filt: MachinePoseFilter
    screen: PlcScreen
    frames: list[TdoaFrame] = field(default_factory=list)
    plc: list[PlcSample] = field(default_factory=list)
    last_t_ns: dict[str, int] = field(default_factory=dict)
    plc_flags: list[str] = field(default_factory=list)
    last_plc_t_ns: int = -1


class FilterCore:
    """TdoaFrame + PlcSample -> MachinePose for every machine of the site; no bus.
    One thread calls `process` and `take_plc`; `latest_plc` may be called from any thread."""

    def __init__(
        self, site: str, machines: Sequence[FilterMachine], anchors: dict[str, np.ndarray],
        roadway: Roadway | None, params: FilterParams | None = None, max_ahead_s: float = 5.0,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:  # fmt: skip
        self.site = site
        self.anchors = anchors
        self._ahead = AheadGuard(max_ahead_s, clock_ns)
        self._counters = Counters(FILTER_COUNTERS)
        self.count = self._counters.count
        self.counters = self._counters.snapshot
        self._m: dict[str, _State] = {}
        self._tag: dict[str, tuple[str, int]] = {}
        p = params or FilterParams()
        for m in machines:
            f = MachinePoseFilter(m.body_m, p, roadway, m.origin_height_m, m.track_gauge_m)
            self._m[m.id] = _State(m, f, PlcScreen())
            for k, t in enumerate(m.tags):
                self._tag[t] = (m.id, k)
        self._latest_plc: dict[str, PlcSample] = {}
        self._lock = threading.Lock()

    def filter_of(self, machine: str) -> MachinePoseFilter:
        return self._m[machine].filt

    def latest_plc(self, machine: str) -> PlcSample | None:
        with self._lock:
            return self._latest_plc.get(machine)

    def take_plc(self, samples: Iterable[PlcSample]) -> None:
        """Queue each machine's samples for its next epoch (they never wait on the UWB)."""
        limit = self._ahead.limit_ns()
        for s in samples:
            self.count("plc_samples_received")
            st = self._m.get(s.machine)
            if s.site != self.site or st is None:
                self.count("plc_rejected_unknown")
                continue
            if s.t_ns > limit:
                self.count("plc_rejected_future")
                continue
            st.plc.append(s)
            self.count("plc_samples_kept")
            with self._lock:
                held = self._latest_plc.get(s.machine)
                if held is None or s.t_ns > held.t_ns:
                    self._latest_plc[s.machine] = s

    def shed_backlog(self, batch: Sequence[object]) -> list[object]:
        """``batch`` with, of each machine whose frames in it span more than BACKLOG_KEEP_S,
        only its newest epoch's frames (the others counted ``shed_stale``); PLC samples, and
        frames the checks of :meth:`process` will refuse (they set no machine's span), pass
        through."""
        limit = self._ahead.limit_ns()
        span: dict[str, tuple[int, int]] = {}
        for m in batch:
            slot = self._tag.get(m.tag) if isinstance(m, TdoaFrame) else None
            if slot is not None and m.site == self.site and m.t_ns <= limit:
                lo, hi = span.get(slot[0], (m.t_ns, m.t_ns))
                span[slot[0]] = (min(lo, m.t_ns), max(hi, m.t_ns))
        keep_ns, epoch_ns = int(BACKLOG_KEEP_S * NS_PER_S), int(EPOCH_WINDOW_S * NS_PER_S)
        cut = {mid: hi - epoch_ns for mid, (lo, hi) in span.items() if hi - lo > keep_ns}
        out: list[object] = []
        for m in batch:
            slot = self._tag.get(m.tag) if isinstance(m, TdoaFrame) else None
            if slot is None or m.t_ns >= cut.get(slot[0], m.t_ns):
                out.append(m)
        if len(out) < len(batch):
            self.count("shed_stale", len(batch) - len(out))
        return out

    def process(self, frames: Sequence[TdoaFrame]) -> list[MachinePose]:
        """Take a batch of frames (any order); returns the poses of the epochs they close."""
        self.count("frames_received", len(frames))
        limit = self._ahead.limit_ns()
        out: list[MachinePose] = []
        for fr in sorted(frames, key=lambda f: f.t_ns):
            if fr.site != self.site:
                self.count("rejected_site")
                continue
            if fr.t_ns > limit:
                self.count("rejected_future")
                continue
            slot = self._tag.get(fr.tag)
            if slot is None:
                self.count("rejected_unknown_tag")
                continue
            if fr.anchor_a not in self.anchors or any(b not in self.anchors for b in fr.anchor_b):
                self.count("rejected_unknown_anchor")
                continue
            st = self._m[slot[0]]
            if fr.t_ns <= st.last_t_ns.get(fr.tag, -1):
                self.count("rejected_out_of_order")
                continue
            st.last_t_ns[fr.tag] = fr.t_ns
            if st.frames and (
                fr.t_ns - st.frames[0].t_ns > EPOCH_WINDOW_S * NS_PER_S
                or any(f.tag == fr.tag for f in st.frames)
            ):
                pose = self._close(st)
                if pose is not None:
                    out.append(pose)
            st.frames.append(fr)
            if {f.tag for f in st.frames} == set(st.m.tags):
                pose = self._close(st)
                if pose is not None:
                    out.append(pose)
        return out

    def _feed_plc(self, st: _State, until_ns: int) -> None:
        filt = st.filt
        keep: list[PlcSample] = []
        for s in sorted(st.plc, key=lambda s: s.t_ns):
            if s.t_ns > until_ns:
                keep.append(s)
                continue
            t = s.t_ns / NS_PER_S
            now = filt.t_s if np.isfinite(filt.t_s) else t
            if filt.initialised and t < now - PLC_LATE_S:
                self.count("plc_late")
                continue
            res = st.screen.take(t, s.values, bad=s.quality == "bad")
            if res.flags:
                self.count("plc_refused")
            st.plc_flags += [f for f in res.flags if f not in st.plc_flags]
            ta = max(t, now) if filt.initialised else t
            if res.inclinometer is not None and filt.initialised:
                if not filt.update_inclinometer(ta, *res.inclinometer):
                    self.count("inclinometer_rejected")
                    if "inclinometer_rejected" not in st.plc_flags:
                        st.plc_flags.append("inclinometer_rejected")
            if res.tracks is not None and filt.initialised:
                if not filt.update_odometry(ta, *res.tracks):
                    self.count("odometry_rejected")
                    if "odometry_rejected" not in st.plc_flags:
                        st.plc_flags.append("odometry_rejected")
        st.plc = keep

    def _close(self, st: _State) -> MachinePose | None:
        frames, st.frames = st.frames, []
        m, filt = st.m, st.filt
        t_ns = max(f.t_ns for f in frames)
        self._feed_plc(st, t_ns)
        M = max(len(f.anchor_b) for f in frames) + 1
        Fn = len(frames)
        anchors = np.zeros((Fn, M, 3))
        d = np.zeros((Fn, M - 1))
        valid = np.zeros((Fn, M - 1), bool)
        tag = np.zeros(Fn, dtype=np.int_)
        t_s = np.zeros(Fn)
        for i, f in enumerate(frames):
            tag[i] = self._tag[f.tag][1]
            t_s[i] = f.t_ns / NS_PER_S
            anchors[i, :] = self.anchors[f.anchor_a]
            for j, (b, v) in enumerate(zip(f.anchor_b, f.tdoa_m, strict=True)):
                anchors[i, j + 1] = self.anchors[b]
                d[i, j] = v
                valid[i, j] = True
        t = t_ns / NS_PER_S
        if filt.initialised and t < filt.t_s:
            self.count("rejected_out_of_order", Fn)
            return None
        r = filt.update_uwb(t, UwbFrames(tag, t_s, anchors, d, valid))
        self.count("epochs")
        if r.contradicts:
            self.count("uwb_contradicts")
        if r.reinit:
            self.count("reinit")
        if not filt.initialised:
            return None
        flags, st.plc_flags = st.plc_flags, []
        for g in ("inclinometer", "tracks"):
            if st.screen.stale(g, t):
                flags.append(f"plc_stale:{g}")
                self.count("plc_stale")
        odo = st.screen.seen("tracks") and not st.screen.stale("tracks", t)
        if not odo and filt.standstill_detected(t):
            filt.update_standstill(t, detected=True)
        flags += uwb_flags(r, filt)
        if "outside_roadway" in flags:
            self.count("outside_roadway")
        present = {f.tag for f in frames}
        flags += [f"stale_tag:{tg}" for tg in m.tags if tg not in present]
        est = filt.pose()
        quality = quality_of(est.sigma_m, est.sigma_deg, flags)
        rms = r.rms_m if np.isfinite(r.rms_m) else 0.0
        return MachinePose(
            site=self.site, machine=m.id, t_ns=t_ns,
            x_m=float(est.p[0]), y_m=float(est.p[1]), z_m=float(est.p[2]),
            heading_deg=est.heading_deg, pitch_deg=est.pitch_deg, roll_deg=est.roll_deg,
            fit_rms_m=float(rms), tags=[tg for tg in m.tags if tg in present],
            quality=quality,  # type: ignore[arg-type]
            flags=flags,
            sigma_m=_finite(est.sigma_m), sigma_deg=_finite(est.sigma_deg),
            inputs=list(est.inputs),
        )  # fmt: skip


def _finite(values: np.ndarray) -> list[float]:
    """Three standard deviations, or none when they are not finite."""
    return [float(v) for v in values] if np.all(np.isfinite(values)) else []


def filter_core_from_site(site: object, clock_ns: Callable[[], int] = time.time_ns) -> FilterCore:
    """A FilterCore from a loaded SiteConfig: anchors, [[machines]] (with track_gauge_m and
    origin_height_m; 0 = not known), [site.roadway], [locator] sigma_toa_m."""
    from roadtwin.config import SiteConfig

    assert isinstance(site, SiteConfig)
    pos = site.anchor_positions_m()
    anchors = {a: pos[i] for i, a in enumerate(site.anchor_ids)}
    machines = [
        FilterMachine(m.id, m.tag_ids, m.body_positions_m(), m.origin_height_m or None,
                      m.track_gauge_m or None)
        for m in site.machines
    ]
    sigma = getattr(site.locator, "sigma_toa_m", None)
    params = FilterParams(sigma_toa_m=float(sigma)) if sigma else FilterParams()
    return FilterCore(site.name, machines, anchors, site.roadway, params,
                      site.site.max_ahead_s, clock_ns)  # fmt: skip
