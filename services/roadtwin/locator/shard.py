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

Pure functions and a small state class; the bus side lives in ``locator.service``.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

#: Key kind of the claim tokens (under roadtwin/<site>/).
CLAIM_KIND = "claim/locator"


def shard_of(key: str, n: int) -> int:
    """The shard (0 .. n-1) of a key: crc32 of its UTF-8 bytes mod n (stable across hosts,
    processes and Python versions, unlike hash())."""
    if n <= 1:
        return 0
    return zlib.crc32(key.encode("utf-8")) % n


def tag_keys(tags: Iterable[str], machine_of: Mapping[str, str]) -> dict[str, str]:
    """Tag -> the key its shard is computed from: its machine's id, else its own id."""
    return {t: machine_of.get(t, t) for t in tags}


def shard_tags(
    tags: Iterable[str], machine_of: Mapping[str, str], index: int, n: int
) -> frozenset[str]:
    """The tags of shard ``index`` of ``n`` (index -1: every tag)."""
    keys = tag_keys(tags, machine_of)
    if index < 0 or n <= 1:
        return frozenset(keys)
    return frozenset(t for t, k in keys.items() if shard_of(k, n) == index)


def claim_key(site: str, tag: str, instance: str) -> str:
    return f"roadtwin/{site}/{CLAIM_KIND}/{tag}/{instance}"


def claim_wildcard(site: str) -> str:
    return f"roadtwin/{site}/{CLAIM_KIND}/**"


def parse_claim(key: str, site: str) -> tuple[str, str] | None:
    """(tag, instance) of a claim token's key, None if it is not one of this site."""
    prefix = f"roadtwin/{site}/{CLAIM_KIND}/"
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix) :].split("/")
    return (rest[0], rest[1]) if len(rest) == 2 and all(rest) else None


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
