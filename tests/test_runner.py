"""``kneeaan run``: bad protocols refused before anything runs; manifest; --resume."""

import json
import os

import pytest

from kneeaan.errors import NotCalibratedError
from kneeaan.storage import ProfileStore
from kneeaan.workflows.inprocess import run_session_in_process
from kneeaan.workflows.protocol import load_protocol
from kneeaan.workflows.runner import (
    RunOptions,
    RunStopped,
    ScriptedOperator,
    latest_manifest,
    read_manifest,
    run_protocol,
)

SHORT = """
name = "short"
[defaults]
duration_s = 1.0
preset = "paper"

[[steps]]
kind = "session"
condition = "R"
instruction = "Relax."

[[steps]]
kind = "pause"
instruction = "Rest."

[[steps]]
kind = "session"
condition = "EA"
instruction = "Help the lift."
"""


def _seeded_subject(cli, subject="S1"):
    code, _, err = cli("subject", "new", subject, "--from-virtual", "paper-S1")
    assert code == 0, err


BAD_PROTOCOLS = [
    ("unknown kind", 'name = "x"\n[[steps]]\nkind = "session"\n[[steps]]\nkind = "dance"\n',
     ["step 2", "unknown step kind", "exo-identification"]),
    ("missing field", 'name = "x"\n[[steps]]\nkind = "session"\n[[steps]]\ncondition = "R"\n',
     ["step 2", "kind"]),
    ("wrong type", 'name = "x"\n[[steps]]\nkind = "session"\nduration_s = "long"\n',
     ["step 1", "duration_s"]),
    ("negative duration",
     'name = "x"\n[[steps]]\nkind = "pause"\n[[steps]]\nkind = "session"\nduration_s = -3\n',
     ["step 2", "duration_s", "-3"]),
    ("missing name", '[[steps]]\nkind = "session"\n', ["name"]),
]


@pytest.mark.parametrize("what, text, fragments", BAD_PROTOCOLS, ids=[b[0] for b in BAD_PROTOCOLS])
def test_bad_protocol_exits_2_naming_file_step_field_and_writes_nothing(cli, tmp_path, what,
                                                                        text, fragments):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code, out, err = cli("run", str(path), "--subject", "S1", "--virtual-subject", "paper-S1",
                         "--yes")
    assert code == 2
    assert out == ""
    assert err.startswith("kneeaan: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for fragment in (str(path), *fragments):
        assert fragment in err, (fragment, err)
    assert not cli.home.exists() or not any(cli.home.rglob("*")), "something was written"


def test_unknown_subject_without_virtual_subject_exit_2(cli, tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    code, out, err = cli("run", str(path), "--subject", "NOBODY", "--yes")
    assert code == 2 and out == "" and "NOBODY" in err and "subject new" in err
    assert not (cli.home / "subjects" / "NOBODY").exists()


def test_resume_without_a_previous_run_exit_2(cli, tmp_path):
    _seeded_subject(cli)
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    code, _, err = cli("run", str(path), "--subject", "S1", "--resume", "--yes")
    assert code == 2 and "--resume" in err and "short" in err


def test_declined_pause_stops_and_resume_continues_at_the_first_unfinished_step(cli, tmp_path):
    """Library path, sessions in process: the manifest after every step, resume from it."""
    _seeded_subject(cli)
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    protocol = load_protocol(path)
    operator = ScriptedOperator(answer=lambda q: not q.startswith("Paused"))
    with pytest.raises(RunStopped, match="--resume"):
        run_protocol(cli.home, protocol, "S1", operator=operator,
                     session_runner=run_session_in_process)
    manifest_path = latest_manifest(cli.home, "S1", "short")
    first = read_manifest(manifest_path)
    assert [s.status for s in first.steps] == ["done", "interrupted", "pending"]
    assert len(first.steps[0].logs) == 1 and first.steps[2].logs == ()
    assert first.steps[0].result["condition"] == "R"
    assert first.first_unfinished == 1
    assert any("Relax." in m for m in operator.messages)

    resumed = run_protocol(cli.home, protocol, "S1", yes=True, resume=True,
                           session_runner=run_session_in_process)
    assert resumed.manifest_path == manifest_path
    assert resumed.resumed_at == 2
    final = read_manifest(manifest_path)
    assert [s.status for s in final.steps] == ["done", "skipped", "done"]
    assert final.steps[0] == first.steps[0], "the finished step was not re-run"
    assert final.steps[2].result["condition"] == "EA"
    sessions = ProfileStore(cli.home).list_sessions("S1")
    assert sorted(str(p) for p in sessions) == sorted(
        [final.steps[0].logs[0], final.steps[2].logs[0]])
    # a complete run resumes to nothing
    again = run_protocol(cli.home, protocol, "S1", yes=True, resume=True,
                         session_runner=run_session_in_process)
    assert again.resumed_at is None and again.manifest.complete


def test_resume_refuses_a_changed_protocol(cli, tmp_path):
    _seeded_subject(cli)
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    with pytest.raises(RunStopped):
        run_protocol(cli.home, load_protocol(path), "S1",
                     operator=ScriptedOperator(answer=False),
                     session_runner=run_session_in_process)
    path.write_text(SHORT.replace("Help the lift.", "Help the lift, please."))
    code, _, err = cli("run", str(path), "--subject", "S1", "--resume", "--yes")
    assert code == 2 and "changed" in err


def test_cli_run_interrupted_then_resumed(cli, tmp_path, monkeypatch):
    """The command end to end (controller processes): stop at the pause, --resume --yes."""
    import io

    _seeded_subject(cli)
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    monkeypatch.setattr("sys.stdin", io.StringIO("y\nn\n"))
    code, out, err = cli("run", str(path), "--subject", "S1")
    assert code == 130, err
    assert out == ""
    assert "--resume" in err and "Relax." in err
    code, out, err = cli("run", str(path), "--subject", "S1", "--resume", "--yes", "--json")
    assert code == 0, err
    payload = json.loads(out)
    assert payload["resumed_at"] == 2 and payload["complete"] is True
    statuses = [s["status"] for s in payload["steps"]]
    assert statuses == ["done", "skipped", "done"]
    ea = payload["steps"][2]["result"]
    assert ea["condition"] == "EA" and ea["phases"]["extension"]["r_h"] > 0
    manifest = json.loads(open(payload["manifest_path"]).read())
    assert manifest["steps"][0]["logs"] == payload["steps"][0]["logs"]
    # the complete run ends with the report of its session steps
    report = payload["report"]
    assert report.endswith("report.html") and os.path.getsize(report) > 10_000
    numbers = json.loads(open(os.path.join(os.path.dirname(report), "report.json")).read())
    assert [log["path"] for log in numbers["logs"]] == [
        log for s in payload["steps"] if s["kind"] == "session" and s["status"] == "done"
        for log in s["logs"]]


def test_missing_profile_is_created_from_the_virtual_subject(tmp_path):
    home = tmp_path / "home"
    protocol_path = tmp_path / "short.toml"
    protocol_path.write_text(SHORT)
    # a fresh profile has no calibration: the first session step refuses to start
    with pytest.raises(NotCalibratedError):
        run_protocol(home, load_protocol(protocol_path), "NEW", yes=True,
                     options=RunOptions(virtual_subject="paper-S2"),
                     session_runner=run_session_in_process)
    profile = ProfileStore(home).load_subject("NEW")
    assert profile.virtual_subject == "paper-S2"
    manifest = read_manifest(latest_manifest(home, "NEW", "short"))
    assert manifest.steps[0].status == "failed" and "calibrat" in manifest.steps[0].message
