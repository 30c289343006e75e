"""Moved to :mod:`roadtwin.uwb_wire`: the wire format is a contract of the simulator and ingest.

A thin re-export so code not yet updated (and branches merged later) keeps importing; import
from ``roadtwin.uwb_wire``.
"""

from roadtwin.uwb_wire import (  # noqa: F401
    MAX_DATAGRAM_BYTES,
    MAX_RX_PS,
    SEQ_MODULUS,
    AnchorReport,
    Reason,
    WireError,
    decode,
    encode,
    encode_many,
)
