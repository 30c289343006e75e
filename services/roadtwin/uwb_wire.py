"""The UDP wire format anchors use to report blink receptions (schemas/uwb-udp-wire.md).

One datagram carries one or more *anchor reports*; each says "anchor A received blink `seq` of
tag T at time `rx_ps` on the synchronised anchor clock". Everything is little-endian:

    header  (10 bytes)  magic b"RTUW" | version u8 | flags u8 | length u16 | count u16
    report  (variable)  tag_len u8 | tag utf-8 | anchor_len u8 | anchor utf-8 |
                        seq u32 | rx_ps u64 | quality u8 | rssi_cdbm i16 | fp_cdbm i16
    [mac]   (variable)  key_len u8 | key id utf-8 | counter u64 | tag 16 bytes   (flag MAC)
    trailer (4 bytes)   crc32 u32  (zlib/IEEE CRC-32 of every byte before it)

With the header flag MAC (0x01) the datagram carries an HMAC-SHA256 (RFC 2104), truncated to
16 bytes, keyed by the sending anchor's secret, over every byte before the tag (header,
reports, key id and counter). The CRC still catches line noise; only the MAC authenticates.
The counter is the sender's Unix time in microseconds, strictly increasing per key: the
receiver refuses one outside its time window or not above the last one it accepted, so replay
protection rests on authenticated bytes, never on the (unauthenticated) blink sequence.

``length`` is the whole datagram including the trailer, so truncation and trailing bytes are
told apart from corruption. :func:`encode` and :func:`decode` are pure; :func:`decode` raises
:class:`WireError` carrying a :class:`Reason` code, which the ingest service counts.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from roadtwin.errors import InputError

#: First four bytes of every datagram ("RoadTwin UWb").
MAGIC = b"RTUW"
#: The only version this module speaks; a different one is rejected, never guessed at.
VERSION = 1
#: Largest datagram accepted or produced: fits one Ethernet frame (1500-byte MTU minus IPv4
#: and UDP headers, with margin for tunnels) so a report is never IP-fragmented.
MAX_DATAGRAM_BYTES = 1400
#: Longest tag or anchor id in UTF-8 bytes (ids are site-file ids and zenoh key chunks).
MAX_ID_BYTES = 32
#: rx_ps is an unsigned 64-bit count of picoseconds since the site epoch: 0 .. 2**64-1 ps,
#: i.e. about 213.5 days before it would overflow (DW1000 ticks are 15.65 ps, well above 1 ps).
MAX_RX_PS = 2**64 - 1
#: Blink sequence numbers are u32 and wrap to 0 after this value.
SEQ_MODULUS = 2**32

_HEADER = struct.Struct("<4sBBHH")  # magic, version, flags, length, count
_REPORT_FIXED = struct.Struct("<IQBhh")  # seq, rx_ps, quality, rssi_cdbm, fp_cdbm
_CRC = struct.Struct("<I")
HEADER_BYTES = _HEADER.size  # 10
CRC_BYTES = _CRC.size  # 4
MIN_DATAGRAM_BYTES = HEADER_BYTES + CRC_BYTES

#: Header flag: the datagram carries a MAC trailer (see the module docstring).
FLAG_MAC = 0x01
#: Header flags defined; any other set bit is rejected (reserved for extensions).
HEADER_FLAGS_KNOWN = FLAG_MAC
#: Bytes of the truncated HMAC-SHA256 tag (128 bits: NIST SP 800-107 allows truncation).
MAC_TAG_BYTES = 16
_MAC_COUNTER = struct.Struct("<Q")

#: Quality byte bits.
Q_RSSI = 0x01  # rssi_cdbm is valid
Q_FP = 0x02  # fp_cdbm (first-path power) is valid
Q_NLOS_HINT_VALID = 0x04  # the anchor made an NLOS judgement (bit 3 is its verdict)
Q_NLOS = 0x08  # anchor's verdict: likely non-line-of-sight
QUALITY_KNOWN = Q_RSSI | Q_FP | Q_NLOS_HINT_VALID | Q_NLOS

#: Power fields are centi-dBm (0.01 dBm steps), signed 16 bit: -327.68 .. +327.67 dBm.
CDBM_PER_DBM = 100


class Reason(enum.StrEnum):
    """Why a datagram was rejected; the value is the counter name suffix."""

    OVERSIZE = "oversize"  # longer than MAX_DATAGRAM_BYTES
    TRUNCATED = "truncated"  # shorter than the header+CRC, or than its declared length
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    BAD_LENGTH = "bad_length"  # declared length impossible, trailing bytes, or count mismatch
    BAD_CRC = "bad_crc"
    BAD_FLAGS = "bad_flags"  # reserved header or quality bits set
    BAD_COUNT = "bad_count"  # zero reports
    BAD_ID = "bad_id"  # empty, too long, not UTF-8, or not a valid key chunk
    # authentication (uwb_ingest.auth: the receiver's policy, not the format's)
    UNAUTHENTICATED = "unauthenticated"  # no MAC where the site requires one
    UNKNOWN_KEY = "unknown_key"  # MAC under a key id the site does not know
    BAD_MAC = "bad_mac"  # the tag does not verify
    MAC_ANCHOR = "mac_anchor"  # a report of another anchor than the key's
    MAC_STALE = "mac_stale"  # counter outside the receiver's time window
    MAC_REPLAYED = "mac_replayed"  # counter not above the last accepted for that key


class WireError(InputError):
    """A datagram that does not follow the wire format; ``reason`` says which rule it broke."""

    def __init__(self, reason: Reason, detail: str) -> None:
        self.reason = reason
        super().__init__("uwb datagram", f"{reason.value}: {detail}")


@dataclass(frozen=True, slots=True)
class AnchorReport:
    """One anchor's reception of one blink.

    rx_ps: receive time on the synchronised anchor clock, integer picoseconds since the site
    epoch. rssi_dbm / fp_dbm: received and first-path power when the anchor measured them.
    nlos_hint: the anchor's own NLOS verdict, None when it gave none.
    """

    tag: str
    seq: int
    anchor: str
    rx_ps: int
    rssi_dbm: float | None = None
    fp_dbm: float | None = None
    nlos_hint: bool | None = None


# Characters an id may not contain: zenoh key syntax and whitespace (same rule as roadtwin.keys).
_FORBIDDEN_ID_CHARS = frozenset("/*$?#") | frozenset(" \t\r\n")


def _id_error(what: str, value: object) -> str | None:
    if not isinstance(value, str) or not value:
        return f"{what} must be a non-empty string"
    if len(value.encode("utf-8")) > MAX_ID_BYTES:
        return f"{what} {value!r} is longer than {MAX_ID_BYTES} UTF-8 bytes"
    if set(value) & _FORBIDDEN_ID_CHARS or not value.isprintable():
        return f"{what} {value!r} contains a forbidden character"
    return None


def _cdbm(value: float | None, what: str) -> int:
    if value is None:
        return 0
    cdbm = round(value * CDBM_PER_DBM)
    if not -(2**15) <= cdbm < 2**15:
        raise InputError("uwb report", f"{what} {value} dBm is outside +-327 dBm")
    return cdbm


def _encode_report(r: AnchorReport) -> bytes:
    for what, value in (("tag", r.tag), ("anchor", r.anchor)):
        problem = _id_error(what, value)
        if problem:
            raise InputError("uwb report", problem)
    if not (isinstance(r.seq, int) and 0 <= r.seq < SEQ_MODULUS):
        raise InputError("uwb report", f"seq {r.seq!r} is not a u32")
    if not (isinstance(r.rx_ps, int) and 0 <= r.rx_ps <= MAX_RX_PS):
        raise InputError("uwb report", f"rx_ps {r.rx_ps!r} is not a u64 picosecond count")
    quality = 0
    if r.rssi_dbm is not None:
        quality |= Q_RSSI
    if r.fp_dbm is not None:
        quality |= Q_FP
    if r.nlos_hint is not None:
        quality |= Q_NLOS_HINT_VALID | (Q_NLOS if r.nlos_hint else 0)
    tag_b = r.tag.encode("utf-8")
    anchor_b = r.anchor.encode("utf-8")
    return b"".join(
        (
            bytes((len(tag_b),)),
            tag_b,
            bytes((len(anchor_b),)),
            anchor_b,
            _REPORT_FIXED.pack(
                r.seq, r.rx_ps, quality, _cdbm(r.rssi_dbm, "rssi"), _cdbm(r.fp_dbm, "fp")
            ),
        )
    )


@dataclass(frozen=True, slots=True)
class MacKey:
    """What a sender signs with: its key id (the anchor id), secret and the counter to use."""

    key_id: str
    secret: bytes
    counter: int


@dataclass(frozen=True, slots=True)
class Datagram:
    """A decoded datagram: its reports and, with the MAC flag, the key id, counter, tag and
    the bytes the tag covers (for :func:`mac_ok`)."""

    reports: list[AnchorReport]
    key_id: str = ""
    counter: int = 0
    tag: bytes = b""
    signed: bytes = b""

    @property
    def authenticated(self) -> bool:
        return bool(self.tag)


class MacSigner:
    """The sending side: per anchor its secret and a strictly increasing counter, the
    sender's Unix time in microseconds (``clock_ns``: Unix ns). ``key(anchor)`` is the
    MacKey for the anchor's next datagram."""

    def __init__(self, secrets: dict[str, bytes], clock_ns: Callable[[], int] = time.time_ns):
        self._secrets = dict(secrets)
        self._clock_ns = clock_ns
        self._last: dict[str, int] = {}

    def key(self, anchor: str) -> MacKey:
        secret = self._secrets.get(anchor)
        if secret is None:
            raise InputError("uwb datagram", f"no MAC secret for anchor {anchor!r}")
        counter = max(self._clock_ns() // 1000, self._last.get(anchor, -1) + 1)
        self._last[anchor] = counter
        return MacKey(anchor, secret, counter)


def mac_tag(secret: bytes, signed: bytes) -> bytes:
    """HMAC-SHA256(secret, signed) truncated to MAC_TAG_BYTES."""
    return hmac.new(secret, signed, hashlib.sha256).digest()[:MAC_TAG_BYTES]


def mac_ok(dg: Datagram, secret: bytes) -> bool:
    """The datagram's tag verifies under ``secret`` (constant-time compare)."""
    return dg.authenticated and hmac.compare_digest(mac_tag(secret, dg.signed), dg.tag)


def encode(reports: Sequence[AnchorReport], mac: MacKey | None = None) -> bytes:
    """One datagram carrying ``reports`` (at least one), with a MAC trailer when ``mac`` is
    given. InputError if a report is invalid or the datagram would exceed MAX_DATAGRAM_BYTES
    (use :func:`encode_many` to split)."""
    if not reports:
        raise InputError("uwb datagram", "needs at least one report")
    body = b"".join(_encode_report(r) for r in reports)
    trailer = b""
    if mac is not None:
        problem = _id_error("mac key id", mac.key_id)
        if problem:
            raise InputError("uwb datagram", problem)
        if not (isinstance(mac.counter, int) and 0 <= mac.counter < 2**64):
            raise InputError("uwb datagram", f"mac counter {mac.counter!r} is not a u64")
        kid = mac.key_id.encode("utf-8")
        trailer = bytes((len(kid),)) + kid + _MAC_COUNTER.pack(mac.counter)
    length = HEADER_BYTES + len(body) + len(trailer) + (MAC_TAG_BYTES if mac else 0) + CRC_BYTES
    if length > MAX_DATAGRAM_BYTES:
        raise InputError("uwb datagram", f"{length} bytes exceeds {MAX_DATAGRAM_BYTES}")
    flags = FLAG_MAC if mac is not None else 0
    head = _HEADER.pack(MAGIC, VERSION, flags, length, len(reports)) + body + trailer
    if mac is not None:
        head += mac_tag(mac.secret, head)
    return head + _CRC.pack(zlib.crc32(head))


def encode_many(reports: Sequence[AnchorReport]) -> list[bytes]:
    """As few datagrams as hold ``reports`` in order, each within MAX_DATAGRAM_BYTES."""
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = MIN_DATAGRAM_BYTES
    for r in reports:
        enc = _encode_report(r)
        if chunk and size + len(enc) > MAX_DATAGRAM_BYTES:
            out.append(_frame(chunk, size))
            chunk, size = [], MIN_DATAGRAM_BYTES
        chunk.append(enc)
        size += len(enc)
    if chunk:
        out.append(_frame(chunk, size))
    return out


def _frame(encoded_reports: list[bytes], length: int) -> bytes:
    head = _HEADER.pack(MAGIC, VERSION, 0, length, len(encoded_reports)) + b"".join(encoded_reports)
    return head + _CRC.pack(zlib.crc32(head))


#: Ids (tag, anchor, MAC key id) already found valid, by their bytes (bounded).
_VALID_IDS: dict[bytes, str] = {}
_VALID_IDS_MAX = 65_536


def _read_id(data: bytes, pos: int, end: int, what: str) -> tuple[str, int]:
    if pos >= end:
        raise WireError(Reason.BAD_LENGTH, f"{what} length byte missing at offset {pos}")
    n = data[pos]
    pos += 1
    if n == 0 or n > MAX_ID_BYTES:
        raise WireError(Reason.BAD_ID, f"{what} length {n} not in 1..{MAX_ID_BYTES}")
    if pos + n > end:
        raise WireError(Reason.BAD_LENGTH, f"{what} runs past the reports at offset {pos}")
    raw = bytes(data[pos : pos + n])
    value = _VALID_IDS.get(raw)
    if value is not None:  # a site has few ids: each is checked once, not per datagram
        return value, pos + n
    try:
        value = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise WireError(Reason.BAD_ID, f"{what} is not UTF-8") from exc
    problem = _id_error(what, value)
    if problem:
        raise WireError(Reason.BAD_ID, problem)
    if len(_VALID_IDS) < _VALID_IDS_MAX:  # bounded: a flood of fresh ids cannot grow it
        _VALID_IDS[raw] = value
    return value, pos + n


def decode(data: bytes) -> list[AnchorReport]:
    """The reports of one datagram; WireError (an InputError) with a Reason if it is malformed
    (a MAC trailer is parsed, not verified: :func:`decode_datagram` and :func:`mac_ok`)."""
    return decode_datagram(data).reports


def decode_datagram(data: bytes) -> Datagram:
    """One datagram: its reports and MAC trailer; WireError with a Reason if it is malformed.

    Checks run cheapest first, so a flood of random bytes costs a length test and a 4-byte
    compare per datagram before the CRC is ever computed.
    """
    n = len(data)
    if n > MAX_DATAGRAM_BYTES:
        raise WireError(Reason.OVERSIZE, f"{n} bytes > {MAX_DATAGRAM_BYTES}")
    if n < MIN_DATAGRAM_BYTES:
        raise WireError(Reason.TRUNCATED, f"{n} bytes < {MIN_DATAGRAM_BYTES}")
    magic, version, flags, length, count = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError(Reason.BAD_MAGIC, f"magic {magic!r}")
    if version != VERSION:
        raise WireError(Reason.BAD_VERSION, f"version {version}, expected {VERSION}")
    if length < MIN_DATAGRAM_BYTES or length > MAX_DATAGRAM_BYTES:
        raise WireError(Reason.BAD_LENGTH, f"declared length {length} is impossible")
    if n < length:
        raise WireError(Reason.TRUNCATED, f"{n} bytes < declared length {length}")
    if n > length:
        raise WireError(Reason.BAD_LENGTH, f"{n - length} trailing bytes")
    end = length - CRC_BYTES
    (crc,) = _CRC.unpack_from(data, end)
    if zlib.crc32(memoryview(data)[:end]) != crc:
        raise WireError(Reason.BAD_CRC, "CRC-32 mismatch")
    if flags & ~HEADER_FLAGS_KNOWN:
        raise WireError(Reason.BAD_FLAGS, f"reserved header flags 0x{flags:02x}")
    if count == 0:
        raise WireError(Reason.BAD_COUNT, "zero reports")
    reports: list[AnchorReport] = []
    pos = HEADER_BYTES
    for _ in range(count):
        tag, pos = _read_id(data, pos, end, "tag")
        anchor, pos = _read_id(data, pos, end, "anchor")
        if pos + _REPORT_FIXED.size > end:
            raise WireError(Reason.BAD_LENGTH, f"report fields run past the end at {pos}")
        seq, rx_ps, quality, rssi, fp = _REPORT_FIXED.unpack_from(data, pos)
        pos += _REPORT_FIXED.size
        if quality & ~QUALITY_KNOWN:
            raise WireError(Reason.BAD_FLAGS, f"reserved quality bits 0x{quality:02x}")
        reports.append(
            AnchorReport(
                tag=tag,
                seq=seq,
                anchor=anchor,
                rx_ps=rx_ps,
                rssi_dbm=rssi / CDBM_PER_DBM if quality & Q_RSSI else None,
                fp_dbm=fp / CDBM_PER_DBM if quality & Q_FP else None,
                nlos_hint=bool(quality & Q_NLOS) if quality & Q_NLOS_HINT_VALID else None,
            )
        )
    if not flags & FLAG_MAC:
        if pos != end:
            raise WireError(Reason.BAD_LENGTH, f"{end - pos} bytes after the {count} reports")
        return Datagram(reports)
    key_id, pos = _read_id(data, pos, end, "mac key id")
    if pos + _MAC_COUNTER.size + MAC_TAG_BYTES != end:
        raise WireError(Reason.BAD_LENGTH, "MAC trailer does not end at the CRC")
    (counter,) = _MAC_COUNTER.unpack_from(data, pos)
    pos += _MAC_COUNTER.size
    return Datagram(reports, key_id, counter, bytes(data[pos:end]), bytes(data[:pos]))
