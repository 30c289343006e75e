"""What the twin store, the archiver, the statistics and the twin view share of the store:
:mod:`common` (UTC text times, the planned axis of a site, the store URL and its TLS driver
arguments, BusGap). No database driver is imported here: each reader opens its own connection.

The rows of the store (message -> row) are twin-store's own (roadtwin.twin_store.rows): no
other service writes them.
"""
