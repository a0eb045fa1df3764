"""`kneeaan run` guides the operator: a prominent panel and a countdown before the leg moves,
each HTE condition announced as its trial starts, and progress lines in unattended runs."""

import io

import numpy as np
from console import assert_no_traceback, run_kneeaan, run_protocol_text
from rich.console import Console

from kneeaan.cli.live import LiveView, ProgressLines
from kneeaan.control.plan import Segment, segment_message
from kneeaan.control.record import RECORD_DTYPE
from kneeaan.report.digest import CONDITION_INSTRUCTIONS
from kneeaan.workflows.session import LiveSnapshot


def _snap(elapsed, events, total=56.0):
    record = np.zeros((), RECORD_DTYPE)
    record["theta"] = record["theta_ref"] = 0.7
    return LiveSnapshot(record=record[()], elapsed_s=elapsed, total_s=total, mode="passive",
                        counters={"ticks": int(elapsed * 500), "late_ticks": 0},
                        recent_events=tuple(events), stopping=False)


def _start(t, condition, duration=28.0):
    seg = Segment(label=f"hte-{condition}", duration_s=duration, condition=condition)
    return (t, "trial-start", segment_message(seg))


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_progress_lines_announce_each_trial_and_never_stay_silent():
    lines, clock = [], _Clock()
    progress = ProgressLines(lambda line: lines.append((clock.now, line)), every_s=10.0,
                             clock=clock)
    events = [_start(0.0, "R")]
    for step in range(1, 60):  # one snapshot a second of wall time, 1 s of session each
        clock.now = float(step)
        if step == 28:
            events.append(_start(28.0, "EA"))
        progress.update(_snap(float(step), events[-4:]))
    texts = [line for _, line in lines]
    assert texts[0] == f"  trial 1: {CONDITION_INSTRUCTIONS['R']}"
    assert (28.0, "  trial 2: Extension assist: push up with the robot") in lines
    times = [0.0] + [t for t, _ in lines]
    assert max(np.diff(times)) <= 10.0  # never more than every_s without a line
    assert "  11.0 / 56.0 s (20 %), mode passive → passive, deadline misses 0" in texts


def test_a_one_trial_session_is_not_announced():
    lines, clock = [], _Clock()
    progress = ProgressLines(lines.append, every_s=5.0, clock=clock)
    for step in range(1, 13):
        clock.now = float(step)
        progress.update(_snap(float(step), [_start(0.0, "EA", 12.0)], total=12.0))
    assert lines and not any("trial" in line for line in lines)


def _live_view(*snapshots):
    """What a live view printed for ``snapshots``, and the trials it announced."""
    buffer = io.StringIO()
    announced = []
    console = Console(file=buffer, width=100, force_terminal=False)
    with LiveView(console, "step 3/4 · hte", on_trial=announced.append) as view:
        for snap in snapshots:
            view.update(snap)
    return buffer.getvalue(), announced


def test_live_view_shows_the_current_condition_and_its_time_left():
    text, announced = _live_view(_snap(1.0, [_start(0.0, "R")]),
                                 _snap(31.0, [_start(0.0, "R"), _start(28.0, "EA")]))
    assert "Extension assist: push up with the robot" in text
    assert "25 s left in this trial" in text
    assert [t.condition for t in announced] == ["R", "EA"]
    assert "40.1 °" in text  # θ in degrees (0.7 rad)


def _pause(t, condition, duration=5.0):
    from kneeaan.control.plan import pause_before

    seg = pause_before(Segment(label=f"hte-{condition}", duration_s=28.0,
                               condition=condition), duration)
    return (t, "trial-start", segment_message(seg))


def test_a_pause_announces_the_next_condition_with_a_countdown():
    text, announced = _live_view(_snap(27.0, [_start(0.0, "R")]),
                                 _snap(29.2, [_start(0.0, "R"), _pause(28.0, "EA")]))
    assert "Next: Extension assist — push up with the robot, in 4 s" in text
    assert "pause before trial 2" in text
    assert [(t.is_pause, t.number) for t in announced] == [(False, 1), (True, 2)]
    # unpaced, a pause may start and end between two snapshots: both are announced
    lines, clock = [], _Clock()
    progress = ProgressLines(lines.append, every_s=10.0, clock=clock)
    progress.update(_snap(1.0, [_start(0.0, "R")]))
    progress.update(_snap(34.0, [_start(0.0, "R"), _pause(28.0, "EA"), _start(33.0, "EA")]))
    assert lines == [f"  trial 1: {CONDITION_INSTRUCTIONS['R']}",
                     "  Next: Extension assist — push up with the robot, in 5 s",
                     f"  trial 2: {CONDITION_INSTRUCTIONS['EA']}"]


def test_console_operator_counts_down_and_reports_each_step(monkeypatch):
    from kneeaan.cli import run as run_cli_module
    from kneeaan.workflows.protocol import SessionStep

    buffer = io.StringIO()
    monkeypatch.setattr(run_cli_module, "stderr_console",
                        Console(file=buffer, width=100, force_terminal=False))
    sleeps = []
    monkeypatch.setattr(run_cli_module.time, "sleep", sleeps.append)
    op = run_cli_module.ConsoleOperator(yes=True, quiet=False, countdown_s=3.0, live=False)
    step = SessionStep(kind="session", condition="EA", duration_s=12,
                       instruction="Help the robot lift your leg.")
    op.instruct(4, 4, "04-session-aan-EA", step)
    op.before_motion(4, 4, "04-session-aan-EA", step)
    op.on_update(_snap(1.0, [_start(0.0, "EA", 12.0)], total=12.0))
    op.close()
    text = buffer.getvalue()
    assert "STEP 4/4 · 04-session-aan-EA" in text and "Help the robot lift your leg." in text
    assert "Extension assist: push up with the robot" in text  # what the step will do
    assert "the leg starts moving in 3 s" in text and sleeps == [3.0]
    assert "▶ step 4/4 (04-session-aan-EA) started" in text


PROTOCOL = """
name = "guided"

[[steps]]
kind = "hte-calibration"
conditions = ["R", "EA"]
repetitions = 1
instruction = "Follow each instruction on the screen."

[[steps]]
kind = "session"
condition = "EA"
duration_s = 2
instruction = "Help the robot lift your leg."
"""


def test_unattended_run_prints_panels_countdown_announcements_and_progress(tmp_path):
    done = run_protocol_text(tmp_path / "home", tmp_path, PROTOCOL, "--yes", "--countdown",
                             "0.5", "--no-report")
    assert done.code == 0, done.stderr
    assert_no_traceback(done)
    err = done.stderr
    assert "STEP 1/2 · 01-hte-calibration" in err and "STEP 2/2" in err
    assert err.count("the leg starts moving in 0.5 s") == 2
    # the HTE conditions announced one by one, in order, as their trials start
    r = err.index(f"trial 1: {CONDITION_INSTRUCTIONS['R']}")
    ea = err.index("trial 2: Extension assist: push up with the robot")
    assert r < ea < err.index("✓ step 1 (01-hte-calibration): done")
    assert "✓ step 2 (02-session-aan-EA): done" in err


def test_bad_countdown_exit_2(tmp_path):
    from console import assert_one_line_error

    protocol = tmp_path / "guided.toml"
    protocol.write_text(PROTOCOL)
    done = run_kneeaan(tmp_path / "home", "run", protocol, "--subject", "S1", "--countdown",
                       "-1")
    assert_one_line_error(done, mentions="--countdown")
