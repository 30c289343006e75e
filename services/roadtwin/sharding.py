"""The stable split of a site's tags into shards, shared by the locator instances and the
uwb-ingest processes (each owns the same tags: a tag's blinks are assembled and located by the
owners of one shard). shard_of(key) = crc32(key) mod n, where a tag's key is its machine's id
(all tags of a machine in one shard) and a tag of no machine keys on its own id. Pure functions.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Mapping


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
