"""Finding EMG streams on the Lab Streaming Layer network."""

from __future__ import annotations

from dataclasses import dataclass

from kneeaan.errors import ConfigError
from kneeaan.hardware.common import DeviceNotFoundError
from kneeaan.hardware.lsl._sdk import import_pylsl
from kneeaan.hardware.lsl.settings import LslSettings


@dataclass(frozen=True, slots=True)
class LslStream:
    """One stream seen on the network.

    Attributes
    ----------
    name, type, source_id, hostname : str
        As the outlet declares them.
    channel_count : int
        Number of channels.
    nominal_rate_hz : float
        Declared sampling rate, Hz (0 = irregular).
    """

    name: str
    type: str
    source_id: str
    hostname: str
    channel_count: int
    nominal_rate_hz: float


def _describe(info) -> LslStream:
    return LslStream(
        name=info.name(),
        type=info.type(),
        source_id=info.source_id(),
        hostname=info.hostname(),
        channel_count=int(info.channel_count()),
        nominal_rate_hz=float(info.nominal_srate()),
    )


def list_streams(timeout_s: float = 0.5) -> list[LslStream]:
    """Return every LSL stream that answers within ``timeout_s``.

    Parameters
    ----------
    timeout_s : float
        How long to wait for answers, s (below ~0.5 s slow hosts may be missed).
    """
    pylsl = import_pylsl()
    return [_describe(info) for info in pylsl.resolve_streams(wait_time=timeout_s)]


def resolve_stream(settings: LslSettings):
    """Find the one stream ``settings`` selects.

    Returns
    -------
    pylsl.StreamInfo

    Raises
    ------
    DeviceNotFoundError
        If no stream matches within ``settings.resolve_timeout_s`` (exit code 2).
    ConfigError
        If several streams match (add ``source_id`` to tell them apart).
    """
    pylsl = import_pylsl()
    found = pylsl.resolve_bypred(
        settings.predicate(), minimum=1, timeout=settings.resolve_timeout_s
    )
    if not found:
        raise DeviceNotFoundError(
            f"no LSL stream with {settings.describe()} found within "
            f"{settings.resolve_timeout_s:g} s; start the amplifier's LSL writer (or "
            "'kneeaan emg-stream') and check lsl.name/lsl.type/lsl.source_id "
            "('kneeaan devices' lists what is visible)"
        )
    unique = {i.uid(): i for i in found}  # one outlet may answer on several interfaces
    if len(unique) > 1:
        names = ", ".join(f"{i.name()}@{i.hostname()} (source_id={i.source_id()!r})"
                          for i in unique.values())
        raise ConfigError(
            f"lsl: {len(unique)} streams match {settings.describe()}: {names}; set "
            "lsl.source_id to pick one"
        )
    return found[0]
