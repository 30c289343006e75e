"""uwb-ingest: anchor reports over UDP -> TdoaFrame per blink (see schemas/uwb-udp-wire.md).

wire.py: the datagram format (pure encode/decode); assembly.py: blink grouping, validation and
counters (pure, time passed in); service.py: the UDP socket, the bus and the heartbeat.
"""
