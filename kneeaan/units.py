"""The one table of physical units used by kneeaan (DESIGN §1).

Every logged dataset, profile field and report label takes its unit from here.
"""

from types import MappingProxyType

UNITS = MappingProxyType(
    {
        "t": "s",
        "theta": "rad",
        "theta_dot": "rad/s",
        "theta_ddot": "rad/s^2",
        "theta_ref": "rad",
        "theta_dot_ref": "rad/s",
        "ref_phase": "1",
        "tau_e": "N*m",
        "tau_e_measured": "N*m",
        "tau_h": "N*m",
        "tau_h_hat": "N*m",
        "tau_g": "N*m",
        "inertia": "kg*m^2",
        "damping": "N*m*s/rad",
        "gravity_torque": "N*m",
        "emg": "mV",
        "emg_raw": "mV",
        "emg_envelope": "mV",
        "activation": "1",
        "mu_a": "1",
        "mu_s": "1",
        "mode_weight": "1",
        "cost": "1",
        "solve_time": "s",
        "lateness": "s",
        "compute_time": "s",
        "flags": "1",
        "frequency": "Hz",
        "rate_hz": "Hz",
    }
)


def unit_of(name: str) -> str:
    """Return the unit string of a named quantity.

    Parameters
    ----------
    name : str
        Quantity name as used in code and in the HDF5 log (e.g. ``"tau_e"``).

    Returns
    -------
    str
        The unit (``"1"`` for dimensionless quantities).

    Raises
    ------
    KeyError
        If the quantity is not in the table; every logged quantity must be.
    """
    try:
        return UNITS[name]
    except KeyError:
        raise KeyError(f"quantity {name!r} has no entry in kneeaan.units.UNITS") from None
