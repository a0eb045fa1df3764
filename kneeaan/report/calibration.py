"""The calibration part of a report: identification and HTE fits re-drawn from their logs.

A subject profile names the session logs each calibration was computed from
(``provenance.logs``). When those logs are still on disk they are re-analysed with the
calibration code itself, so the figures show exactly the data and fit the profile holds:
measured vs. fitted τe per reference frequency (paper, "Parametric Identification") and the
reference human torque τhr vs. the HTE estimate per involvement condition (paper Fig. 7).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from kneeaan.errors import KneeaanError
from kneeaan.model import KneeParams
from kneeaan.report.figures import FIGURE_WIDTH_IN
from kneeaan.workflows.calibration import (
    CalibrationSettings,
    analyse_exo,
    analyse_limb,
    hte_fit_data,
)


@dataclass(frozen=True)
class CalibrationSection:
    """Tables and figures of the calibrations behind a session.

    Attributes
    ----------
    rows : list of list
        (calibration, quantity, value, unit) rows for the report's table.
    figures : list of (name, caption, Figure)
    notes : list of str
        Why a figure is missing (logs moved or unreadable).
    """

    rows: list[list]
    figures: list[tuple[str, str, Figure]]
    notes: list[str]


def identification_fit_figure(title: str, fit) -> Figure:
    """Measured and fitted exoskeleton torque per trial of a ``KneeIdentification``."""
    labels = [tr.label for tr in fit.trials]
    n = max(len(labels), 1)
    fig = Figure(figsize=(min(max(3.0 * n, FIGURE_WIDTH_IN), 15.0), 3.2),
                 layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, (i, tr) in zip(axes, enumerate(fit.trials), strict=False):
        sel = fit.trial_index == i
        t = fit.t_s[sel] - fit.t_s[sel][0]
        ax.plot(t, fit.tau_e_nm[sel], color="k", lw=0.8, label="τe measured")
        ax.plot(t, fit.tau_e_hat_nm[sel], color="C1", lw=0.8, ls="--", label="τe model")
        ax.set_title(f"{tr.label}  RMS {tr.rmse_nm:.3f} N·m", fontsize=8)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0].set_ylabel("τe (N·m)")
    fig.suptitle(f"{title}: RMSE {fit.rmse_nm:.3f} N·m, condition number "
                 f"{fit.condition_number:.3g}", fontsize=9)
    return fig


def hte_fit_figure(data, hte: dict) -> Figure:
    """τhr and the HTE estimate (with the fitted lead) over one cycle of each condition."""
    ds = data.dataset
    coef = np.array([hte["b0"], hte["a1"], hte["a2"]])
    lag = int(round(hte.get("lead_s", 0.0) * data.rate_hz))
    conditions = [c for c in ("R", "EA", "ER", "FA", "FR") if np.any(ds.condition == c)]
    fig = Figure(figsize=(max(3.0 * len(conditions), FIGURE_WIDTH_IN), 3.2),
                 layout="constrained")
    axes = fig.subplots(1, len(conditions), squeeze=False, sharey=True)[0]
    period_samples = int(round(4.0 * data.rate_hz))
    for ax, cond in zip(axes, conditions, strict=True):
        idx = np.flatnonzero(ds.condition == cond)
        tau_hat = np.full(idx.size, np.nan)
        src = idx - lag  # envelope sample i estimates the torque at i + lag
        ok = (src >= 0) & (src < ds.envelope.shape[0])
        ok[ok] &= ds.trial_index[src[ok]] == ds.trial_index[idx[ok]]
        tau_hat[ok] = coef[0] + ds.envelope[src[ok]] @ coef[1:]
        keep = slice(0, min(idx.size, period_samples))
        t = np.arange(idx.size)[keep] / data.rate_hz
        ax.plot(t, ds.tau_ref[idx][keep], color="k", lw=1.0, label="τhr (reference)")
        ax.plot(t, tau_hat[keep], color="C1", lw=1.0, label="τ̂h (HTE)")
        ax.set_title(cond, fontsize=9)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0].set_ylabel("human torque (N·m)")
    fig.suptitle(f"HTE fit: b0 {hte['b0']:.3g}, a1 {hte['a1']:.4g}, a2 {hte['a2']:.4g} "
                 f"N·m/mV, lead {hte.get('lead_s', 0.0) * 1e3:.0f} ms, RMSE "
                 f"{hte.get('rmse_nm', float('nan')):.2f} N·m", fontsize=9)
    return fig


def _existing(paths) -> list[Path]:
    return [Path(p) for p in paths or () if Path(p).is_file()]


def _params_rows(name: str, params: dict) -> list[list]:
    units = {"inertia": "kg·m²", "damping": "N·m·s/rad", "gravity_torque": "N·m"}
    return [[name, q, params.get(q), u] for q, u in units.items()]


def calibration_section(profile: dict | None, device: dict | None) -> CalibrationSection:
    """Build the calibration tables and fit figures from a subject and a device profile.

    Parameters
    ----------
    profile, device : dict or None
        The subject profile (as logged with the session) and the device profile (plain
        dicts, as ``model_dump(mode="json")`` gives them).
    """
    rows, figures, notes = [], [], []
    settings = CalibrationSettings()
    exo = (device or {}).get("exo") or None
    if exo:
        rows += _params_rows("exoskeleton", exo["params"])
        rows.append(["exoskeleton", "fit RMSE", exo.get("rmse_nm"), "N·m"])
        rows.append(["exoskeleton", "condition number", exo.get("condition_number"), "1"])
        logs = _existing((exo.get("provenance") or {}).get("logs"))
        try:
            if not logs:
                raise KneeaanError("the exoskeleton identification logs are not on disk")
            _, fit = analyse_exo(logs, settings)
            figures.append(("fit-exo", "Exoskeleton identification: measured vs. model τe "
                            "per reference frequency.",
                            identification_fit_figure("Exoskeleton", fit)))
        except KneeaanError as err:
            notes.append(f"exoskeleton fit not drawn: {err}")
    profile = profile or {}
    limb = profile.get("limb") or None
    if limb:
        rows += _params_rows("limb", limb)
        rows.append(["limb", "fit RMSE (combined)", limb.get("rmse_nm"), "N·m"])
        extra = (limb.get("provenance") or {}).get("extra") or {}
        logs = _existing((limb.get("provenance") or {}).get("logs"))
        try:
            if not logs or "exo_inertia" not in extra:
                raise KneeaanError("the limb identification logs are not on disk")
            exo_params = KneeParams(extra["exo_inertia"], extra["exo_damping"],
                                    extra["exo_gravity_torque"])
            _, fit, _ = analyse_limb(logs, exo_params, settings)
            figures.append(("fit-limb", "Limb identification (relaxed subject attached): "
                            "measured vs. model τe per reference frequency.",
                            identification_fit_figure("Exoskeleton + limb", fit)))
        except KneeaanError as err:
            notes.append(f"limb fit not drawn: {err}")
    hte = profile.get("hte") or None
    if hte:
        for q, u in (("b0", "N·m"), ("a1", "N·m/mV"), ("a2", "N·m/mV"), ("lead_s", "s"),
                     ("rmse_nm", "N·m"), ("nrmse", "1"), ("accuracy", "1"),
                     ("cv_rmse_nm", "N·m")):
            rows.append(["HTE", q, hte.get(q), u])
        logs = _existing((hte.get("provenance") or {}).get("logs"))
        try:
            if not logs:
                raise KneeaanError("the HTE calibration logs are not on disk")
            figures.append(("fit-hte", "HTE calibration: reference human torque τhr = "
                            "τe,R − τe,C and the estimate, first cycle of each condition.",
                            hte_fit_figure(hte_fit_data(logs, settings), hte)))
        except KneeaanError as err:
            notes.append(f"HTE fit not drawn: {err}")
    source = "ground truth of a virtual subject" if profile.get("ground_truth") else None
    if source:
        notes.append(f"the subject's calibration is the {source}, not identified")
    return CalibrationSection(rows, figures, notes)
