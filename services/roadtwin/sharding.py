"""The stable split of a site's tags into shards, shared by the locator instances and the
uwb-ingest processes (each owns the same tags: a tag's blinks are assembled and located by the
owners of one shard). shard_of(key) = crc32(key) mod n, where a tag's key is its machine's id
(all tags of a machine in one shard) and a tag of no machine keys on its own id.

And the site's shard layout that more than the two services need (the router's access control,
roadtwin.bus.acl; `roadtwin up`): how many locator shards and ingest processes a site runs,
their instance names, which tags each owns, and the keys of the locators' claim tokens
(roadtwin.locator.shard watches them). Pure functions of the site file.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.config import SiteConfig

#: Locator shards when `[locator] shards = 0`: one per core, at most this many.
MAX_AUTO_SHARDS = 4
#: `[ingest] processes = 0`: one per core beyond the first, at most this many.
MAX_AUTO_PROCESSES = 4
#: Key kind of the locators' claim tokens (under roadtwin/<site>/).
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


def machine_of(site: SiteConfig) -> dict[str, str]:
    """Tag -> the id of the machine that carries it (tags of no machine are absent)."""
    return {t: m.id for m in site.machines for t in m.tags}


def locator_shards(site: SiteConfig) -> int:
    """How many locator shards the site asks for (0: one per core, at most MAX_AUTO_SHARDS)."""
    n = int(site.locator.shards)
    if n == 0:
        n = max(1, min(os.cpu_count() or 1, MAX_AUTO_SHARDS))
    return n


def ingest_processes(site: SiteConfig) -> int:
    """How many ingest processes the site asks for (0: from the cores)."""
    n = int(site.ingest.processes)
    if n == 0:
        n = max(1, min((os.cpu_count() or 1) - 1, MAX_AUTO_PROCESSES))
    return n


def shard_instance(index: int) -> str:
    """The instance name (bus identity ``locator.<it>``, ``uwb-ingest.<it>``) of shard
    ``index``."""
    return f"shard{index}"


def tag_shards(site: SiteConfig, n: int) -> dict[str, int]:
    """Tag -> its shard (0 .. n-1): the ingest process that assembles its blinks."""
    return {t: shard_of(k, n) for t, k in tag_keys(site.tags, machine_of(site)).items()}


def claim_key(site: str, tag: str, instance: str) -> str:
    """The liveliness token by which locator ``instance`` claims ``tag``."""
    return f"roadtwin/{site}/{CLAIM_KIND}/{tag}/{instance}"


def claim_wildcard(site: str) -> str:
    """Every claim token of the site."""
    return f"roadtwin/{site}/{CLAIM_KIND}/**"


def parse_claim(key: str, site: str) -> tuple[str, str] | None:
    """(tag, instance) of a claim token's key, None if it is not one of this site."""
    prefix = f"roadtwin/{site}/{CLAIM_KIND}/"
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix) :].split("/")
    return (rest[0], rest[1]) if len(rest) == 2 and all(rest) else None
