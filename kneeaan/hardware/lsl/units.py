"""Scaling of EMG samples to mV from the unit a stream declares."""

from __future__ import annotations

import re

from kneeaan.errors import ConfigError

#: Factor to mV per unit spelling (lower case, spaces removed). TMSi writes 'µVolt'.
_TO_MV = {
    "v": 1e3, "volt": 1e3, "volts": 1e3,
    "mv": 1.0, "mvolt": 1.0, "millivolt": 1.0, "millivolts": 1.0,
    "uv": 1e-3, "µv": 1e-3, "μv": 1e-3, "uvolt": 1e-3, "µvolt": 1e-3, "μvolt": 1e-3,
    "microvolt": 1e-3, "microvolts": 1e-3,
    "nv": 1e-6, "nvolt": 1e-6, "nanovolt": 1e-6, "nanovolts": 1e-6,
}

#: Spellings accepted, for error messages.
KNOWN_UNITS = ("V", "mV", "uV", "µV", "nV", "volts", "millivolts", "microvolts", "µVolt",
               "an exponent of volts such as '-6'")


def scale_to_mv(unit: str, where: str) -> float:
    """Factor that turns samples in ``unit`` into mV.

    Parameters
    ----------
    unit : str
        A unit spelling (``"uV"``, ``"microvolts"``, ``"µVolt"``...) or, as pylsl writes
        it, an exponent of volts (``"-6"`` = µV).
    where : str
        What the unit belongs to, for the error message.

    Raises
    ------
    ConfigError
        If the unit is not a voltage kneeaan knows.
    """
    key = unit.strip().replace(" ", "").lower()
    if re.fullmatch(r"[+-]?\d+", key):
        return 10.0 ** (int(key) + 3)
    if key in _TO_MV:
        return _TO_MV[key]
    raise ConfigError(
        f"{where}: unknown EMG unit {unit!r}; allowed: {', '.join(KNOWN_UNITS)} "
        "(or set lsl.unit / lsl.scale_to_mv in the configuration)"
    )
