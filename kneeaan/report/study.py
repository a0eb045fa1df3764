"""The cohort report of a virtual study: side by side with the paper's published numbers.

:func:`build_study_report` takes what :func:`kneeaan.workflows.study.run_study` returns and writes
``study.html`` (self-contained), ``study.json`` (every number, the paper's beside them, and
the check of the paper's qualitative claims) and one PNG per figure.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from html import escape
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kneeaan.config import CONDITIONS  # noqa: E402
from kneeaan.report import html, paper  # noqa: E402
from kneeaan.report.sweep import dial_sentence, monotonicity  # noqa: E402
from kneeaan.workflows.study import (  # noqa: E402
    ACTIVE_PHASE,
    PHASES,
    cohort_metrics,
    dial_numbers,
    metric,
)

__all__ = ["StudyReport", "qualitative_claims", "dial_verdicts", "build_study_report"]

CELLS = tuple((c, p) for c in CONDITIONS for p in PHASES)
_COLOURS = {"paper (published)": "#444444", "paper": "#1f77b4", "safe": "#2ca02c"}


@dataclass(frozen=True)
class StudyReport:
    """Files of a study report and its numbers.

    Attributes
    ----------
    html_path, json_path : Path
    png_paths : tuple of Path
    numbers : dict
        What ``study.json`` holds.
    """

    html_path: Path
    json_path: Path
    png_paths: tuple[Path, ...]
    numbers: dict


def _abs(x: float) -> float:
    return abs(x) if math.isfinite(x) else math.nan


def qualitative_claims(cohort: dict, preset: str = "paper", value=None) -> list[dict]:
    """Check the paper's qualitative claims on the cohort's numbers.

    Claims: (1) R has the smallest |median error| and the lowest R_h (R's, in both phases,
    below every other condition's in its active phase); (2) EA and FA show larger
    compliance (|median error|) and higher R_h than R in their phase; (3) ER and FR have
    the largest errors (above EA/FA and R in their phase); (4) RMS μA peaks in EA-extension
    and FA-flexion, RMS μS in ER-extension and FR-flexion (the two largest cells).

    Returns
    -------
    list of dict
        ``claim``, ``holds`` (bool; None when a number it compares is missing, e.g. the
        protocol has no R session) and ``detail`` (the numbers compared).
    """
    def m(cond, phase, name):
        return metric(cohort, preset, cond, phase, name, value)

    active = [(c, ACTIVE_PHASE[c]) for c in ("EA", "ER", "FA", "FR")]
    r_err = max(_abs(m("R", p, "median_error_rad")) for p in PHASES)
    r_rh = max(m("R", p, "r_h") for p in PHASES)
    others_err = {f"{c}-{p}": _abs(m(c, p, "median_error_rad")) for c, p in active}
    others_rh = {f"{c}-{p}": m(c, p, "r_h") for c, p in active}
    claims = [
        {"claim": "R has the smallest |median error|",
         "holds": all(r_err < v for v in others_err.values()),
         "detail": {"R (max over phases)": r_err, **others_err}},
        {"claim": "R has the lowest R_h",
         "holds": all(r_rh < v for v in others_rh.values()),
         "detail": {"R (max over phases)": r_rh, **others_rh}},
    ]
    for cond in ("EA", "FA"):
        phase = ACTIVE_PHASE[cond]
        e_c, e_r = _abs(m(cond, phase, "median_error_rad")), _abs(m("R", phase,
                                                                     "median_error_rad"))
        h_c, h_r = m(cond, phase, "r_h"), m("R", phase, "r_h")
        claims.append({"claim": f"{cond} is more compliant than R in {phase}",
                       "holds": e_c > e_r, "detail": {cond: e_c, "R": e_r}})
        claims.append({"claim": f"{cond} has a higher R_h than R in {phase}",
                       "holds": h_c > h_r, "detail": {cond: h_c, "R": h_r}})
    for resist, assist in (("ER", "EA"), ("FR", "FA")):
        phase = ACTIVE_PHASE[resist]
        e_res = _abs(m(resist, phase, "median_error_rad"))
        e_ass = _abs(m(assist, phase, "median_error_rad"))
        e_r = _abs(m("R", phase, "median_error_rad"))
        claims.append({"claim": f"{resist} has the largest error in {phase}",
                       "holds": e_res > e_ass and e_res > e_r,
                       "detail": {resist: e_res, assist: e_ass, "R": e_r}})
    for name, expected in (("rms_mu_a", {"EA-extension", "FA-flexion"}),
                           ("rms_mu_s", {"ER-extension", "FR-flexion"})):
        values = {f"{c}-{p}": m(c, p, name) for c, p in CELLS}
        finite = {k: v for k, v in values.items() if math.isfinite(v)}
        top = set(sorted(finite, key=finite.get, reverse=True)[:2])
        claims.append({"claim": f"RMS {name[4:].replace('_', '').replace('mua', 'μA')} peaks "
                                f"in {' and '.join(sorted(expected))}".replace("mus", "μS"),
                       "holds": top == expected, "detail": values})
    for claim in claims:  # a protocol without a condition's session cannot judge it
        if not all(math.isfinite(v) for v in claim["detail"].values()):
            claim["holds"] = None
    return claims


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _comparison_figure(cohort: dict, presets: list[str], name: str):
    published = paper.PHASE_METRICS[name]
    series = {"paper (published)": [published.get(cell, math.nan) for cell in CELLS]}
    for preset in presets:
        series[preset] = [metric(cohort, preset, c, p, name) for c, p in CELLS]
    fig, ax = plt.subplots(figsize=(10, 3.6))
    x = np.arange(len(CELLS))
    width = 0.8 / len(series)
    for i, (label, values) in enumerate(series.items()):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width,
               label=label if label != "paper" else "paper preset",
               color=_COLOURS.get(label, None))
    ax.set_xticks(x, [f"{c}\n{p[:3]}" for c, p in CELLS])
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_ylabel(paper.METRIC_LABELS[name])
    ax.legend(fontsize=8)
    ax.set_title(f"{paper.METRIC_LABELS[name]}: cohort vs paper")
    return fig


def _calibration_figure(cohort: dict):
    cal = cohort["calibration"]["subjects"]
    names = list(cal)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    x = np.arange(len(names))
    sim = [cal[n].get("hte_rmse_nm", math.nan) for n in names]
    pub = [paper.HTE_RMSE_BY_SUBJECT_NM.get(n, math.nan) for n in names]
    axes[0].bar(x - 0.2, pub, 0.4, label="paper", color=_COLOURS["paper (published)"])
    axes[0].bar(x + 0.2, sim, 0.4, label="simulated cohort", color=_COLOURS["paper"])
    axes[0].set_xticks(x, names, rotation=20, fontsize=8)
    axes[0].set_ylabel("HTE RMSE (N·m)")
    axes[0].legend(fontsize=8)
    limb = [cal[n].get("limb_rmse_nm", math.nan) for n in names]
    axes[1].bar(x, limb, 0.5, color=_COLOURS["paper"], label="simulated cohort")
    axes[1].axhline(paper.LIMB_FIT_RMSE_NM, color="k", ls="--", label="paper mean")
    axes[1].set_xticks(x, names, rotation=20, fontsize=8)
    axes[1].set_ylabel("limb identification RMSE (N·m)")
    axes[1].legend(fontsize=8)
    return fig


def _errorbars(points: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Means and the (below, above) distances to the min and max over the cohort."""
    mean = np.array([p["mean"] for p in points], dtype=float)
    low = np.array([p["min"] for p in points], dtype=float)
    high = np.array([p["max"] for p in points], dtype=float)
    return mean, np.nan_to_num(np.vstack([mean - low, high - mean]))


#: Axis labels of the dial plots (braking share in %).
_DIAL_LABELS = {
    "yield_error_rad": "leg-ahead error: signed median θ − θr (rad)",
    "r_h": "human torque ratio R_h",
    "braking_share": "robot braking work / person's positive work (%)",
    "torque_met_nm": "torque the person meets (N·m)\nmean τe against their push",
}


def _dial_points(dial: dict, preset: str, cell: str, quantity: str) -> list[dict]:
    points = dial["presets"][preset][cell][quantity]
    if quantity != "braking_share":
        return points
    return [{**p, **{k: 100.0 * p[k] for k in ("mean", "min", "max")}} for p in points]


def _assisted_dial_figure(dial: dict, presets: list[str]):
    """Leg-ahead error against R_h (top) and against the braking share (bottom), one
    column per assisted cell, one curve per preset, points labelled by the swept value;
    error bars: min–max over the cohort."""
    cells = dial["cells"]
    fig, axes = plt.subplots(2, len(cells), figsize=(5.2 * len(cells), 8.0), squeeze=False)
    for col, cell in enumerate(cells):
        for row, x_name in enumerate(("r_h", "braking_share")):
            ax = axes[row, col]
            for preset in presets:
                y, yerr = _errorbars(_dial_points(dial, preset, cell, "yield_error_rad"))
                x, xerr = _errorbars(_dial_points(dial, preset, cell, x_name))
                ax.errorbar(x, y, yerr=yerr, xerr=xerr, marker="o", capsize=3,
                            color=_COLOURS.get(preset), label=f"{preset} preset")
                for v, xv, yv in zip(dial["values"], x, y, strict=True):
                    if math.isfinite(xv) and math.isfinite(yv):
                        ax.annotate(f"{dial['parameter']}={v:g}", (xv, yv), fontsize=7,
                                    xytext=(4, 4), textcoords="offset points")
            ax.axhline(0.0, color="k", lw=0.5)
            ax.set_xlabel(_DIAL_LABELS[x_name])
            ax.set_ylabel(_DIAL_LABELS["yield_error_rad"])
            ax.set_title(f"{cell} over {dial['parameter']}", fontsize=10)
            ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _resisted_dial_figure(dial: dict, presets: list[str]):
    """Torque the resisting person meets (top) and the leg's yield (bottom) against the
    swept value, one column per resisted cell, one curve per preset; error bars: min–max
    over the cohort."""
    cells = dial["cells"]
    fig, axes = plt.subplots(2, len(cells), figsize=(5.2 * len(cells), 7.5), squeeze=False)
    labels = {"yield_error_rad": "yield (rad)\nsigned median θ − θr, behind θr"}
    for col, cell in enumerate(cells):
        for row, name in enumerate(("torque_met_nm", "yield_error_rad")):
            ax = axes[row, col]
            for preset in presets:
                y, yerr = _errorbars(_dial_points(dial, preset, cell, name))
                ax.errorbar(dial["values"], y, yerr=yerr, marker="o", capsize=3,
                            color=_COLOURS.get(preset), label=f"{preset} preset")
            ax.set_xlabel(dial["parameter"])
            ax.set_ylabel(labels.get(name, _DIAL_LABELS[name]))
            ax.set_title(f"{cell} over {dial['parameter']}", fontsize=10)
            ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def dial_verdicts(dial: dict) -> dict[str, dict[str, dict[str, dict]]]:
    """Preset → cell → quantity → :func:`kneeaan.report.sweep.monotonicity` (the dial's
    direction applies to its own quantity; the others are judged without a claim)."""
    return {preset: {cell: {q: monotonicity(points, dial["direction"] if q == dial["quantity"]
                                            else None)
                            for q, points in cells[cell].items()}
                     for cell in dial["cells"]}
            for preset, cells in dial["presets"].items()}


def _spread_text(point: dict) -> str:
    """``mean [min, max]`` of one swept value (the mean alone for one session)."""
    if point["n"] < 2:
        return _fmt(point["mean"])
    return f"{_fmt(point['mean'])} [{_fmt(point['min'])}, {_fmt(point['max'])}]"


def _dial_section(dial: dict, verdicts: dict, sentence: str) -> str:
    """The sentence and the table of the numbers behind the dial plots."""
    shown = ("yield_error_rad", "r_h", "braking_share", "torque_met_nm", "braking_work_j",
             "human_work_j")
    rows = []
    for preset, cells in dial["presets"].items():
        for cell in dial["cells"]:
            for i, value in enumerate(dial["values"]):
                rows.append([preset, cell, f"{value:g}",
                             *(_spread_text(cells[cell][q][i]) for q in shown),
                             cells[cell][shown[0]][i]["n"]])
    yield_name = "yield: leg behind" if dial["parameter"] == "p_s" else "leg-ahead error"
    header = ["preset", "cell", dial["parameter"], f"{yield_name} (rad)", "R_h",
              "braking share", "torque met (N·m)", "braking work (J)", "person's work (J)",
              "n"]
    verdict_rows = [[preset, cell, q, v["verdict"], v["levels"]]
                    for preset, cells in verdicts.items() for cell, qs in cells.items()
                    for q, v in qs.items() if q in ("yield_error_rad", "r_h", "braking_share",
                                                   "torque_met_nm")]
    return (f"<p><b>{escape(sentence)}</b></p>"
            + html.table(header, rows, caption="mean [min, max] over the cohort's sessions")
            + html.table(["preset", "cell", "quantity", "over the swept values",
                          "distinguishable levels"], verdict_rows,
                         caption="monotonicity of each quantity (docs/study.md)"))


def _clean(obj):
    """JSON-able copy: NaN and infinities become None, tuples lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    return obj


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def build_study_report(study: dict, out_dir: Path) -> StudyReport:
    """Write the cohort report of ``study`` (the result of ``run_study``) to ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    presets = list(study["presets"])
    sweep = study.get("sweep")
    cohort = cohort_metrics(study)
    base_value = None if sweep is None else sweep["values"][0]
    claim_preset = "paper" if "paper" in presets else presets[0]
    claims = {p: qualitative_claims(cohort, p, base_value) for p in presets}
    rows = []
    for name, published in paper.PHASE_METRICS.items():
        for cond, phase in CELLS:
            row = {"metric": name, "condition": cond, "phase": phase,
                   "paper_published": published.get((cond, phase))}
            for preset in presets:
                row[preset] = metric(cohort, preset, cond, phase, name, base_value)
            if row["paper_published"] is not None and claim_preset in row:
                row["difference"] = row[claim_preset] - row["paper_published"]
            rows.append(row)
    cal = cohort["calibration"]
    calibration_rows = [
        {"quantity": "HTE RMSE, mean (N·m)", "paper": paper.HTE_RMSE_NM,
         "cohort": cal["hte_rmse_nm"]},
        *({"quantity": f"HTE RMSE {n} (N·m)", "paper": paper.HTE_RMSE_BY_SUBJECT_NM.get(n),
           "cohort": e.get("hte_rmse_nm")} for n, e in cal["subjects"].items()),
        {"quantity": "HTE NRMSE", "paper": paper.HTE_NRMSE, "cohort": cal["hte_nrmse"]},
        {"quantity": "HTE accuracy (%)", "paper": paper.HTE_ACCURACY_PCT,
         "cohort": cal["hte_accuracy_pct"]},
        {"quantity": "HTE lead k1 (s)", "paper": None, "cohort": cal["hte_lead_s"]},
        {"quantity": "limb identification RMSE, mean (N·m)", "paper": paper.LIMB_FIT_RMSE_NM,
         "cohort": cal["limb_rmse_nm"]},
    ]

    figures: list[tuple[str, str, bytes]] = []
    for name in paper.PHASE_METRICS:
        figures.append((f"study-{name}.png", paper.METRIC_LABELS[name],
                        _png(_comparison_figure(cohort, presets, name))))
    figures.append(("study-calibration.png", "HTE and limb identification errors",
                    _png(_calibration_figure(cohort))))
    dial = dial_numbers(study)
    dial_json = None
    if dial is not None:
        verdicts = dial_verdicts(dial)
        sentence = dial_sentence(dial, {p: {c: v[dial["quantity"]] for c, v in cells.items()}
                                        for p, cells in verdicts.items()})
        dial_json = {**dial, "verdicts": verdicts, "sentence": sentence}
        if dial["parameter"] == "p_s":
            figures.append(("study-sweep.png", f"resisted phases over {dial['parameter']}: "
                            "torque the person meets and the leg's yield",
                            _png(_resisted_dial_figure(dial, presets))))
        else:
            figures.append(("study-sweep.png", f"assisted phases over {dial['parameter']}: "
                            "leg-ahead error against R_h and against braking",
                            _png(_assisted_dial_figure(dial, presets))))
    png_paths = []
    for fname, _, data in figures:
        path = out_dir / fname
        path.write_bytes(data)
        png_paths.append(path)

    numbers = {"format": "kneeaan.study-report", "format_version": 1,
               "protocol": study["protocol"], "presets": presets, "sweep": sweep,
               "seed": study["seed"], "repeats": study.get("repeats", 1),
               "subjects": [s["name"] for s in study["subjects"]],
               "wall_s": study["wall_s"], "sim_s": sum(s["sim_s"] for s in study["subjects"]),
               "executor": study["executor"], "cohort": cohort, "comparison": rows,
               "calibration_comparison": calibration_rows, "claims": claims,
               "dial": dial_json, "logs": study.get("logs", [])}
    json_path = out_dir / "study.json"
    json_path.write_text(json.dumps(_clean(numbers), indent=2, allow_nan=False) + "\n",
                         encoding="utf-8")

    header = ["metric", "condition", "phase", "paper (published)",
              *[f"{p} preset" for p in presets], f"{claim_preset} − paper"]
    table_rows = [[paper.METRIC_LABELS[r["metric"]], r["condition"], r["phase"],
                   _fmt(r["paper_published"]), *[_fmt(r[p]) for p in presets],
                   _fmt(r.get("difference"))] for r in rows]
    claim_html = "".join(
        html.table(["claim", "holds", "numbers"],
                   [[c["claim"], {True: "yes", False: "NO", None: "not judged"}[c["holds"]],
                     ", ".join(f"{k} {_fmt(v)}" for k, v in c["detail"].items())]
                    for c in claims[p]], caption=f"{p} preset")
        for p in presets)
    intro = (f"<p>Protocol <b>{escape(study['protocol'])}</b> on "
             f"{len(study['subjects'])} virtual subjects "
             f"({escape(', '.join(numbers['subjects']))}), seed {study['seed']}"
             + (f", every session {study['repeats']}× with different seeds"
                if study.get("repeats", 1) > 1 else "") + ", "
             f"{numbers['sim_s']:.0f} s simulated in {study['wall_s']:.0f} s "
             f"({escape(study['executor'])}). Cohort numbers: medians over "
             "subjects of each subject's median tracking error; means over subjects of R_h "
             "and RMS μA/μS. See docs/study.md for why they differ from the paper's.</p>")
    sections = [
        ("Study", intro),
        *([("The dial", _dial_section(dial, verdicts, sentence))] if dial else []),
        ("The paper's qualitative claims", claim_html),
        ("Side by side with the paper", html.table(header, table_rows)),
        ("Calibration", html.table(["quantity", "paper", "cohort"],
                                   [[r["quantity"], _fmt(r["paper"]), _fmt(r["cohort"])]
                                    for r in calibration_rows])),
        ("Figures", "".join(html.figure(data, alt, alt) for _, alt, data in figures)),
    ]
    html_path = out_dir / "study.html"
    html_path.write_text(html.page(f"kneeaan study · {study['protocol']}", sections),
                         encoding="utf-8")
    return StudyReport(html_path, json_path, tuple(png_paths), numbers)
