"""The site file (TOML): anchors, machines and their tags, bus endpoints, service settings.

``load_site(path)`` reads and validates a site file into frozen dataclasses; ``load_site(None)``
loads the embedded default, the paper's lab (``roadtwin/data/site_default.toml``). Every problem
is a :class:`roadtwin.errors.ConfigError` whose message names the file and the key, e.g.
``site.toml: machines[0].tags.E: expected 3 numbers, got 2``. Unknown keys are errors (a typo
must not silently fall back to a default). ``deploy/site.example.toml`` documents every key.

Relative paths (var_dir, spool_dir, archive dir, TLS and credential files) are kept as given and
are relative to the working directory of the process that uses them.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import os
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from roadtwin import keys
from roadtwin.bus.config import AuthConfig, BusConfig, TlsConfig
from roadtwin.constants import DEFAULT_HEALTH_INTERVAL_S, DEFAULT_MAX_AHEAD_S
from roadtwin.errors import ConfigError
from roadtwin.geometry.chan import ANCHOR_RANK_RTOL
from roadtwin.geometry.nlos_prior import NlosModeModel
from roadtwin.geometry.roadway import Roadway
from roadtwin.site_roadway import (
    RoadwayError,
    check_anchors,
    check_machine,
    legacy_roadway,
    parse_roadway,
    roadway_toml,
)

_log = logging.getLogger(__name__)

#: Package resource of the embedded default site.
DEFAULT_SITE_RESOURCE = "data/site_default.toml"
#: Name shown in errors about the embedded default site.
DEFAULT_SITE_SOURCE = "<default site>"

#: A 3-D TDOA fix needs at least 3 independent range differences, i.e. 4 anchors.
MIN_ANCHORS = 4
#: A rigid-body pose (position + 3 angles) needs at least 3 non-collinear tags.
MIN_TAGS_PER_MACHINE = 3
#: Two anchors closer than this are the same point: the geometry would be degenerate.
MIN_ANCHOR_SEPARATION_M = 1e-3
#: Largest UDP port number.
MAX_PORT = 65_535

Position = tuple[float, float, float]


class _Missing:
    """Marker of a required key."""


# --------------------------------------------------------------------------------------------
# Sections.


@dataclass(frozen=True)
class SiteSection:
    """[site]: name (a key chunk, used in every bus key), frame of the coordinates."""

    name: str
    frame: str = "roadway"
    description: str = ""
    #: How far ahead of the receiving host's own clock a message's time may be (s). Every
    #: service refuses and counts (``rejected_future``) input dated further ahead, so one
    #: poisoned time cannot move a watermark or a "latest" (issue 10).
    max_ahead_s: float = DEFAULT_MAX_AHEAD_S
    #: Deprecated (issue 20): the roadway is [site.roadway] (SiteConfig.roadway). An old file's
    #: axis line, from axis_start_m towards axis_end_m, is converted to it at load.
    axis_start_m: tuple[float, ...] = ()
    axis_end_m: tuple[float, ...] = ()
    #: The radio channel of the simulated anchors (sim-anchors, `roadtwin up`): "nlos" (Markov
    #: NLOS episodes), "los" or "realistic" (heavy tails, antenna pattern, anchor clock
    #: residuals, burst losses; roadtwin.sim.files.CHANNELS).
    sim_channel: Literal["nlos", "los", "realistic"] = "nlos"


@dataclass(frozen=True)
class Anchor:
    """[[anchors]]: id and position in the site frame (metres)."""

    id: str
    position_m: Position


@dataclass(frozen=True)
class Machine:
    """[[machines]]: id and its tags' positions in the body frame (metres).

    Body frame: origin at the machine centre, x forward, y left, z up.
    """

    id: str
    tags: Mapping[str, Position]
    #: Crawler gauge, centre to centre (m): the pose filter's yaw rate from the track speeds;
    #: 0 = not known (the simulated PLC's 2.0 m in ``roadtwin up``).
    track_gauge_m: float = 0.0
    #: Height of the body origin over the floor when the machine stands level (m): the pose
    #: filter's floor constraint with a [site.roadway]; 0 = not known (no floor constraint).
    origin_height_m: float = 0.0

    @property
    def tag_ids(self) -> tuple[str, ...]:
        return tuple(self.tags)

    def body_positions_m(self) -> NDArray[np.float64]:
        """(K, 3) body-frame tag positions, in the order of ``tag_ids``."""
        return np.array([self.tags[t] for t in self.tags], dtype=float)


@dataclass(frozen=True)
class IngestConfig:
    """[ingest]: uwb-ingest. UDP socket, blink assembly limits, health period."""

    udp_host: str = "127.0.0.1"
    udp_port: int = 47600
    #: Largest plausible spread of one blink's receive times over the anchors (ns); larger
    #: spreads mean reports of different blinks (1 us = 300 m of light travel).
    max_skew_ns: int = 1_000
    #: A blink is closed this long after its first report, heard by all anchors or not (ms).
    blink_timeout_ms: float = 50.0
    #: Reference anchor of the frames ("" = the first configured anchor that heard the blink).
    reference_anchor: str = ""
    #: Unix time (ns, UTC) at which the anchors' clock read 0: t_ns = this + rx_ps // 1000.
    #: 0 means "not set": every blink then maps to 1970 and is refused (rejected_time_base).
    clock_epoch_unix_ns: int = 0
    #: A blink mapped further behind this host's clock than this means the time base is wrong:
    #: refused and counted ``rejected_time_base``, Health "degraded" (s).
    max_behind_s: float = 86_400.0
    #: Slack on the physical gate |tdoa| <= anchor separation (m).
    tdoa_margin_m: float = 0.5
    max_open_blinks_per_tag: int = 8
    #: A blink within this many seqs of the tag's line is assembled.
    seq_window: int = 256
    #: Further behind than this, a blink may be a restart of the tag's counter.
    seq_restart_gap: int = 65_536
    #: A jump or restart of a tag's sequence is taken only after this many agreeing reports ...
    seq_resync_reports: int = 3
    #: ... from at least this many distinct anchors (in as many datagrams) ...
    seq_resync_anchors: int = 2
    #: ... gathered within this time of the first of them (ms).
    seq_resync_window_ms: float = 2000.0
    #: A blink older on the anchor clock than the tag's newest by more than this is a replay (ms).
    seq_reorder_ms: float = 30_000.0
    #: Anchor secrets for the datagrams' MAC (lines "<anchor id> <hex key>", mode 0600;
    #: uwb_ingest.auth); "" = none. With keys, a datagram with a MAC must verify.
    anchor_keys_file: str = ""
    #: Refuse datagrams without a MAC (needs anchor_keys_file).
    require_mac: bool = False
    #: A MAC counter (the sender's Unix time, us) further than this from this host's clock is
    #: refused as stale (s): replay protection that survives an ingest restart.
    mac_window_s: float = 5.0
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"
    #: A blink closes when the anchors of the tag's last this many blinks have all reported
    #: (who can hear it, learnt), else at blink_timeout_ms; 0: wait for every anchor.
    hearing_memory: int = 8
    #: Datagrams read from the socket in one go before assembling them (batched reads).
    batch_datagrams: int = 256
    #: uwb-ingest processes `roadtwin up` starts on the one UDP port (SO_REUSEPORT), blink
    #: assembly sharded by tag; 0: one per core beyond the first, at most 4 (uwb_ingest.shard).
    processes: int = 1
    #: This process's index (0 .. processes - 1; `roadtwin up` sets it per process).
    process_index: int = 0
    #: Datagrams that waited in the socket's queue longer than this are shed, counted
    #: ``shed_stale`` (overload: the fresh ones are assembled), and Health says "degraded"
    #: (overloaded); 0: never (ms). A blink's datagrams normally wait < 10 ms.
    max_lag_ms: float = 300.0


#: Choices of [locator] solver / filter (and of `roadtwin locate --solver / --filter`).
SOLVERS = ("chan", "taylor", "chan-taylor")
FILTERS = ("none", "kf", "mckf")


@dataclass(frozen=True)
class MotionPreset:
    """What carries a tag: the filter's process noise and the velocity prior of a new track.

    accel_psd_m2ps3: white-acceleration power spectral density q of the constant-velocity
    model (m^2/s^3); the velocity random-walks by sqrt(q * 1 s) within a second.
    speed_sigma_mps: velocity std of a new or restarted track (m/s). A restart happens inside
    NLOS episodes too, where a loose velocity takes the next biased fixes as motion.
    """

    name: str
    accel_psd_m2ps3: float
    speed_sigma_mps: float


# Motion presets: the one place where the paths differ, and why.
#
#   path                                          preset / values
#   [locator] defaults -> the locator service     FAST_TAG
#   the embedded default site (site_default.toml) ROADHEADER's speed, q = 0.045^2 = 0.002025
#   roadtwin evaluate, the NLOS tests, stats      ROADHEADER
#   roadtwin locate without --accel-psd-m2ps3     OFFLINE_TAG (its default since before issue 11)
#
# A site file states its machine's preset in [locator] (site.example.toml: a roadheader).
#: A hand-carried or flying tag: changes speed by ~0.5 m/s within a second, moves at up to a few
#: m/s. The [locator] defaults.
FAST_TAG = MotionPreset("fast-tag", accel_psd_m2ps3=0.25, speed_sigma_mps=1.0)
#: A roadheader: trams at < 0.1 m/s and changes speed by ~1 cm/s within a second
#: (sqrt(0.002 * 1 s) = 4.5 cm/s of velocity drift).
ROADHEADER = MotionPreset("roadheader", accel_psd_m2ps3=0.002, speed_sigma_mps=0.2)
#: `roadtwin locate` when not told: a walking test tag or a roadheader changes speed by a few
#: cm/s per second; q = 0.05 lets v drift ~0.22 m/s in one second.
OFFLINE_TAG = MotionPreset("offline-tag", accel_psd_m2ps3=0.05, speed_sigma_mps=1.0)
#: TOA noise of one reception (m): DW1000-class receivers time-stamp with ~0.1-0.2 ns jitter
#: (3-6 cm) in line of sight; the simulator's channel uses the same 5 cm. The [locator]
#: default, and what `roadtwin locate` without --sigma-toa weights with until it has estimated
#: the noise from the data. One value on purpose: the service ran with 3 cm against receivers
#: of 5 cm, and the too narrow clear hypothesis lost to biased ones in line of sight, leaving
#: tracks up to 1 m off for tens of seconds (issue 10).
RECEIVER_SIGMA_TOA_M = 0.05
OFFLINE_SIGMA_TOA_M = RECEIVER_SIGMA_TOA_M
#: The site file's former accel_sigma_mps2 (a white-acceleration std) is q = sigma^2 * T over
#: this reference time T (s): the velocity random walk grows by sigma in one second.
ACCEL_REFERENCE_S = 1.0

#: [locator] keys of before [locator.nlos] (still read, with a warning) -> NlosModeModel field.
DEPRECATED_NLOS_KEYS = {
    "nlos_mean_clear_s": "mean_clear_s",
    "nlos_mean_obstructed_s": "mean_obstructed_s",
    "nlos_bias_mean_m": "bias_mean_m",
    "nlos_bias_sigma_m": "bias_sigma_m",
    "nlos_extra_sigma_m": "extra_sigma_m",
    "nlos_p_outlier": "p_outlier",
    "nlos_hypotheses": "hypotheses",
}
#: [locator.nlos] keys a site may set: the prior of the links (the rest of NlosModeModel are
#: internals of the bank).
NLOS_KEYS = tuple(DEPRECATED_NLOS_KEYS.values())


@dataclass(frozen=True)
class LocatorConfig:
    """[locator]: snapshot solver, filter and their tuning.

    The service's settings are these (roadtwin.locator.settings); `roadtwin locate` takes its
    defaults from here too, except the motion preset (OFFLINE_TAG) and the TOA noise (estimated
    from the data unless --sigma-toa is given).
    """

    solver: Literal["chan", "taylor", "chan-taylor"] = "chan-taylor"
    filter: Literal["none", "kf", "mckf"] = "mckf"
    #: Standard deviation of one TOA measurement (m); TDOA covariance follows from it.
    sigma_toa_m: float = RECEIVER_SIGMA_TOA_M
    #: MCKF Gaussian kernel bandwidth (in units of the normalised innovation).
    mckf_sigma: float = 2.0
    mckf_max_iter: int = 10
    mckf_eps: float = 1e-6
    taylor_max_iter: int = 10
    taylor_tol_m: float = 1e-4
    #: Process noise of the constant-velocity model: white-acceleration PSD (m^2/s^3).
    accel_psd_m2ps3: float = FAST_TAG.accel_psd_m2ps3
    #: Velocity std of a new or restarted track (m/s): what the machine can do.
    speed_sigma_mps: float = FAST_TAG.speed_sigma_mps
    #: MCKF: frames go through the NLOS mode bank (per-link clear/obstructed hypotheses with
    #: link bias states, roadtwin.geometry.nlos_modes); false: the single-hypothesis chain.
    nlos_modes: bool = True
    #: How frames couple to the filter (roadtwin.chains.decide_chain, as `roadtwin
    #: locate --coupling`): auto (the mode bank for the MCKF when nlos_modes, else the tight
    #: MC-EKF; loose for the KF), loose (the paper's chain), tight, modes. A combination no
    #: chain runs is refused when the site file loads (_locator_chain).
    coupling: Literal["auto", "loose", "tight", "modes"] = "auto"
    #: [locator.nlos]: the bank's prior of the links: mean sojourns clear / obstructed (s), a
    #: new episode's bias N(mean, sigma^2) (m), the extra spread of an obstructed reception
    #: (m), the share of gross errors, hypotheses kept (NlosModeModel holds the defaults).
    nlos: NlosModeModel = field(default_factory=NlosModeModel)
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    #: Service: a micro-batch of pending frames is solved at most this often (ms).
    batch_ms: float = 5.0
    #: Service: frames waiting for the worker; beyond this the OLDEST is shed and counted
    #: (``dropped``), so the freshest frames are located under overload.
    queue_size: int = 10_000
    instance: str = "main"
    #: Locator instances `roadtwin up` starts, each owning shard i of this many of the tags
    #: (stable hash, locator.shard); 0: one per core, at most 4.
    shards: int = 1
    #: This instance's shard (0-based) of ``shards``; -1: every tag (one locator for all).
    shard_index: int = -1
    #: Or the tags this instance owns, by id (overrides shard_index).
    shard_tags: tuple[str, ...] = ()
    #: Take over the tags of shard (shard_index + 1) % shards while its instance is gone
    #: (its liveliness tokens vanished), and hand them back when it returns.
    takeover: bool = False
    #: Frames that waited longer than this are shed unlocated (``shed_stale``): under overload
    #: the freshest frames are located (ms); 0: never. A frame normally waits < batch_ms + a
    #: batch's solve.
    max_lag_ms: float = 300.0
    #: A track silent for longer than this is re-initialised at its next snapshot fix (s).
    max_silence_s: float = 2.0
    #: A snapshot fix whose geometric dilution of precision, GDOP = sqrt(tr cov) / sigma_toa,
    #: exceeds this is refused as ill-conditioned (snapshot_ill_conditioned): 3 of 4 anchors
    #: nearly collinear, or a tag far outside the anchors, where the fix is dominated by the
    #: noise (the paper lab's GDOP is ~2, a 40 m tunnel's ~5-10).
    max_gdop: float = 30.0
    #: A snapshot fix farther than this (m) outside the band the anchors span, across the
    #: planned axis (horizontally) or in height, is refused (snapshot_outside_site): a tag rides
    #: on a machine inside the roadway, and a fix 3 m beyond the wall is an NLOS-biased
    #: solution that must not start a track. No bound along the axis: the machine may stand
    #: beyond the last anchors. 0 = no gate.
    site_margin_m: float = 1.0


#: The tags of pose method "paper": its model (eq. 22-23) names them E, F, G, in this order.
PAPER_TAGS = ("E", "F", "G")


@dataclass(frozen=True)
class PoseConfig:
    """[pose]: pose-fusion. Method, grouping window of tag fixes, quality thresholds.

    method: "filter" (default): the machine pose filter from the body tags' TDOA frames, the
    roadway and the PLC (roadtwin.geometry.machine_filter); "rigid": the rigid-body fit of the
    tags' fixes; "paper": the paper's eq. 22-23 on the fixes of E, F, G."""

    method: Literal["filter", "rigid", "paper"] = "filter"
    #: Fixes of one machine's tags closer in time than this form one pose epoch (ms).
    max_tag_skew_ms: float = 100.0
    #: A tag fix older than this is not used (ms).
    stale_ms: float = 500.0
    #: fit_rms_m above this -> quality "degraded"; above fit_rms_bad_m -> "bad" (m).
    fit_rms_degraded_m: float = 0.05
    fit_rms_bad_m: float = 0.15
    #: A used tag whose fix is this far from the fitted pose is flagged "tag_residual:<tag>" (m).
    tag_residual_m: float = 0.10
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"


@dataclass(frozen=True)
class StoreConfig:
    """[store]: twin-store. url "" = embedded SQLite at sqlite_path (default var_dir)."""

    url: str = ""
    #: File holding the database password (never the password itself in the site file).
    password_file: str = ""
    sqlite_path: str = ""
    spool_dir: str = ""
    batch_size: int = 500
    flush_interval_ms: float = 1000.0
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    #: MySQL url with DDL rights (migrations, partitions); "" = use url.
    admin_url: str = ""
    admin_password_file: str = ""
    instance: str = "main"
    #: Days of time series kept (old day partitions dropped); 0 = keep everything.
    retention_days: int = 0
    #: Days of health_history kept (every Health of every service: ~1 row per service per
    #: 5 s, with its counters); 0 = keep everything.
    health_history_days: int = 30


@dataclass(frozen=True)
class MetricsConfig:
    """[metrics]: the Health counters as Prometheus metrics, one HTTP port per service.

    Off by default. Each service serves ``http://<host>:<port + offset>/metrics``, its offset
    fixed by name (``roadtwin.services.METRICS_PORT_OFFSET``: uwb-ingest 0, locator 1, ...).
    """

    enabled: bool = False
    host: str = "127.0.0.1"
    #: Port of the first service; the others follow it.
    port: int = 9460


@dataclass(frozen=True)
class FoxgloveConfig:
    """[foxglove]: roadtwin service foxglove, the live Foxglove WebSocket server (the channels
    of the archive: /tf, /scene and one per bus key; docs/foxglove.md).

    The Foxglove WebSocket protocol has no authentication: anyone who reaches the port sees
    the live data (nothing can be commanded through it). Loopback by default; bind it to the
    mine network only on purpose, and set tls_certificate + tls_private_key for wss://.
    """

    #: `roadtwin up` starts the service (the service itself runs whatever this says).
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 8765
    #: PEM certificate and its PKCS#8 PEM private key: both set = wss:// only; both "" = ws://.
    tls_certificate: str = ""
    tls_private_key: str = ""
    #: Messages queued per client before its oldest is dropped (a slow client loses data).
    backlog: int = 1024
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"


@dataclass(frozen=True)
class ArchiveConfig:
    """[archive]: MCAP archiver; a file is rotated at rotate_mb or rotate_s, whichever first."""

    dir: str = ""
    rotate_mb: float = 256.0
    rotate_s: float = 3600.0


@dataclass(frozen=True)
class DashboardConfig:
    """[dashboard]: the web twin view (``roadtwin service dashboard``, docs/dashboard.md).

    Served on https://host:port/ with the certificate ``tls_certificate`` / ``tls_private_key``
    (both "" = plain HTTP: only behind a TLS proxy or on a test bench). ``viewing``: "open" =
    the read-only view needs no login; "login" = every page, API and the WebSocket need one.
    Commands always need an operator login (``users_file``: ``NAME ROLE scrypt-hash`` lines,
    role operator or reader, ``roadtwin dashboard user``), and are signed on the server with
    ``gateway_key`` (Ed25519 PEM, 0600) on behalf of the logged-in operator.
    The scene sizes: 0 = from the anchors' bounding box (roadway) or the tag layout (body).
    """

    host: str = "127.0.0.1"
    port: int = 8443
    tls_certificate: str = ""
    tls_private_key: str = ""
    viewing: Literal["open", "login"] = "open"
    users_file: str = ""
    gateway_key: str = ""
    #: History the page loads at start and the API serves at most (s).
    history_s: float = 300.0
    #: Most points one history query returns per series (older ones are thinned evenly).
    history_max_points: int = 2000
    #: Messages queued per browser; past it the oldest is dropped and counted (ws.dropped).
    client_queue: int = 512
    #: The page shows a machine stale when its pose is older than this (s).
    stale_after_s: float = 2.0
    #: Longest wait for the CommandResult of a command (s).
    command_timeout_s: float = 10.0
    #: A browser session lasts this long (s).
    session_ttl_s: float = 28_800.0
    #: Failed logins allowed per client address (and per user name) within login_window_s.
    login_attempts: int = 5
    login_window_s: float = 60.0
    #: Folder holding three/ ("" = node_modules at the repository root, where npm ci puts it).
    node_modules: str = ""
    roadway_width_m: float = 0.0
    roadway_height_m: float = 0.0
    roadway_length_m: float = 0.0
    body_length_m: float = 0.0
    body_width_m: float = 0.0
    body_height_m: float = 0.0
    boom_length_m: float = 1.2
    cutting_head_radius_m: float = 0.3
    cutting_head_length_m: float = 0.5
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"
    #: PLC values older than this (their OPC UA source time) are shown stale (s).
    plc_stale_after_s: float = 5.0
    #: Guidance tolerances (docs/dashboard.md): transverse and vertical offset from the design
    #: (m), heading and pitch against the design heading and grade (deg).
    tolerance_transverse_m: float = 0.15
    tolerance_vertical_m: float = 0.15
    tolerance_heading_deg: float = 2.0
    tolerance_pitch_deg: float = 2.0
    #: Design height of the machine's origin over the floor (m; 0 = half the body height).
    design_height_m: float = 0.0
    #: Chainage of the face (m; negative = the site defines none: no distance to the face).
    face_chainage_m: float = -1.0
    #: Longest shelve of an alarm (s); events kept for the page's event log.
    alarm_shelve_max_s: float = 3600.0
    alarm_log_events: int = 200


@dataclass(frozen=True)
class PlcMachine:
    """[[plc.machines]]: one machine's PLC: its OPC UA endpoint and node map.

    nodes: PLC variable name (as in PlcSample.values / MachineCommand.target) -> where it lives
    on the server: a NodeId string (``ns=2;s=RH1.Cutter.Current``, ``ns=3;i=10001``,
    ``nsu=urn:...;s=...``) or a browse path from the Objects folder (``/2:RH1/2:Cutter/2:Current``).
    Empty: the simulator's default layout (``roadtwin.plc_variables.default_nodes``).
    """

    machine: str
    endpoint: str
    nodes: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class PlcSimConfig:
    """[plc.sim]: plc-sim, the simulated roadheader PLC (an asyncua server, all machines)."""

    #: Where the simulator listens (one server, one object per machine of the site).
    endpoint: str = "opc.tcp://127.0.0.1:4840"
    #: Address-space layout: default or vendor (roadtwin.plc_variables).
    layout: Literal["default", "vendor"] = "default"
    certificate: str = ""
    private_key: str = ""
    #: Folder of trusted client certificates / CAs ("" = no client certificate is trusted).
    trusted_dir: str = ""
    #: Users file: NAME ROLE scrypt-hash lines (roadtwin certs user).
    users_file: str = ""
    allow_anonymous: bool = False
    #: Endpoints offered: POLICY:MODE entries, or "None" (only when the site says so).
    policies: tuple[str, ...] = (
        "Basic256Sha256:SignAndEncrypt",
        "Basic256Sha256:Sign",
        "Aes256_Sha256_RsaPss:SignAndEncrypt",
        "Aes256_Sha256_RsaPss:Sign",
    )
    #: Simulated PLC scan: values are recomputed and time-stamped this often (ms).
    update_interval_ms: float = 100.0
    #: Seed of the inclinometer noise.
    seed: int = 0
    #: Start of the simulated run (Unix ns); 0 = [ingest] clock_epoch_unix_ns, else own start.
    start_unix_ns: int = 0
    #: SIGUSR1: the server drops out for this long, then comes back (fault tests) (s).
    dropout_s: float = 5.0
    #: Alarms the simulator raises from its start (demos, tests): ``ALARM`` (every machine) or
    #: ``MACHINE:ALARM``, ALARM one of roadtwin.plc.sim_server.SIM_ALARMS (methane, estop,
    #: fault, hydraulic, oil).
    alarms: tuple[str, ...] = ()


@dataclass(frozen=True)
class PlcConfig:
    """[plc]: plc-collector (OPC UA client) and, in [plc.sim], the simulator.

    endpoint / machine / nodes: the one-machine form, same as one [[plc.machines]] entry.
    Empty endpoint and no [[plc.machines]] = no PLC at this site.
    """

    endpoint: str = ""
    machine: str = ""
    nodes: Mapping[str, str] = field(default_factory=dict)
    machines: tuple[PlcMachine, ...] = ()
    #: None, Basic256Sha256 or Aes256_Sha256_RsaPss; mode Sign or SignAndEncrypt.
    security_policy: str = "Basic256Sha256"
    security_mode: Literal["Sign", "SignAndEncrypt"] = "SignAndEncrypt"
    #: "" = anonymous session.
    username: str = ""
    #: File holding the collector's password (never the password itself in the site file).
    password_file: str = ""
    certificate: str = ""
    private_key: str = ""
    #: Pinned server certificate; and/or a folder of trusted server certificates / CAs.
    server_certificate: str = ""
    trusted_dir: str = ""
    sample_interval_ms: float = 500.0
    #: Reconnect backoff: first wait, doubling up to the max (s).
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 10.0
    #: Longest wait for one OPC UA request (s).
    request_timeout_s: float = 4.0
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"
    sim: PlcSimConfig = field(default_factory=PlcSimConfig)
    commands: PlcCommandsConfig = field(default_factory=lambda: PlcCommandsConfig())


@dataclass(frozen=True)
class SiteConfig:
    """A loaded, validated site file."""

    site: SiteSection
    anchors: tuple[Anchor, ...]
    machines: tuple[Machine, ...]
    #: How services join the bus.
    bus: BusConfig
    #: The router ``roadtwin up`` starts ([bus.router]); None when no router is configured.
    router: BusConfig | None
    ingest: IngestConfig
    locator: LocatorConfig
    pose: PoseConfig
    store: StoreConfig
    archive: ArchiveConfig
    plc: PlcConfig
    var_dir: Path
    #: Where this config was loaded from (a path, or "<default site>").
    source: str
    shifts: ShiftsConfig = field(default_factory=lambda: ShiftsConfig())
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)
    dashboard: DashboardConfig = field(default_factory=DashboardConfig)
    #: The router's generated access control ([bus.router] access_control, viewers).
    acl: AclSettings = field(default_factory=lambda: AclSettings())
    #: The roadway ([site.roadway], or converted from the old [site] axis_* / [dashboard]
    #: roadway_* keys); None = none described (the locator gates on the anchors' band).
    roadway: Roadway | None = None

    @property
    def name(self) -> str:
        return self.site.name

    @property
    def anchor_ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.anchors)

    def anchor_positions_m(self) -> NDArray[np.float64]:
        """(M, 3) anchor positions in the site frame, in the order of ``anchor_ids``."""
        return np.array([a.position_m for a in self.anchors], dtype=float)

    def anchor(self, anchor_id: str) -> Anchor:
        for a in self.anchors:
            if a.id == anchor_id:
                return a
        raise ConfigError(f"{self.source}: no anchor {anchor_id!r}")

    @property
    def tags(self) -> tuple[str, ...]:
        """Every tag id of every machine."""
        return tuple(t for mach in self.machines for t in mach.tags)

    def machine(self, machine_id: str) -> Machine:
        for mach in self.machines:
            if mach.id == machine_id:
                return mach
        raise ConfigError(f"{self.source}: no machine {machine_id!r}")

    def machine_of_tag(self, tag: str) -> Machine:
        for mach in self.machines:
            if tag in mach.tags:
                return mach
        raise ConfigError(f"{self.source}: tag {tag!r} is on no machine")


# --------------------------------------------------------------------------------------------
# Parsing.


class _Reader:
    """Converts TOML values to the types of the dataclass fields, naming the key on error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def error(self, key: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.source}: {key}: {problem}")

    def table(self, value: Any, key: str) -> dict[str, Any]:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table, got {type(value).__name__}")
        return value

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {value!r}")
        return float(value)

    def position(self, value: Any, key: str) -> Position:
        if not isinstance(value, list) or len(value) != 3:
            got = f"{len(value)}" if isinstance(value, list) else repr(value)
            raise self.error(key, f"expected 3 numbers [x, y, z] in metres, got {got}")
        x, y, z = (self.number(v, f"{key}[{i}]") for i, v in enumerate(value))
        return (x, y, z)

    def ident(self, value: Any, key: str) -> str:
        if not keys.is_valid_id(value):
            raise self.error(
                key, f"{value!r} is not a valid id (non-empty, no '/', '*', '$', '?', '#', space)"
            )
        return value

    def convert(self, hint: Any, value: Any, key: str) -> Any:
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if hint is str:
            if not isinstance(value, str):
                raise self.error(key, f"expected a string, got {value!r}")
            return value
        if hint is bool:
            if not isinstance(value, bool):
                raise self.error(key, f"expected true or false, got {value!r}")
            return value
        if hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.error(key, f"expected an integer, got {value!r}")
            return value
        if hint is float:
            return self.number(value, key)
        if origin is Literal:
            if value not in args:
                raise self.error(key, f"expected one of {', '.join(args)}, got {value!r}")
            return value
        if hint == Position:
            return self.position(value, key)
        if origin is tuple and args[1:] == (Ellipsis,):
            if not isinstance(value, list):
                raise self.error(key, f"expected a list, got {value!r}")
            return tuple(self.convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if origin is Mapping and args == (str, str):
            table = self.table(value, key)
            return {k: self.convert(str, v, f"{key}.{k}") for k, v in table.items()}
        raise TypeError(f"no converter for {hint!r}")  # a bug in this module, not in the file

    def section(self, cls: type[Any], value: Any, key: str) -> Any:
        """Build dataclass ``cls`` from the TOML table ``value`` at ``key``."""
        table = self.table(value, key)
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        for k in table:
            if k not in names:
                raise self.error(f"{key}.{k}", f"unknown key (known: {', '.join(names)})")
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name in table:
                kwargs[f.name] = self.convert(hints[f.name], table[f.name], f"{key}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise self.error(f"{key}.{f.name}", "missing")
        return cls(**kwargs)

    def positive(self, obj: Any, key: str, *names: str, allow_zero: bool = False) -> None:
        for name in names:
            value = getattr(obj, name)
            if value < 0 or (value == 0 and not allow_zero):
                bound = ">= 0" if allow_zero else "> 0"
                raise self.error(f"{key}.{name}", f"must be {bound}, got {value!r}")


# --------------------------------------------------------------------------------------------
# [shifts]: the shift calendar (stats, dashboards; issue 15).


@dataclass(frozen=True)
class ShiftInstance:
    """One shift on one local day: [start_ns, end_ns) in UTC ns, its local date and name."""

    start_ns: int
    end_ns: int
    local_date: str
    name: str
    utc_offset_min: int


@dataclass(frozen=True)
class ShiftsConfig:
    """[shifts]: local shift start times in an IANA time zone; a shift ends at the next start.

    Shifts are turned into UTC instants here, with Python's zoneinfo (daylight-saving changes
    included), and written to the ``shift_calendar`` table: MySQL's own time-zone tables are
    not needed (they are usually not loaded).
    """

    #: IANA zone of the mine's clock, e.g. "Asia/Shanghai"; "UTC" by default.
    timezone: str = "UTC"
    #: Local start times "HH:MM" of the shifts of a day, in order from the first after midnight.
    starts: tuple[str, ...] = ("00:00", "08:00", "16:00")
    #: Name of each shift (same length as starts).
    names: tuple[str, ...] = ("night", "day", "evening")
    #: A pose interval longer than this (s) is a gap (v_pose_gap, stats availability).
    pose_gap_s: float = 1.0
    #: Days of calendar the store writes before and after today.
    calendar_days_back: int = 40
    calendar_days_ahead: int = 40

    def start_minutes(self) -> list[int]:
        return [int(t[:2]) * 60 + int(t[3:]) for t in self.starts]

    def calendar(self, t0_ns: int, t1_ns: int) -> list[ShiftInstance]:
        """Every shift overlapping [t0_ns, t1_ns), in time order."""
        import datetime as dt
        from zoneinfo import ZoneInfo

        zone = ZoneInfo(self.timezone)
        utc = dt.UTC
        first = dt.datetime.fromtimestamp(t0_ns / 1e9, utc).astimezone(zone).date()
        last = dt.datetime.fromtimestamp(t1_ns / 1e9, utc).astimezone(zone).date()
        minutes = self.start_minutes()
        starts: list[tuple[int, str, str, int]] = []
        day = first - dt.timedelta(days=1)
        while day <= last + dt.timedelta(days=1):
            for m, name in zip(minutes, self.names, strict=True):
                local = dt.datetime.combine(day, dt.time(m // 60, m % 60), tzinfo=zone)
                off = local.utcoffset()
                off_min = int(off.total_seconds() // 60) if off is not None else 0
                t = local.astimezone(utc)
                ns = int(t.timestamp()) * 1_000_000_000
                starts.append((ns, day.isoformat(), name, off_min))
            day += dt.timedelta(days=1)
        out = []
        for (s_ns, date, name, off), (e_ns, *_rest) in itertools.pairwise(starts):
            if e_ns > t0_ns and s_ns < t1_ns:
                out.append(ShiftInstance(s_ns, e_ns, date, name, off))
        return out


def _shifts(r: _Reader, value: Any) -> ShiftsConfig:
    shifts = r.section(ShiftsConfig, value, "shifts")
    try:
        from zoneinfo import ZoneInfo

        ZoneInfo(shifts.timezone)
    except (ValueError, OSError, KeyError) as exc:
        raise r.error("shifts.timezone", f"unknown time zone {shifts.timezone!r} ({exc})") from None
    if not shifts.starts:
        raise r.error("shifts.starts", "at least one shift start is needed")
    if len(shifts.names) != len(shifts.starts):
        raise r.error("shifts.names", "needs one name per entry of shifts.starts")
    for i, t in enumerate(shifts.starts):
        ok = len(t) == 5 and t[2] == ":" and t[:2].isdigit() and t[3:].isdigit()
        if not ok or int(t[:2]) > 23 or int(t[3:]) > 59:
            raise r.error(f"shifts.starts[{i}]", f"expected local time HH:MM, got {t!r}")
    mins = shifts.start_minutes()
    if any(b <= a for a, b in itertools.pairwise(mins)):
        raise r.error("shifts.starts", "must be increasing within the day")
    for i, n in enumerate(shifts.names):
        if not n or len(n) > 32:
            raise r.error(f"shifts.names[{i}]", "expected 1..32 characters")
    r.positive(shifts, "shifts", "pose_gap_s")
    r.positive(shifts, "shifts", "calendar_days_back", "calendar_days_ahead", allow_zero=True)
    return shifts


def _axis(r: _Reader, site: SiteSection) -> None:
    if bool(site.axis_start_m) != bool(site.axis_end_m):
        raise r.error("site.axis_end_m", "axis_start_m and axis_end_m go together")
    for key in ("axis_start_m", "axis_end_m"):
        v = getattr(site, key)
        if v and len(v) != 3:
            raise r.error(f"site.{key}", f"expected 3 numbers, got {len(v)}")
    a, b = site.axis_start_m, site.axis_end_m
    if a and math.hypot(b[0] - a[0], b[1] - a[1]) < MIN_ANCHOR_SEPARATION_M:
        raise r.error("site.axis_end_m", "the axis needs a horizontal extent")


TOP_LEVEL_KEYS = (
    "var_dir",
    "site",
    "anchors",
    "machines",
    "bus",
    "ingest",
    "locator",
    "pose",
    "store",
    "archive",
    "plc",
    "shifts",
    "metrics",
    "foxglove",
    "dashboard",
)
BUS_KEYS = ("mode", "connect", "listen", "multicast_scouting", "tls", "auth", "router", "zenoh")
ROUTER_KEYS = ("listen", "config_file", "users_file", "access_control", "viewers", "replayers")
CLIENT_AUTH_KEYS = ("user", "password_file")


@dataclass(frozen=True)
class AclSettings:
    """[bus.router] access_control, viewers: the router's generated access-control policy.

    enabled: the router loads :func:`roadtwin.bus.acl.policy` of the site (default deny; each
      identity may say only what it owns). Needs mutual TLS or user/password, which is what
      tells the router who a client is.
    viewers: names of the read-only client identities (``viewer.<name>``: subscribe, query,
      liveliness; nothing else). ``roadtwin status`` is ``viewer.main`` unless told otherwise.
    """

    enabled: bool = False
    viewers: tuple[str, ...] = ("main",)
    #: Names of the replay identities (``replay.<name>``, `roadtwin replay --identity`): they may
    #: publish every recorded kind of the site except commands. None by default: a replay
    #: onto a live site's bus is a decision of its owner, written in the site file.
    replayers: tuple[str, ...] = ()


def _locator(r: _Reader, value: Any) -> LocatorConfig:
    table = dict(r.table(value, "locator"))
    nlos_table = dict(r.table(table.pop("nlos", None), "locator.nlos"))
    # where each NLOS value came from, so an error names the key as the file wrote it
    nlos_keys = {name: f"locator.nlos.{name}" for name in NLOS_KEYS}
    for old, name in DEPRECATED_NLOS_KEYS.items():
        if old in table:
            if name in nlos_table:
                raise r.error(f"locator.{old}", f"given twice: also as [locator.nlos] {name}")
            _log.warning("%s: locator.%s is deprecated; write %s in [locator.nlos]",
                         r.source, old, name)  # fmt: skip
            nlos_table[name] = table.pop(old)
            nlos_keys[name] = f"locator.{old}"
    if "accel_sigma_mps2" in table:
        if "accel_psd_m2ps3" in table:
            raise r.error("locator.accel_sigma_mps2", "given twice: also as accel_psd_m2ps3")
        sigma = r.number(table.pop("accel_sigma_mps2"), "locator.accel_sigma_mps2")
        if sigma < 0:
            raise r.error("locator.accel_sigma_mps2", f"must be >= 0, got {sigma!r}")
        _log.warning("%s: locator.accel_sigma_mps2 is deprecated; write accel_psd_m2ps3 = "
                     "%r (sigma^2 * 1 s)", r.source, sigma**2 * ACCEL_REFERENCE_S)  # fmt: skip
        table["accel_psd_m2ps3"] = sigma**2 * ACCEL_REFERENCE_S  # q = sigma_a^2 T
    for k in nlos_table:
        if k not in NLOS_KEYS:
            raise r.error(f"locator.nlos.{k}", f"unknown key (known: {', '.join(NLOS_KEYS)})")
    locator = r.section(LocatorConfig, table, "locator")
    hints = typing.get_type_hints(NlosModeModel)
    nlos_values = {k: r.convert(hints[k], v, nlos_keys[k]) for k, v in nlos_table.items()}
    r.positive(locator, "locator", "sigma_toa_m", "mckf_sigma", "mckf_max_iter", "mckf_eps")
    r.positive(locator, "locator", "taylor_max_iter", "taylor_tol_m", "health_interval_s")
    r.positive(locator, "locator", "accel_psd_m2ps3", allow_zero=True)
    r.positive(locator, "locator", "speed_sigma_mps")
    r.positive(locator, "locator", "batch_ms", "queue_size", "max_silence_s", "max_gdop")
    r.positive(locator, "locator", "site_margin_m", allow_zero=True)
    r.positive(locator, "locator", "shards", "max_lag_ms", allow_zero=True)
    if not -1 <= locator.shard_index < max(locator.shards, 1):
        raise r.error("locator.shard_index", f"expected -1 (every tag) or 0 .. shards - 1 = "
                      f"{max(locator.shards, 1) - 1}, got {locator.shard_index}")  # fmt: skip
    # checked here, before NlosModeModel checks them, so the error names the key
    merged = {**dataclasses.asdict(locator.nlos), **nlos_values}

    def check(name: str, allow_zero: bool = False) -> None:
        value = merged[name]
        if value < 0 or (value == 0 and not allow_zero):
            raise r.error(nlos_keys[name], f"must be {'>= 0' if allow_zero else '> 0'}, "
                          f"got {value!r}")  # fmt: skip

    for name in ("mean_clear_s", "mean_obstructed_s", "bias_sigma_m", "hypotheses"):
        check(name)
    for name in ("extra_sigma_m", "p_outlier"):
        check(name, allow_zero=True)
    if merged["p_outlier"] >= 1.0:
        raise r.error(nlos_keys["p_outlier"], f"must be < 1, got {merged['p_outlier']!r}")
    r.ident(locator.instance, "locator.instance")
    _locator_chain(r, locator, "coupling" in table)
    return dataclasses.replace(locator, nlos=NlosModeModel(**merged))


def _locator_chain(r: _Reader, locator: LocatorConfig, coupling_given: bool) -> None:
    """A filter, coupling and NLOS bank no chain of the service runs (its frames are
    synchronous) is refused at load, naming the key: coupling when the file sets it."""
    from roadtwin.chains import decide_chain  # not at import: chains imports config

    try:
        decide_chain(locator.filter, locator.coupling, "sync", locator.nlos_modes)
    except ConfigError as exc:
        raise r.error("locator.coupling" if coupling_given else "locator.filter",
                      str(exc)) from None  # fmt: skip


def _pose(r: _Reader, value: Any, machines: tuple[Machine, ...]) -> PoseConfig:
    pose = r.section(PoseConfig, value, "pose")
    r.positive(pose, "pose", "max_tag_skew_ms", "stale_ms", "health_interval_s")
    r.positive(pose, "pose", "fit_rms_degraded_m", "fit_rms_bad_m", "tag_residual_m")
    r.ident(pose.instance, "pose.instance")
    if pose.fit_rms_bad_m < pose.fit_rms_degraded_m:
        raise r.error("pose.fit_rms_bad_m", "must be >= pose.fit_rms_degraded_m")
    if pose.stale_ms < pose.max_tag_skew_ms:
        raise r.error("pose.stale_ms", f"must be >= pose.max_tag_skew_ms "
                      f"({pose.max_tag_skew_ms!r}), got {pose.stale_ms!r}")  # fmt: skip
    if pose.method == "paper":
        for i, m in enumerate(machines):
            if m.tag_ids != PAPER_TAGS:
                raise r.error("pose.method", f"paper: machines[{i}] ({m.id}) needs tags "
                              f"E, F, G (eq. 22-23), has {', '.join(m.tag_ids)}")  # fmt: skip
    return pose


def _anchors(r: _Reader, value: Any, coplanar_ok: bool = False) -> tuple[Anchor, ...]:
    if value is None:
        raise r.error("anchors", f"missing: at least {MIN_ANCHORS} [[anchors]] are needed")
    if not isinstance(value, list):
        raise r.error("anchors", "expected an array of tables [[anchors]]")
    anchors = []
    for i, item in enumerate(value):
        a = r.section(Anchor, item, f"anchors[{i}]")
        r.ident(a.id, f"anchors[{i}].id")
        anchors.append(a)
    if len(anchors) < MIN_ANCHORS:
        raise r.error("anchors", f"{len(anchors)} anchors; a 3-D fix needs {MIN_ANCHORS}")
    seen: dict[str, int] = {}
    for i, a in enumerate(anchors):
        if a.id in seen:
            raise r.error(
                f"anchors[{i}].id", f"duplicate anchor id {a.id!r} (anchors[{seen[a.id]}])"
            )
        seen[a.id] = i
    pos = np.array([a.position_m for a in anchors])
    dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)  # |a_i - a_j|
    close = np.argwhere(np.triu(dist < MIN_ANCHOR_SEPARATION_M, k=1))
    if len(close):
        i, j = close[0]
        raise r.error(f"anchors[{j}].position_m", f"same position as anchors[{i}]")
    # all anchors on one plane or line: no frame can ever give a 3-D fix (each would be
    # refused as degenerate_geometry); say so at load rather than locating nothing
    rel = pos[1:] - pos[:1]
    sv = np.linalg.svd(rel, compute_uv=False)
    if coplanar_ok and sv[1] > ANCHOR_RANK_RTOL * sv[0]:
        return tuple(anchors)  # one plane: the roadway says on which side the tags are
    if coplanar_ok:
        raise r.error("anchors", "all anchors are collinear: a position is not observable "
                      "(mount them on at least two lines, e.g. the roof and a rib)")
    if not sv[-1] > ANCHOR_RANK_RTOL * sv[0]:
        raise r.error("anchors", "all anchors are coplanar or collinear: the 3-D position is not "
                      "observable (put at least one anchor off the plane of the others)")  # fmt: skip
    return tuple(anchors)


def _machines(r: _Reader, value: Any, anchor_ids: set[str]) -> tuple[Machine, ...]:
    if value is None:
        return ()
    if not isinstance(value, list):
        raise r.error("machines", "expected an array of tables [[machines]]")
    machines = []
    tag_owner: dict[str, str] = {}
    for i, item in enumerate(value):
        key = f"machines[{i}]"
        table = r.table(item, key)
        for k in table:
            if k not in ("id", "tags", "track_gauge_m", "origin_height_m"):
                raise r.error(f"{key}.{k}",
                              "unknown key (known: id, tags, track_gauge_m, origin_height_m)")
        if "id" not in table:
            raise r.error(f"{key}.id", "missing")
        mid = r.ident(table["id"], f"{key}.id")
        if any(mach.id == mid for mach in machines):
            raise r.error(f"{key}.id", f"duplicate machine id {mid!r}")
        if "tags" not in table:
            raise r.error(f"{key}.tags", "missing: a table {E = [x, y, z], ...} in metres")
        tags_table = r.table(table["tags"], f"{key}.tags")
        tags: dict[str, Position] = {}
        for tag, pos in tags_table.items():
            tkey = f"{key}.tags.{tag}"
            r.ident(tag, tkey)
            if tag in tag_owner:
                raise r.error(tkey, f"tag {tag!r} is already on machine {tag_owner[tag]!r}")
            if tag in anchor_ids:
                raise r.error(tkey, f"tag id {tag!r} is also an anchor id")
            tags[tag] = r.position(pos, tkey)
            tag_owner[tag] = mid
        if len(tags) < MIN_TAGS_PER_MACHINE:
            raise r.error(
                f"{key}.tags", f"{len(tags)} tags; a pose needs {MIN_TAGS_PER_MACHINE} or more"
            )
        body = np.array(list(tags.values()))
        # Non-collinear tags: the centred positions must span at least a plane (rank >= 2).
        if np.linalg.matrix_rank(body - body.mean(axis=0), tol=MIN_ANCHOR_SEPARATION_M) < 2:
            raise r.error(f"{key}.tags", "tags are collinear: the roll about their line is lost")
        extra: dict[str, float] = {}
        for opt in ("track_gauge_m", "origin_height_m"):
            if opt in table:
                v = table[opt]
                if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
                    raise r.error(f"{key}.{opt}", f"must be a number >= 0 (metres), got {v!r}")
                extra[opt] = float(v)
        machines.append(Machine(mid, tags, **extra))
    return tuple(machines)


def _bus(r: _Reader, value: Any) -> tuple[BusConfig, BusConfig | None, AclSettings]:
    table = r.table(value, "bus")
    for k in table:
        if k not in BUS_KEYS:
            raise r.error(f"bus.{k}", f"unknown key (known: {', '.join(BUS_KEYS)})")
    tls = None
    if "tls" in table:
        tls = r.section(TlsConfig, table["tls"], "bus.tls")
    auth_table = r.table(table.get("auth"), "bus.auth")
    for k in auth_table:
        if k not in CLIENT_AUTH_KEYS:
            raise r.error(f"bus.auth.{k}", f"unknown key (known: {', '.join(CLIENT_AUTH_KEYS)})")
    auth = r.section(AuthConfig, auth_table, "bus.auth") if auth_table else None
    if auth is not None and bool(auth.user) != bool(auth.password_file):
        raise r.error("bus.auth", "user and password_file go together")
    extra = tuple(
        (k, r.convert(str, v, f"bus.zenoh.{k}"))
        for k, v in r.table(table.get("zenoh"), "bus.zenoh").items()
    )
    str_list = tuple[str, ...]
    try:
        bus = BusConfig(
            mode=r.convert(str, table.get("mode", "client"), "bus.mode"),  # type: ignore[arg-type]
            connect=r.convert(str_list, table.get("connect", []), "bus.connect"),
            listen=r.convert(str_list, table.get("listen", []), "bus.listen"),
            multicast_scouting=r.convert(
                bool, table.get("multicast_scouting", False), "bus.multicast_scouting"
            ),
            tls=tls,
            extra_json5=extra,
            auth=auth,
        )
        router_table = r.table(table.get("router"), "bus.router")
        for k in router_table:
            if k not in ROUTER_KEYS:
                raise r.error(f"bus.router.{k}", f"unknown key (known: {', '.join(ROUTER_KEYS)})")
        if "listen" in router_table:
            router_listen = r.convert(str_list, router_table["listen"], "bus.router.listen")
        else:  # the router listens where the clients connect
            router_listen = bus.connect if bus.mode == "client" else ()
        acl = AclSettings(
            enabled=r.convert(bool, router_table.get("access_control", False),
                              "bus.router.access_control"),
            viewers=r.convert(str_list, router_table.get("viewers", ["main"]),
                              "bus.router.viewers"),
            replayers=r.convert(str_list, router_table.get("replayers", []),
                                "bus.router.replayers"),
        )  # fmt: skip
        for i, name in enumerate(acl.viewers):
            r.ident(name, f"bus.router.viewers[{i}]")
        for i, name in enumerate(acl.replayers):
            r.ident(name, f"bus.router.replayers[{i}]")
        users_file = r.convert(str, router_table.get("users_file", ""), "bus.router.users_file")
        router = None
        if router_listen:
            router = BusConfig(
                mode="router",
                listen=router_listen,
                multicast_scouting=bus.multicast_scouting,
                tls=tls,
                auth=AuthConfig(users_file=users_file) if users_file else None,
                config_file=r.convert(str, router_table.get("config_file", ""),
                                      "bus.router.config_file"),
            )  # fmt: skip
        if acl.enabled and not ((tls is not None and tls.enable_mtls) or users_file):
            raise r.error("bus.router.access_control", "needs [bus.tls] enable_mtls = true or "
                          "[bus.router] users_file: the router must know who each client is")
    except ConfigError as exc:
        if str(exc).startswith(r.source):
            raise
        raise ConfigError(f"{r.source}: {exc}") from None
    return bus, router, acl


PLC_POLICIES = ("None", "Basic256Sha256", "Aes256_Sha256_RsaPss")
#: OPC UA message security modes (roadtwin.plc.security.MODES maps them to asyncua's).
PLC_MODES = ("Sign", "SignAndEncrypt")


def check_server_policy(entry: str) -> None:
    """ConfigError unless ``entry`` is ``None`` or ``POLICY:MODE`` ([plc.sim] policies); the
    names only, so that reading a site file needs no asyncua (roadtwin.plc.security maps them)."""
    policy, _, mode = entry.partition(":")
    if entry != "None" and (policy not in PLC_POLICIES[1:] or mode not in PLC_MODES):
        raise ConfigError(
            f"security policy {entry!r}: expected None or POLICY:MODE with POLICY in "
            f"{', '.join(PLC_POLICIES[1:])} and MODE in {', '.join(PLC_MODES)}"
        )


def _opc_endpoint(r: _Reader, value: str, key: str) -> None:
    if not value.startswith("opc.tcp://"):
        raise r.error(key, f"expected opc.tcp://host:port, got {value!r}")


# --------------------------------------------------------------------------------------------
# [plc.commands]: the command path of plc-collector (roadtwin.plc.commands; docs/commands.md).


@dataclass(frozen=True)
class CommandTarget:
    """[plc.commands.targets.NAME]: a command an operator may ask for, and its limits.

    variable: the PLC variable written (a [plc.nodes] name). type float/int: the value must lie
    in [min, max] and change by at most max_rate_per_s x elapsed (0: no rate limit); bool: the
    value must be one of ``values``, written negated when ``invert`` (start_cutting writes
    stop_cutting = false). Interlocked ("moves the machine"): a number above ``moves_above``,
    a bool equal to ``moves_if``; None: never interlocked (a stop must never be blocked).
    """

    name: str
    variable: str
    type: Literal["float", "int", "bool"] = "float"
    min: float = 0.0
    max: float = 0.0
    max_rate_per_s: float = 0.0
    moves_above: float | None = None
    values: tuple[bool, ...] = (True, False)
    invert: bool = False
    moves_if: bool | None = None


@dataclass(frozen=True)
class OperatorGrant:
    """[plc.commands.operators] NAME = { roles = [...], machines = [...] } ("*": every machine)."""

    roles: tuple[str, ...]
    machines: tuple[str, ...]


#: The targets of a site that names none: the simulator's set-points (roadtwin.plc_variables).
DEFAULT_COMMAND_TARGETS: tuple[CommandTarget, ...] = (
    CommandTarget("stop_cutting", "stop_cutting", "bool", values=(True,)),
    CommandTarget("start_cutting", "stop_cutting", "bool", values=(True,), invert=True,
                  moves_if=True),
    CommandTarget("ack_fault", "fault_ack", "bool", values=(True,)),
    CommandTarget("cutting_head_speed_setpoint", "cutter_speed_setpoint_rpm", "float", 20.0,
                  60.0, max_rate_per_s=10.0, moves_above=0.0),
    CommandTarget("travel_speed_setpoint", "travel_speed_setpoint_mps", "float", 0.0, 0.15,
                  max_rate_per_s=0.05, moves_above=0.0),
)  # fmt: skip
#: The roles of a site that names none.
DEFAULT_COMMAND_ROLES: Mapping[str, tuple[str, ...]] = {
    "operator": tuple(t.name for t in DEFAULT_COMMAND_TARGETS),
    "safety": ("stop_cutting", "ack_fault"),
}


@dataclass(frozen=True)
class PlcCommandsConfig:
    """[plc.commands]: who may command which machine, with what, within which limits.

    operators_file: the operators' public keys, ``OPERATOR KEY_ID ed25519 BASE64`` lines
    (``roadtwin command keygen``); "" = no operator can be authenticated (all refused).
    max_age_s: a command dated further from the collector's clock (past or future) is refused.
    audit_file: the collector's audit and seen-ids SQLite
    ("" = ``<var_dir>/plc-commands-<instance>.sqlite3``).
    """

    operators_file: str = ""
    max_age_s: float = 5.0
    methane_limit_pct: float = 1.0
    #: Longest elapsed time the rate of change limit credits between two commands (s).
    rate_window_s: float = 1.0
    audit_file: str = ""
    targets: Mapping[str, CommandTarget] = field(
        default_factory=lambda: {t.name: t for t in DEFAULT_COMMAND_TARGETS})
    roles: Mapping[str, tuple[str, ...]] = field(
        default_factory=lambda: dict(DEFAULT_COMMAND_ROLES))
    operators: Mapping[str, OperatorGrant] = field(default_factory=dict)
    #: Machine -> its command list (target names); a machine not named has every target.
    machines: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    #: Targets whose commands take the collector's safety lane (a lane of their own that a
    #: flood of other commands cannot fill); a numeric target set to a value that does not
    #: move the machine (a speed to 0) takes it too. Names not among the targets are ignored.
    safety_targets: tuple[str, ...] = ("stop_cutting", "stop_travel", "emergency_stop_request")
    #: Authenticated commands per key and lane: a token bucket (refill per s, burst);
    #: beyond it refused (check rate_limited).
    identity_rate_per_s: float = 10.0
    identity_burst: int = 20
    #: Refusals per claimed identity that get their own audit row, log line and answer (a
    #: token bucket); beyond it they are counted per window in command_reject_summary.
    reject_detail_per_s: float = 5.0
    reject_detail_burst: int = 20
    #: Commands waiting for their signature check, per key and lane (oldest dropped beyond).
    lane_size: int = 64

    def machine_targets(self, machine: str) -> tuple[str, ...]:
        return self.machines.get(machine, tuple(self.targets))


COMMAND_TARGET_KEYS = ("variable", "type", "min", "max", "max_rate_per_s", "moves_above",
                       "values", "invert", "moves_if")  # fmt: skip


def _str_list(r: _Reader, value: Any, key: str) -> tuple[str, ...]:
    return typing.cast(tuple[str, ...], r.convert(tuple[str, ...], value, key))


def _command_target(r: _Reader, name: str, value: Any, key: str) -> CommandTarget:
    t = dict(r.table(value, key))
    for k in t:
        if k not in COMMAND_TARGET_KEYS:
            raise r.error(f"{key}.{k}", f"unknown key (known: {', '.join(COMMAND_TARGET_KEYS)})")
    kind = r.convert(Literal["float", "int", "bool"], t.get("type", "float"), f"{key}.type")
    variable = r.ident(t.get("variable", name), f"{key}.variable")
    if kind == "bool":
        for k in ("min", "max", "max_rate_per_s", "moves_above"):
            if k in t:
                raise r.error(f"{key}.{k}", "not for a bool target (use values / moves_if)")
        values = r.convert(tuple[bool, ...], t.get("values", [True, False]), f"{key}.values")
        if not values:
            raise r.error(f"{key}.values", "needs at least one value")
        moves_if = r.convert(bool, t["moves_if"], f"{key}.moves_if") if "moves_if" in t else None
        return CommandTarget(name, variable, "bool", values=values,
                             invert=r.convert(bool, t.get("invert", False), f"{key}.invert"),
                             moves_if=moves_if)  # fmt: skip
    for k in ("values", "invert", "moves_if"):
        if k in t:
            raise r.error(f"{key}.{k}", "only for a bool target")
    for k in ("min", "max"):
        if k not in t:
            raise r.error(f"{key}.{k}", "missing (a numeric target needs its limits)")
    lo, hi = r.number(t["min"], f"{key}.min"), r.number(t["max"], f"{key}.max")
    if hi < lo:
        raise r.error(f"{key}.max", "must be >= min")
    rate = r.number(t.get("max_rate_per_s", 0.0), f"{key}.max_rate_per_s")
    if rate < 0:
        raise r.error(f"{key}.max_rate_per_s", f"must be >= 0, got {rate!r}")
    moves = r.number(t["moves_above"], f"{key}.moves_above") if "moves_above" in t else None
    return CommandTarget(name, variable, kind, lo, hi, rate, moves)


def _plc_commands(r: _Reader, value: Any, machine_ids: list[str]) -> PlcCommandsConfig:
    key = "plc.commands"
    table = dict(r.table(value, key))
    targets_v, roles_v = table.pop("targets", None), table.pop("roles", None)
    operators_v, machines_v = table.pop("operators", None), table.pop("machines", None)
    cfg = r.section(PlcCommandsConfig, table, key)
    r.positive(cfg, key, "max_age_s", "methane_limit_pct", "rate_window_s")
    r.positive(cfg, key, "identity_rate_per_s", "identity_burst", "reject_detail_per_s",
               "reject_detail_burst", "lane_size")
    targets = cfg.targets
    if targets_v is not None:
        targets = {r.ident(n, f"{key}.targets.{n}"): _command_target(r, n, v, f"{key}.targets.{n}")
                   for n, v in r.table(targets_v, f"{key}.targets").items()}  # fmt: skip
    roles = cfg.roles
    if roles_v is not None:
        roles = {n: _str_list(r, v, f"{key}.roles.{n}")
                 for n, v in r.table(roles_v, f"{key}.roles").items()}  # fmt: skip
    for n, names in roles.items():
        for i, t in enumerate(names):
            if t != "*" and t not in targets:
                raise r.error(f"{key}.roles.{n}[{i}]", f"no target {t!r} in [plc.commands.targets]")
    operators: dict[str, OperatorGrant] = {}
    for n, v in r.table(operators_v, f"{key}.operators").items():
        k = f"{key}.operators.{n}"
        r.ident(n, k)
        g = dict(r.table(v, k))
        for extra in set(g) - {"roles", "machines"}:
            raise r.error(f"{k}.{extra}", "unknown key (known: roles, machines)")
        grant = OperatorGrant(_str_list(r, g.get("roles", []), f"{k}.roles"),
                              _str_list(r, g.get("machines", []), f"{k}.machines"))  # fmt: skip
        for i, role in enumerate(grant.roles):
            if role not in roles:
                raise r.error(f"{k}.roles[{i}]", f"no role {role!r} in [plc.commands.roles]")
        for i, m in enumerate(grant.machines):
            if m != "*" and m not in machine_ids:
                raise r.error(f"{k}.machines[{i}]", f"no machine {m!r} in [[machines]]")
        operators[n] = grant
    machines: dict[str, tuple[str, ...]] = {}
    for m, v in r.table(machines_v, f"{key}.machines").items():
        if m not in machine_ids:
            raise r.error(f"{key}.machines.{m}", f"no machine {m!r} in [[machines]]")
        machines[m] = _str_list(r, v, f"{key}.machines.{m}")
        for i, t in enumerate(machines[m]):
            if t not in targets:
                raise r.error(f"{key}.machines.{m}[{i}]", f"no target {t!r}")
    return dataclasses.replace(cfg, targets=targets, roles=roles, operators=operators,
                               machines=machines)  # fmt: skip


def _plc(r: _Reader, value: Any, machine_ids: list[str]) -> PlcConfig:
    table = dict(r.table(value, "plc"))
    sim_table = table.pop("sim", None)
    machines_value = table.pop("machines", None)
    commands_table = table.pop("commands", None)
    plc = r.section(PlcConfig, table, "plc")
    sim = r.section(PlcSimConfig, sim_table, "plc.sim")
    r.positive(plc, "plc", "sample_interval_ms", "reconnect_min_s", "reconnect_max_s")
    r.positive(plc, "plc", "request_timeout_s", "health_interval_s")
    r.ident(plc.instance, "plc.instance")
    if plc.reconnect_max_s < plc.reconnect_min_s:
        raise r.error("plc.reconnect_max_s", "must be >= plc.reconnect_min_s")
    if plc.security_policy not in PLC_POLICIES:
        raise r.error("plc.security_policy", f"expected one of {', '.join(PLC_POLICIES)}, "
                      f"got {plc.security_policy!r}")  # fmt: skip
    r.positive(sim, "plc.sim", "update_interval_ms", "dropout_s")
    r.positive(sim, "plc.sim", "start_unix_ns", allow_zero=True)
    _opc_endpoint(r, sim.endpoint, "plc.sim.endpoint")
    for i, entry in enumerate(sim.policies):
        try:
            check_server_policy(entry)
        except ConfigError as exc:
            raise r.error(f"plc.sim.policies[{i}]", str(exc)) from None
    if plc.machine and plc.machine not in machine_ids:
        raise r.error("plc.machine", f"no machine {plc.machine!r} in [[machines]]")
    machines: list[PlcMachine] = []
    if machines_value is not None:
        if not isinstance(machines_value, list):
            raise r.error("plc.machines", "expected an array of tables [[plc.machines]]")
        for i, item in enumerate(machines_value):
            machines.append(r.section(PlcMachine, item, f"plc.machines[{i}]"))
    if plc.endpoint:
        machines.insert(0, PlcMachine(plc.machine or (machine_ids[0] if machine_ids else ""),
                                      plc.endpoint, plc.nodes))  # fmt: skip
    elif plc.machine or plc.nodes:
        raise r.error("plc.endpoint", "plc.machine / plc.nodes need plc.endpoint")
    seen: set[str] = set()
    for i, m in enumerate(machines):
        key = "plc" if (plc.endpoint and i == 0) else f"plc.machines[{i - bool(plc.endpoint)}]"
        if not m.machine:
            raise r.error(f"{key}.machine", "a PLC endpoint needs a machine")
        if m.machine not in machine_ids:
            raise r.error(f"{key}.machine", f"no machine {m.machine!r} in [[machines]]")
        if m.machine in seen:
            raise r.error(f"{key}.machine", f"machine {m.machine!r} has two PLCs")
        seen.add(m.machine)
        _opc_endpoint(r, m.endpoint, f"{key}.endpoint")
        for name, node in m.nodes.items():
            r.ident(name, f"{key}.nodes.{name}")
            if not node:
                raise r.error(f"{key}.nodes.{name}", "empty node id")
    secure = plc.security_policy != "None"
    if machines and secure:
        for k in ("certificate", "private_key"):
            if not getattr(plc, k):
                raise r.error(f"plc.{k}", f"security_policy {plc.security_policy} needs it "
                              "(roadtwin certs create)")  # fmt: skip
        if not plc.server_certificate and not plc.trusted_dir:
            raise r.error("plc.trusted_dir", "a secured connection needs the server certificate "
                          "pinned (server_certificate) or a trusted_dir")  # fmt: skip
    if plc.username and not plc.password_file:
        raise r.error("plc.password_file", "a username needs its password_file")
    return dataclasses.replace(plc, machine=machines[0].machine if machines else plc.machine,
                               machines=tuple(machines), sim=sim,
                               commands=_plc_commands(r, commands_table, machine_ids))  # fmt: skip


def parse_site(data: Mapping[str, Any], source: str = "<site>") -> SiteConfig:
    """Validate a decoded site file (the dict tomllib gives) into a SiteConfig."""
    r = _Reader(source)
    for k in data:
        if k not in TOP_LEVEL_KEYS:
            raise r.error(k, f"unknown key (known: {', '.join(TOP_LEVEL_KEYS)})")
    if "site" not in data:
        raise r.error("site", "missing [site] table")
    site_table = dict(r.table(data["site"], "site"))
    roadway_table = site_table.pop("roadway", None)
    site = r.section(SiteSection, site_table, "site")
    r.ident(site.name, "site.name")
    r.positive(site, "site", "max_ahead_s")
    _axis(r, site)
    roadway = _roadway(r, roadway_table)
    anchors = _anchors(r, data.get("anchors"), coplanar_ok=roadway is not None)
    anchor_ids = {a.id for a in anchors}
    machines = _machines(r, data.get("machines"), anchor_ids)
    dashboard = _dashboard(r, data.get("dashboard"))
    roadway = _site_roadway(r, roadway, site, dashboard, anchors, machines)
    bus, router, acl = _bus(r, data.get("bus"))

    ingest = r.section(IngestConfig, data.get("ingest"), "ingest")
    if not 0 < ingest.udp_port <= MAX_PORT:
        raise r.error("ingest.udp_port", f"expected 1..{MAX_PORT}, got {ingest.udp_port}")
    if ingest.reference_anchor and ingest.reference_anchor not in anchor_ids:
        raise r.error(
            "ingest.reference_anchor", f"no anchor {ingest.reference_anchor!r} in [[anchors]]"
        )
    r.positive(ingest, "ingest", "max_skew_ns", "blink_timeout_ms", "health_interval_s")
    r.positive(ingest, "ingest", "max_open_blinks_per_tag", "seq_window", "seq_restart_gap")
    r.positive(ingest, "ingest", "tdoa_margin_m", "clock_epoch_unix_ns", allow_zero=True)
    r.positive(ingest, "ingest", "max_behind_s", "seq_resync_reports", "seq_resync_window_ms")
    r.positive(ingest, "ingest", "seq_reorder_ms", allow_zero=True)
    r.positive(ingest, "ingest", "hearing_memory", "processes", "max_lag_ms", allow_zero=True)
    r.positive(ingest, "ingest", "batch_datagrams")
    if not ingest.seq_window < ingest.seq_restart_gap < 2**31:
        raise r.error("ingest.seq_restart_gap", "need seq_window < seq_restart_gap < 2**31")
    if not 1 <= ingest.seq_resync_anchors <= min(ingest.seq_resync_reports, len(anchor_ids)):
        raise r.error(
            "ingest.seq_resync_anchors",
            f"expected 1 .. min(seq_resync_reports, anchors) = "
            f"{min(ingest.seq_resync_reports, len(anchor_ids))}, got {ingest.seq_resync_anchors}",
        )
    r.ident(ingest.instance, "ingest.instance")

    locator = _locator(r, data.get("locator"))

    pose = _pose(r, data.get("pose"), machines)

    if "var_dir" in data:
        var_dir = Path(r.convert(str, data["var_dir"], "var_dir"))
    else:
        var_dir = Path("./var")

    store = r.section(StoreConfig, data.get("store"), "store")
    r.positive(store, "store", "batch_size", "flush_interval_ms", "health_interval_s")
    r.positive(store, "store", "retention_days", "health_history_days", allow_zero=True)
    r.ident(store.instance, "store.instance")
    store = dataclasses.replace(
        store,
        sqlite_path=store.sqlite_path or str(var_dir / "roadtwin.sqlite3"),
        spool_dir=store.spool_dir or str(var_dir / "spool"),
    )

    archive = r.section(ArchiveConfig, data.get("archive"), "archive")
    r.positive(archive, "archive", "rotate_mb", "rotate_s")
    archive = dataclasses.replace(archive, dir=archive.dir or str(var_dir / "archive"))

    plc = _plc(r, data.get("plc"), [mach.id for mach in machines])

    return SiteConfig(
        site=site,
        anchors=anchors,
        machines=machines,
        bus=bus,
        router=router,
        acl=acl,
        ingest=ingest,
        locator=locator,
        pose=pose,
        store=store,
        archive=archive,
        plc=plc,
        var_dir=var_dir,
        source=source,
        shifts=_shifts(r, data.get("shifts")),
        metrics=_metrics(r, data.get("metrics")),
        foxglove=_foxglove(r, data.get("foxglove")),
        dashboard=dashboard,
        roadway=roadway,
    )


def _roadway(r: _Reader, value: Any) -> Roadway | None:
    if value is None:
        return None
    try:
        return parse_roadway(value, "site.roadway")
    except RoadwayError as exc:
        raise r.error(exc.key, exc.problem) from None


def _site_roadway(r: _Reader, roadway: Roadway | None, site: SiteSection,
                  d: DashboardConfig, anchors: tuple[Anchor, ...],
                  machines: tuple[Machine, ...]) -> Roadway | None:
    """[site.roadway], or the one the old keys describe (converted, with a deprecation
    warning that says what to write); checked against the anchors and the machines."""
    old = [f"site.{k}" for k in ("axis_start_m", "axis_end_m") if getattr(site, k)]
    old += [f"dashboard.{k}" for k in ("roadway_width_m", "roadway_height_m", "roadway_length_m")
            if getattr(d, k) > 0]
    pos = np.array([a.position_m for a in anchors], dtype=float)
    if roadway is not None and old:
        raise r.error(old[0], "replaced by [site.roadway] (axis_m, width_m, height_m): remove it")
    if roadway is None and old:
        roadway = legacy_roadway(pos, site.axis_start_m, site.axis_end_m, d.roadway_width_m,
                                 d.roadway_height_m, d.roadway_length_m)
        _log.warning("%s: %s are deprecated: the roadway is now [site.roadway]; converted to "
                     "%s", r.source, ", ".join(old), roadway_toml(roadway))
    if roadway is None:
        return None
    try:
        check_anchors(roadway, pos, [f"anchors[{i}].position_m" for i in range(len(anchors))])
        for i, mach in enumerate(machines):
            check_machine(roadway, mach.body_positions_m(), f"machines[{i}].tags")
    except RoadwayError as exc:
        raise r.error(exc.key, exc.problem) from None
    return roadway


def _dashboard(r: _Reader, value: Any) -> DashboardConfig:
    d = r.section(DashboardConfig, value, "dashboard")
    if not 0 < d.port <= MAX_PORT:
        raise r.error("dashboard.port", f"expected 1..{MAX_PORT}, got {d.port}")
    if bool(d.tls_certificate) != bool(d.tls_private_key):
        raise r.error("dashboard.tls_private_key", "give tls_certificate and tls_private_key both")
    r.positive(d, "dashboard", "history_s", "history_max_points", "client_queue",
               "stale_after_s", "command_timeout_s", "session_ttl_s", "login_attempts",
               "login_window_s", "boom_length_m", "cutting_head_radius_m",
               "cutting_head_length_m", "health_interval_s")  # fmt: skip
    r.positive(d, "dashboard", "roadway_width_m", "roadway_height_m", "roadway_length_m",
               "body_length_m", "body_width_m", "body_height_m", allow_zero=True)  # fmt: skip
    r.positive(d, "dashboard", "plc_stale_after_s", "tolerance_transverse_m",
               "tolerance_vertical_m", "tolerance_heading_deg", "tolerance_pitch_deg",
               "alarm_shelve_max_s", "alarm_log_events")  # fmt: skip
    r.positive(d, "dashboard", "design_height_m", allow_zero=True)
    r.ident(d.instance, "dashboard.instance")
    return d


def _foxglove(r: _Reader, value: Any) -> FoxgloveConfig:
    fox = r.section(FoxgloveConfig, value, "foxglove")
    if not 0 < fox.port <= MAX_PORT:
        raise r.error("foxglove.port", f"expected 1..{MAX_PORT}, got {fox.port}")
    r.positive(fox, "foxglove", "backlog", "health_interval_s")
    r.ident(fox.instance, "foxglove.instance")
    if bool(fox.tls_certificate) != bool(fox.tls_private_key):
        raise r.error("foxglove.tls_certificate",
                      "set both tls_certificate and tls_private_key, or neither")  # fmt: skip
    return fox


def _metrics(r: _Reader, value: Any) -> MetricsConfig:
    metrics = r.section(MetricsConfig, value, "metrics")
    if not 0 < metrics.port <= MAX_PORT:
        raise r.error("metrics.port", f"expected 1..{MAX_PORT}, got {metrics.port}")
    return metrics


def load_site(path: str | Path | None = None) -> SiteConfig:
    """Load and validate a site file; None = the embedded default (the paper's lab)."""
    if path is None:
        source = DEFAULT_SITE_SOURCE
        text = resources.files("roadtwin").joinpath(DEFAULT_SITE_RESOURCE).read_text("utf-8")
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{source}: cannot read site file: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from None
    return parse_site(data, source)


# --------------------------------------------------------------------------------------------
# The site check's look at the disk (issue 22): what the site file names must be usable.


def _writable_file_path(path: Path) -> str | None:
    """Why a file at ``path`` cannot be created or written (None: it can). Tried, not
    guessed from mode bits (root passes those): the nearest existing folder gets a probe
    file, an existing file is opened for appending (nothing written)."""
    if path.is_dir():
        return f"{path} is a directory"
    if path.exists():
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            return f"{path} cannot be written: {exc.strerror or exc}"
        return None
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is not a directory"
    probe = parent / f".roadtwin-check-{os.getpid()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"cannot create files in {parent}: {exc.strerror or exc}"
    return None


def check_site_paths(site: SiteConfig) -> None:
    """ConfigError naming the key when a path the site's services write is unusable: the
    store's SQLite file (``[store] sqlite_path``, when ``[store] url`` is empty). Run by
    ``roadtwin check`` and before ``roadtwin up`` starts anything, so a bad path fails at
    once, with its key, not 10 s into the run."""
    if not site.store.url:
        why = _writable_file_path(Path(site.store.sqlite_path))
        if why is not None:
            raise ConfigError(f"{site.source}: [store] sqlite_path = {site.store.sqlite_path!r}:"
                              f" {why}")
