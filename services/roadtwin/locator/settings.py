"""What the locator service runs with: its [locator] config, the site's anchors and name.

Every tuning default is the site file's ([locator] in roadtwin.config.LocatorConfig); nothing
here declares a value of its own, so the service, the site file and its documentation cannot
drift apart. Nothing is checked here either: the site file's values were when it loaded
(roadtwin.config._locator, naming the key), and these settings derive from them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from roadtwin.config import LocatorConfig, SiteConfig, SiteSection
from roadtwin.geometry.nlos_modes import NlosModeModel
from roadtwin.locator.chain import Chain, decide_chain
from roadtwin.locator.snapshot import RoadwayGate, SiteBand, site_band
from roadtwin.locator.tracking import TrackOptions

FloatArray = NDArray[np.float64]

#: The [locator] defaults, for settings built without a site file (tests, tools).
_LOC = LocatorConfig()


@dataclass(frozen=True, eq=False)
class LocatorSettings:
    """Everything the service needs; :func:`settings_from_site` builds it from the site file."""

    site: str
    anchor_ids: tuple[str, ...]
    anchor_positions_m: FloatArray  # (M, 3)
    solver: str = _LOC.solver
    filter: str = _LOC.filter
    sigma_toa_m: float = _LOC.sigma_toa_m
    mckf_sigma: float = _LOC.mckf_sigma
    accel_psd_m2ps3: float = _LOC.accel_psd_m2ps3
    speed_sigma_mps: float = _LOC.speed_sigma_mps
    #: The MCKF chain runs the NLOS mode bank on frames (TrackOptions.nlos_modes), with this
    #: prior of the links.
    nlos_modes: bool = _LOC.nlos_modes
    nlos_model: NlosModeModel = field(default_factory=lambda: _LOC.nlos)
    #: [locator] coupling: with filter and nlos_modes, what decide_chain runs on frames.
    coupling: str = _LOC.coupling
    batch_ms: float = _LOC.batch_ms
    queue_size: int = _LOC.queue_size
    health_interval_s: float = _LOC.health_interval_s
    instance: str = _LOC.instance
    max_silence_s: float = _LOC.max_silence_s
    max_gdop: float = _LOC.max_gdop
    #: Snapshot fixes outside this band are refused ([locator] site_margin_m; None: no gate).
    band: SiteBand | RoadwayGate | None = None
    #: Frames dated further ahead of this host's clock are refused ([site] max_ahead_s).
    max_ahead_s: float = SiteSection.max_ahead_s

    def __post_init__(self) -> None:
        # the chain is derived once: decide_chain raises for a combination no chain runs
        # (settings built without a site file: tests, tools; a site file's was refused at load)
        self.chain()

    def chain(self) -> Chain:
        """The chain of the service's frames (roadtwin.locator.chain.decide_chain)."""
        return decide_chain(self.filter, self.coupling, "sync", self.nlos_modes)

    def track_options(self) -> TrackOptions:
        opts = TrackOptions(
            filter=self.filter,
            sigma_toa_m=self.sigma_toa_m,
            mckf_sigma=self.mckf_sigma,
            accel_psd_m2ps3=self.accel_psd_m2ps3,
            speed_sigma_mps=self.speed_sigma_mps,
            nlos_model=self.nlos_model,
            max_silence_s=self.max_silence_s,
        )
        chain = self.chain()
        return chain.track_options(opts) if chain.filtered else opts


def settings_from_site(site_config: SiteConfig) -> LocatorSettings:
    """LocatorSettings from a loaded SiteConfig ([site] name, [[anchors]], [locator])."""
    loc = site_config.locator
    return LocatorSettings(
        site=site_config.name,
        anchor_ids=site_config.anchor_ids,
        anchor_positions_m=site_config.anchor_positions_m(),
        solver=loc.solver,
        filter=loc.filter,
        sigma_toa_m=loc.sigma_toa_m,
        mckf_sigma=loc.mckf_sigma,
        accel_psd_m2ps3=loc.accel_psd_m2ps3,
        speed_sigma_mps=loc.speed_sigma_mps,
        nlos_modes=loc.nlos_modes,
        nlos_model=loc.nlos,
        coupling=loc.coupling,
        batch_ms=loc.batch_ms,
        queue_size=loc.queue_size,
        health_interval_s=loc.health_interval_s,
        instance=loc.instance,
        max_silence_s=loc.max_silence_s,
        max_gdop=loc.max_gdop,
        band=site_band(
            site_config.anchor_positions_m(),
            site_config.site.axis_start_m,
            site_config.site.axis_end_m,
            loc.site_margin_m,
            roadway=site_config.roadway,
        ),
        max_ahead_s=site_config.site.max_ahead_s,
    )
