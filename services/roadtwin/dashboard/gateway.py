"""The command gateway: a logged-in operator's request -> a signed MachineCommand on the bus ->
the CommandResult plc-collector answers (or a timeout).

The command is signed with the gateway key on behalf of the operator (``operator`` = the login
name; key_id ``<operator>-<hash of the gateway key>``, see :mod:`roadtwin.dashboard.provision`);
plc-collector authenticates, authorises and audits it as any other. Every request is logged
(``command id=... operator=... target=... outcome=...``) and counted.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from roadtwin.commands.client import signed_command
from roadtwin.messages import CommandResult, CommandValue, MachineCommand, Message
from roadtwin.services import Counters

_log = logging.getLogger(__name__)


class Gateway:
    def __init__(self, site: str, key: Ed25519PrivateKey | None,
                 publish: Callable[[Message], None], counters: Counters,
                 clock_ns: Callable[[], int]) -> None:  # fmt: skip
        self.site = site
        self.key = key
        self._publish = publish
        self.counters = counters
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._pending: dict[str, tuple[asyncio.AbstractEventLoop, asyncio.Future[Any]]] = {}

    @property
    def enabled(self) -> bool:
        return self.key is not None

    def observe(self, _key: str, msg: Message) -> None:
        """Every bus message (Hub observer, any thread): resolve a waiting command."""
        if not isinstance(msg, CommandResult):
            return
        with self._lock:
            waiting = self._pending.pop(msg.command_id, None)
        if waiting is not None:
            loop, fut = waiting
            loop.call_soon_threadsafe(_resolve, fut, msg)

    async def send(self, operator: str, machine: str, target: str, value: CommandValue,
                   reason: str, timeout_s: float) -> tuple[MachineCommand, CommandResult | None]:  # fmt: skip
        assert self.key is not None
        cmd = signed_command(self.site, machine, operator, self.key, target, value, reason,
                             clock_ns=self._clock_ns)  # fmt: skip
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        with self._lock:
            self._pending[cmd.command_id] = (loop, fut)
        self.counters.count("commands.sent")
        try:
            await loop.run_in_executor(None, self._publish, cmd)
            result = await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            result = None
        finally:
            with self._lock:
                self._pending.pop(cmd.command_id, None)
        outcome = result.status if result is not None else "no_answer"
        self.counters.count(f"commands.{outcome}")
        _log.info("command id=%s machine=%s operator=%s target=%s value=%r outcome=%s check=%s",
                  cmd.command_id, machine, operator, target, value, outcome,
                  (result.check if result else "") or "-")  # fmt: skip
        return cmd, result


def _resolve(fut: asyncio.Future[Any], msg: CommandResult) -> None:
    if not fut.done():
        fut.set_result(msg)
