"""Virtual subjects: the paper's tables, TOML files, and reactive behaviour per condition."""

from __future__ import annotations

import numpy as np
import pytest

from kneeaan.errors import ConfigError
from kneeaan.hardware.sim import (
    PAPER_EXO,
    VIRTUAL_SUBJECTS,
    SimBackend,
    SimulatorSettings,
    VirtualSubject,
    load_virtual_subject,
)
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.simulate import PdGains, simulate_records

RATE = 500.0
EXAMPLE = "subjects/virtual-example.toml"


def test_paper_tables():
    assert VIRTUAL_SUBJECTS == ("paper-S1", "paper-S2", "paper-S3")
    assert PAPER_EXO.as_dict() == {"inertia": 0.0377, "damping": 0.0207,
                                   "gravity_torque": 1.7536}
    table = {
        "paper-S1": ("male", 27, 188, 85, (0.4315, 0.1676, 14.256), (0.181, 206.2, -90.5)),
        "paper-S2": ("female", 22, 155, 53, (0.1927, 0.1534, 7.5008), (0.127, 163.8, -110.1)),
        "paper-S3": ("male", 27, 179, 65, (0.3060, 0.1575, 10.595), (0.204, 181.7, -132.8)),
    }
    for name, (sex, age, height, weight, limb, hte) in table.items():
        s = load_virtual_subject(name)
        assert (s.sex, s.age_years, s.height_cm, s.weight_kg) == (sex, age, height, weight)
        assert tuple(s.limb_params().as_dict().values()) == limb
        assert (s.hte.b0, s.hte.a1, s.hte.a2) == hte


def test_toml_subject_and_one_line_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(__file__.rsplit("/tests/", 1)[0])
    s = load_virtual_subject(EXAMPLE)
    assert isinstance(s, VirtualSubject) and s.name == "virtual-example"
    assert s.muscles.electromechanical_delay_s == 0.06
    text = open(EXAMPLE).read()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("inertia = 0.25", "inertia = -0.25"))
    with pytest.raises(ConfigError) as err:
        load_virtual_subject(bad)
    message = str(err.value)
    assert str(bad) in message and "limb.inertia" in message and "\n" not in message
    bad.write_text(text.replace("reaction_time_s", "reaction_tme_s"))
    with pytest.raises(ConfigError, match="behaviour.reaction_tme_s"):
        load_virtual_subject(bad)
    bad.write_text("name = [")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_virtual_subject(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_virtual_subject(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="'paper-S1', 'paper-S2', 'paper-S3'"):
        load_virtual_subject("paper-S4")


def _condition_run(condition, seconds=8.0, reference=None, seed=0, subject="paper-S3"):
    backend = SimBackend(SimulatorSettings(), load_virtual_subject(subject), condition, seed)
    backend.open()
    return simulate_records(backend, seconds, reference=reference,
                            gains=PdGains(kp_nm_per_rad=300.0, kd_nm_s_per_rad=6.0))


@pytest.mark.parametrize(("condition", "phase", "sign"), [
    ("EA", "extension", +1), ("ER", "extension", -1),
    ("FA", "flexion", -1), ("FR", "flexion", +1),
])
def test_each_condition_pushes_in_its_phase(condition, phase, sign):
    recs = _condition_run(condition)
    tau = recs["sim_tau_h"]
    # Phase as the person sees it (reaction time ~0.2 s): shift the cycle by 0.3 s.
    shifted = np.mod(recs["ref_phase"] - 0.3 / 4.0, 1.0)
    in_phase = (shifted < 0.5) if phase == "extension" else (shifted >= 0.5)
    steady = recs["t"] > 1.0
    pushing = sign * tau[in_phase & steady]
    assert np.mean(pushing) > 3.0
    # of the paper's size; an assisting person (who regulates their own movement, and whose
    # shortening muscles lose torque) reaches at least 40 % of their assist capacity
    behaviour = load_virtual_subject("paper-S3").behaviour
    floor = 5.0
    if condition.endswith("A"):
        strength = behaviour.flexion_strength_ratio if sign < 0 else 1.0
        floor = 0.4 * behaviour.assist_peak_torque_nm * strength
    assert floor < np.max(pushing) < 25.0, (np.max(pushing), floor)
    assert np.mean(np.abs(tau[~in_phase & steady])) < 0.35 * np.mean(pushing)


def test_relaxed_subject_makes_no_torque():
    recs = _condition_run("R", 4.0)
    assert np.max(np.abs(recs["sim_tau_h"])) < 1e-9


def test_effort_starts_after_a_reaction_time():
    recs = _condition_run("EA", 4.0)
    subject = load_virtual_subject("paper-S3")
    onset = recs["t"][np.argmax(recs["sim_tau_h"] > 0.5)]
    reaction = subject.behaviour.reaction_time_s
    emd = subject.muscles.electromechanical_delay_s
    assert reaction + emd < onset < reaction + emd + 0.2


def test_behaviour_follows_the_reference_it_sees_not_a_script():
    slow = _condition_run("EA", 8.0, reference=SinusoidReference(frequency_hz=0.25))
    fast = _condition_run("EA", 8.0, reference=SinusoidReference(frequency_hz=0.5))
    for recs, period in ((slow, 4.0), (fast, 2.0)):
        tau = recs["sim_tau_h"] - recs["sim_tau_h"].mean()
        spectrum = np.abs(np.fft.rfft(tau))
        freqs = np.fft.rfftfreq(len(tau), 1 / RATE)
        assert freqs[np.argmax(spectrum[1:]) + 1] == pytest.approx(1 / period, abs=0.07)


def test_resisting_reacts_to_the_felt_motion():
    # No reference on the monitor: the resisting person still pushes against felt motion.
    settings = SimulatorSettings(initial_theta_rad=0.2)
    backend = SimBackend(settings, load_virtual_subject("paper-S3"), "ER", seed=0)
    backend.open()
    tau_h = []
    for i in range(1500):
        t = i / RATE
        backend.actuator.command_torque(8.0 * np.sin(np.pi * t) + 5.0)  # lift the leg
        tau_h.append(backend.ground_truth()["tau_h"])
        backend.advance(1 / RATE)
    assert min(tau_h) < -3.0


def test_set_condition_changes_behaviour_between_trials():
    backend = SimBackend(SimulatorSettings(), load_virtual_subject("paper-S1"), "R", seed=0)
    backend.open()
    ref = SinusoidReference()
    tau = []
    for i in range(4000):
        if i == 2000:
            backend.set_condition("EA")
        t = i / RATE
        fb = backend.actuator.read()
        backend.actuator.command_torque(300 * (float(ref.theta(t)) - fb.theta))
        backend.show_reference(float(ref.theta(t)), float(ref.theta_dot(t)))
        tau.append(backend.ground_truth()["tau_h"])
        backend.advance(1 / RATE)
    assert max(abs(x) for x in tau[:2000]) < 1e-9 and max(tau[2000:]) > 8.0
    with pytest.raises(ConfigError, match="'R', 'EA', 'ER', 'FA' and 'FR'"):
        backend.set_condition("XX")


def test_exoskeleton_alone_has_no_person():
    backend = SimBackend(SimulatorSettings(), None, "EA", seed=0)
    backend.open()
    for _ in range(100):
        backend.show_reference(0.5, 0.5)
        backend.advance(1 / RATE)
    truth = backend.ground_truth()
    assert truth["tau_h"] == 0.0 and np.all(truth["activation"] == 0.0)
    chunk = backend.emg.read()
    assert len(chunk.t_s) > 0 and np.std(chunk.samples_mv) < 0.05
