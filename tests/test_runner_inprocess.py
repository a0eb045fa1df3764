"""In-process unpaced sessions equal ``run_session --fast`` value by value."""

import numpy as np
import pytest

from kneeaan.control.law import LawConfig
from kneeaan.control.plan import Segment, SessionPlan
from kneeaan.control.realtime import BackendSpec, LoopSettings
from kneeaan.errors import ConfigError
from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
from kneeaan.storage import read_session_log
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.inprocess import run_session_in_process
from kneeaan.workflows.session import run_session

TIMING = ("compute_time", "lateness", "solve_time")


def _config():
    subject = load_virtual_subject("paper-S1")
    knee = PAPER_EXO + subject.limb_params()
    hte = {"b0": subject.hte.b0, "a1": subject.hte.a1, "a2": subject.hte.a2, "lead_s": 0.0}
    return subject, LawConfig.model_validate({"mode": "aan", "preset": "paper",
                                              "knee": knee.as_dict(), "hte": hte})


def test_in_process_log_equals_the_controller_process_log(tmp_path):
    subject, cfg = _config()
    plan = SessionPlan(segments=(
        Segment(label="EA", duration_s=1.5, condition="EA"),
        Segment(label="FR", duration_s=1.0, condition="FR",
                reference=SinusoidReference(frequency_hz=0.5))))
    kwargs = dict(law_config=cfg, attrs={"subject_id": "x", "mode": "aan", "condition": "EA",
                                         "backend": "sim"},
                  backend=BackendSpec(condition="EA", seed=7,
                                      virtual_subject=subject.model_dump(mode="json")),
                  loop=LoopSettings(paced=False, ring_seconds=0.5), handle_signals=False)
    proc = run_session(plan, log_path=tmp_path / "process.h5", **kwargs)
    inproc = run_session_in_process(plan, log_path=tmp_path / "inprocess.h5", **kwargs)
    assert proc.completed and inproc.completed
    assert proc.ticks == inproc.ticks == proc.rows == inproc.rows
    a, b = read_session_log(proc.log_path), read_session_log(inproc.log_path)
    for name, values in a.control.items():
        if name in TIMING:
            continue
        np.testing.assert_array_equal(values, b.control[name], err_msg=name)
    np.testing.assert_array_equal(a.emg_raw, b.emg_raw)
    for name, values in a.sim.items():
        np.testing.assert_array_equal(values, b.sim[name], err_msg=name)
    assert [e for e in a.events if e[1] != "supervisor"] == \
        [e for e in b.events if e[1] != "supervisor"]
    for phase in ("extension", "flexion"):
        assert proc.summary["phases"][phase] == inproc.summary["phases"][phase]


def test_in_process_refuses_paced_loops_and_existing_logs(tmp_path):
    _, cfg = _config()
    plan = SessionPlan.single("R", 0.1)
    attrs = {"subject_id": "x", "mode": "aan", "condition": "R", "backend": "sim"}
    with pytest.raises(ConfigError, match="unpaced"):
        run_session_in_process(plan, law_config=cfg, log_path=tmp_path / "a.h5", attrs=attrs,
                               loop=LoopSettings(paced=True))
    (tmp_path / "b.h5").write_bytes(b"keep")
    with pytest.raises(ConfigError, match="already exists"):
        run_session_in_process(plan, law_config=cfg, log_path=tmp_path / "b.h5", attrs=attrs)
    assert (tmp_path / "b.h5").read_bytes() == b"keep"
