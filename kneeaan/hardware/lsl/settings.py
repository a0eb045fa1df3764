"""Configuration of the Lab Streaming Layer EMG input."""

from __future__ import annotations

from pydantic import Field, model_validator

from kneeaan.config import FrozenModel


class LslSettings(FrozenModel):
    """Which LSL stream carries the EMG and how to read it.

    At least one of ``name``, ``type`` and ``source_id`` selects the stream; all given
    must match. ``channels`` picks the extensor (vastus medialis) and the flexor (biceps
    femoris), in that order, by index or by the channel label in the stream's metadata.
    """

    name: str | None = Field(None, description="LSL stream name")
    type: str | None = Field("EMG", description="LSL stream type (TMSi's writer says 'EEG')")
    source_id: str | None = Field(None, description="LSL source id (e.g. 'tmsi-<serial>')")
    resolve_timeout_s: float = Field(
        2.0, gt=0.0, le=60.0, description="how long to look for the stream, s"
    )
    channels: tuple[int | str, int | str] = Field(
        (0, 1), description="extensor and flexor channel: index or label"
    )
    unit: str | None = Field(
        None,
        description="unit of the samples when the stream does not declare one (or declares "
        "it wrongly): 'V', 'mV', 'uV', ... ",
    )
    scale_to_mv: float | None = Field(
        None, gt=0.0, description="explicit factor to mV; overrides every unit"
    )
    expected_rate_hz: float | None = Field(
        None, gt=0.0, description="refuse a stream with another nominal rate, Hz"
    )
    stale_timeout_s: float = Field(
        0.05,
        gt=0.0,
        le=5.0,
        description="no sample for this long marks the stream stale, s (must exceed the "
        "sender's chunk interval)",
    )
    max_samples_per_read: int = Field(
        32,
        ge=1,
        le=4096,
        description="most samples one read returns (MAX_EMG_PER_TICK); the rest waits for "
        "the next tick",
    )
    buffer_s: int = Field(
        2, ge=1, le=360, description="inlet buffer, s (older samples are dropped)"
    )
    apply_sync_offset: bool = Field(
        True,
        description="subtract desc/synchronization/offset_mean (TMSi declares its transfer "
        "delay there) from the timestamps",
    )

    @model_validator(mode="after")
    def _selects_a_stream(self):
        if self.name is None and self.type is None and self.source_id is None:
            raise ValueError("give at least one of name, type and source_id")
        return self

    def predicate(self) -> str:
        """XPath predicate that selects the stream (``pylsl.resolve_bypred``)."""
        parts = []
        for key in ("name", "type", "source_id"):
            value = getattr(self, key)
            if value is not None:
                parts.append(f"{key}='{value}'")
        return " and ".join(parts)

    def describe(self) -> str:
        """Human-readable selection, e.g. ``name='kneeaan-emg' type='EMG'``."""
        return self.predicate().replace(" and ", " ")
