"""Wire format: round trip and every malformed variant rejected with its reason."""

from __future__ import annotations

import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roadtwin.errors import InputError
from roadtwin.uwb_wire import (
    HEADER_BYTES,
    MAX_DATAGRAM_BYTES,
    MAX_RX_PS,
    AnchorReport,
    Reason,
    WireError,
    decode,
    encode,
    encode_many,
)

_ID_ALPHABET = st.characters(
    codec="utf-8",
    exclude_characters="/*$?# \t\r\n",
    exclude_categories=("Cc", "Cs", "Zl", "Zp", "Zs", "Cf", "Co", "Cn"),
)
ids = st.text(_ID_ALPHABET, min_size=1, max_size=8)
cdbm = st.one_of(st.none(), st.integers(-(2**15), 2**15 - 1).map(lambda v: v / 100))
reports = st.builds(
    AnchorReport,
    tag=ids,
    seq=st.integers(0, 2**32 - 1),
    anchor=ids,
    rx_ps=st.integers(0, MAX_RX_PS),
    rssi_dbm=cdbm,
    fp_dbm=cdbm,
    nlos_hint=st.one_of(st.none(), st.booleans()),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(reports, min_size=1, max_size=20))
def test_round_trip(rs: list[AnchorReport]) -> None:
    data = encode(rs)
    assert len(data) <= MAX_DATAGRAM_BYTES
    assert decode(data) == rs


@settings(max_examples=50, deadline=None)
@given(st.lists(reports, min_size=1, max_size=200))
def test_encode_many_splits_within_limit_and_keeps_order(rs: list[AnchorReport]) -> None:
    chunks = encode_many(rs)
    assert all(len(c) <= MAX_DATAGRAM_BYTES for c in chunks)
    assert [r for c in chunks for r in decode(c)] == rs


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_raise_only_wire_error(data: bytes) -> None:
    try:
        decode(data)
    except WireError as exc:
        assert isinstance(exc.reason, Reason)
        assert isinstance(exc, InputError)


@settings(max_examples=200, deadline=None)
@given(st.lists(reports, min_size=1, max_size=5), st.data())
def test_any_single_bit_flip_is_rejected(rs: list[AnchorReport], data: st.DataObject) -> None:
    raw = bytearray(encode(rs))
    bit = data.draw(st.integers(0, len(raw) * 8 - 1))
    raw[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(WireError):
        decode(bytes(raw))


GOOD = [
    AnchorReport("E", 7, "A1", 123_456_789, rssi_dbm=-80.5, fp_dbm=-83.25, nlos_hint=False),
    AnchorReport("E", 7, "A2", 123_460_000),
]


def _recrc(body: bytes) -> bytes:
    """Datagram with a correct CRC over ``body`` (to reach the checks behind the CRC)."""
    return body + struct.pack("<I", zlib.crc32(body))


def _with_header(data: bytes, **changes: int) -> bytes:
    magic, version, flags, length, count = struct.unpack_from("<4sBBHH", data)
    fields = {"version": version, "flags": flags, "length": length, "count": count} | changes
    head = struct.pack(
        "<4sBBHH", magic, fields["version"], fields["flags"], fields["length"], fields["count"]
    )
    return _recrc(head + data[HEADER_BYTES:-4])


def _reason(data: bytes) -> Reason:
    with pytest.raises(WireError) as info:
        decode(data)
    return info.value.reason


def test_good_datagram_decodes() -> None:
    assert decode(encode(GOOD)) == GOOD


def test_malformed_variants_have_their_reason() -> None:
    good = encode(GOOD)
    assert _reason(b"") == Reason.TRUNCATED
    assert _reason(good[:5]) == Reason.TRUNCATED
    assert _reason(good[:-1]) == Reason.TRUNCATED
    assert _reason(b"\x00" * (MAX_DATAGRAM_BYTES + 1)) == Reason.OVERSIZE
    assert _reason(b"XTUW" + good[4:]) == Reason.BAD_MAGIC
    assert _reason(_with_header(good, version=2)) == Reason.BAD_VERSION
    assert _reason(good + b"\x00") == Reason.BAD_LENGTH
    assert _reason(_with_header(good, length=3)) == Reason.BAD_LENGTH
    flipped = bytearray(good)
    flipped[HEADER_BYTES + 3] ^= 0x40
    assert _reason(bytes(flipped)) == Reason.BAD_CRC
    assert _reason(good[:-4] + b"\x00\x00\x00\x00") == Reason.BAD_CRC
    assert _reason(_with_header(good, flags=2)) == Reason.BAD_FLAGS  # reserved bits
    assert _reason(_with_header(good, flags=0x80)) == Reason.BAD_FLAGS
    # the MAC flag (0x01) on a datagram without its trailer: the reports fill it, no room
    assert _reason(_with_header(good, flags=1)) == Reason.BAD_LENGTH
    assert _reason(_with_header(good, count=0)) == Reason.BAD_COUNT
    # Count says 3 but only 2 reports are there / count 1 leaves a report unread.
    assert _reason(_with_header(good, count=3)) == Reason.BAD_LENGTH
    assert _reason(_with_header(good, count=1)) == Reason.BAD_LENGTH


def _one_report_datagram(tag: bytes, anchor: bytes = b"A1", quality: int = 0) -> bytes:
    body = (
        bytes((len(tag),))
        + tag
        + bytes((len(anchor),))
        + anchor
        + struct.pack("<IQBhh", 1, 2, quality, 0, 0)
    )
    length = HEADER_BYTES + len(body) + 4
    return _recrc(struct.pack("<4sBBHH", b"RTUW", 1, 0, length, 1) + body)


def test_bad_ids_and_quality_bits() -> None:
    assert decode(_one_report_datagram(b"E"))[0].tag == "E"
    assert _reason(_one_report_datagram(b"\xff\xfe")) == Reason.BAD_ID  # not UTF-8
    assert _reason(_one_report_datagram(b"a/b")) == Reason.BAD_ID  # zenoh separator
    assert _reason(_one_report_datagram(b"a b")) == Reason.BAD_ID  # whitespace
    assert _reason(_one_report_datagram(b"E", b"")) == Reason.BAD_ID  # empty
    assert _reason(_one_report_datagram(b"x" * 33)) == Reason.BAD_ID  # too long
    assert _reason(_one_report_datagram(b"E", quality=0x10)) == Reason.BAD_FLAGS


def test_encode_rejects_invalid_reports() -> None:
    with pytest.raises(InputError):
        encode([])
    with pytest.raises(InputError):
        encode([AnchorReport("E", 2**32, "A1", 0)])
    with pytest.raises(InputError):
        encode([AnchorReport("E", 0, "A1", -1)])
    with pytest.raises(InputError):
        encode([AnchorReport("E/x", 0, "A1", 0)])
    with pytest.raises(InputError):
        encode([AnchorReport("E", 0, "A1", 0, rssi_dbm=-400.0)])
    with pytest.raises(InputError):
        encode([AnchorReport("T" * 30, i, "A" * 30, 0) for i in range(30)])


def test_layout_is_little_endian_as_documented() -> None:
    data = encode([AnchorReport("E", 0x01020304, "A1", 0x0102030405060708, rssi_dbm=-1.0)])
    assert data[:4] == b"RTUW"
    assert data[4] == 1 and data[5] == 0
    assert struct.unpack_from("<HH", data, 6) == (len(data), 1)
    assert data[10:12] == b"\x01E" and data[12:15] == b"\x02A1"
    assert data[15:19] == bytes((4, 3, 2, 1))
    assert data[19:27] == bytes((8, 7, 6, 5, 4, 3, 2, 1))
    assert data[27] == 0x01 and struct.unpack_from("<hh", data, 28) == (-100, 0)
    assert struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])


def test_mac_trailer_round_trips_and_any_changed_byte_breaks_it() -> None:
    from roadtwin.uwb_wire import FLAG_MAC, MacKey, decode_datagram, mac_ok

    secret = bytes(range(32))
    reports = [AnchorReport("E", 7, "A1", 123_456_789), AnchorReport("F", 8, "A1", 5)]
    data = encode(reports, MacKey("A1", secret, 1_765_000_000_000_000))
    assert data[5] == FLAG_MAC
    dg = decode_datagram(data)
    assert dg.reports == reports and dg.key_id == "A1" and dg.counter == 1_765_000_000_000_000
    assert mac_ok(dg, secret) and not mac_ok(dg, bytes(32))
    assert decode(data) == reports  # decode parses the trailer, authenticates nothing
    # flip each byte the tag covers (then fix the CRC so only the MAC can notice)
    end = len(data) - 4
    for i in range(10, end - 16):
        bad = bytearray(data[:end])
        bad[i] ^= 0x01
        bad += struct.pack("<I", zlib.crc32(bad))
        try:
            dgb = decode_datagram(bytes(bad))
        except WireError:
            continue  # the change broke the format itself: refused before the MAC
        assert not mac_ok(dgb, secret), i
    plain = decode_datagram(encode(reports))
    assert not plain.authenticated and not mac_ok(plain, secret)
