"""Homes with session logs for the lab-data tests (sessions, export, replay, LSL outlet).

``make_home(root)`` creates subject S1 (virtual paper-S1, ground truth) and runs one short
unpaced ``aan`` session through the installed console script; ``crashed_log(path)`` writes
a log whose writer process dies before closing it (a real crashed SWMR log).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from console import run_kneeaan


def make_home(root: Path) -> tuple[Path, Path]:
    """(home, log): subject S1 from paper-S1 and one 3 s aan EA session with halting on.

    The session runs in-process (``kneeaan.workflows.inprocess``: the controller's own loop and the
    same log as ``kneeaan session --fast``), so a loaded machine cannot cut it short by a
    lost supervisor heartbeat."""
    from kneeaan.workflows.inprocess import run_session_in_process
    from kneeaan.workflows.session import SessionRequest, run_subject_session

    home = root / "home"
    done = run_kneeaan(home, "subject", "new", "S1", "--from-virtual", "paper-S1")
    assert done.code == 0, done.stderr
    request = SessionRequest(subject_id="S1", mode="aan", condition="EA", duration_s=3.0,
                             paced=False, adaptation=True, r_th=0.6)
    result = run_subject_session(home, request, handle_signals=False,
                                 session_runner=run_session_in_process)
    return home, result.log_path


def crashed_log(path: Path, ticks: int = 1200, *, crash: bool = True) -> Path:
    """Write ``ticks`` records to a new log at ``path`` and kill the writer before it closes
    the file (``os._exit``): the log stays ``complete = false`` with its SWMR flag set.
    With ``crash=False`` the log is closed cleanly after a ``session-end`` event "end of
    plan"."""
    code = textwrap.dedent(f"""
        import os
        import numpy as np
        from kneeaan.control.record import RECORD_DTYPE
        from kneeaan.storage import SessionLogWriter
        n = {ticks}
        rec = np.zeros(n, RECORD_DTYPE)
        rec["tick"] = np.arange(n)
        rec["t"] = np.arange(n) / 500.0
        rec["theta"] = 0.7 + 0.5 * np.sin(rec["t"])
        rec["tau_h_hat"] = np.cos(rec["t"])
        rec["emg_count"] = 4
        rec["emg_t"][:, :4] = rec["t"][:, None] + np.arange(4) / 2000.0
        rec["emg_raw"][:, :4, 0] = 0.1
        rec["emg_raw"][:, :4, 1] = -0.05
        attrs = dict(subject_id="S1", mode="aan", condition="R", backend="sim",
                     rate_hz=500.0, preset="safe",
                     config=dict(emg_rate_hz=2000.0, reference=dict()),
                     profile=dict(subject_id="S1", sex="female", age_years=70.0))
        w = SessionLogWriter({str(path)!r}, attrs=attrs)
        w.add_event(0.0, "trial-start", "label=R condition=R frequency_hz=0.25 duration_s=9")
        w.append_records(rec)
        w.add_event(2.0, "state-limit", "theta beyond limits")
        w.flush()
        if {crash!r}:
            os._exit(0)
        w.add_event(n / 500.0, "session-end", "end of plan")
        w.close()
    """)
    subprocess.run([sys.executable, "-c", code], check=True)
    return path
