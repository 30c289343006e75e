"""The MCAP format of roadtwin's archives, shared by whoever reads or draws them.

- :mod:`names`: the names of roadtwin's metadata records and of the site attachment;
- :mod:`reader`: the tolerant reader (one file or a folder of rotated files, log-time order)
  and the ``.mcap`` input of the offline commands (locate, pose, stats);
- :mod:`mcap_scan`: the fast bulk scan of raw payloads (``roadtwin stats``);
- :mod:`foxglove`: the Foxglove 3D views (``/tf``, ``/scene``) the archiver writes and the
  live Foxglove service serves.

The archiver (roadtwin.archive) writes the format; it is no service's own, so the offline
commands and the other services import it from here, never from roadtwin.archive.
"""
