"""The numbers Caulcrick et al. publish ("Parametric Identification", "Experimental Results").

Keys are (condition, phase). Only the cells the paper states in its text are here; the
others appear only in its figures and are not read off them.
"""

from __future__ import annotations

from types import MappingProxyType

#: Median tracking error θ − θr per (condition, phase), rad (the paper's box plots, text).
MEDIAN_ERROR_RAD = MappingProxyType({
    ("R", "extension"): -0.03, ("R", "flexion"): 0.02,
    ("EA", "extension"): 0.10, ("FA", "flexion"): -0.05,
    ("ER", "extension"): -0.14, ("FR", "flexion"): 0.15,
})

#: Human torque ratio R_h per (condition, phase), 1.
R_H = MappingProxyType({
    ("R", "extension"): 0.036, ("R", "flexion"): 0.042,
    ("EA", "extension"): 0.46, ("FA", "flexion"): 0.18,
    ("ER", "extension"): 0.23, ("FR", "flexion"): 0.59,
})

#: RMS active-assist likelihood μA per (condition, phase), 1 (the largest ones).
RMS_MU_A = MappingProxyType({("EA", "extension"): 0.50, ("FA", "flexion"): 0.45})

#: RMS safety likelihood μS per (condition, phase), 1 (the largest ones).
RMS_MU_S = MappingProxyType({("ER", "extension"): 0.45, ("FR", "flexion"): 0.60})

#: HTE error: mean RMSE over the three subjects (N·m), per subject, NRMSE and accuracy (%).
HTE_RMSE_NM = 2.82
HTE_RMSE_BY_SUBJECT_NM = MappingProxyType({"paper-S1": 2.96, "paper-S2": 2.38,
                                           "paper-S3": 3.11})
HTE_NRMSE = 0.0695
HTE_ACCURACY_PCT = 93.05
#: Range of the reference human torque over all conditions, N·m.
HTE_TAU_RANGE_NM = 40.6

#: Mean RMSE of the human–exoskeleton identification fit over the subjects, N·m.
LIMB_FIT_RMSE_NM = 1.47

#: Per-phase metrics and their published values, in table order.
PHASE_METRICS = MappingProxyType({
    "median_error_rad": MEDIAN_ERROR_RAD,
    "r_h": R_H,
    "rms_mu_a": RMS_MU_A,
    "rms_mu_s": RMS_MU_S,
})

METRIC_LABELS = MappingProxyType({
    "median_error_rad": "median tracking error θ − θr (rad)",
    "r_h": "human torque ratio R_h",
    "rms_mu_a": "RMS μA",
    "rms_mu_s": "RMS μS",
})
