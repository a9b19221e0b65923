"""Length and time units, and the canonical units of heliocentric simulation.

Canonical units (Bate, Mueller & White, *Fundamentals of Astrodynamics*, ch. 1): the distance unit
is one astronomical unit and the time unit is chosen so that the Sun's gravitational parameter
is 1 DU^3/TU^2.

>>> round(TU_S / 86400.0, 4)      # one TU in days (1 year = 2*pi TU)
58.1324
"""

from __future__ import annotations

import math

from rfm_server.frames import errors

__all__ = [
    "AU_M",
    "DU_M",
    "MU_SUN_M3_PER_S2",
    "MU_EARTH_M3_PER_S2",
    "TU_S",
    "LENGTH_UNITS_M",
    "TIME_UNITS_S",
    "length_unit_m",
    "time_unit_s",
]

#: IAU 2012 Resolution B2: the astronomical unit, exactly, in metres.
AU_M = 1.495978707e11
DU_M = AU_M
#: IAU 2015 Resolution B3 nominal solar GM (TCB-compatible), m^3/s^2.
MU_SUN_M3_PER_S2 = 1.32712440018e20
#: WGS 84 / EGM96 Earth GM, m^3/s^2.
MU_EARTH_M3_PER_S2 = 3.986004418e14
#: The canonical time unit, seconds: sqrt(DU^3 / mu_sun), about 5.0226e6 s.
TU_S = math.sqrt(DU_M**3 / MU_SUN_M3_PER_S2)

LENGTH_UNITS_M: dict[str, float] = {
    "m": 1.0,
    "km": 1.0e3,
    "AU": AU_M,
    "DU": DU_M,
}

TIME_UNITS_S: dict[str, float] = {
    "s": 1.0,
    "min": 60.0,
    "h": 3600.0,
    "day": 86400.0,
    "TU": TU_S,
}


def length_unit_m(unit: str, field: str | None = None) -> float:
    """Metres in one length unit.

    Parameters
    ----------
    unit : str
        A key of :data:`LENGTH_UNITS_M` (``"m"``, ``"km"``, ``"AU"``, ``"DU"``).
    field : str, optional
        The message field or argument the unit came from, carried by the error.

    Returns
    -------
    float
        Metres per ``unit``.

    Raises
    ------
    InvalidDefinitionError
        For an unknown unit (or a value that is not a unit name), naming the known ones.
    """
    return _lookup(LENGTH_UNITS_M, unit, "length", field)


def time_unit_s(unit: str, field: str | None = None) -> float:
    """Seconds in one time unit, a key of :data:`TIME_UNITS_S` (``"s"``, ``"min"``, ``"h"``,
    ``"day"``, ``"TU"``); ``field`` and the :class:`InvalidDefinitionError` raised for an unknown
    unit are those of :func:`length_unit_m`.
    """
    return _lookup(TIME_UNITS_S, unit, "time", field)


def _lookup(table: dict[str, float], unit: str, quantity: str, field: str | None) -> float:
    try:
        return table[unit]
    except (KeyError, TypeError):
        raise errors.InvalidDefinitionError(f"unknown {quantity} unit {unit!r}; known: {', '.join(table)}", field) from None
