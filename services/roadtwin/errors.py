"""One exception root for the whole package (as mcap does): callers catch RoadtwinError."""

from __future__ import annotations


class RoadtwinError(Exception):
    """Root of every error roadtwin raises on purpose."""


class InputError(RoadtwinError):
    """Bad user input (file, CSV column, JSON field, value). The CLI maps it to exit code 2.

    The message names where the problem is, so it can be shown as one line on stderr.
    """

    def __init__(self, where: str, problem: str) -> None:
        self.where = where
        self.problem = problem
        super().__init__(f"{where}: {problem}")


class ConfigError(RoadtwinError):
    """The site file is missing, unreadable or inconsistent."""


class GeometryError(RoadtwinError):
    """A numerical routine was called with arrays of the wrong shape or too few anchors."""
