"""``kneeaan simulate``: the session log it writes and its bad-input contract."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from kneeaan.cli import main
from kneeaan.storage import read_session_log

CONTROL = ("t", "theta", "theta_dot", "theta_ref", "theta_dot_ref", "tau_e", "tau_e_measured",
           "tau_h_hat", "mu_a", "mu_s", "mode_weight", "cost", "solve_time", "lateness",
           "flags", "emg_envelope")


def _simulate(capsys, *args):
    main(["simulate", *args])
    return capsys.readouterr()


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return out


def test_log_has_every_dataset_with_units_and_one_row_per_tick(tmp_path, capsys):
    out = tmp_path / "s1.h5"
    captured = _simulate(capsys, "--virtual-subject", "paper-S1", "--condition", "EA",
                         "--duration", "3", "--seed", "4", "--out", str(out), "--json")
    report = json.loads(captured.out)
    assert report["log"] == str(out) and report["ticks"] == 1500
    assert 5.0 < report["max_abs_tau_h_nm"] < 25.0
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "kneeaan.session" and f.attrs["format_version"] == 1
        for name in ("subject_id", "mode", "condition", "backend", "started_at", "rate_hz",
                     "config", "profile"):
            assert name in f.attrs, name
        assert f.attrs["condition"] == "EA" and f.attrs["backend"] == "sim"
        for name in CONTROL:
            ds = f["control"][name]
            assert ds.shape[0] == 3 * 500 and "units" in ds.attrs, name
        assert f["control/emg_envelope"].shape == (1500, 2)
        for name in ("emg/raw", "emg/t", "events", "sim/tau_h", "sim/activation"):
            assert "units" in f[name].attrs, name
        assert f["emg/raw"].dtype == np.float32 and f["emg/raw"].shape[1] == 2
        assert f["emg/t"].shape[0] == f["emg/raw"].shape[0] == int(np.ceil(1499 * 2048 / 500))
        assert f["sim/activation"].shape == (1500, 2)
        assert f["sim"].attrs["limb_inertia"] == 0.4315
        assert f["sim"].attrs["hte_a1"] == 206.2
        assert np.all(np.isnan(f["control/tau_h_hat"][()]))
        assert np.nanmax(np.abs(f["sim/tau_h"][()])) > 5.0
    log = read_session_log(out)
    kinds = [e[1] for e in log.events]
    assert kinds == ["trial-start", "trial-end"]
    assert log.sim is not None and log.complete


def test_same_seed_gives_bit_identical_datasets(tmp_path, capsys):
    paths = [tmp_path / f"{name}.h5" for name in ("a", "b", "c")]
    for path, seed in zip(paths, (7, 7, 8), strict=True):
        _simulate(capsys, "--virtual-subject", "paper-S2", "--condition", "FR", "--duration",
                  "1.5", "--seed", str(seed), "--out", str(path))
    a, b, c = (_datasets(p) for p in paths)
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), name
    assert not np.array_equal(a["emg/raw"], c["emg/raw"])


def test_default_path_under_home(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(__file__.rsplit("/tests/", 1)[0])
    main(["--home", str(tmp_path), "simulate", "--virtual-subject",
          "subjects/virtual-example.toml", "--controller", "none", "--theta0", "0.4",
          "--duration", "1"])
    line = capsys.readouterr().out.strip()
    logs = list((tmp_path / "simulations").glob("virtual-example-R-*.h5"))
    assert len(logs) == 1 and line == f"simulation log: {logs[0]}"
    with h5py.File(logs[0], "r") as f:
        assert f["control/theta"][0] == pytest.approx(0.4, abs=1e-4)
        assert np.all(f["control/tau_e"][()] == 0.0)
        assert f.attrs["mode"] == "none"


@pytest.mark.parametrize(("args", "needle"), [
    (["--virtual-subject", "paper-S9"], "paper-S1"),
    (["--condition", "XA"], "'R', 'EA', 'ER', 'FA' and 'FR'"),
    (["--duration", "0"], "--duration"),
    (["--duration", "-2"], "--duration"),
    (["--controller", "mpc"], "'pd' and 'none'"),
    (["--sim-fault", "emg-dropout@soon"], "--sim-fault"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, args, needle):
    with pytest.raises(SystemExit) as exit_info:
        main(["--home", str(tmp_path), "simulate", "--duration", "1", *args])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and "Traceback" not in err
    assert not (tmp_path / "simulations").exists() or not any(
        (tmp_path / "simulations").iterdir())


def test_existing_out_needs_force_and_is_never_lost(tmp_path, capsys):
    out = tmp_path / "keep.h5"
    out.write_bytes(b"precious")
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", "--duration", "1", "--out", str(out)])
    assert exit_info.value.code == 2
    assert "--force" in capsys.readouterr().err
    assert out.read_bytes() == b"precious"
    main(["simulate", "--duration", "0.5", "--out", str(out), "--force"])
    with h5py.File(out, "r") as f:
        assert f["control/t"].shape == (250,)
    assert [p.name for p in tmp_path.iterdir()] == ["keep.h5"], "no partial file left"
