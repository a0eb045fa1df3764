"""`kneeaan report`: HTML with every figure present, PNGs on disk, JSON of the numbers."""

import base64
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from kneeaan.control.record import RECORD_DTYPE
from kneeaan.report.build import build_report
from kneeaan.storage import SessionLogWriter


def _write_log(path, condition="EA", seconds=8.0, rate=500.0, with_sim=True):
    n = int(seconds * rate)
    rec = np.zeros(n, dtype=RECORD_DTYPE)
    t = np.arange(n) / rate
    phase = np.mod(t * 0.25, 1.0)
    rec["tick"] = np.arange(n)
    rec["t"] = t
    rec["ref_phase"] = phase
    rec["theta_ref"] = 0.7 + 0.5 * np.cos(2 * np.pi * 0.25 * t - np.pi)
    rec["theta_dot_ref"] = 0.5 * 2 * np.pi * 0.25 * np.sin(2 * np.pi * 0.25 * t)
    rec["theta"] = rec["theta_ref"] + np.where(phase < 0.5, 0.1, -0.02)
    rec["tau_e"] = 8.0 * np.sin(2 * np.pi * phase)
    rec["tau_h_hat"] = np.where(phase < 0.5, 5.0, 0.0)
    rec["mu_a"] = np.where(phase < 0.5, 0.7, 0.0)
    rec["mu_s"] = 0.05
    rec["mode_weight"] = 1 - 0.5 * rec["mu_a"] - rec["mu_s"]
    rec["cost"] = 3.0
    rec["sim_tau_h"] = rec["tau_h_hat"] + 0.5
    attrs = {"subject_id": "S1", "mode": "aan", "condition": condition, "backend": "sim",
             "rate_hz": rate, "config": {"reference": {"frequency_hz": 0.25}}}
    with SessionLogWriter(path, attrs=attrs, with_sim=with_sim) as w:
        w.append_records(rec)
        w.add_event(3.0, "emg-fault", "channel 0 flat")
    return path


def test_report_has_every_figure_and_number(tmp_path):
    logs = [_write_log(tmp_path / "a.h5", "EA"), _write_log(tmp_path / "b.h5", "R",
                                                            with_sim=False)]
    res = build_report(logs, tmp_path / "out")
    html = res.html_path.read_text()
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)"', html)
    names = [a for a, _ in images]
    assert {"tracking", "error-boxes", "bars", "fla-1", "fla-2", "hte-1"} <= set(names)
    assert "hte-2" not in names  # no ground truth in the second log
    for _, data in images:
        png = base64.b64decode(data)
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    for path in res.png_paths:
        assert path.stat().st_size > 5000
    numbers = json.loads(res.json_path.read_text())
    ext = numbers["logs"][0]["metrics"]["phases"]["extension"]
    assert ext["tracking_error"]["median"] == pytest.approx(0.1)
    assert ext["rms_mu_a"] == pytest.approx(0.7)
    assert numbers["logs"][0]["events"][0]["kind"] == "emg-fault"
    assert "emg-fault" in html and "S1 aan EA" in html


def test_report_cli_bad_input_exit_2(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "kneeaan", "report", str(tmp_path / "no.h5"),
                           "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "not found" in proc.stderr
    assert not out.exists()


def test_report_cli_json(tmp_path):
    log = _write_log(tmp_path / "a.h5")
    proc = subprocess.run([sys.executable, "-m", "kneeaan", "report", str(log), "--out",
                           str(tmp_path / "o"), "--json"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["html"].endswith("report.html")
