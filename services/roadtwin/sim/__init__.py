"""Seeded site simulator: site model, trajectories, UWB channel, receive records, TDOA streams,
the machine PLC's working data (machine_dynamics)."""

from roadtwin.sim.channel import SPEED_OF_LIGHT_MPS, ChannelConfig
from roadtwin.sim.files import simulate_to_dir, write_scenario_files
from roadtwin.sim.generate import (
    ReceiveRecords,
    Simulation,
    TdoaRows,
    Truth,
    async_pairs,
    simulate,
    sync_frames,
)
from roadtwin.sim.site import Anchor, Machine, Scenario, many_tags, paper_lab, roadway
from roadtwin.sim.trajectory import Trajectory

__all__ = [
    "SPEED_OF_LIGHT_MPS",
    "Anchor",
    "ChannelConfig",
    "Machine",
    "ReceiveRecords",
    "Scenario",
    "Simulation",
    "TdoaRows",
    "Trajectory",
    "Truth",
    "async_pairs",
    "many_tags",
    "paper_lab",
    "roadway",
    "simulate",
    "simulate_to_dir",
    "sync_frames",
    "write_scenario_files",
]
