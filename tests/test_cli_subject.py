"""``kneeaan subject new|list|show``: exit codes, one-line errors, JSON, nothing overwritten."""

import json

import pytest

from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
from kneeaan.storage import ProfileStore


def assert_one_line_error(code, out, err, *fragments):
    assert code == 2
    assert out == ""
    assert err.startswith("kneeaan: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


def test_new_show_list_json(cli):
    code, out, err = cli("subject", "new", "S1", "--sex", "F", "--age", "31",
                         "--height-cm", "170", "--weight-kg", "62.5", "--json")
    assert code == 0 and err == ""
    created = json.loads(out)
    assert created["profile_path"] == str(cli.home / "subjects" / "S1" / "profile.toml")
    assert created["backup_path"] is None and created["device_profile_path"] is None
    assert created["profile"]["sex"] == "female" and created["profile"]["weight_kg"] == 62.5

    code, out, _ = cli("subject", "show", "S1", "--json")
    shown = json.loads(out)
    assert code == 0 and shown["profile"] == created["profile"]
    assert shown["missing_calibrations"]["aan"] == ["exo", "limb", "hte"]
    assert shown["missing_calibrations"]["pd"] == []

    cli("subject", "new", "S2", "--sex", "mAlE")
    code, out, _ = cli("subject", "list", "--json")
    listed = json.loads(out)
    assert code == 0 and [s["subject_id"] for s in listed["subjects"]] == ["S1", "S2"]
    assert listed["subjects"][1]["sex"] == "male" and listed["subjects"][1]["error"] is None

    code, out, _ = cli("subject", "list")
    assert code == 0 and "S1" in out and "female" in out


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (("--sex", "x"), ("'--sex'", "'female'", "'x'")),
        (("--weight-kg", "-70"), ("--weight-kg", "greater than or equal to 10", "-70")),
        (("--age", "0"), ("--age",)),
        (("--height-cm", "900"), ("--height-cm", "less than or equal to 250")),
    ],
)
def test_bad_demographics_exit_2_and_write_nothing(cli, args, fragments):
    assert_one_line_error(*cli("subject", "new", "S1", *args), *fragments)
    assert not (cli.home / "subjects").exists()


@pytest.mark.parametrize("bad_id", ["../x", "a/b", ".x"])
def test_bad_id_exit_2(cli, bad_id, tmp_path):
    assert_one_line_error(*cli("subject", "new", bad_id), "Invalid subject ID", repr(bad_id))
    assert not (cli.home / "subjects").exists() and not (tmp_path / "x").exists()


def test_existing_id_needs_force_and_force_keeps_a_backup(cli):
    cli("subject", "new", "S1", "--weight-kg", "60")
    path = cli.home / "subjects" / "S1" / "profile.toml"
    before = path.read_bytes()
    assert_one_line_error(*cli("subject", "new", "S1", "--weight-kg", "80"),
                          "already exists", "--force")
    assert path.read_bytes() == before

    code, out, _ = cli("subject", "new", "S1", "--weight-kg", "80", "--force", "--json")
    assert code == 0
    backup = json.loads(out)["backup_path"]
    assert backup and open(backup, "rb").read() == before
    assert ProfileStore(cli.home).load_subject("S1").weight_kg == 80.0


def test_show_missing_and_broken_profiles(cli):
    assert_one_line_error(*cli("subject", "show", "S9"), "no profile", "subject new S9")
    cli("subject", "new", "S1")
    path = cli.home / "subjects" / "S1" / "profile.toml"
    path.write_text(path.read_text().replace('preset = "safe"', 'preset = "fast"'))
    assert_one_line_error(*cli("subject", "show", "S1"), str(path), "controller.preset")
    code, out, _ = cli("subject", "list", "--json")  # list still works and names the problem
    assert code == 0 and "controller.preset" in json.loads(out)["subjects"][0]["error"]


def test_from_virtual_seeds_ground_truth_and_the_device(cli):
    truth = load_virtual_subject("paper-S1")
    code, out, _ = cli("subject", "new", "V1", "--from-virtual", "paper-S1", "--json")
    assert code == 0
    created = json.loads(out)
    assert created["device_profile_path"] == str(cli.home / "device" / "profile.toml")
    store = ProfileStore(cli.home)
    profile = store.load_subject("V1")
    assert profile.ground_truth and profile.virtual_subject == "paper-S1"
    assert (profile.sex, profile.age_years, profile.weight_kg) == (
        truth.sex, truth.age_years, truth.weight_kg)
    assert profile.limb.knee_params() == truth.limb_params()
    assert profile.limb.combined.knee_params() == PAPER_EXO + truth.limb_params()
    assert (profile.hte.b0, profile.hte.a1, profile.hte.a2) == (truth.hte.b0, truth.hte.a1,
                                                                truth.hte.a2)
    assert profile.limb.provenance.source == profile.hte.provenance.source == "ground-truth"
    device = store.load_device()
    assert device.exo.knee_params() == PAPER_EXO
    assert device.exo.provenance.source == "ground-truth"
    assert profile.missing_calibrations("aan", device) == ()

    # An existing exo calibration is not replaced by a second seeding.
    device_bytes = (cli.home / "device" / "profile.toml").read_bytes()
    code, out, _ = cli("subject", "new", "V2", "--from-virtual", "paper-S2", "--json")
    assert code == 0 and json.loads(out)["device_profile_path"] is None
    assert (cli.home / "device" / "profile.toml").read_bytes() == device_bytes


def test_unknown_virtual_subject_exit_2(cli):
    assert_one_line_error(*cli("subject", "new", "V1", "--from-virtual", "paper-S9"),
                          "paper-S1", "paper-S9")
    assert not (cli.home / "subjects").exists() and not (cli.home / "device").exists()


def test_profile_choices_in_any_case_through_the_console_script(tmp_path):
    """A person's profile TOML may spell choices in any case, as the CLI does; an invalid
    one is a one-line error naming the field and the allowed values (exit 2)."""
    from console import assert_one_line_error as one_line
    from console import run_kneeaan

    home = tmp_path / "home"
    assert run_kneeaan(home, "subject", "new", "P1").code == 0
    path = home / "subjects" / "P1" / "profile.toml"
    text = path.read_text()
    for old, new in (('sex = "unspecified"', 'sex = "F"'), ('mode = "aan"', 'mode = "AAN"'),
                     ('preset = "safe"', 'preset = "Safe"')):
        assert old in text
        text = text.replace(old, new)
    path.write_text(text + '\n[exercise]\nshape = "Min-Jerk"\nhold_s = 0.5\n'
                    if "[exercise]" not in text else
                    text.replace("[exercise]", '[exercise]\nshape = "Min-Jerk"\nhold_s = 0.5'))
    shown = run_kneeaan(home, "subject", "show", "P1", "--json")
    assert shown.code == 0, shown.stderr
    profile = json.loads(shown.stdout)["profile"]
    assert profile["sex"] == "female" and profile["exercise"]["shape"] == "min-jerk"
    assert (profile["controller"]["mode"], profile["controller"]["preset"]) == ("aan", "safe")
    path.write_text(path.read_text().replace('mode = "AAN"', 'mode = "turbo"'))
    before = path.read_bytes()
    bad = run_kneeaan(home, "subject", "show", "P1")
    one_line(bad, mentions="controller.mode: allowed values are 'aan', 'passive'")
    assert "any case" in bad.stderr and "'turbo'" in bad.stderr
    assert "Input should" not in bad.stderr and "Value error" not in bad.stderr
    assert path.read_bytes() == before
