"""Which locator chain runs: the one decision (`decide_chain`) and its table (CHAIN_TABLE).

Neutral (no service imports it from another): `roadtwin locate` (locator/batch.py), the locator
service (locator/settings.py) and the site file's reader (config.py, which refuses a
combination no chain runs when the site loads) all decide here. A combination the table does
not list is an error (ConfigError), never a silent fallback; tests/test_chains.py holds the
table:

| filter | coupling | input | chain            | what runs                                           |
|--------|----------|-------|------------------|-----------------------------------------------------|
| none   | auto/loose | sync | snapshot        | the snapshot fixes themselves                       |
| none   | auto/tight | async | windows        | robust window fixes of the pairs                    |
| kf     | auto/loose | sync | loose-kf        | the paper's chain: C-T fix -> KF (eq. 9)            |
| mckf   | loose    | sync  | loose-mckf       | the paper's chain: C-T fix -> MCKF (eq. 12-21)      |
| kf     | tight    | sync  | tight-ekf        | EKF on the frames' TDOAs (>= 6 anchors), loose below|
| mckf   | tight, or auto without the NLOS bank | sync | tight-mc-ekf | MC-EKF, as tight-ekf |
| kf/mckf| modes, or mckf auto with the bank | sync | modes | the NLOS mode bank (geometry/nlos_modes) |
| kf     | auto/tight | async | pairs-ekf      | windows of pairs, joint motion-compensated EKF      |
| mckf   | auto/tight | async | pairs-mc-ekf   | the same, MC-EKF                                    |

Everything else (e.g. --filter none with tight or modes, the mode bank or loose coupling on
asynchronous pairs) raises.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from roadtwin.config import FILTERS
from roadtwin.errors import ConfigError

COUPLINGS = ("auto", "loose", "tight", "modes")
INPUTS = ("sync", "async")


@dataclass(frozen=True)
class Chain:
    """A decided chain: its name (what runs), the filter inside, and how frames couple to it
    ("none", "loose", "tight", "modes" or "pairs")."""

    name: str
    filter: str
    coupling: str

    @property
    def filtered(self) -> bool:
        return self.filter != "none"

    @property
    def tight(self) -> bool:
        """Frames of >= 6 anchors update the filter from their TDOAs (TrackBank.epoch)."""
        return self.coupling == "tight"

    @property
    def modes(self) -> bool:
        return self.coupling == "modes"

    def track_options(self, options: Any) -> Any:
        """options (locator.tracking.TrackOptions) with the filter and the NLOS bank this
        chain runs."""
        return replace(options, filter=self.filter, nlos_modes=self.modes)


#: (filter, coupling, input) -> (chain name, coupling kind); decide_chain resolves "auto" first.
CHAIN_TABLE: dict[tuple[str, str, str], tuple[str, str]] = {
    ("none", "loose", "sync"): ("snapshot", "none"),
    ("none", "tight", "async"): ("windows", "none"),
    ("kf", "loose", "sync"): ("loose-kf", "loose"),
    ("mckf", "loose", "sync"): ("loose-mckf", "loose"),
    ("kf", "tight", "sync"): ("tight-ekf", "tight"),
    ("mckf", "tight", "sync"): ("tight-mc-ekf", "tight"),
    ("kf", "modes", "sync"): ("modes", "modes"),
    ("mckf", "modes", "sync"): ("modes", "modes"),
    ("kf", "tight", "async"): ("pairs-ekf", "pairs"),
    ("mckf", "tight", "async"): ("pairs-mc-ekf", "pairs"),
}


def resolve_coupling(filter: str, coupling: str, input_kind: str, nlos_modes: bool) -> str:
    """What "auto" means: asynchronous pairs couple tightly (one pair cannot give a fix);
    frames go loosely to the KF and the filter "none", and to the mode bank for the MCKF (the
    single-hypothesis MC-EKF when the bank is switched off)."""
    if coupling != "auto":
        return coupling
    if input_kind == "async":
        return "tight"
    if filter == "mckf":
        return "modes" if nlos_modes else "tight"
    return "loose"


def decide_chain(filter: str, coupling: str = "auto", input_kind: str = "sync",
                 nlos_modes: bool = True) -> Chain:  # fmt: skip
    """The one decision of which chain runs (CHAIN_TABLE); an unlisted combination raises."""
    if filter not in FILTERS:
        raise ConfigError(f"filter {filter!r} is not one of {', '.join(FILTERS)}")
    if coupling not in COUPLINGS:
        raise ConfigError(f"coupling {coupling!r} is not one of {', '.join(COUPLINGS)}")
    if input_kind not in INPUTS:
        raise ConfigError(f"input {input_kind!r} is not one of {', '.join(INPUTS)}")
    c = resolve_coupling(filter, coupling, input_kind, nlos_modes)
    got = CHAIN_TABLE.get((filter, c, input_kind))
    if got is None:
        raise ConfigError(f"no chain runs filter {filter!r} with coupling {coupling!r} on "
                          f"{input_kind} input (see roadtwin.chains.CHAIN_TABLE)")  # fmt: skip
    return Chain(got[0], filter, got[1])
