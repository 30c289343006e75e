"""The names roadtwin gives its own records in an MCAP archive (written by
roadtwin.archive.writer, read by :mod:`roadtwin.archive_format.reader`)."""

from __future__ import annotations

#: Metadata record names and the attachment of the site file.
SITE_METADATA = "roadtwin.site"
ANCHORS_METADATA = "roadtwin.anchors"
#: A span lost on the bus (roadtwin.store.common.BusGap.metadata), one record per loss.
GAP_METADATA = "roadtwin.bus_gap"
SITE_ATTACHMENT = "site.json"
SITE_MEDIA_TYPE = "application/json"
