"""Import of ``pylsl`` with a clear error when the hardware extra is missing."""

from __future__ import annotations

import os
from pathlib import Path

from kneeaan.errors import HardwareError

#: Where liblsl looks for its configuration (besides ``$LSLAPICFG``).
_CONFIG_FILES = ("lsl_api.cfg", "~/lsl_api/lsl_api.cfg", "/etc/lsl_api/lsl_api.cfg")

#: Used only when the lab has no liblsl configuration of its own: warnings and errors only
#: (liblsl logs an INFO line on stderr at every start otherwise).
_QUIET_CONFIG = "[log]\nlevel = -1\n"

_configured = False


def _quiet_unless_configured(pylsl) -> None:
    global _configured
    if _configured:
        return
    _configured = True
    if os.environ.get("LSLAPICFG"):
        return
    if any(Path(p).expanduser().is_file() for p in _CONFIG_FILES):
        return
    pylsl.set_config_content(_QUIET_CONFIG)


def import_pylsl():
    """Return the ``pylsl`` module.

    When the lab has no liblsl configuration file, liblsl's INFO logging is turned down
    to warnings; a lab's own ``lsl_api.cfg`` (network settings such as KnownPeers) is
    never overridden.

    Raises
    ------
    HardwareError
        If ``pylsl`` (or the liblsl it bundles) cannot be loaded.
    """
    try:
        import pylsl
    except (ImportError, RuntimeError) as exc:
        raise HardwareError(
            f"pylsl is not usable ({exc}); install the hardware extra: "
            "pip install 'kneeaan[hardware]'"
        ) from None
    _quiet_unless_configured(pylsl)
    return pylsl
