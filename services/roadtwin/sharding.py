"""The stable split of a site's tags into shards, shared by the locator and uwb-ingest.

shard_of(key) = crc32(key) mod n, where the key of a tag is its machine's id (all tags of a
machine in one shard), else its own id (roadtwin.locator.shard has the rest: claims, takeover).
Pure functions, standard library only.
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
