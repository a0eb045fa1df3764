"""Is a swept parameter a dial? The monotonicity verdict and the study report's sentence.

Pure numbers in, words out: :func:`monotonicity` judges one quantity over the swept values
(the cohort's mean and spread at each, as :func:`kneeaan.workflows.study.dial_numbers`
gives them) and :func:`dial_sentence` says in one sentence, from those verdicts, whether
the dial is monotonic under each preset.

A quantity is **monotonic** over the values when every step moves its mean in the same
direction (the one the dial should move it in, where it makes a claim) and every step is
beyond the spread: the ranges (min–max over the cohort's sessions) of the two values are
separated. A step whose mean moves the right way but whose ranges overlap is **within the
spread**; a step that moves the mean the other way (or not at all) **breaks** it. With one
session per value the spread is unknown and the means alone decide (the sentence says so).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["QUANTITY_TEXT", "distinguishable_levels", "monotonicity", "dial_sentence"]

#: How the sentence names each dial quantity, and its unit.
QUANTITY_TEXT = {
    "yield_error_rad": ("the leg-ahead error (signed median θ − θr in the direction of "
                        "the person's push)", "rad"),
    "torque_met_nm": ("the torque the resisting person meets (mean τe against their push)",
                      "N·m"),
    "r_h": ("R_h", ""),
    "braking_share": ("the robot's braking work as a share of the person's positive work",
                      ""),
}

VERDICTS = ("monotonic", "within-spread", "wrong-direction", "not-monotonic", "incomplete")
_MOVES = {1: "rises", -1: "falls"}


def distinguishable_levels(samples) -> int:
    """How many successive dial settings are told apart, rising.

    ``samples[i]`` are the values (e.g. the median error over seeds) at the i-th setting,
    in dial order. A setting counts as a new level when all its values lie above all the
    values of the last counted level (their ranges over the seeds are separated, rising).
    Returns the number of levels (1 when nothing rises; 0 without samples).
    """
    levels = 0
    top = -math.inf
    for values in samples:
        values = np.asarray(values, dtype=float)
        if levels == 0:
            levels, top = 1, float(values.max())
        elif float(values.min()) > top:
            levels, top = levels + 1, float(values.max())
    return levels


def _sign(x: float) -> int:
    return (x > 0) - (x < 0)


def _separated(a: dict, b: dict, direction: int) -> bool | None:
    """Whether the step from ``a`` to ``b`` (stats over the cohort) leaves the spread in
    ``direction``; None when a range is unknown (fewer than two sessions)."""
    if a["n"] < 2 or b["n"] < 2:
        return None
    return b["min"] > a["max"] if direction > 0 else b["max"] < a["min"]


def monotonicity(points: list[dict], direction: int | None = None) -> dict:
    """Judge one quantity over the swept values.

    Parameters
    ----------
    points : list of dict
        Per swept value, in sweep order: ``value``, ``mean``, ``min``, ``max``, ``n`` (and
        optionally ``per_subject``: the sessions' values, for the count of distinguishable
        levels).
    direction : {+1, -1} or None
        Which way raising the parameter should move the mean; None: no claim (monotonic
        either way).

    Returns
    -------
    dict
        ``verdict`` (one of ``monotonic``, ``within-spread``, ``wrong-direction``,
        ``not-monotonic``, ``incomplete``), ``moves`` (``rises``/``falls``/None),
        ``first``, ``last`` (means), ``steps`` (``from``, ``to``, ``change``,
        ``separated``: True/False/None), ``breaking`` (the steps against the direction),
        ``unresolved`` (the steps within the spread), ``levels`` (distinguishable levels
        along the direction, :func:`distinguishable_levels`) and
        ``spread_known``.
    """
    out = {"verdict": "incomplete", "moves": None, "first": math.nan, "last": math.nan,
           "steps": [], "breaking": [], "unresolved": [], "levels": 0,
           "spread_known": False, "missing": []}
    missing = [p["value"] for p in points if not math.isfinite(p["mean"])]
    if len(points) < 2 or missing:
        out["missing"] = missing
        return out
    means = [p["mean"] for p in points]
    out.update(first=means[0], last=means[-1],
               spread_known=all(p["n"] >= 2 for p in points))
    changes = [b - a for a, b in zip(means, means[1:], strict=False)]
    signs = {_sign(c) for c in changes}
    moves = signs.pop() if len(signs) == 1 and 0 not in signs else None
    reference = direction or moves or _sign(means[-1] - means[0]) or 1
    for a, b, change in zip(points, points[1:], changes, strict=False):
        step = {"from": a["value"], "to": b["value"], "change": change,
                "separated": _separated(a, b, _sign(change) or reference)}
        out["steps"].append(step)
        if _sign(change) != reference:
            out["breaking"].append(step)
        elif step["separated"] is False:
            out["unresolved"].append(step)
    samples = [[reference * v for v in p["per_subject"].values() if math.isfinite(v)]
               if p.get("per_subject") else [reference * p["mean"]] for p in points]
    out["levels"] = distinguishable_levels(samples)
    out["moves"] = _MOVES.get(moves)
    if moves is None:
        out["verdict"] = "not-monotonic"
    elif direction is not None and moves != direction:
        out["verdict"] = "wrong-direction"
    elif out["unresolved"]:
        out["verdict"] = "within-spread"
    else:
        out["verdict"] = "monotonic"
    return out


def _num(x: float, unit: str) -> str:
    return f"{x:+.3g}{' ' + unit if unit else ''}"


def _step(parameter: str, step: dict) -> str:
    return f"{parameter} = {step['from']:g} → {step['to']:g}"


def _clause(cell: str, verdict: dict, parameter: str, unit: str) -> str:
    """What one cell's verdict says (a clause of the sentence)."""
    span = f"{_num(verdict['first'], unit)} → {_num(verdict['last'], unit)}"
    kind = verdict["verdict"]
    if kind == "incomplete":
        where = ", ".join(f"{parameter} = {v:g}" for v in verdict["missing"])
        return f"in {cell} it cannot be judged (no numbers{' at ' + where if where else ''})"
    if kind == "monotonic":
        return (f"in {cell} it {verdict['moves']} at every step ({span}, "
                f"{verdict['levels']} distinguishable levels)")
    if kind == "within-spread":
        steps = verdict["unresolved"]
        if len(steps) == 1:
            which = f"the step {_step(parameter, steps[0])} ({_num(steps[0]['change'], unit)}) is"
        else:
            largest = max((s["change"] for s in steps), key=abs)
            which = (f"the steps {', '.join(_step(parameter, s) for s in steps)} (at most "
                     f"{_num(largest, unit)}) are")
        return (f"in {cell} its mean {verdict['moves']} at every step ({span}) but {which} "
                f"within the spread over the cohort")
    if kind == "wrong-direction":
        return (f"in {cell} it {verdict['moves']} at every step ({span}), against the "
                f"direction the dial should move it")
    first, others = verdict["breaking"][0], len(verdict["breaking"]) - 1
    moved = ("leaves it unchanged" if first["change"] == 0 else
             f"{'raises' if first['change'] > 0 else 'lowers'} it by "
             f"{abs(first['change']):.2g}{' ' + unit if unit else ''}")
    more = ("" if not others else
            f", and {others} more step{'s break' if others > 1 else ' breaks'} it")
    return (f"in {cell} it is not monotonic ({span}): the step {_step(parameter, first)} "
            f"{moved}{more}")


def dial_sentence(dial: dict, verdicts: dict[str, dict[str, dict]]) -> str:
    """One sentence: is the swept parameter a monotonic dial, per preset, and why not.

    Parameters
    ----------
    dial : dict
        :func:`kneeaan.workflows.study.dial_numbers` (``parameter``, ``values``,
        ``quantity``, ``direction``, ``cells``).
    verdicts : dict
        Preset → cell → :func:`monotonicity` of ``dial["quantity"]``.
    """
    parameter, quantity = dial["parameter"], dial["quantity"]
    name, unit = QUANTITY_TEXT[quantity]
    presets = list(verdicts)
    good = [p for p in presets if all(v["verdict"] == "monotonic"
                                      for v in verdicts[p].values())]
    if len(presets) == 1:
        verdict = "monotonic" if good else "not monotonic"
        head = f"The {parameter} dial is {verdict} under the {presets[0]} preset"
    elif len(good) == len(presets):
        head = f"The {parameter} dial is monotonic under every preset"
    elif not good:
        head = f"The {parameter} dial is monotonic under no preset"
    else:
        head = f"The {parameter} dial is monotonic under {' and '.join(good)} only"
    values = ", ".join(f"{v:g}" for v in dial["values"])
    spread_known = all(v["spread_known"] for p in presets for v in verdicts[p].values())
    over = ("mean over the cohort, steps judged against its spread" if spread_known else
            "mean over the cohort; one session per value, so its spread is not known")
    claim = {1: ", which it should raise", -1: ", which it should lower"}.get(
        dial["direction"], "")
    parts = [f"under {p}, " + ", and ".join(_clause(cell, v, parameter, unit)
                                           for cell, v in verdicts[p].items())
             for p in presets]
    return (f"{head} over {parameter} = {values} for {name}{claim} ({over}): "
            f"{'; '.join(parts)}.")
