"""Times as people write them, turned into tree times (:mod:`rfm_server.frames.timescales`).

    from clients.times import tree_time
    t = tree_time("2026-12-15T12:00:00Z")          # UTC, leap seconds included
    t = tree_time("tdb:2026-12-15T12:00:00")       # a calendar time read in TDB (or tt:, tai:)
    client.lookup("earth", "moon", t)

A tree whose ephemeris frames are used runs on TDB seconds past J2000; ``time_unit`` divides
the result for a tree whose root time unit is not the second.
"""

from __future__ import annotations

from rfm_server.frames import timescales
from rfm_server.frames.units import time_unit_s

__all__ = ["tree_time", "time_text"]


def tree_time(text: str | float, time_unit: str = "s") -> float:
    """Tree time (``time_unit``, TDB past J2000) of a number or a time text (a number is
    already a tree time and is returned unchanged). Bad text raises
    :class:`~rfm_server.frames.errors.InvalidDefinitionError` naming what was wrong."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return timescales.parse_time(text)
    try:
        float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return timescales.parse_time(text) / time_unit_s(time_unit, "time_unit")
    return timescales.parse_time(text)


def time_text(t: float, scale: str = "utc", time_unit: str = "s", digits: int = 6) -> str:
    """ISO 8601 text of a tree time (``time_unit``, TDB past J2000) in ``scale`` (``utc`` ends in Z)."""
    return timescales.seconds_to_iso(t * time_unit_s(time_unit, "time_unit"), scale, digits)
