"""The one decision of which filter chain runs (roadtwin.chains; locator/chain.py builds it), for
`roadtwin locate` and the locator service alike: the table, the errors, and that both paths
take it."""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.chains import decide_chain
from roadtwin.errors import ConfigError
from roadtwin.evaluate import anchor_set, tdoa_table
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.locator.chain import (
    LooseFilter,
    ModesFilter,
    PairsFilter,
    TightFilter,
    make_filter,
)
from roadtwin.locator.service import LocatorCore
from roadtwin.locator.settings import LocatorSettings
from roadtwin.locator.tracking import TrackOptions
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import simulate, sync_frames

#: (filter, coupling, input, NLOS bank on) -> chain name; None: refused.
TABLE = [
    ("none", "auto", "sync", True, "snapshot"),
    ("none", "loose", "sync", True, "snapshot"),
    ("none", "tight", "sync", True, None),
    ("none", "modes", "sync", True, None),
    ("none", "auto", "async", True, "windows"),
    ("none", "loose", "async", True, None),
    ("kf", "auto", "sync", True, "loose-kf"),
    ("kf", "auto", "sync", False, "loose-kf"),
    ("kf", "loose", "sync", True, "loose-kf"),
    ("kf", "tight", "sync", True, "tight-ekf"),
    ("kf", "modes", "sync", True, "modes"),
    ("mckf", "auto", "sync", True, "modes"),
    ("mckf", "auto", "sync", False, "tight-mc-ekf"),
    ("mckf", "loose", "sync", True, "loose-mckf"),
    ("mckf", "tight", "sync", True, "tight-mc-ekf"),
    ("mckf", "modes", "sync", False, "modes"),
    ("kf", "auto", "async", True, "pairs-ekf"),
    ("mckf", "auto", "async", True, "pairs-mc-ekf"),
    ("mckf", "tight", "async", True, "pairs-mc-ekf"),
    ("mckf", "modes", "async", True, None),
    ("kf", "loose", "async", True, None),
    ("ukf", "auto", "sync", True, None),
    ("kf", "both", "sync", True, None),
]


@pytest.mark.parametrize(("filt", "coupling", "kind", "nlos", "name"), TABLE)
def test_decision_table(filt, coupling, kind, nlos, name) -> None:  # type: ignore[no-untyped-def]
    if name is None:
        with pytest.raises(ConfigError):
            decide_chain(filt, coupling, kind, nlos)
        return
    chain = decide_chain(filt, coupling, kind, nlos)
    assert chain.name == name
    assert chain.filter == filt


def test_each_chain_has_its_filter_and_the_paper_chain_is_named() -> None:
    kinds = {"loose-kf": LooseFilter, "loose-mckf": LooseFilter, "tight-ekf": TightFilter,
             "tight-mc-ekf": TightFilter, "modes": ModesFilter, "pairs-mc-ekf": PairsFilter}  # fmt: skip
    for filt, coupling, kind, nlos, name in TABLE:
        if name in kinds:
            tf = make_filter(decide_chain(filt, coupling, kind, nlos), 2, TrackOptions(), 8)
            assert type(tf) is kinds[name]
            assert (tf.bank.modes is not None) == (name == "modes")  # type: ignore[attr-defined]
    with pytest.raises(ConfigError):
        make_filter(decide_chain("none"), 1, TrackOptions(), 8)


def _settings(**kw: object) -> LocatorSettings:
    pos = np.array([[0, 0, 0.2], [5, 0, 2.9], [5, 3, 0.2], [0, 3, 2.9]], dtype=float)
    return LocatorSettings("lab", ("A", "B", "C", "D"), pos, **kw)  # type: ignore[arg-type]


def test_service_and_locate_take_the_same_decision() -> None:
    for filt, coupling, kind, nlos, name in TABLE:
        if kind != "sync" or filt == "ukf" or coupling == "both":
            continue
        opts = LocateOptions(filter=filt, coupling=coupling, nlos_modes=nlos)
        if name is None:
            with pytest.raises(ConfigError):
                _settings(filter=filt, coupling=coupling, nlos_modes=nlos)
            with pytest.raises(ConfigError):
                opts.chain("sync")
            continue
        core = LocatorCore(_settings(filter=filt, coupling=coupling, nlos_modes=nlos))
        assert core.chain == opts.chain("sync")


def test_unsupported_combination_is_an_error_in_roadtwin_locate() -> None:
    sim = simulate(build_scenario("paper_lab"), 5.0, 1, ChannelConfig.los())
    table, anchors = tdoa_table(sync_frames(sim.records)), anchor_set(sim)
    with pytest.raises(ConfigError):
        locate_table(table, anchors, LocateOptions(filter="none", coupling="modes"))
    with pytest.raises(ConfigError):
        locate_table(table, anchors, LocateOptions(filter="mckf", coupling="loose",
                                                   mode="async"))  # fmt: skip


def test_offline_path_honours_max_gdop_as_the_live_one() -> None:
    sim = simulate(build_scenario("paper_lab"), 5.0, 1, ChannelConfig.los())
    table, anchors = tdoa_table(sync_frames(sim.records)), anchor_set(sim)
    loose = locate_table(table, anchors, LocateOptions(filter="none", sigma_toa_m=0.05))
    tight = locate_table(table, anchors, LocateOptions(filter="none", sigma_toa_m=0.05,
                                                       max_gdop=1.0))  # fmt: skip
    assert loose.counters["snapshot_ill_conditioned"] == 0
    assert tight.counters["snapshot_ill_conditioned"] == loose.counters["snapshot_fixes"]
    assert len(tight) == 0
