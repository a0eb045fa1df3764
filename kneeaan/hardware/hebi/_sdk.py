"""Import of ``hebi-py`` and the two places where its public API is not enough.

``import hebi`` prints a notice about the optional ``pynput`` package on *stdout*, which
would break the ``--json`` contract of the CLI; the import here swallows it.

HEBI feedback enum fields (M-stop, temperature and limit states) read as 0 when a module
did not report them (the imitation group reports none), and 0 means "M-stop triggered".
``EnumPresence`` asks the library's own presence bit so an absent field is never read as
a fault; real X-series actuators report all of them.
"""

from __future__ import annotations

import contextlib
import ctypes
import io

import numpy as np

from kneeaan.errors import HardwareError

_INSTALL_HINT = "install the hardware extra: pip install 'kneeaan[hardware]'"


def import_hebi():
    """Return the ``hebi`` module, imported without its stdout notice.

    Raises
    ------
    HardwareError
        If ``hebi-py`` is not installed.
    """
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            import hebi
        except ImportError as exc:
            raise HardwareError(f"hebi-py is not installed ({exc}); {_INSTALL_HINT}") from None
    return hebi


class EnumPresence:
    """Presence test for HEBI feedback enum fields of module 0, set up once.

    Parameters
    ----------
    field_names : tuple of str
        Names of ``FeedbackEnumField`` members, e.g. ``("MstopState", "TemperatureState")``.
    """

    def __init__(self, field_names: tuple[str, ...]) -> None:
        self._out = np.zeros(1, dtype=bool)
        self._out_ptr = self._out.ctypes.data_as(ctypes.POINTER(ctypes.c_bool))
        try:
            from hebi._internal.ffi import _marshalling, api
            from hebi._internal.ffi._message_enums import FeedbackEnumField

            offset = _marshalling._feedback_metadata.enum_field_bitfield_offset_
            self._bits = {n: offset + getattr(FeedbackEnumField, n).value for n in field_names}
            self._has_field = api.hwFeedbackHasField
        except (ImportError, AttributeError):
            self._bits = {}
            self._has_field = None

    def reported(self, group_feedback, field_name: str) -> bool:
        """True if module 0 of ``group_feedback`` reported ``field_name``.

        True as well when this hebi-py version keeps its internals elsewhere: a field is
        then taken as reported, the safe reading.
        """
        if self._has_field is None:
            return True
        self._has_field(self._out_ptr, group_feedback._refs, 1, self._bits[field_name])
        return bool(self._out[0])
