"""Tag shards: which locator (and which uwb-ingest process) owns which tags.

A site's tags are split into ``n`` shards by a stable hash, so every process computes the same
split with no coordination, on any host: shard_of(key) = crc32(key) mod n, where the key of a
tag is its machine's id (all tags of a machine in one shard: one locator's fixes make that
machine's pose, and a lost locator loses whole machines, not a tag of each) and a tag of no
machine keys on its own id. ``[locator] shard_tags`` instead names the tags of an instance.

Liveliness (the bus's tokens): each locator instance declares one token per tag it serves,
``roadtwin/<site>/claim/locator/<tag>/<instance>``, and watches ``.../claim/locator/**``:

- two instances claiming one tag is a conflict (counted ``shard_conflicts``, the tags listed
  in the log, Health "degraded"): the tag's fixes would arrive twice;
- with ``[locator] takeover``, an instance also serves the tags of the next shard
  ((i + 1) mod n) while no instance claims them, and gives them back when one does.

The split, the shard count and the claim keys are the site's shard layout, in
:mod:`roadtwin.sharding` (the router's access control needs them too); here the state of a
locator shard (its plan, the claims it sees) and its watch; the bus side lives in
``locator.service``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from roadtwin.sharding import (
    claim_key,
    claim_wildcard,
    locator_shards,
    machine_of,
    parse_claim,
    shard_tags,
)


@dataclass
class Claims:
    """The claims other instances hold (tag -> instances), from liveliness put / delete."""

    me: str
    others: dict[str, set[str]] = field(default_factory=dict)

    def update(self, tag: str, instance: str, alive: bool) -> None:
        if instance == self.me:
            return
        holders = self.others.setdefault(tag, set())
        if alive:
            holders.add(instance)
        else:
            holders.discard(instance)
            if not holders:
                del self.others[tag]

    def conflicts(self, mine: Iterable[str]) -> list[str]:
        """My tags another instance claims too (sorted)."""
        return sorted(t for t in mine if self.others.get(t))

    def unclaimed(self, tags: Iterable[str]) -> frozenset[str]:
        """The tags no other instance claims."""
        return frozenset(t for t in tags if not self.others.get(t))


#: How often a shard looks at the claims of the others (s).
WATCH_PERIOD_S = 0.5


@dataclass(frozen=True)
class ShardPlan:
    """What one locator instance serves: its own tags, the tags it takes over while their
    shard is gone (``[locator] takeover``), and every tag of the site (to report orphans)."""

    index: int
    n: int
    own: frozenset[str]
    takeover: frozenset[str]
    all_tags: frozenset[str]


def locator_plan(site: Any) -> ShardPlan | None:
    """This locator's shard from the site file, or None: one locator for every tag."""
    loc = site.locator
    tags = frozenset(site.tags)
    if loc.shard_tags:
        own = frozenset(loc.shard_tags)
        return ShardPlan(max(loc.shard_index, 0), max(locator_shards(site), 1), own,
                         frozenset(), tags | own)  # fmt: skip
    if loc.shard_index < 0:
        return None
    n = locator_shards(site)
    mo = machine_of(site)
    own = shard_tags(tags, mo, loc.shard_index, n)
    nxt = (loc.shard_index + 1) % n
    take = shard_tags(tags, mo, nxt, n) if loc.takeover and n > 1 else frozenset()
    return ShardPlan(loc.shard_index, n, own, take, tags)


class ShardWatch:
    """The liveliness side of a locator shard on an open Bus: claims its tags (one token
    each), then every WATCH_PERIOD_S reads every claim of the site and

    - counts a conflict (``shard_conflicts``, once per tag and claimant; logged) when another
      instance claims one of its tags;
    - reports the tags no instance claims (``tags_unclaimed``, a level; logged when it
      changes): a locator is gone, and its machines get no pose;
    - with a takeover set: subscribes (``subscribe(tag) -> closable``) to the tags of the next
      shard while nobody claims them (``tags_taken_over``, a level) and lets them go when
      their owner is back.
    """

    def __init__(self, plan: ShardPlan, site: str, instance: str, bus: Any,
                 subscribe: Callable[[str], Any], stop: threading.Event,
                 log: logging.Logger | None = None) -> None:  # fmt: skip
        self.plan = plan
        self.site = site
        self.instance = instance
        self._bus = bus
        self._subscribe = subscribe
        self._stop = stop
        self._log = log if log is not None else logging.getLogger(__name__)
        self._taken: dict[str, Any] = {}
        self._seen_conflicts: set[tuple[str, str]] = set()
        self._unclaimed: frozenset[str] = frozenset()
        self._lock = threading.Lock()
        self.conflict_events = 0
        self.conflicts: list[str] = []
        self._thread: threading.Thread | None = None

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"shard_index": self.plan.index, "shard_tags": len(self.plan.own),
                    "shard_conflicts": self.conflict_events,
                    "tags_unclaimed": len(self._unclaimed),
                    "tags_taken_over": len(self._taken)}  # fmt: skip

    def trouble(self) -> str:
        """ "" or why the Health is degraded (a conflict now, or tags nobody serves)."""
        with self._lock:
            if self.conflicts:
                return "shard_conflict"
            if self._unclaimed - set(self._taken):
                return "tags_unclaimed"
            return ""

    def start(self) -> None:
        for tag in sorted(self.plan.own):
            self._bus.declare_token(claim_key(self.site, tag, self.instance))
        self._thread = threading.Thread(target=self._run, name="shard-watch", daemon=True)
        self._thread.start()

    def join(self, timeout_s: float = 2.0) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while not self._stop.wait(WATCH_PERIOD_S):
            try:
                self.poll_once()
            except Exception as exc:
                self._log.warning("locator: shard watch: %s", exc)

    def poll_once(self) -> None:
        """One look at the claims (the thread calls it; tests may too)."""
        claims = Claims(self.instance)
        for key in self._bus.alive(claim_wildcard(self.site), timeout_s=1.0):
            parsed = parse_claim(key, self.site)
            if parsed is not None:
                claims.update(parsed[0], parsed[1], True)
        conflicts = claims.conflicts(self.plan.own)
        new = [(t, i) for t in conflicts for i in sorted(claims.others[t])
               if (t, i) not in self._seen_conflicts]  # fmt: skip
        unclaimed = claims.unclaimed(self.plan.all_tags - self.plan.own)
        want = self.plan.takeover & unclaimed
        with self._lock:
            self.conflicts = conflicts
            for pair in new:
                self._seen_conflicts.add(pair)
                self.conflict_events += 1
            changed = unclaimed != self._unclaimed
            self._unclaimed = unclaimed
        if new:
            self._log.error("locator %s: tags claimed by another locator too (their fixes "
                            "arrive twice): %s", self.instance,
                            ", ".join(f"{t} ({i})" for t, i in new))  # fmt: skip
        if changed:
            if unclaimed:
                self._log.warning("locator %s: %d tags served by no locator: %s", self.instance,
                                  len(unclaimed), ", ".join(sorted(unclaimed)[:20]))  # fmt: skip
            else:
                self._log.info("locator %s: every tag has a locator again", self.instance)
        for tag in sorted(want - set(self._taken)):
            sub = self._subscribe(tag)
            with self._lock:
                self._taken[tag] = sub
            self._log.warning(
                "locator %s: took over tag %s (its shard is gone)", self.instance, tag
            )
        for tag in sorted(set(self._taken) - want):
            with self._lock:
                sub = self._taken.pop(tag)
            sub.close()
            self._log.info("locator %s: tag %s handed back to its shard", self.instance, tag)
