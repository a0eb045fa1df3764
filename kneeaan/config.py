"""Shared base for settings models and the cross-cutting timing settings.

Each component owns its own frozen settings model (``MpcSettings`` in ``kneeaan.mpc``,
``SimulatorSettings`` in ``kneeaan.hardware.sim`` ...); all derive from ``FrozenModel`` so a
typo in a file fails at load with the field named, not at minute 20 of a session.
"""

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from kneeaan.errors import ConfigError, allowed_values


class FrozenModel(BaseModel):
    """Immutable pydantic model that rejects unknown fields."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


class Timing(FrozenModel):
    """Rates of the control loop and the EMG stream."""

    control_rate_hz: float = Field(500.0, gt=0, description="control loop rate, Hz")
    emg_rate_hz: float = Field(2048.0, gt=0, description="EMG sampling rate, Hz")

    @property
    def dt_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.control_rate_hz


def format_validation_error(err: ValidationError, source: str) -> str:
    """Render a pydantic ``ValidationError`` as one line naming source, field and problem.

    Parameters
    ----------
    err : pydantic.ValidationError
        The error to render.
    source : str
        Where the data came from (a file path, ``"--option"``, ...).
    """
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        given = e.get("input")
        given_txt = "" if isinstance(given, dict) else f" (got {given!r})"
        parts.append(f"{loc + ': ' if loc else ''}{plain_message(e)}{given_txt}")
    return f"{source}: " + "; ".join(parts)


def any_case(*allowed: str, aliases: dict[str, str] | None = None) -> BeforeValidator:
    """A field validator for a choice written by a person (a profile, a protocol): any
    case of ``allowed`` (``AAN`` is ``aan``, ``ea`` is ``EA``) or of an alias (``f`` is
    ``female``) becomes its canonical spelling, as on the command line; anything else is
    refused naming the allowed values (one line, no pydantic wording).

    Use as ``Annotated[Literal["aan", ...], any_case("aan", ...)]``.
    """
    canonical = {value.lower(): value for value in allowed}
    canonical.update({k.lower(): v for k, v in (aliases or {}).items()})
    extra = f", or {'/'.join(aliases)}" if aliases else ""

    def canon(value):
        found = canonical.get(value.strip().lower()) if isinstance(value, str) else None
        if found is None:
            raise ValueError(f"allowed values are {allowed_values(allowed)} (any case{extra})")
        return found

    return BeforeValidator(canon)


def plain_message(error: dict) -> str:
    """The message of one pydantic error without pydantic's wording ("Value error, ...").

    Parameters
    ----------
    error : dict
        One entry of ``ValidationError.errors()``.
    """
    message = str(error.get("msg", ""))
    for prefix in ("Value error, ", "Assertion failed, "):
        if message.startswith(prefix):
            return message[len(prefix):]
    return message


def validate(model: type[BaseModel], data: object, source: str):
    """Validate ``data`` into ``model``; raise ``ConfigError`` with a one-line message."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


#: Human involvement conditions (paper §"Experimental Results"): relaxed, extension assist,
#: extension resist, flexion assist, flexion resist.
CONDITIONS = ("R", "EA", "ER", "FA", "FR")

#: Longest session, trial or pause a command, option or protocol may ask for, s.
MAX_SESSION_S = 3600.0
