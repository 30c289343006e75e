"""Moved: the archive reader is :mod:`roadtwin.archive_format.reader` (issue 25).

A thin re-export for scripts outside roadtwin that followed docs/foxglove.md and
docs/recovery.md (``roadtwin.archive.reader.read_site_info``, ``read_bus_gaps``); roadtwin
itself imports the new path (tests/test_import_arrows.py keeps the services off this one).
"""

from roadtwin.archive_format.reader import (  # noqa: F401 (re-exported)
    ArchivedMessage,
    ArchiveReader,
    FileReport,
    FixRows,
    ReadReport,
    SiteInfo,
    TdoaRows,
    archive_files,
    fix_rows_from_mcap,
    iter_file,
    read_archive,
    read_bus_gaps,
    read_site_info,
    tdoa_rows_from_mcap,
)
