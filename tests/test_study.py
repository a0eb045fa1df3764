"""The virtual study: the paper's qualitative claims from the JSON, the report, executors.

The full paper study (protocols/paper-study.toml: calibration, then 5 x 24 s AAN sessions;
three paper subjects; both presets, one calibration per subject) runs once per test session
(about 2-3 minutes on 2 cores, see docs/performance.md); every claim of the paper's
controller is its own test on the report's JSON, and the `safe` controller's claims and its
compliance margin (issue 13, item 4) are checked too.
"""

import json
import math
from pathlib import Path

import pytest

from kneeaan.errors import ConfigError
from kneeaan.hardware.sim import load_virtual_subject
from kneeaan.report.study import build_study_report
from kneeaan.workflows.protocol import load_protocol, parse_protocol
from kneeaan.workflows.study import (
    LIMB_SPREAD,
    STRENGTH_SPREAD,
    StudySpec,
    cohort_metrics,
    draw_subjects,
    load_cohort,
    parse_sweep,
    plan_tasks,
    run_study,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER_SUBJECTS = ("paper-S1", "paper-S2", "paper-S3")


def _spec(protocol, names=PAPER_SUBJECTS, **kw):
    subjects = tuple(load_virtual_subject(n).model_dump(mode="json") for n in names)
    return StudySpec(protocol=protocol, subjects=subjects, **kw)


@pytest.fixture(scope="session")
def paper_study(tmp_path_factory):
    protocol = load_protocol(ROOT / "protocols" / "paper-study.toml")
    study = run_study(_spec(protocol, presets=("paper", "safe")), workers=2)
    report = build_study_report(study, tmp_path_factory.mktemp("study-report"))
    return study, report, json.loads(report.json_path.read_text())


def _cell(numbers, cond, phase, name, preset="paper"):
    run = next(r for r in numbers["cohort"]["runs"] if r["preset"] == preset)
    return run["conditions"][cond][phase][name]


def _abs_err(numbers, cond, phase):
    return abs(_cell(numbers, cond, phase, "median_error_rad"))


ACTIVE = (("EA", "extension"), ("ER", "extension"), ("FA", "flexion"), ("FR", "flexion"))
CELLS = tuple((c, p) for c in ("R", "EA", "ER", "FA", "FR") for p in ("extension", "flexion"))


def test_r_has_the_smallest_median_error(paper_study):
    _, _, numbers = paper_study
    r = max(_abs_err(numbers, "R", p) for p in ("extension", "flexion"))
    for cond, phase in ACTIVE:
        assert r < _abs_err(numbers, cond, phase), (cond, phase, r)


def test_r_has_the_lowest_human_torque_ratio(paper_study):
    _, _, numbers = paper_study
    r = max(_cell(numbers, "R", p, "r_h") for p in ("extension", "flexion"))
    for cond, phase in ACTIVE:
        assert r < _cell(numbers, cond, phase, "r_h"), (cond, phase, r)


@pytest.mark.parametrize("cond, phase", [("EA", "extension"), ("FA", "flexion")])
def test_assistance_is_more_compliant_with_more_human_torque_than_r(paper_study, cond, phase):
    _, _, numbers = paper_study
    assert _abs_err(numbers, cond, phase) > _abs_err(numbers, "R", phase)
    assert _cell(numbers, cond, phase, "r_h") > _cell(numbers, "R", phase, "r_h")


@pytest.mark.parametrize("resist, assist, phase", [("ER", "EA", "extension"),
                                                   ("FR", "FA", "flexion")])
def test_resistance_gives_the_largest_errors(paper_study, resist, assist, phase):
    _, _, numbers = paper_study
    e = _abs_err(numbers, resist, phase)
    assert e > _abs_err(numbers, assist, phase) and e > _abs_err(numbers, "R", phase)


@pytest.mark.parametrize("name, expected", [
    ("rms_mu_a", {("EA", "extension"), ("FA", "flexion")}),
    ("rms_mu_s", {("ER", "extension"), ("FR", "flexion")}),
])
def test_mode_likelihoods_peak_where_the_paper_says(paper_study, name, expected):
    _, _, numbers = paper_study
    values = {cell: _cell(numbers, *cell, name) for cell in CELLS}
    top_two = set(sorted(values, key=values.get, reverse=True)[:2])
    assert top_two == expected, values


def test_report_files_and_side_by_side_numbers(paper_study):
    study, report, numbers = paper_study
    html = report.html_path.read_text()
    assert html.count("<img ") == len(report.png_paths) >= 5
    for path in report.png_paths:
        assert path.stat().st_size > 1000
    rows = {(r["metric"], r["condition"], r["phase"]): r for r in numbers["comparison"]}
    assert rows[("r_h", "EA", "extension")]["paper_published"] == 0.46
    row = rows[("median_error_rad", "ER", "extension")]
    assert math.isclose(row["difference"], row["paper"] - row["paper_published"])
    cal = {r["quantity"]: r for r in numbers["calibration_comparison"]}
    assert cal["HTE RMSE, mean (N·m)"]["paper"] == 2.82
    assert 0 < cal["HTE RMSE, mean (N·m)"]["cohort"] < 10
    assert 0 < cal["limb identification RMSE, mean (N·m)"]["cohort"] < 5
    assert all(c["holds"] for c in numbers["claims"]["paper"]), numbers["claims"]["paper"]
    # the simulated time: 3 subjects x (exo + limb + HTE + 2 presets x 5 x 24 s)
    assert numbers["sim_s"] > 3 * (2 * 5 * 24)


def test_the_safe_controller_keeps_the_claims_and_yields_to_assistance(paper_study):
    """Issue 13, item 4: under `safe` at the paper's pA = 0.5, pS = 1 every claim holds and
    the assisted phases are more compliant than R by at least 0.03 rad, the leg ahead of
    the reference (measured 0.034-0.037 rad over seeds 0-4, docs/study.md)."""
    _, _, numbers = paper_study
    assert all(c["holds"] for c in numbers["claims"]["safe"]), numbers["claims"]["safe"]
    for cond, phase, ahead in (("EA", "extension", 1.0), ("FA", "flexion", -1.0)):
        error = _cell(numbers, cond, phase, "median_error_rad", preset="safe")
        r = abs(_cell(numbers, "R", phase, "median_error_rad", preset="safe"))
        assert ahead * error - r >= 0.03, (cond, error, r)


# ---------------------------------------------------------------------- executors

TINY = {
    "name": "tiny",
    "defaults": {"duration_s": 2.0, "repetitions": 1, "cycles": 1},
    "steps": [
        {"kind": "exo-identification", "frequencies_hz": [0.25, 0.5, 1.0]},
        {"kind": "limb-identification", "frequencies_hz": [0.25, 0.5, 1.0]},
        {"kind": "hte-calibration", "conditions": ["R", "EA"]},
        {"kind": "pause"},
        {"kind": "session", "condition": "EA"},
        {"kind": "session", "condition": "R"},
    ],
}


def _numbers(study):
    cohort = cohort_metrics(study)
    for entry in cohort["calibration"]["subjects"].values():
        entry.pop("hte_coefficients", None)
    return cohort


def test_dask_scheduler_gives_the_numbers_of_the_process_pool():
    from dask.distributed import LocalCluster

    spec = _spec(parse_protocol(TINY, "tiny"), names=("paper-S2",), seed=3)
    pool = run_study(spec, workers=2)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        dask = run_study(spec, scheduler=cluster.scheduler_address)
    assert dask["executor"] == "dask"
    # compared as JSON text: NaN (a phase a short session never reached) equals NaN there
    assert json.dumps(_numbers(pool), sort_keys=True) == json.dumps(_numbers(dask),
                                                                    sort_keys=True)
    cohort = _numbers(pool)
    assert {r["preset"] for r in cohort["runs"]} == {"paper", "safe"}
    assert cohort["calibration"]["hte_rmse_nm"] > 0


def test_plan_tasks_chains_calibration_and_fans_out_sessions():
    protocol = parse_protocol(TINY, "tiny")
    tasks = plan_tasks(_spec(protocol, names=("paper-S1", "paper-S3"),
                             sweep=parse_sweep("p_a=0.2,0.8")))
    per_subject = [t for t in tasks if t.subject == 0]
    cal = [t for t in per_subject if t.preset is None]
    assert [t.position for t in cal] == [0, 1, 2]
    assert cal[0].depends_on is None and cal[1].depends_on == cal[0].key
    sessions = [t for t in per_subject if t.preset is not None]
    assert len(sessions) == 2 * 2 * 2  # steps x presets x sweep values
    assert all(t.depends_on == cal[2].key for t in sessions)
    assert all(t.position != 3 for t in tasks), "pauses are no task"


def test_drawn_subjects_are_reproducible_and_plausible():
    base = load_cohort(list(PAPER_SUBJECTS))
    a, b = draw_subjects(base, 5, seed=11), draw_subjects(base, 5, seed=11)
    assert a == b and a != draw_subjects(base, 5, seed=12)
    for drawn in a:
        origin = next(s for s in base if drawn.name.startswith(s.name))
        for name in ("inertia", "damping", "gravity_torque"):
            ratio = getattr(drawn.limb, name) / getattr(origin.limb, name)
            assert abs(ratio - 1) <= LIMB_SPREAD
        f = drawn.muscles.extensor_max_torque_nm / origin.muscles.extensor_max_torque_nm
        assert abs(f - 1) <= STRENGTH_SPREAD
        assert math.isclose(drawn.hte.a1 / origin.hte.a1, f)
    assert len({s.name for s in a}) == 5


@pytest.mark.parametrize("text, fragment", [
    ("p_a", "NAME=V1"), ("w_theta=1,2", "p_a"), ("p_a=0.2,x", "numbers"),
    ("p_a=0.2,1.5", "[0, 1]"),
])
def test_bad_sweeps_are_refused(text, fragment):
    with pytest.raises(ConfigError, match=None) as info:
        parse_sweep(text)
    assert fragment in str(info.value)


def test_cli_study_bad_input_exit_2(tmp_path, capsys):
    from kneeaan.cli import main

    for args, fragment in ((["--preset", "fast"], "--preset"),
                           (["--subjects", "paper-S9"], "paper-S9"),
                           (["--sweep", "p_a"], "NAME=V1")):
        with pytest.raises(SystemExit) as exc:
            main(["--home", str(tmp_path), "study", *args])
        out, err = capsys.readouterr()
        assert exc.value.code == 2 and out == "" and fragment in err, err
    assert not (tmp_path / "studies").exists() or not any((tmp_path / "studies").iterdir())
