"""Protocol files: the shipped ones load; bad ones fail with file, step and field named."""

from pathlib import Path

import pytest

from kneeaan.errors import ConfigError
from kneeaan.workflows.protocol import (
    PauseStep,
    SessionStep,
    load_protocol,
    parse_protocol,
    step_label,
)

ROOT = Path(__file__).resolve().parents[1]


def test_paper_study_matches_the_paper():
    p = load_protocol(ROOT / "protocols" / "paper-study.toml")
    kinds = [s.kind for s in p.steps]
    assert kinds[:3] == ["exo-identification", "limb-identification", "hte-calibration"]
    sessions = [s for s in p.steps if isinstance(s, SessionStep)]
    assert [s.condition for s in sessions] == ["R", "EA", "ER", "FA", "FR"]
    assert all(s.mode == "aan" and s.duration_s == 24 for s in sessions)
    assert p.steps[2].repetitions == 6
    assert p.steps[0].frequencies_hz == (0.1, 0.2, 0.25, 0.5, 1.0)
    pause = next(s for s in p.steps if isinstance(s, PauseStep))
    assert pause.duration_s is None  # session default does not turn a pause into a timer


def test_quick_demo_is_short():
    p = load_protocol(ROOT / "protocols" / "quick-demo.toml")
    total_session = sum(s.duration_s for s in p.steps if isinstance(s, SessionStep))
    assert total_session <= 30


def _doc(*steps, **defaults):
    return {"name": "t", "defaults": defaults, "steps": list(steps)}


def test_step_overrides_default():
    p = parse_protocol(_doc({"kind": "session", "duration_s": 5}, {"kind": "session"},
                            duration_s=9, preset="paper"), "x.toml")
    assert [s.duration_s for s in p.steps] == [5, 9]
    assert all(s.preset == "paper" for s in p.steps)
    assert step_label(2, p.steps[1]) == "02-session-aan-R"


@pytest.mark.parametrize(
    ("step", "needles"),
    [
        ({"kind": "dance"}, ["x.toml", "step 1", "unknown step kind", "session"]),
        ({"mode": "aan"}, ["step 1", "missing field 'kind'"]),
        ({"kind": "session", "duration_s": -3}, ["step 1 (session)", "duration_s", "-3"]),
        ({"kind": "session", "mode": "turbo"}, ["step 1 (session)", "mode", "turbo"]),
        ({"kind": "session", "durations": 3}, ["step 1 (session)", "durations"]),
        ({"kind": "hte-calibration", "repetitions": "six"}, ["repetitions", "six"]),
        ({"kind": "session", "condition": "XX"}, ["condition", "XX"]),
    ],
)
def test_bad_steps_name_file_step_and_field(step, needles):
    with pytest.raises(ConfigError) as info:
        parse_protocol(_doc(step), "x.toml")
    msg = str(info.value)
    assert "\n" not in msg
    for needle in needles:
        assert needle in msg, msg


def test_bad_header_and_files(tmp_path):
    with pytest.raises(ConfigError, match="steps"):
        parse_protocol({"name": "t", "steps": []}, "x.toml")
    with pytest.raises(ConfigError, match="name"):
        parse_protocol({"steps": [{"kind": "pause"}]}, "x.toml")
    with pytest.raises(ConfigError, match="not found"):
        load_protocol(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_protocol(bad)
    neg = tmp_path / "neg.toml"
    neg.write_text('name = "n"\n[defaults]\nduration_s = -1\n[[steps]]\nkind = "pause"\n')
    with pytest.raises(ConfigError, match=r"neg\.toml.*defaults\.duration_s"):
        load_protocol(neg)
