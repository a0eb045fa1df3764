"""The one place that builds a backend: any actuator with any EMG source.

Sessions and calibration call only ``make_backend``; nothing above ``kneeaan.hardware``
knows which devices it drives.

========== ======= ==============================================================
backend    emg     what runs
========== ======= ==============================================================
``sim``    ``sim`` the simulator: plant, virtual person and its EMG (the default)
``sim``    ``lsl`` the simulator's plant and person, EMG from an LSL stream (rehearsal
                   of the LSL path, e.g. against ``kneeaan emg-stream``; run paced)
``hebi``   ``lsl`` the rig: HEBI actuator and an amplifier's LSL stream
``hebi``   ``sim`` the HEBI actuator with simulated relaxed EMG (no amplifier; passive
                   and PD work only)
========== ======= ==============================================================
"""

from __future__ import annotations

from typing import Any

from kneeaan.config import validate
from kneeaan.errors import ConfigError, NotCalibratedError, check_option
from kneeaan.hardware.base import Backend
from kneeaan.hardware.common import SessionClock

BACKENDS = ("sim", "hebi")
EMG_SOURCES = ("sim", "lsl")

#: Keys of ``BackendSpec.options`` understood here (values as JSON data).
OPTION_KEYS = ("hebi", "joint", "lsl", "theta_limits_rad", "torque_limit_nm",
               "control_rate_hz", "emg_envelope_mv")


def _load_subject(virtual_subject):
    from kneeaan.hardware import sim

    if virtual_subject is None or isinstance(virtual_subject, sim.VirtualSubject):
        return virtual_subject
    if isinstance(virtual_subject, dict):
        return validate(sim.VirtualSubject, virtual_subject, "virtual subject")
    return sim.load_virtual_subject(virtual_subject)


def _sim_backend(simulator, virtual_subject, condition: str, seed: int):
    from kneeaan.hardware import sim

    if simulator is None:
        settings = sim.SimulatorSettings()
    elif isinstance(simulator, sim.SimulatorSettings):
        settings = simulator
    else:
        settings = validate(sim.SimulatorSettings, simulator, "simulator settings")
    return sim.SimBackend(settings, _load_subject(virtual_subject), condition=condition,
                          seed=seed)


def _model(model_type, value, what: str):
    if value is None or isinstance(value, model_type):
        return value
    return validate(model_type, value, what)


def make_backend(
    backend: Any = "sim",
    emg: str = "sim",
    *,
    condition: str = "R",
    seed: int = 0,
    virtual_subject=None,
    simulator=None,
    hebi=None,
    joint=None,
    lsl=None,
    theta_limits_rad: tuple[float, float] = (0.0, 1.4),
    torque_limit_nm: float | None = None,
    control_rate_hz: float = 500.0,
    emg_envelope_mv: tuple[float, float] = (0.0, 0.0),
    hebi_group=None,
) -> Backend:
    """Build (not open) a backend.

    Parameters
    ----------
    backend : {"sim", "hebi"} or BackendSpec
        The actuator. A ``kneeaan.control.realtime.BackendSpec`` (anything with ``kind``,
        ``emg``, ``condition``, ``seed``, ``virtual_subject``, ``simulator`` and
        ``options``) is unpacked: its ``options`` carry the keyword arguments below by name
        (``OPTION_KEYS``) as JSON data (``kneeaan.workflows.session.backend_options`` builds them
        from the device profile); ``hebi_group`` may still be given.
    emg : {"sim", "lsl"}
        The EMG source.
    condition : str
        Initial condition of the simulated person.
    seed : int
        Simulator seed.
    virtual_subject : VirtualSubject, dict, str or None
        The simulated person (a model, its JSON data, a built-in name or a TOML path);
        None = the exoskeleton alone.
    simulator : SimulatorSettings or dict, optional
        Simulator settings.
    hebi : HebiSettings or dict
        The actuator's family, name, command lifetime and limits (``backend="hebi"``).
    joint : JointCalibration or dict
        Zero offset and direction of the joint (``backend="hebi"``).
    lsl : LslSettings or dict, optional
        Which stream carries the EMG (``emg="lsl"``; default: the first of type 'EMG').
    theta_limits_rad : tuple of float
        Joint limits, rad (firmware position limits go a margin outside them).
    torque_limit_nm : float, optional
        Subject torque limit, N·m (the actuator's limit is the smaller of this and
        ``hebi.effort_limit_nm``).
    control_rate_hz : float
        Control rate, Hz (the HEBI feedback frequency).
    emg_envelope_mv : tuple of float
        Envelope of the simulated EMG with ``backend="hebi", emg="sim"``, mV.
    hebi_group : hebi.Group, optional
        A group already in hand (e.g. an imitation group) instead of a network lookup.

    Raises
    ------
    ConfigError
        Unknown backend or EMG source, bad settings, or hebi settings missing.
    NotCalibratedError
        ``backend="hebi"`` without a joint calibration.
    """
    if not isinstance(backend, str):
        return _from_spec(backend, hebi_group)
    check_option("backend", backend, BACKENDS)
    check_option("emg", emg, EMG_SOURCES)
    clock = SessionClock()
    lsl_source = None
    if emg == "lsl":
        from kneeaan.hardware.lsl import LslEmgSource, LslSettings

        lsl_settings = _model(LslSettings, lsl, "lsl settings") or LslSettings()
        lsl_source = LslEmgSource(lsl_settings, clock=clock)

    if backend == "sim":
        plant = _sim_backend(simulator, virtual_subject, condition, seed)
        if lsl_source is None:
            return plant
        from kneeaan.hardware.composite import RehearsalBackend

        return RehearsalBackend(plant, lsl_source, clock)

    from kneeaan.hardware.composite import HardwareBackend, PacedSyntheticEmg
    from kneeaan.hardware.hebi import HebiActuator, HebiSettings, JointCalibration

    hebi_settings = _model(HebiSettings, hebi, "hebi settings")
    if hebi_settings is None:
        raise ConfigError(
            "backend 'hebi' needs the actuator's settings (at least hebi.family and "
            "hebi.name, as named in HEBI Scope) from the device profile"
        )
    calibration = _model(JointCalibration, joint, "joint calibration")
    if calibration is None:
        raise NotCalibratedError(
            "backend 'hebi' needs the joint's zero angle and direction; run "
            "'kneeaan devices zero' with the exoskeleton empty"
        )
    actuator = HebiActuator(
        hebi_settings, calibration, control_rate_hz=control_rate_hz,
        theta_limits_rad=tuple(theta_limits_rad), torque_limit_nm=torque_limit_nm,
        clock=clock, group=hebi_group,
    )
    if lsl_source is None:
        from kneeaan.hardware import sim

        settings = _model(sim.SimulatorSettings, simulator, "simulator settings") \
            or sim.SimulatorSettings()
        synth = sim.EmgSynthesizer(settings.timing.emg_rate_hz, 2, settings.emg, seed=seed)
        emg_source = PacedSyntheticEmg(synth, emg_envelope_mv, clock)
    else:
        emg_source = lsl_source
    return HardwareBackend("hebi", actuator, emg_source, clock)


def _from_spec(spec, hebi_group=None) -> Backend:
    options = dict(getattr(spec, "options", None) or {})
    unknown = sorted(set(options) - set(OPTION_KEYS))
    if unknown:
        raise ConfigError(
            f"backend options: unknown key(s) {', '.join(map(repr, unknown))}; allowed: "
            f"{', '.join(OPTION_KEYS)}"
        )
    if "theta_limits_rad" in options:
        options["theta_limits_rad"] = tuple(options["theta_limits_rad"])
    if "emg_envelope_mv" in options:
        options["emg_envelope_mv"] = tuple(options["emg_envelope_mv"])
    return make_backend(
        spec.kind, spec.emg, condition=spec.condition, seed=spec.seed,
        virtual_subject=spec.virtual_subject, simulator=spec.simulator or None,
        hebi_group=hebi_group, **options,
    )
