"""Finding HEBI modules on the network."""

from __future__ import annotations

import time
from dataclasses import dataclass

from kneeaan.hardware.common import DeviceNotFoundError
from kneeaan.hardware.hebi._sdk import import_hebi
from kneeaan.hardware.hebi.settings import HebiSettings


@dataclass(frozen=True, slots=True)
class HebiModule:
    """One module seen by HEBI's lookup.

    Attributes
    ----------
    family, name : str
        As set in HEBI Scope.
    mac_address : str
        Hardware address.
    ip_address : str
        Network address.
    stale : bool
        True if the module stopped answering the lookup.
    """

    family: str
    name: str
    mac_address: str
    ip_address: str
    stale: bool


def _entries(lookup) -> list[HebiModule]:
    entries = lookup.entrylist
    if entries is None:
        return []
    return [
        HebiModule(e.family, e.name, str(e.mac_address), str(e.ip_address), bool(e.is_stale))
        for e in entries
    ]


def list_modules(timeout_s: float = 0.5) -> list[HebiModule]:
    """Return the HEBI modules that answer the lookup within ``timeout_s``.

    Parameters
    ----------
    timeout_s : float
        How long to listen for lookup answers, s.
    """
    hebi = import_hebi()
    lookup = hebi.Lookup()
    time.sleep(timeout_s)
    return _entries(lookup)


def find_group(settings: HebiSettings):
    """Look up the knee actuator by family and name.

    Parameters
    ----------
    settings : HebiSettings
        Family, name and lookup timeout.

    Returns
    -------
    hebi.Group
        A group of exactly that one module.

    Raises
    ------
    DeviceNotFoundError
        If the module does not answer within ``settings.lookup_timeout_s`` (exit code 2).
    """
    hebi = import_hebi()
    lookup = hebi.Lookup()
    group = lookup.get_group_from_names(
        [settings.family], [settings.name], timeout_ms=settings.lookup_timeout_s * 1000.0
    )
    if group is None:
        seen = ", ".join(f"{m.family}/{m.name}" for m in _entries(lookup)) or "none"
        raise DeviceNotFoundError(
            f"HEBI actuator family={settings.family!r} name={settings.name!r} not found on "
            f"the network within {settings.lookup_timeout_s:g} s (modules seen: {seen}); "
            "check power, the Ethernet link and hebi.family/hebi.name in the device profile"
        )
    return group
