"""What one controlled session runs: a sequence of trial segments.

A calibration, a protocol step or a plain ``kneeaan session`` is a ``SessionPlan``: segments
of (label, duration, reference, condition) run back to back by the real-time loop. Each
segment boundary restarts the reference clock (``law.set_reference``), sets the simulated
person's behaviour (``backend.set_condition``) and is logged as a ``trial-end`` /
``trial-start`` event whose message :func:`segment_message` formats and
:func:`parse_segment_message` reads back.

A *pause* (:func:`pause_before`) is a segment like any other: the leg is held at the next
trial's start angle (a sine of zero amplitude), the simulated person relaxed, while the
operator is told what comes next; its ``next_condition`` names the trial it leads to and its
label starts with ``pause-``, so an analysis selecting trials by label skips it.
"""

from __future__ import annotations

from pydantic import Field, field_validator

from kneeaan.config import CONDITIONS, FrozenModel
from kneeaan.errors import check_option
from kneeaan.trajectory import Reference, SinusoidReference


class Segment(FrozenModel):
    """One trial of a session.

    Attributes
    ----------
    label : str
        Name logged with the trial boundaries (``"R"``, ``"exo-0.25Hz"``...).
    duration_s : float
        Length of the trial, s (> 0).
    reference : SinusoidReference, MinJerkReference or TableReference
        Reference followed during the trial; its clock restarts at the trial's start.
    condition : str
        Human involvement condition (one of ``CONDITIONS``): drives the simulated person;
        on hardware it is the instruction shown and the label logged.
    next_condition : str or None
        A pause: the condition of the trial it leads to (announced during the pause);
        None for a trial.
    """

    label: str = Field(min_length=1, max_length=60, pattern=r"^[^\s=]+$")
    duration_s: float = Field(gt=0, description="trial length, s")
    reference: Reference = SinusoidReference()
    condition: str = "R"
    next_condition: str | None = None

    @field_validator("condition", "next_condition")
    @classmethod
    def _known_condition(cls, value: str | None) -> str | None:
        if value is not None:
            check_option("condition", value, CONDITIONS)
        return value

    @property
    def is_pause(self) -> bool:
        """True for a pause between trials (see :func:`pause_before`)."""
        return self.next_condition is not None


class SessionPlan(FrozenModel):
    """The segments one session runs, in order (at least one)."""

    segments: tuple[Segment, ...] = Field(min_length=1)

    @classmethod
    def single(cls, condition: str, duration_s: float,
               reference: Reference | None = None, label: str | None = None):
        """A one-trial plan (what ``kneeaan session`` runs)."""
        return cls(segments=(Segment(label=label or condition, duration_s=duration_s,
                                     reference=reference or SinusoidReference(),
                                     condition=condition),))

    def with_pauses(self, pause_s: float) -> SessionPlan:
        """The plan with a pause of ``pause_s`` seconds before every segment but the first
        (:func:`pause_before`); itself when ``pause_s`` is 0."""
        if pause_s <= 0:
            return self
        segments = [self.segments[0]]
        for segment in self.segments[1:]:
            segments += [pause_before(segment, pause_s), segment]
        return SessionPlan(segments=tuple(segments))

    @property
    def duration_s(self) -> float:
        """Total planned length, s (safe-stop ramp not included)."""
        return float(sum(s.duration_s for s in self.segments))

    def boundary_ticks(self, rate_hz: float) -> list[int]:
        """Tick index at which each segment starts, plus the end of the plan (len n+1)."""
        ticks = [0]
        for seg in self.segments:
            ticks.append(ticks[-1] + max(1, round(seg.duration_s * rate_hz)))
        return ticks


#: Label prefix of a pause segment.
PAUSE_PREFIX = "pause-"


def pause_before(segment: Segment, duration_s: float) -> Segment:
    """A pause of ``duration_s`` s before ``segment``: the leg held still at the angle its
    reference starts at, the person relaxed (condition R), ``segment``'s condition
    announced.

    The reference is the paper's sine with zero amplitude at that angle (θr constant,
    θ̇r = 0, so the pause belongs to neither movement phase), at ``segment``'s frequency.
    The trial after it starts its reference clock at 0 as without the pause.
    """
    reference = segment.reference
    hold = SinusoidReference(offset_rad=float(reference.theta(0.0)), amplitude_rad=0.0,
                             frequency_hz=reference.frequency_hz)
    return Segment(label=(PAUSE_PREFIX + segment.label)[:60], duration_s=duration_s,
                   reference=hold, condition="R", next_condition=segment.condition)


def segment_message(segment: Segment) -> str:
    """The message of a segment's ``trial-start``/``trial-end`` event.

    ``label=<label> condition=<C> frequency_hz=<f> duration_s=<d> shape=<shape>``, space
    separated ``key=value`` pairs (labels hold no spaces or ``=``); a pause adds
    ``next=<C>``, the condition of the trial it leads to.
    """
    message = (f"label={segment.label} condition={segment.condition} "
               f"frequency_hz={segment.reference.frequency_hz:g} "
               f"duration_s={segment.duration_s:g} shape={segment.reference.shape}")
    if segment.next_condition is not None:
        message += f" next={segment.next_condition}"
    return message


def parse_segment_message(message: str) -> dict[str, str | float]:
    """Read a trial event message back into ``{label, condition, frequency_hz, duration_s,
    shape}`` and, for a pause, ``next`` (``shape`` absent in logs before issue 14: the
    sine; ``next`` in logs before pauses: none)."""
    fields: dict[str, str | float] = {}
    for part in message.split():
        key, _, value = part.partition("=")
        fields[key] = float(value) if key in ("frequency_hz", "duration_s") else value
    return fields
