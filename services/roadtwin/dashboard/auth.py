"""Logins of the dashboard: the users file, sessions, login rate limiting.

Users file: ``NAME ROLE scrypt$N$r$p$SALT$KEY`` lines (roadtwin.security.passwords: the same format
and KDF as the OPC UA users, 0600), role ``operator`` (may command) or ``reader`` (may view
when ``viewing = "login"``). It is read at each login, so a user added with ``roadtwin
dashboard user`` can log in without a restart.

A session is a random 256-bit token in an HttpOnly, SameSite=Strict cookie (Secure under
TLS), kept in memory only (a restart logs everyone out). Failed logins are counted per client
address and per user name (:class:`LoginLimiter`): a source past its failures is refused
before the password is even hashed (a flood costs no scrypt time); an account past its
failures is slowed down (a backoff), never locked, so a stranger cannot lock the operator out.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from roadtwin.security import passwords as sec

COOKIE = "rt_session"
ROLE_OPERATOR = sec.ROLE_OPERATOR
#: Bytes of a session token.
TOKEN_BYTES = 32


@dataclass(frozen=True)
class Session:
    user: str
    role: str
    expires_s: float  # monotonic


class Sessions:
    """token -> Session, thread-safe, expiring after ``ttl_s``."""

    def __init__(self, ttl_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl_s = ttl_s
        self._clock = clock
        self._lock = threading.Lock()
        self._by_token: dict[str, Session] = {}

    def create(self, user: str, role: str) -> str:
        token = secrets.token_urlsafe(TOKEN_BYTES)
        with self._lock:
            now = self._clock()
            self._by_token = {t: s for t, s in self._by_token.items() if s.expires_s > now}
            self._by_token[token] = Session(user, role, now + self.ttl_s)
        return token

    def get(self, token: str | None) -> Session | None:
        if not token:
            return None
        with self._lock:
            s = self._by_token.get(token)
            if s is None or s.expires_s <= self._clock():
                self._by_token.pop(token, None)
                return None
            return s

    def drop(self, token: str | None) -> None:
        with self._lock:
            self._by_token.pop(token or "", None)


class LoginLimiter:
    """Failed logins counted per source address and per account, within ``window_s``.

    - A **source** with ``attempts`` failures in the window is refused (429) before the
      password is hashed: a guesser is stopped, and a flood costs no scrypt time.
    - An **account** with failures is never blocked: a stranger could otherwise lock the
      operator out by failing on purpose. Past ``attempts`` failures (from any source) each
      login for it waits a backoff, ``base_delay_s * 2**(n - attempts)`` up to
      ``max_delay_s``, before its password is checked: guessing slows down, and a correct
      password from a source that has not failed still gets in (later by at most
      ``max_delay_s``).

    A success clears the source's and the account's failures.
    """

    def __init__(self, attempts: int, window_s: float,
                 clock: Callable[[], float] = time.monotonic, *,
                 base_delay_s: float = 0.25, max_delay_s: float = 2.0) -> None:  # fmt: skip
        self.attempts = attempts
        self.window_s = window_s
        self.base_delay_s = base_delay_s
        self.max_delay_s = max_delay_s
        self._clock = clock
        self._lock = threading.Lock()
        self._fails: dict[str, deque[float]] = {}

    def _recent(self, key: str, now: float) -> deque[float]:
        q = self._fails.setdefault(key, deque())
        while q and now - q[0] > self.window_s:
            q.popleft()
        return q

    def limited(self, *keys_: str) -> bool:
        """Is a source among ``keys_`` (``addr:...``; an ``user:...`` key never blocks) past
        its failures?"""
        with self._lock:
            now = self._clock()
            return any(len(self._recent(k, now)) >= self.attempts for k in keys_
                       if not k.startswith("user:"))  # fmt: skip

    def delay_s(self, account_key: str) -> float:
        """The backoff before checking a password for ``account_key`` (0: none)."""
        with self._lock:
            n = len(self._recent(account_key, self._clock()))
        if n < self.attempts:
            return 0.0
        return min(self.max_delay_s, self.base_delay_s * 2.0 ** (n - self.attempts))

    def failed(self, *keys_: str) -> None:
        with self._lock:
            now = self._clock()
            for k in keys_:
                self._recent(k, now).append(now)
            if len(self._fails) > 10_000:  # a spray of names must not grow without bound
                self._fails = {k: q for k, q in self._fails.items() if q}

    def succeeded(self, *keys_: str) -> None:
        with self._lock:
            for k in keys_:
                self._fails.pop(k, None)


def check_password(users_file: str, user: str, password: str) -> str | None:
    """The role of ``user`` when ``password`` is theirs, else None (no users file: None)."""
    if not users_file or not Path(users_file).exists():
        return None
    entry = sec.load_users(users_file).get(user)
    if entry is None:
        # hash anyway: the answer time must not tell which user names exist
        sec.verify_password(password, _DUMMY_HASH)
        return None
    return entry.role if sec.verify_password(password, entry.password_hash) else None


_DUMMY_HASH = sec.hash_password(secrets.token_urlsafe(8))
