"""uwb-ingest on several processes: one UDP port, blink assembly sharded by tag.

Where one core cannot keep up (thousands of datagrams per second: decoding, MAC, assembly and
publishing cost tens of microseconds each in Python), ``[ingest] processes = N`` runs N ingest
processes (`roadtwin up` starts them, each with its ``process_index``):

- each binds ``[ingest] udp_host:udp_port`` with SO_REUSEPORT; the kernel hands each anchor
  (source address and port) to one of them, always the same one, so an anchor's datagrams stay
  in order and its MAC counters rise within one process;
- the blinks of a tag are assembled by ONE process, the owner of its shard (the locator's
  stable hash, :func:`roadtwin.sharding.shard_of` of the tag's machine): a process that
  receives a datagram of another shard's tag hands it, untouched and with its arrival time,
  to the owner over a local datagram socket (Linux abstract namespace, one name per site, port
  and process; the owner takes only what a process of its own user sent, SCM_CREDENTIALS, and
  checks the MAC itself);
- the owner learns all of its tags' reports either way: nothing is lost (tests/test_shards.py).

The tag of a datagram is read from its first report without decoding it (a datagram whose
reports belong to tags of several shards goes, whole, to the first one's owner: anchors that
batch reports of several machines into one datagram should run one ingest process).

How many processes a site runs and which tag each owns are the site's shard layout
(:func:`roadtwin.sharding.ingest_processes`, :func:`roadtwin.sharding.tag_shards`): the
router's access control needs them too.
"""

from __future__ import annotations

import socket
from typing import Any

from roadtwin.uwb_wire import HEADER_BYTES, MAGIC


def first_tag(data: bytes) -> str | None:
    """The tag id of a datagram's first report, read in place (None: not a datagram)."""
    if len(data) <= HEADER_BYTES or data[:4] != MAGIC:
        return None
    n = data[HEADER_BYTES]
    start = HEADER_BYTES + 1
    if n == 0 or start + n > len(data):
        return None
    try:
        return data[start : start + n].decode("utf-8")
    except UnicodeDecodeError:
        return None


def peer_address(settings: Any, index: int) -> bytes:
    """The abstract-namespace address of ingest process ``index`` of this site and port."""
    site = settings.assembler.site
    return f"\0roadtwin-ingest/{site}/{settings.udp_port}/{index}".encode()


def peer_socket(settings: Any) -> socket.socket:
    """This process's local datagram socket, bound to its address, taking credentials."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, settings.rcvbuf_bytes)
        sock.bind(peer_address(settings, settings.process_index))
    except OSError as exc:
        sock.close()
        from roadtwin.errors import ConfigError

        raise ConfigError(f"ingest: cannot bind the shard socket of process "
                          f"{settings.process_index}: {exc}") from None  # fmt: skip
    return sock
