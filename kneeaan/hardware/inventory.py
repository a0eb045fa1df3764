"""What is on the network: HEBI modules and LSL streams, listed in one wait."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from kneeaan.errors import HardwareError
from kneeaan.hardware.hebi.discovery import HebiModule, _entries
from kneeaan.hardware.lsl.discovery import LslStream, _describe


@dataclass(frozen=True)
class DeviceInventory:
    """Devices that answered within the wait.

    Attributes
    ----------
    hebi_modules : list of HebiModule
    lsl_streams : list of LslStream
    errors : dict
        ``"hebi"`` / ``"lsl"`` → why that library could not look (e.g. not installed).
    waited_s : float
        Wall time spent, s.
    """

    hebi_modules: list[HebiModule] = field(default_factory=list)
    lsl_streams: list[LslStream] = field(default_factory=list)
    errors: dict[str, str] = field(default_factory=dict)
    waited_s: float = 0.0


def discover_devices(timeout_s: float = 0.5) -> DeviceInventory:
    """List HEBI modules and LSL streams; both listen during the same ``timeout_s``.

    Parameters
    ----------
    timeout_s : float
        How long to listen, s.
    """
    start = time.monotonic()
    errors: dict[str, str] = {}
    lookup = None
    try:
        from kneeaan.hardware.hebi._sdk import import_hebi

        lookup = import_hebi().Lookup()  # starts broadcasting in the background
    except HardwareError as exc:
        errors["hebi"] = str(exc)
    streams: list[LslStream] = []
    try:
        from kneeaan.hardware.lsl._sdk import import_pylsl

        streams = [_describe(i) for i in import_pylsl().resolve_streams(wait_time=timeout_s)]
    except HardwareError as exc:
        errors["lsl"] = str(exc)
        time.sleep(timeout_s)
    modules = _entries(lookup) if lookup is not None else []
    return DeviceInventory(modules, streams, errors, time.monotonic() - start)
