"""``kneeaan subject new|list|show|edit``: subject profiles under the data root."""

from __future__ import annotations

from pathlib import Path

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from kneeaan import __version__
from kneeaan.cli.common import app_state, choice_option, emit_json, examples
from kneeaan.config import plain_message
from kneeaan.errors import ProfileError
from kneeaan.storage import (
    MODES,
    SEXES,
    DeviceProfile,
    ExoCalibration,
    HteCalibration,
    KneeParamsRecord,
    LimbCalibration,
    ProfileStore,
    Provenance,
    SubjectProfile,
    validate_name,
)

#: The paper's envelope low-pass (DESIGN §1.3) the virtual subjects' HTE truth refers to.
VIRTUAL_ENVELOPE_LOWPASS_HZ = 2.0

_OPTION_OF_FIELD = {
    "subject_id": "ID",
    "sex": "--sex",
    "age_years": "--age",
    "height_cm": "--height-cm",
    "weight_kg": "--weight-kg",
}


def parse_sex(text: str | None) -> str | None:
    """Normalise ``--sex``: any case of the four names, or F/M; None passes through."""
    if text is None:
        return None
    value = {"f": "female", "m": "male"}.get(text.strip().lower(), text.strip().lower())
    if value not in SEXES:
        allowed = ", ".join(repr(s) for s in SEXES)
        raise ProfileError(
            f"Invalid value for the '--sex' parameter. Allowed values are {allowed} "
            f"(any case) or F/M, but got {text!r} instead."
        )
    return value


def _build_profile(data: dict) -> SubjectProfile:
    try:
        return SubjectProfile(**data)
    except ValidationError as err:
        parts = []
        for e in err.errors():
            field = str(e["loc"][0]) if e["loc"] else "(profile)"
            where = _OPTION_OF_FIELD.get(field, field)
            parts.append(f"{where}: {plain_message(e)} (got {e.get('input')!r})")
        raise ProfileError("subject new: " + "; ".join(parts)) from None


def _virtual_seed(name_or_path: str):
    """Demographics and ground-truth calibrations of a simulator's virtual subject."""
    from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject

    virtual = load_virtual_subject(name_or_path)
    path = Path(name_or_path)
    reference = str(path.resolve()) if path.suffix.lower() == ".toml" else virtual.name
    provenance = Provenance(
        source="ground-truth",
        software_version=__version__,
        extra={"virtual_subject": virtual.name},
    )
    limb = LimbCalibration(
        inertia=virtual.limb.inertia,
        damping=virtual.limb.damping,
        gravity_torque=virtual.limb.gravity_torque,
        combined=KneeParamsRecord.model_validate(PAPER_EXO + virtual.limb_params()),
        provenance=provenance,
    )
    lead_s = getattr(virtual.hte, "lead_s", None)
    if lead_s is None:
        lead_s = getattr(virtual, "hte_lead_s", None)
    lead_note = "virtual subject's HTE lead" if lead_s is not None else (
        "the virtual subject exposes no HTE lead; 0.0 used"
    )
    hte_extra = {**provenance.extra, "lead_source": lead_note}
    delay = getattr(getattr(virtual, "muscles", None), "electromechanical_delay_s", None)
    if delay is not None:
        hte_extra["electromechanical_delay_s"] = float(delay)
    hte = HteCalibration(
        b0=virtual.hte.b0,
        a1=virtual.hte.a1,
        a2=virtual.hte.a2,
        lead_s=float(lead_s or 0.0),
        envelope_lowpass_hz=VIRTUAL_ENVELOPE_LOWPASS_HZ,
        provenance=provenance.model_copy(update={"extra": hte_extra}),
    )
    exo = ExoCalibration(
        params=KneeParamsRecord.model_validate(PAPER_EXO),
        provenance=provenance.model_copy(update={"extra": {"device": "PAPER_EXO"}}),
    )
    demographics = {
        "sex": virtual.sex,
        "age_years": virtual.age_years,
        "height_cm": virtual.height_cm,
        "weight_kg": virtual.weight_kg,
    }
    return reference, demographics, limb, hte, exo


def new(
    subject_id: str = typer.Argument(..., metavar="ID", help="Subject ID (letters, digits, "
                                     "'-', '_'; 1-64 characters)."),
    sex: str = typer.Option(None, "--sex", help="female, male, other or unspecified (F/M "
                            "accepted, any case)."),
    age: float = typer.Option(None, "--age", help="Age, years (1-120)."),
    height_cm: float = typer.Option(None, "--height-cm", help="Height, cm (50-250)."),
    weight_kg: float = typer.Option(None, "--weight-kg", help="Body mass, kg (10-300)."),
    from_virtual: str = typer.Option(
        None, "--from-virtual", metavar="NAME|FILE",
        help="Seed from a simulator virtual subject (paper-S1, paper-S2, paper-S3 or a "
             "TOML file): demographics and ground-truth limb and HTE calibrations, marked "
             "as ground truth; also seeds the device's exo calibration if it has none.",
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing profile (the old "
                               "one is kept as a backup)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Create a subject profile."""
    store = ProfileStore(app_state.home)
    validate_name(subject_id, "subject ID")
    path = store.subject_profile_path(subject_id)
    if path.exists() and not force:
        raise ProfileError(
            f"{path}: subject {subject_id!r} already exists; nothing was written "
            f"(use --force to replace it; the old profile is then kept as a backup)"
        )
    data: dict = {"subject_id": subject_id}
    device: DeviceProfile | None = None
    if from_virtual is not None:
        reference, demographics, limb, hte, exo = _virtual_seed(from_virtual)
        data.update(demographics, virtual_subject=reference, ground_truth=True, limb=limb,
                    hte=hte)
        current = store.load_device(missing_ok=True)
        if current.exo is None:
            device = current.with_exo(exo)
    given = {"sex": parse_sex(sex), "age_years": age, "height_cm": height_cm,
             "weight_kg": weight_kg}
    data.update({k: v for k, v in given.items() if v is not None})
    profile = _build_profile(data)

    backups_before = set(store.backups(subject_id))
    saved = store.save_subject(profile, overwrite=force)
    backup = sorted(set(store.backups(subject_id)) - backups_before)
    device_path = store.save_device(device) if device is not None else None
    if json_out:
        emit_json({
            "subject_id": subject_id,
            "profile_path": saved,
            "backup_path": backup[-1] if backup else None,
            "device_profile_path": device_path,
            "profile": profile,
        })
        return
    print(f"subject {subject_id}: {saved}")
    if backup:
        print(f"previous profile kept as {backup[-1]}")
    if profile.ground_truth:
        print(f"seeded with the ground truth of virtual subject {profile.virtual_subject}")
    if device_path is not None:
        print(f"device exo calibration seeded with the simulator's device: {device_path}")


def _summary(store: ProfileStore, subject_id: str) -> dict:
    row = {"subject_id": subject_id, "sessions": len(store.list_sessions(subject_id))}
    try:
        profile = store.load_subject(subject_id)
    except ProfileError as err:
        return {**row, "error": str(err)}
    return {
        **row,
        "sex": profile.sex,
        "age_years": profile.age_years,
        "height_cm": profile.height_cm,
        "weight_kg": profile.weight_kg,
        "virtual_subject": profile.virtual_subject,
        "ground_truth": profile.ground_truth,
        "limb": profile.limb is not None,
        "hte": profile.hte is not None,
        "error": None,
    }


def list_subjects(
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """List the subjects under the data root (an unreadable profile is listed with its error)."""
    store = ProfileStore(app_state.home)
    rows = [_summary(store, subject_id) for subject_id in store.list_subjects()]
    if json_out:
        emit_json({"home": store.home, "subjects": rows})
        return
    if not rows:
        print(f"no subjects under {store.home}")
        return
    table = Table("ID", "sex", "age", "height cm", "weight kg", "limb", "hte", "sessions",
                  "note")
    for row in rows:
        if row["error"]:
            table.add_row(row["subject_id"], "", "", "", "", "", "", str(row["sessions"]),
                          f"[red]{row['error']}[/red]")
            continue
        note = f"ground truth of {row['virtual_subject']}" if row["ground_truth"] else (
            row["virtual_subject"] or "")
        table.add_row(
            row["subject_id"], row["sex"],
            *("" if row[k] is None else f"{row[k]:g}" for k in ("age_years", "height_cm",
                                                                "weight_kg")),
            "yes" if row["limb"] else "-", "yes" if row["hte"] else "-",
            str(row["sessions"]), note,
        )
    Console(width=160).print(table)


def show(
    subject_id: str = typer.Argument(..., metavar="ID", help="Subject ID."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Show one subject's profile, calibrations, sessions and what each mode still needs."""
    store = ProfileStore(app_state.home)
    profile = store.load_subject(subject_id)
    device = store.load_device(missing_ok=True)
    missing = {mode: list(profile.missing_calibrations(mode, device)) for mode in MODES}
    from kneeaan.workflows.sessions import list_sessions

    sessions = store.list_sessions(subject_id)
    entries = list_sessions(store.home, subject_id)
    if json_out:
        emit_json({
            "profile_path": store.subject_profile_path(subject_id),
            "profile": profile,
            "device_profile_path": store.device_profile_path if store.device_exists() else None,
            "missing_calibrations": missing,
            "sessions": sessions,
            "session_entries": [e.as_dict() for e in entries],
            "backups": store.backups(subject_id),
        })
        return
    print(f"subject {profile.subject_id}  ({store.subject_profile_path(subject_id)})")
    for field in ("sex", "age_years", "height_cm", "weight_kg", "created_at",
                  "virtual_subject", "ground_truth"):
        print(f"  {field}: {getattr(profile, field)}")
    c = profile.controller
    print(f"  controller: mode={c.mode} preset={c.preset} p_a={c.p_a} p_s={c.p_s} "
          f"r_th={c.r_th} adaptation={c.adaptation}")
    if profile.limb is None:
        print("  limb: not calibrated")
    else:
        limb = profile.limb
        print(f"  limb: J={limb.inertia:.4g} kg*m^2 B={limb.damping:.4g} N*m*s/rad "
              f"tau_g={limb.gravity_torque:.4g} N*m ({limb.provenance.source}, "
              f"{limb.provenance.date:%Y-%m-%d})")
    if profile.hte is None:
        print("  hte: not calibrated")
    else:
        hte = profile.hte
        print(f"  hte: b0={hte.b0:.4g} N*m a1={hte.a1:.4g} a2={hte.a2:.4g} N*m/mV "
              f"lead={hte.lead_s * 1e3:.0f} ms ({hte.provenance.source}, "
              f"{hte.provenance.date:%Y-%m-%d})")
    print(f"  history: {len(profile.history)} earlier calibration(s)")
    for mode, needs in missing.items():
        print(f"  mode {mode}: " + ("ready" if not needs else "needs " + ", ".join(needs)))
    print(f"  sessions: {len(sessions)}")
    for e in entries:
        print(f"    {e.date[:19].replace('T', ' ')}  {e.mode:7s} {e.condition:3s} "
              f"{e.duration_s:6.1f} s  {e.status:11s} safety events {e.safety_events}  "
              f"{e.path}")
    print(f"  profile backups: {len(store.backups(subject_id))}")


def _edit_error(err: ValidationError, path) -> ProfileError:
    parts = []
    for e in err.errors():
        loc = [str(part) for part in e["loc"]]
        field = loc[-1] if loc else "(profile)"
        where = _EDIT_OPTION_OF_FIELD.get(field, _OPTION_OF_FIELD.get(field, field))
        parts.append(f"{where}: {e['msg']} (got {e.get('input')!r})")
    return ProfileError(f"{path}: subject edit: " + "; ".join(parts) + "; nothing was written")


_EDIT_OPTION_OF_FIELD = {"mode": "--mode", "preset": "--preset", "p_a": "--p-a",
                         "p_s": "--p-s", "r_th": "--r-th", "adaptation": "--adaptation",
                         "torque_limit_nm": "--torque-limit-nm"}


def edit(
    subject_id: str = typer.Argument(..., metavar="ID", help="Subject ID."),
    sex: str = typer.Option(None, "--sex", help="female, male, other or unspecified."),
    age: float = typer.Option(None, "--age", help="Age, years (1-120)."),
    height_cm: float = typer.Option(None, "--height-cm", help="Height, cm (50-250)."),
    weight_kg: float = typer.Option(None, "--weight-kg", help="Body mass, kg (10-300)."),
    mode: str = choice_option(None, "--mode", allowed=("aan", "passive", "assist", "safety",
                                                       "pd"), help="Default mode, any case."),
    preset: str = choice_option(None, "--preset", allowed=("safe", "paper"),
                                help="Default preset, any case."),
    p_a: float = typer.Option(None, "--p-a", help="Assistance level pA in [0, 1]."),
    p_s: float = typer.Option(None, "--p-s", help="Safety level pS in [0, 1]."),
    r_th: float = typer.Option(None, "--r-th", help="Halting threshold R_th in [0, 1]."),
    adaptation: bool = typer.Option(None, "--adaptation/--no-adaptation",
                                    help="Trajectory halting on/off."),
    torque_limit_nm: float = typer.Option(None, "--torque-limit-nm",
                                          help="The subject's own |tau_e| limit, N*m (> 0)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Change fields of a subject profile; the previous profile is kept as a backup."""
    store = ProfileStore(app_state.home)
    profile = store.load_subject(subject_id)
    path = store.subject_profile_path(subject_id)
    person = {"sex": parse_sex(sex), "age_years": age, "height_cm": height_cm,
              "weight_kg": weight_kg}
    controller = {"mode": mode, "preset": preset, "p_a": p_a, "p_s": p_s, "r_th": r_th,
                  "adaptation": adaptation, "torque_limit_nm": torque_limit_nm}
    person = {k: v for k, v in person.items() if v is not None}
    controller = {k: v for k, v in controller.items() if v is not None}
    if not person and not controller:
        raise ProfileError(f"subject edit {subject_id}: give at least one field to change "
                           "(--sex, --age, --height-cm, --weight-kg, --mode, --preset, "
                           "--p-a, --p-s, --r-th, --adaptation, --torque-limit-nm)")

    def apply(current: SubjectProfile) -> SubjectProfile:
        data = current.model_dump(mode="python")
        data.update(person)
        data["controller"] = {**data["controller"], **controller}
        try:
            return SubjectProfile.model_validate(data)
        except ValidationError as err:
            raise _edit_error(err, path) from None

    updated = apply(profile)  # bad input: refused before anything is locked or written
    before = profile.model_dump(mode="json")
    after = updated.model_dump(mode="json")
    changes = {k: {"from": before[k], "to": after[k]} for k in person if before[k] != after[k]}
    changes.update({f"controller.{k}": {"from": before["controller"][k],
                                        "to": after["controller"][k]}
                    for k in controller if before["controller"][k] != after["controller"][k]})
    backup = None
    if changes:
        backups_before = set(store.backups(subject_id))
        # applied again under the profile lock to the profile as it is on disk now, so a
        # calibration saved meanwhile by another process is kept
        updated, _ = store.update_subject(subject_id, apply)
        new = sorted(set(store.backups(subject_id)) - backups_before)
        backup = new[-1] if new else None
    if json_out:
        emit_json({"subject_id": subject_id, "profile_path": path, "changes": changes,
                   "backup_path": backup, "profile": updated})
        return
    if not changes:
        print(f"subject {subject_id}: nothing changed ({path})")
        return
    for name, change in changes.items():
        print(f"  {name}: {change['from']} -> {change['to']}")
    print(f"subject {subject_id}: {path}")
    print(f"previous profile kept as {backup}")


def register(app: typer.Typer) -> None:
    subject_app = typer.Typer(help="Subject profiles: create, list, show, edit.",
                              no_args_is_help=True)
    subject_app.command("new", epilog=examples(
        "kneeaan subject new P07 --sex F --age 54 --height-cm 165 --weight-kg 70",
        "kneeaan subject new S1 --from-virtual paper-S1",
    ))(new)
    subject_app.command("list", epilog=examples("kneeaan subject list",
                                                "kneeaan subject list --json"))(list_subjects)
    subject_app.command("show", epilog=examples("kneeaan subject show S1",
                                                "kneeaan subject show S1 --json"))(show)
    subject_app.command("edit", epilog=examples(
        "kneeaan subject edit S1 --weight-kg 72",
        "kneeaan subject edit S1 --p-a 0.75",
    ))(edit)
    app.add_typer(subject_app, name="subject")
