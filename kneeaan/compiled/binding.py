"""Raw ctypes binding of a casadi-generated function with preallocated buffers.

The generated API (see the generated C): ``<name>_work(&sz_arg, &sz_res, &sz_iw, &sz_w)``
gives the work sizes, ``<name>_incref()``/``<name>_checkout()`` a memory slot, and
``<name>(arg, res, iw, w, mem)`` evaluates with ``arg``/``res`` arrays of pointers to dense
double vectors, returning non-zero on failure. ``casadi.external`` adds ≈ 10 µs a call;
this call costs well under a microsecond.
"""

from __future__ import annotations

import ctypes
import functools
import weakref
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from kneeaan.errors import DataError, SolverError


def check_buffer(array: np.ndarray, shape: tuple[int, ...], name: str, *,
                 writable: bool = True, error: type[Exception] = DataError) -> np.ndarray:
    """``array`` if it can serve as a kernel's buffer of ``shape`` (contiguous float64, and
    writable when the kernel writes it); else ``error`` naming ``name``.

    A bound kernel reads and writes through raw pointers, past numpy's own checks, so the
    buffers are checked once, when they are bound.
    """
    if (array.shape != shape or array.dtype != np.float64 or not array.flags.c_contiguous
            or (writable and not array.flags.writeable)):
        need = "writable contiguous float64" if writable else "contiguous float64"
        raise error(f"{name} must be a {need} array of shape {shape}, got {array.dtype} "
                    f"{array.shape}")
    return array


class CompiledFunction:
    """A generated function loaded from ``library``, with its work vectors allocated once.

    Parameters
    ----------
    library : Path
        Shared library built from the generated C.
    name : str
        Name of the casadi Function in it.
    source_name : str
        Name of the generated C file (without ``.c``): the prefix of its library-wide
        symbols such as ``<source_name>_casadi_int_size``.
    """

    def __init__(self, library: Path, name: str, source_name: str) -> None:
        self._lib = ctypes.CDLL(str(library))
        self.name = name
        int_size = getattr(self._lib, f"{source_name}_casadi_int_size")()
        int_type = {4: ctypes.c_int32, 8: ctypes.c_int64}.get(int_size)
        if int_type is None:
            raise SolverError(f"{library}: unsupported casadi_int size {int_size}")
        sizes = [int_type() for _ in range(4)]
        work = getattr(self._lib, f"{name}_work")
        if work(*[ctypes.byref(s) for s in sizes]):
            raise SolverError(f"{library}: {name}_work failed")
        self.n_arg, self.n_res, n_iw, n_w = (int(s.value) for s in sizes)
        self._n_in = int(getattr(self._lib, f"{name}_n_in")())
        self._n_out = int(getattr(self._lib, f"{name}_n_out")())
        self._iw = (int_type * max(n_iw, 1))()
        self._w = (ctypes.c_double * max(n_w, 1))()
        getattr(self._lib, f"{name}_incref")()
        self._mem = int(getattr(self._lib, f"{name}_checkout")())
        if self._mem < 0:
            raise SolverError(f"{library}: no free memory slot in {name}")
        release = getattr(self._lib, f"{name}_release")
        release.argtypes = [ctypes.c_int]
        # the slot goes back to the library when this object goes (a library's memory
        # slots are per process, shared by every object loading the same file)
        weakref.finalize(self, release, self._mem)
        self._fn = getattr(self._lib, name)
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        # the same symbol without argtypes: ctypes arrays and ints pass through unconverted
        self._raw = self._lib[name]  # item access: a new function object, unlike getattr
        self._raw.restype = ctypes.c_int

    @property
    def n_in(self) -> int:
        return self._n_in

    @property
    def n_out(self) -> int:
        return self._n_out

    def pointer_array(self, arrays: Sequence[np.ndarray], *, outputs: bool) -> ctypes.Array:
        """An ``arg`` (or ``res``) array pointing at ``arrays`` (contiguous float64).

        The caller keeps ``arrays`` alive for as long as it uses the pointer array.
        """
        count = self.n_res if outputs else self.n_arg
        expected = self._n_out if outputs else self._n_in
        if len(arrays) != expected:
            raise SolverError(f"{self.name}: expected {expected} buffers, got {len(arrays)}")
        for a in arrays:
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise SolverError(f"{self.name}: buffers must be contiguous float64")
        pointers = [a.ctypes.data for a in arrays] + [None] * (count - len(arrays))
        return (ctypes.c_void_p * count)(*pointers)

    def call(self, arg: ctypes.Array, res: ctypes.Array) -> int:
        """Evaluate; returns the generated function's status (0 = success)."""
        return self._fn(arg, res, self._iw, self._w, self._mem)

    def bind(self, inputs: Sequence[np.ndarray], outputs: Sequence[np.ndarray], *,
             entry: str | None = None) -> Callable[[], int]:
        """A zero-argument callable evaluating on these buffers (→ status, 0 = success).

        All arguments are converted once, here: a call is the bare foreign call. The
        caller keeps the buffers alive for as long as it uses the callable.

        ``entry`` names another entry point of the same function, ``<name>_<entry>``,
        with the same signature, called on this function's memory slot and work vectors
        (the condensed MPC step's ``prepare``, ``feedback`` and ``complete``).
        """
        arg = self.pointer_array(inputs, outputs=False)
        res = self.pointer_array(outputs, outputs=True)
        raw = self._raw
        if entry is not None:
            try:
                raw = self._lib[f"{self.name}_{entry}"]
            except AttributeError as exc:
                raise SolverError(f"{self.name}: no entry point {entry!r}") from exc
            raw.restype = ctypes.c_int
        bound = functools.partial(raw, arg, res, self._iw, self._w, self._mem)
        bound.keepalive = (arg, res, inputs, outputs)  # the pointers' targets
        return bound
