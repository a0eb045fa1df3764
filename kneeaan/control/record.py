"""The fixed-size record one control tick publishes to the ring buffer.

The real-time loop fills one record per tick; the supervisor drains records into the HDF5
log (DESIGN §9: ``/control``, ``/emg`` and ``/sim``) and the live view.
"""

import numpy as np

#: Most raw EMG samples one tick can carry (2048 Hz / 500 Hz ≈ 4.1; hardware may batch).
MAX_EMG_PER_TICK = 32

RECORD_DTYPE = np.dtype(
    [
        ("tick", "u8"),
        ("t", "f8"),  # s, session clock
        ("theta", "f8"),  # rad
        ("theta_dot", "f8"),  # rad/s
        ("theta_ref", "f8"),  # rad
        ("theta_dot_ref", "f8"),  # rad/s
        ("ref_phase", "f8"),  # 1, position in the reference cycle [0, 1)
        ("tau_e", "f8"),  # N·m, commanded
        ("tau_e_measured", "f8"),  # N·m
        ("tau_h_hat", "f8"),  # N·m
        ("mu_a", "f8"),
        ("mu_s", "f8"),
        ("mode_weight", "f8"),
        ("cost", "f8"),
        ("solve_time", "f8"),  # s
        ("compute_time", "f8"),  # s, tick start (wake-up) to torque command
        ("lateness", "f8"),  # s, tick start minus its deadline
        ("flags", "u4"),  # kneeaan.control.flags.Flag bits
        ("emg_envelope", "f8", (2,)),  # mV
        ("emg_count", "u2"),  # valid entries in emg_t / emg_raw
        ("emg_t", "f8", (MAX_EMG_PER_TICK,)),  # s
        ("emg_raw", "f4", (MAX_EMG_PER_TICK, 2)),  # mV
        ("sim_tau_h", "f8"),  # N·m, simulator truth (NaN on hardware)
        ("sim_activation", "f8", (2,)),  # 1, simulator truth (NaN on hardware)
    ]
)

#: Record fields that map one-to-one to ``/control/<name>`` datasets.
CONTROL_FIELDS = (
    "t", "theta", "theta_dot", "theta_ref", "theta_dot_ref", "ref_phase", "tau_e",
    "tau_e_measured", "tau_h_hat", "mu_a", "mu_s", "mode_weight", "cost", "solve_time",
    "compute_time", "lateness", "flags", "emg_envelope",
)
