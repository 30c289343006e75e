"""The pose-fusion service: the machine pose of every machine of the site -> MachinePose.

With ``[pose] method = "filter"`` (the default) it runs the machine pose filter on the body
tags' TdoaFrames and the machines' PlcSamples (`roadtwin.pose_fusion.filter_core`,
`roadtwin.geometry.machine_filter`). With ``"rigid"`` or ``"paper"`` it fits the tags' TagFix,
as described below.

``main(site_config)`` subscribes ``roadtwin/<site>/tag/*/fix`` and ``machine/*/plc``. :class:`PoseCore` keeps, per
machine of the site, the latest fix of each body tag. A machine's epoch is complete when every
tag that is not missing has a fix not yet used in a pose, all within ``[pose] max_tag_skew_ms``
of the newest (the tags of one machine blink together), and at least 3 tags take part. A tag is
missing when its fix is older than ``stale_ms`` before the newest (or it never reported, and the
machine's first fix is that old): the pose is then formed from the others and flagged ``stale_tag:<tag>``. Complete epochs are solved by the
rigid-body fit (weighted Kabsch, ``geometry.pose.rigid_fit``; or the paper's eq. 22-23 with
``method = "paper"``), one vectorised call per machine over its complete epochs of the batch, and
published on ``roadtwin/<site>/machine/<id>/pose`` with t_ns = the newest fix used. A pose is
published once per (machine, t_ns): a repeated fix does not produce a second one.

quality (what it means to a user; docs/quality.md):

- "ok": every body tag took part with a fresh, filtered fix (no tag's track restarted at it),
  and the rigid fit's RMS residual is <= fit_rms_degraded_m: the tags agree with the body
  geometry to within the positioning noise;
- "degraded": usable with care: a tag is missing (``stale_tag:<tag>``), a tag's track has just
  (re)started so its fix is an unfiltered snapshot (``tag_restart:<tag>``), or the residual is
  between fit_rms_degraded_m and fit_rms_bad_m;
- "bad": the residual exceeds fit_rms_bad_m: the tags disagree with the body by more than the
  positioning can explain (NLOS, a wrong fix); do not steer by it.

The latest PlcSample of each machine (``roadtwin/<site>/machine/<id>/plc``, from plc-collector)
is kept: :meth:`PoseCore.latest_plc` (the inclinometer and track speeds a later fusion uses; the
pose is not changed by it yet). Older or equally old samples, samples of other sites or
machines and samples dated beyond ``max_ahead_s`` are counted and ignored.

Tags farther than ``tag_residual_m`` from the fitted pose are flagged ``tag_residual:<tag>``.
Fixes of tags on no machine are counted (``rejected_unknown_tag``) and ignored; fixes dated
more than ``[site] max_ahead_s`` ahead of this host's clock are refused (``rejected_future``)
before they touch any state.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from roadtwin import keys
from roadtwin.config import PoseConfig, SiteSection
from roadtwin.errors import RoadtwinError
from roadtwin.geometry.pose import (
    MIN_TAGS,
    flag_bad_tags,
    pose_covariance,
    pose_small_angle,
    rigid_fit,
)
from roadtwin.messages import MachinePose, PlcSample, TagFix, TdoaFrame
from roadtwin.services import (
    NS_PER_S,
    SYSTEM_CLOCK,
    WARM_HISTORY_S,
    AheadGuard,
    Clock,
    Counters,
    ServiceLoop,
    serve_batches,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.config import SiteConfig

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

SERVICE = "pose-fusion"
#: Nanoseconds per millisecond.
NS_PER_MS = 1_000_000
#: Fixes waiting for the loop; beyond this they are dropped and counted (a few seconds of a
#: large site: 100 tags at 10 Hz).
QUEUE_SIZE = 10_000
#: Under overload the oldest queued fix makes room for the new one, and a fix that waited
#: longer than this (s) is shed (``shed_stale``): the freshest poses go out (issue 24).
MAX_WAIT_S = 0.5
#: Once the stop is requested, what is still queued is handled for at most this long (s); the
#: rest is counted (``unprocessed_at_stop``) and logged, not worked through: on a loaded host
#: the machine pose filter's backlog (up to QUEUE_SIZE frames, ~5 ms of CPU per epoch idle,
#: many times that under load) made a stop take 6 s at a load average of 20, past `roadtwin
#: up`'s budget (issue 22). Its inputs are on the bus, in the store and the archive.
STOP_DRAIN_S = 0.5
#: Messages handled between two looks at the stop (a slice of a batch).
STOP_SLICE = 30

#: A tag whose track restarted within this time (s) is on a new track: an epoch that fits such
#: tags together with tags not restarted as recently, and disagrees (rms > fit_rms_bad_m), is a
#: mix of two tracks of one jump (the tags' tracks see a lap jump a frame or a few apart), and
#: gives no pose.
RESTART_MIX_S = 1.0

COUNTERS = (
    "fixes_received",
    "poses_published",
    "dropped",
    "shed_stale",
    "rejected_site",
    "rejected_unknown_tag",
    "rejected_out_of_order",
    "rejected_duplicate",
    "epochs_incomplete_skew",
    "fit_invalid",
    "withheld_mixed_restart",
    "publish_errors",
    "rejected_future",
    "batch_errors",
    "plc_samples_received",
    "plc_samples_kept",
    "plc_rejected_unknown",
    "plc_rejected_out_of_order",
    "plc_rejected_future",
    "unprocessed_at_stop",
)
#: TagFix flag of a fix at which the tag's track (re)started (roadtwin.locator.service).
FIX_FLAG_RESTART = "restart"


#: The [pose] defaults, for settings built without a site file (tests, tools).
_POSE = PoseConfig()


@dataclass(frozen=True, eq=False)
class MachineBody:
    """A machine's tags (ids in order) and their body-frame positions (K, 3)."""

    id: str
    tags: tuple[str, ...]
    body_m: FloatArray


@dataclass(frozen=True, eq=False)
class PoseSettings:
    """Everything the service needs; every default is [pose]'s (roadtwin.config.PoseConfig).

    Nothing is checked here: the site file's values were when it loaded (config._pose: the
    method's tags, stale_ms >= max_tag_skew_ms > 0, ...); :func:`settings_from_site` derives
    these from them."""

    site: str
    machines: tuple[MachineBody, ...]
    method: str = _POSE.method
    max_tag_skew_ms: float = _POSE.max_tag_skew_ms
    stale_ms: float = _POSE.stale_ms
    fit_rms_degraded_m: float = _POSE.fit_rms_degraded_m
    fit_rms_bad_m: float = _POSE.fit_rms_bad_m
    tag_residual_m: float = _POSE.tag_residual_m
    health_interval_s: float = _POSE.health_interval_s
    instance: str = _POSE.instance
    #: Fixes dated further ahead of this host's clock are refused ([site] max_ahead_s).
    max_ahead_s: float = SiteSection.max_ahead_s


def settings_from_site(site_config: SiteConfig) -> PoseSettings:
    """PoseSettings from a loaded SiteConfig ([site] name, [[machines]], [pose])."""
    p = site_config.pose
    return PoseSettings(
        site=site_config.name,
        machines=tuple(
            MachineBody(m.id, m.tag_ids, m.body_positions_m()) for m in site_config.machines
        ),
        method=p.method,
        max_tag_skew_ms=p.max_tag_skew_ms,
        stale_ms=p.stale_ms,
        fit_rms_degraded_m=p.fit_rms_degraded_m,
        fit_rms_bad_m=p.fit_rms_bad_m,
        tag_residual_m=p.tag_residual_m,
        health_interval_s=p.health_interval_s,
        instance=p.instance,
        max_ahead_s=site_config.site.max_ahead_s,
    )


@dataclass
class _Epoch:
    """A complete epoch waiting for its fit: world (K, 3) with NaN rows for missing tags."""

    machine: int
    t_ns: int
    world: FloatArray
    missing: NDArray[np.bool_]
    restarted: NDArray[np.bool_]
    cov: FloatArray  # (K, 3, 3) the fixes' covariances (NaN for missing tags)
    #: Some of the present tags' tracks restarted within RESTART_MIX_S, the others not.
    mixed_restart: bool = False


def _full_cov(upper: list[float]) -> FloatArray:
    """The 3x3 covariance of a TagFix's upper triangle [xx, xy, xz, yy, yz, zz]."""
    xx, xy, xz, yy, yz, zz = upper
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], dtype=float)


def _sigmas(values: FloatArray) -> list[float]:
    """The three standard deviations of a pose, or none when they are not finite."""
    return [float(v) for v in values] if np.all(np.isfinite(values)) else []


class PoseCore:
    """Tag fixes -> machine poses; no bus. One thread calls :meth:`process` and
    :meth:`take_plc`; :meth:`latest_plc` may be called from any thread.

    clock_ns (injected) is read only to refuse fixes and samples dated beyond max_ahead_s.
    """

    def __init__(self, settings: PoseSettings, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.settings = settings
        self._ahead = AheadGuard(settings.max_ahead_s, clock_ns)
        self._slot: dict[str, tuple[int, int]] = {}
        for mi, m in enumerate(settings.machines):
            for k, tag in enumerate(m.tags):
                self._slot[tag] = (mi, k)
        k_max = max((len(m.tags) for m in settings.machines), default=0)
        n = len(settings.machines)
        self._pos = np.full((n, k_max, 3), np.nan)
        self._cov = np.full((n, k_max, 3, 3), np.nan)  # each held fix's covariance (m^2)
        self._t_ns = np.full((n, k_max), -1, dtype=np.int64)  # -1: no fix yet
        self._used = np.zeros((n, k_max), dtype=bool)
        self._restart = np.zeros((n, k_max), dtype=bool)  # the fix held is a track restart
        self._restart_ns = np.full((n, k_max), -1, dtype=np.int64)  # its track's last restart
        self._last_pub = np.full(n, -1, dtype=np.int64)
        self._first_ns = np.full(n, -1, dtype=np.int64)  # first fix of the machine
        self._skew_ns = round(settings.max_tag_skew_ms * NS_PER_MS)
        self._stale_ns = round(settings.stale_ms * NS_PER_MS)
        self._counters = Counters(COUNTERS)
        self.count = self._counters.count
        self.counters = self._counters.snapshot
        self._plc: dict[str, PlcSample] = {}
        self._plc_lock = threading.Lock()

    def take_plc(self, samples: Iterable[PlcSample]) -> None:
        """Keep each machine's newest PlcSample (by its OPC UA source time t_ns)."""
        limit_ns = self._ahead.limit_ns()
        machines = {m.id for m in self.settings.machines}
        for s in samples:
            self.count("plc_samples_received")
            if s.site != self.settings.site or s.machine not in machines:
                self.count("plc_rejected_unknown")
            elif s.t_ns > limit_ns:  # a future time would hide every later sample
                self.count("plc_rejected_future")
            else:
                with self._plc_lock:
                    held = self._plc.get(s.machine)
                    if held is not None and s.t_ns <= held.t_ns:
                        self.count("plc_rejected_out_of_order")
                        continue
                    self._plc[s.machine] = s
                self.count("plc_samples_kept")

    def latest_plc(self, machine: str) -> PlcSample | None:
        """The newest PlcSample of ``machine`` taken so far (None before the first)."""
        with self._plc_lock:
            return self._plc.get(machine)

    def process(self, fixes: Sequence[TagFix]) -> list[MachinePose]:
        """Take a batch of fixes (any order); returns the poses they complete, in time order."""
        self.count("fixes_received", len(fixes))
        epochs: list[_Epoch] = []
        limit_ns = self._ahead.limit_ns()
        for fix in sorted(fixes, key=lambda f: f.t_ns):  # bookkeeping only; fits are batched
            if fix.site != self.settings.site:
                self.count("rejected_site")
                continue
            if fix.t_ns > limit_ns:  # never let a future time move the tag's watermark
                self.count("rejected_future")
                continue
            slot = self._slot.get(fix.tag)
            if slot is None:
                self.count("rejected_unknown_tag")
                continue
            mi, k = slot
            if fix.t_ns < self._t_ns[mi, k]:
                self.count("rejected_out_of_order")
                continue
            if fix.t_ns == self._t_ns[mi, k]:
                self.count("rejected_duplicate")
                continue
            self._pos[mi, k] = (fix.x_m, fix.y_m, fix.z_m)
            self._cov[mi, k] = _full_cov(fix.cov_m2)
            self._t_ns[mi, k] = fix.t_ns
            self._used[mi, k] = False
            self._restart[mi, k] = FIX_FLAG_RESTART in fix.flags
            if self._restart[mi, k]:
                self._restart_ns[mi, k] = fix.t_ns
            if self._first_ns[mi] < 0:
                self._first_ns[mi] = fix.t_ns
            epoch = self._complete(mi)
            if epoch is not None:
                epochs.append(epoch)
        return self._solve(epochs)

    def _complete(self, mi: int) -> _Epoch | None:
        """The epoch of machine mi if it is complete now (and mark its fixes used)."""
        K = len(self.settings.machines[mi].tags)
        t = self._t_ns[mi, :K]
        newest = int(t.max())
        # a tag that never reported is waited for during stale_ms after the machine's first fix
        never = (t < 0) & (newest - self._first_ns[mi] >= self._stale_ns)
        missing = never | ((t >= 0) & (t < newest - self._stale_ns))
        waiting = ~missing & ((t < 0) | self._used[mi, :K] | (t < newest - self._skew_ns))
        if np.any(waiting) or np.count_nonzero(~missing) < MIN_TAGS:
            return None
        if newest <= self._last_pub[mi]:
            return None
        self._used[mi, :K] |= ~missing
        self._last_pub[mi] = newest
        world = np.where(missing[:, None], np.nan, self._pos[mi, :K])
        recent = (self._restart_ns[mi, :K] >= 0) & (
            newest - self._restart_ns[mi, :K] <= RESTART_MIX_S * NS_PER_S
        )
        present = ~missing
        mixed = bool(np.any(recent & present) and not np.all(recent[present]))
        return _Epoch(mi, newest, world, missing, self._restart[mi, :K] & ~missing,
                      self._cov[mi, :K].copy(), mixed)  # fmt: skip

    def _solve(self, epochs: list[_Epoch]) -> list[MachinePose]:
        s = self.settings
        out: list[MachinePose] = []
        for mi in sorted({e.machine for e in epochs}):
            mine = [e for e in epochs if e.machine == mi]
            mach = s.machines[mi]
            world = np.stack([e.world for e in mine])  # (N, K, 3)
            if s.method == "paper":
                fit = pose_small_angle(world[:, 0], world[:, 1], world[:, 2], mach.body_m)
            else:
                fit = rigid_fit(world, mach.body_m)
            # the uncertainty of the rigid fit, from the fixes' covariances (first order); the
            # paper's small-angle model has no such propagation here: none is given
            if s.method == "paper":
                sigma_m = sigma_deg = np.full((len(mine), 3), np.nan)
            else:
                sigma_m, sigma_deg = pose_covariance(fit, mach.body_m,
                                                     np.stack([e.cov for e in mine]))  # fmt: skip
            bad = flag_bad_tags(fit, s.tag_residual_m)  # (N, K)
            for n, e in enumerate(mine):
                if not fit.valid[n]:
                    self.count("fit_invalid")
                    continue
                rms = float(fit.rms_m[n])
                if e.mixed_restart and rms > s.fit_rms_bad_m:
                    # fixes of new tracks fitted with those of tracks that have not yet seen the
                    # same jump: no pose of the machine at all (docs/quality.md); withheld, the
                    # twin keeps its last pose
                    self.count("withheld_mixed_restart")
                    continue
                flags = [f"tag_residual:{tag}" for k, tag in enumerate(mach.tags)
                         if bad[n, k] and not e.missing[k]]  # fmt: skip
                flags += [f"stale_tag:{tag}" for k, tag in enumerate(mach.tags) if e.missing[k]]
                flags += [f"tag_restart:{tag}" for k, tag in enumerate(mach.tags)
                          if e.restarted[k]]  # fmt: skip
                if rms > s.fit_rms_bad_m:
                    quality = "bad"
                elif rms > s.fit_rms_degraded_m or np.any(e.missing) or np.any(e.restarted):
                    quality = "degraded"
                else:
                    quality = "ok"
                out.append(
                    MachinePose(
                        site=s.site,
                        machine=mach.id,
                        t_ns=e.t_ns,
                        x_m=float(fit.t[n, 0]),
                        y_m=float(fit.t[n, 1]),
                        z_m=float(fit.t[n, 2]),
                        heading_deg=float(fit.heading_deg[n]),
                        pitch_deg=float(fit.pitch_deg[n]),
                        roll_deg=float(fit.roll_deg[n]),
                        fit_rms_m=rms,
                        tags=[tag for k, tag in enumerate(mach.tags) if not e.missing[k]],
                        quality=quality,  # type: ignore[arg-type]
                        flags=flags,
                        sigma_m=_sigmas(sigma_m[n]),
                        sigma_deg=_sigmas(sigma_deg[n]),
                    )
                )
        out.sort(key=lambda p: p.t_ns)
        return out


class StopBudget:
    """Handles a batch in slices of STOP_SLICE messages in time order; once ``stop`` is set, for
    at most ``drain_s`` more (from when a slice first saw it), then counts what is left as
    ``unprocessed_at_stop`` and returns. Worker and final drain share one budget."""

    def __init__(self, stop: threading.Event, monotonic: Callable[[], float],
                 count: Callable[..., object], drain_s: float = STOP_DRAIN_S) -> None:  # fmt: skip
        self._stop = stop
        self._monotonic = monotonic
        self._count = count
        self.drain_s = drain_s
        self._deadline: float | None = None

    def slices(self, batch: Sequence[Any]) -> Iterable[list[Any]]:
        """``batch`` sorted by time, in slices, until the budget is spent."""
        ordered = sorted(batch, key=lambda m: m.t_ns)
        for i in range(0, len(ordered), STOP_SLICE):
            if self._stop.is_set():
                now = self._monotonic()
                if self._deadline is None:
                    self._deadline = now + self.drain_s
                if now >= self._deadline:
                    left = len(ordered) - i
                    self._count("unprocessed_at_stop", left)
                    _log.warning("%s: stopping: %d queued message(s) left unprocessed after "
                                 "%.1f s (a backlog is not worked through at a stop)", SERVICE,
                                 left, self.drain_s)  # fmt: skip
                    return
            yield ordered[i : i + STOP_SLICE]


def _batch_handler(core: Any, loop: ServiceLoop, kind: type[TagFix] | type[TdoaFrame],
                   shed: Callable[[list[Any]], list[Any]] | None = None,
                   warm: bool = False) -> Callable[[list[Any]], None]:  # fmt: skip
    """The worker's ``handle(batch)`` for a core (PoseCore: TagFix; FilterCore: TdoaFrame): the
    PLC samples taken, the ``kind`` messages processed, the poses published, slice by slice
    under a :class:`StopBudget`. ``shed(batch)``: what of a batch is worked (the filter's
    backlog cap); not applied to the first batch when it is a ``warm`` start's recovered
    history, which is worked whole."""
    budget = StopBudget(loop.stop, loop.clock.monotonic, core.count)
    warming = warm

    def handle(batch: list[Any]) -> None:
        nonlocal warming
        if shed is not None and not warming:
            batch = shed(batch)
        warming = False
        for part in budget.slices(batch):
            core.take_plc(m for m in part if isinstance(m, PlcSample))
            try:
                poses = core.process([m for m in part if isinstance(m, kind)])
            except RoadtwinError as exc:  # input the checks missed: count, log, serve on
                core.count("batch_errors")
                _log.warning("%s: batch of %d messages failed: %s", SERVICE, len(part), exc)
                continue
            loop.publish_all(poses, core.count, "poses_published")

    return handle


def main(
    site: SiteConfig,
    *,
    stop: threading.Event | None = None,
    ready: Callable[[PoseCore], None] | None = None,
    clock: Clock | None = None,
) -> int:
    """Run pose-fusion until SIGINT/SIGTERM (or ``stop``); returns 0, or EXIT_WORKER_FAILED.

    A ``get`` on ``roadtwin/<site>/machine/*/pose`` answers the latest pose of each machine.
    """
    settings = settings_from_site(site)
    clock = clock if clock is not None else SYSTEM_CLOCK
    if settings.method == "filter":
        return _main_filter(site, settings, stop, ready, clock)
    core = PoseCore(settings, clock.time_ns)
    loop = ServiceLoop(SERVICE, settings.site, settings.instance, counters=core.counters,
                       health_interval_s=settings.health_interval_s, stop=stop, clock=clock,
                       metrics=site.metrics)  # fmt: skip
    _log.info("%s: machines %s", SERVICE, [m.id for m in settings.machines])
    handle = _batch_handler(core, loop, TagFix)
    return serve_batches(
        loop, site.bus, source=keys.kind_wildcard(settings.site, keys.KIND_FIX), msg_type=TagFix,
        output=keys.kind_wildcard(settings.site, keys.KIND_POSE), handle=handle,
        queue_size=QUEUE_SIZE, on_drop=lambda: core.count("dropped"),
        also=[(keys.kind_wildcard(settings.site, keys.KIND_PLC), PlcSample)],
        warm_s=WARM_HISTORY_S, ready=None if ready is None else lambda: ready(core),
        shed_oldest=True, max_wait_s=MAX_WAIT_S,
        on_stale=lambda n: core.count("shed_stale", n), status=_overload_status(loop),
    )  # fmt: skip


def _overload_status(loop: ServiceLoop) -> Callable[[dict[str, int], dict[str, int]], str]:
    """The heartbeat's status: "degraded", reason overloaded, when input was shed (stale or
    dropped) since the last heartbeat; else "ok"."""

    def status(now: dict[str, int], last: dict[str, int]) -> str:
        shed = any(now.get(c, 0) > last.get(c, 0) for c in ("shed_stale", "dropped"))
        loop.beat.reason = "overloaded" if shed else ""
        return "degraded" if shed else "ok"

    return status


def _main_filter(
    site: SiteConfig, settings: PoseSettings, stop: threading.Event | None,
    ready: Callable[[Any], None] | None, clock: Clock,
) -> int:  # fmt: skip
    """``[pose] method = "filter"``: the machine pose filter on the body tags' TdoaFrames and
    the machines' PlcSamples (`roadtwin.pose_fusion.filter_core`)."""
    from roadtwin.pose_fusion.filter_core import filter_core_from_site

    core = filter_core_from_site(site, clock.time_ns)
    loop = ServiceLoop(SERVICE, settings.site, settings.instance, counters=core.counters,
                       health_interval_s=settings.health_interval_s, stop=stop, clock=clock,
                       metrics=site.metrics)  # fmt: skip
    _log.info("%s: machine pose filter for %s", SERVICE, [m.id for m in settings.machines])
    handle = _batch_handler(core, loop, TdoaFrame, shed=core.shed_backlog, warm=True)

    return serve_batches(
        loop, site.bus, source=keys.kind_wildcard(settings.site, keys.KIND_TDOA),
        msg_type=TdoaFrame, output=keys.kind_wildcard(settings.site, keys.KIND_POSE),
        handle=handle, queue_size=QUEUE_SIZE, on_drop=lambda: core.count("dropped"),
        also=[(keys.kind_wildcard(settings.site, keys.KIND_PLC), PlcSample)],
        warm_s=WARM_HISTORY_S,  # a restart recovers its input (issue 22)
        ready=None if ready is None else lambda: ready(core),
        # Overloaded, the filter works on each machine's freshest frames (shed_backlog; the
        # filter predicts across what was shed) instead of falling behind until its queue is
        # full (issue 24). No shedding by the wait in the inbox: after a burst that would
        # shed the newest frames too.
        shed_oldest=True, status=_overload_status(loop),
    )  # fmt: skip


if __name__ == "__main__":  # python -m roadtwin.pose_fusion.service [SITE.toml]
    import sys

    from roadtwin.services import run_service

    sys.exit(run_service(SERVICE, sys.argv[1] if len(sys.argv) > 1 else None))
