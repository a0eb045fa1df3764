"""The simulator's virtual subject of a profile: given once, remembered, checked early.

``--virtual-subject NAME|FILE`` on ``calibrate``, ``run`` or ``session`` picks the simulated
person; :func:`virtual_subject_for` stores it in the subject's profile the first time (or
when another one is given), so later commands find it there, and refuses a simulator run
without one before anything moves.
"""

from __future__ import annotations

from pathlib import Path

from kneeaan.errors import ConfigError


def _stored_name(name: str) -> str:
    path = Path(name)
    return str(path.resolve()) if path.suffix.lower() == ".toml" else name


def missing_virtual_subject_error(subject_id: str) -> ConfigError:
    """The error of a simulator run for a profile without a virtual subject."""
    return ConfigError(
        f"the simulator needs a virtual subject: subject {subject_id!r} has none in its "
        "profile; pass --virtual-subject NAME|FILE once (built in: paper-S1, paper-S2, "
        "paper-S3), it is then kept in the profile")


def virtual_subject_for(store, profile, name: str | None, backend: str = "sim"):
    """The virtual subject a simulator run of ``profile`` uses, remembered in the profile.

    Parameters
    ----------
    store : kneeaan.storage.ProfileStore
    profile : kneeaan.storage.SubjectProfile
    name : str or None
        ``--virtual-subject`` as given (None: the profile's).
    backend : str
        Nothing is needed (None returned) unless ``"sim"``.

    Returns
    -------
    profile : SubjectProfile
        The profile, updated and saved when ``name`` was new to it.
    subject : kneeaan.hardware.sim.VirtualSubject or None

    Raises
    ------
    ConfigError
        No virtual subject anywhere; an unknown name or a bad file; or a profile whose
        calibrations are another virtual subject's ground truth.
    """
    if backend != "sim":
        return profile, None
    from kneeaan.hardware.sim import load_virtual_subject

    chosen = name if name is not None else profile.virtual_subject
    if chosen is None:
        raise missing_virtual_subject_error(profile.subject_id)
    subject = load_virtual_subject(chosen)  # a bad name or file: nothing written
    stored = _stored_name(chosen)
    if name is not None and stored != profile.virtual_subject:
        if profile.ground_truth:
            raise ConfigError(
                f"subject {profile.subject_id!r} holds the ground truth of virtual subject "
                f"{profile.virtual_subject!r}; --virtual-subject {name!r} would not match it "
                "(create a new subject for another virtual subject)")
        profile, _ = store.update_subject(  # under the profile lock: no lost update
            profile.subject_id, lambda current: current.with_virtual_subject(stored))
    return profile, subject
