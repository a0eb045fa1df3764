"""EMG over Lab Streaming Layer (``pylsl``) behind the ``EmgSource`` protocol."""

from kneeaan.hardware.lsl.discovery import LslStream, list_streams, resolve_stream
from kneeaan.hardware.lsl.settings import LslSettings
from kneeaan.hardware.lsl.source import LslEmgSource
from kneeaan.hardware.lsl.units import scale_to_mv

__all__ = [
    "LslEmgSource",
    "LslSettings",
    "LslStream",
    "list_streams",
    "resolve_stream",
    "scale_to_mv",
]
