"""The operator's side of the command path: build, sign, send a MachineCommand, await its result.

Used by ``roadtwin command send`` and by tests; an operator console in another language does
the same: the canonical encoding is documented in :mod:`roadtwin.commands.signing` and
docs/commands.md.
"""

from __future__ import annotations

import queue
import time
import uuid
from collections.abc import Callable

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from roadtwin import keys
from roadtwin.bus.config import BusConfig
from roadtwin.commands.signing import key_id_for, sign
from roadtwin.messages import CommandResult, CommandValue, MachineCommand


def parse_value(text: str) -> CommandValue:
    """A command value from the command line: true/false, an integer, else a number."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(low)
    except ValueError:
        return float(low)


def signed_command(site: str, machine: str, operator: str, private_key: Ed25519PrivateKey,
                   target: str, value: CommandValue, reason: str, *,
                   clock_ns: Callable[[], int] = time.time_ns,
                   command_id: str | None = None) -> MachineCommand:  # fmt: skip
    """A fresh MachineCommand (a new UUID, dated now), signed with the operator's key."""
    cmd = MachineCommand(site=site, machine=machine,
                         command_id=command_id or str(uuid.uuid4()), t_ns=clock_ns(),
                         operator=operator, target=target, value=value, reason=reason)  # fmt: skip
    return sign(cmd, private_key, key_id_for(operator, private_key.public_key()))


def send(bus_config: BusConfig, cmd: MachineCommand, timeout_s: float) -> CommandResult | None:
    """Publish ``cmd`` and wait up to ``timeout_s`` for its CommandResult (None: no answer)."""
    from roadtwin.bus import Bus  # zenoh only when sending

    got: queue.Queue[CommandResult] = queue.Queue()

    def on_result(_key: str, msg: object) -> None:
        if isinstance(msg, CommandResult) and msg.command_id == cmd.command_id:
            got.put(msg)

    with Bus(bus_config) as bus:
        # subscribed before the put: the router knows the subscriber before the command
        # reaches the collector, so the answer cannot pass by unseen
        bus.subscribe(keys.cmd_result_key(cmd.site, cmd.machine), on_result, [CommandResult])
        # a command is rare and matters: ahead of the data traffic, waiting rather than dropped
        bus.put(cmd, urgent=True, block=True)
        try:
            return got.get(timeout=timeout_s)
        except queue.Empty:
            return None
