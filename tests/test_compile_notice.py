"""A first build announces its compile time; a cached one says nothing (issue 16)."""

import re

import casadi as ca
from console import assert_one_line_error, run_kneeaan, run_protocol_text

from kneeaan.compiled import codegen


def test_on_compile_is_called_with_an_estimate_only_when_compiling(tmp_path):
    x = ca.SX.sym("x", 3)
    function = ca.Function("notice_kernel", [x], [ca.sin(x) * 2])
    calls = []
    for _ in range(2):
        built = codegen.build_functions({"notice_lib": [function]}, {"kernel": "notice"},
                                        codegen.KERNEL_FLAGS, tmp_path,
                                        on_compile=calls.append)
        assert built is not None
    assert len(calls) == 1 and calls[0] > 0
    # the timed build sets the speed the next estimate uses
    source = codegen.generate_source([function], "notice_lib")
    assert (tmp_path / codegen.RATE_FILE).is_file()
    assert codegen.compile_estimate_s([source], tmp_path) > 0


def test_bench_mpc_refuses_an_unknown_solver(tmp_path):
    result = run_kneeaan(tmp_path, "bench", "mpc", "--solvers", "qrqp,osqp")
    assert_one_line_error(result, mentions="--solvers")


SESSION_PROTOCOL = """
name = "one-session"

[[steps]]
kind = "session"
mode = "passive"
condition = "R"
duration_s = 1
instruction = "Relax."
"""


def test_run_announces_a_cold_mpc_build_once_and_a_cached_one_never(tmp_path):
    """`kneeaan run` with an empty MPC cache says that it compiles before the first tick
    (progress lines: stderr is not a terminal); the next run, cached, does not."""
    home = tmp_path / "home"
    env = {"KNEEAAN_CACHE_DIR": str(tmp_path / "cache")}  # cold: nothing compiled yet
    cold = run_protocol_text(home, tmp_path, SESSION_PROTOCOL, "--yes", "--no-report",
                             env=env, timeout=900)
    assert cold.code == 0, cold.stderr
    notices = [line.strip() for line in cold.stderr.splitlines() if "compiling" in line]
    assert len(notices) == 1, cold.stderr
    assert re.fullmatch(r"compiling the MPC \(once, ≈ \d+ s\)", notices[0])
    err = cold.stderr
    assert err.index("▶ step 1/1") < err.index(notices[0]) < err.index("✓ step 1")
    warm = run_kneeaan(home, "run", tmp_path / "protocol.toml", "--subject", "S1", "--yes",
                       "--no-report", env=env)
    assert warm.code == 0, warm.stderr
    assert "compiling" not in warm.stderr


def test_session_without_a_terminal_announces_a_cold_mpc_build(tmp_path):
    """`kneeaan session` with stderr not a terminal (no live view) prints the notice on a
    cold cache and nothing on a warm one."""
    home = tmp_path / "home"
    env = {"KNEEAAN_CACHE_DIR": str(tmp_path / "cache")}
    made = run_kneeaan(home, "subject", "new", "S1", "--from-virtual", "paper-S1")
    assert made.code == 0, made.stderr
    args = ("session", "--subject", "S1", "--mode", "passive", "--condition", "R",
            "--duration", "1", "--fast")
    cold = run_kneeaan(home, *args, env=env, timeout=900)
    assert cold.code == 0, cold.stderr
    notices = [line.strip() for line in cold.stderr.splitlines() if "compiling" in line]
    assert len(notices) == 1, cold.stderr
    assert re.fullmatch(r"compiling the MPC \(once, ≈ \d+ s\)", notices[0])
    warm = run_kneeaan(home, *args, env=env)
    assert warm.code == 0 and "compiling" not in warm.stderr, warm.stderr


def _compiling(estimate_s):
    from kneeaan.workflows.session import LiveSnapshot

    return LiveSnapshot(record=None, elapsed_s=0.0, total_s=10.0, mode="aan", counters={},
                        recent_events=(), stopping=False, compile_estimate_s=estimate_s)


def test_live_view_and_plain_lines_show_the_compile_notice():
    import io

    from rich.console import Console

    from kneeaan.cli.live import CompileNotice, LiveView, ProgressLines

    buffer = io.StringIO()
    with LiveView(Console(file=buffer, width=100, force_terminal=False), "session") as view:
        view.update(_compiling(37.4))
    assert "compiling the MPC (once, ≈ 37 s)" in buffer.getvalue()
    lines = []
    ProgressLines(lines.append).update(_compiling(0.2))
    assert lines == ["  compiling the MPC (once, ≈ 1 s)"]
    plain = []
    notice = CompileNotice(plain.append)
    notice(_compiling(0.0))  # cached: nothing to say
    notice(_compiling(52.0))
    assert plain == ["compiling the MPC (once, ≈ 52 s)"]
