"""Generate C for casadi Functions, compile it with the system C compiler, cache the libraries.

Each library is one generated C file holding several casadi Functions; missing libraries
are compiled concurrently (one compiler process each). The MPC's SQP steps and the loop's
small kernels (HTE horizon, reference over the horizon, FLA) are built this way.

The cache key hashes the generated C source (which is the problem's structure), a
description of what it computes, the casadi version, the compiler's identity and flags and,
for ``-march=native``, the CPU model. Libraries live in ``$KNEEAAN_CACHE_DIR``, else
``~/.cache/kneeaan/mpc``; a build goes to a temporary file that is renamed into place, so a
concurrent or interrupted build never leaves a half-written library behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import casadi as ca

from kneeaan.compiled.binding import CompiledFunction
from kneeaan.errors import SolverError

CACHE_ENV = "KNEEAAN_CACHE_DIR"
#: File in the cache with the last build's compile speed (bytes of C per second).
RATE_FILE = "compile-rate.json"
#: Compile speed assumed before any build was timed, bytes of C per second.
DEFAULT_RATE = 20_000.0

#: Flags of the control loop's small kernels (HTE horizon, reference, FLA): plain -O2, IEEE
#: semantics kept so that NaN in gives NaN out, as in their numpy twins.
KERNEL_FLAGS = ("-O2", "-fPIC", "-shared")


def default_cache_dir() -> Path:
    """``$KNEEAAN_CACHE_DIR`` if set, else ``~/.cache/kneeaan/mpc``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "kneeaan" / "mpc"


def find_compiler() -> str | None:
    """Path of the system C compiler (``$CC``, ``cc``, ``gcc`` or ``clang``), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and (path := shutil.which(name)):
            return path
    return None


def _compiler_identity(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                             timeout=10, check=False).stdout
    except OSError:
        return compiler
    return out.splitlines()[0] if out else compiler


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


class CSource(NamedTuple):
    """Hand-written C appended to a generated library: ``code`` defines the function
    ``name`` with the generated API (``<name>``, ``_work``, ``_n_in``, ``_n_out``,
    ``_incref``, ``_checkout``, ``_release``), typically glue calling the library's
    generated functions and a solver's C API."""

    name: str
    code: str


def part_name(part: ca.Function | CSource) -> str:
    """Name of the function a library part defines."""
    return part.name if isinstance(part, CSource) else part.name()


def generate_source(functions: list[ca.Function | CSource], name: str) -> str:
    """C source of ``functions`` and their dependencies in one file (casadi
    ``CodeGenerator``; shared dependencies are emitted once), then any ``CSource``."""
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    extra = []
    for function in functions:
        if isinstance(function, CSource):
            extra.append(function.code)
        else:
            generator.add(function)
    return "\n".join([generator.dump(), *extra])


def cache_key(source: str, description: dict, compiler: str,
              flags: tuple[str, ...]) -> str:
    """Hex digest identifying one compiled library (``description``: JSON-able data naming
    what the library computes, e.g. the MPC's problem structure)."""
    description = {
        "structure": description,
        "casadi": ca.__version__,
        "compiler": _compiler_identity(compiler),
        "flags": list(flags),
        "cpu": _cpu_model() if any("native" in f for f in flags) else platform.machine(),
    }
    digest = hashlib.sha256(json.dumps(description, sort_keys=True).encode())
    digest.update(source.encode())
    return digest.hexdigest()[:24]


class LibrarySource(NamedTuple):
    """One library to build: generated C ``source`` named ``name`` (the file's stem, the
    prefix of its library-wide symbols) and its cache ``key``."""

    source: str
    name: str
    key: str


def compile_estimate_s(sources: list[str], cache_dir: Path) -> float:
    """Seconds compiling ``sources`` concurrently will take, from the last timed build's
    speed in ``cache_dir`` (the largest source sets the time)."""
    try:
        rate = float(json.loads((cache_dir / RATE_FILE).read_text())["bytes_per_s"])
    except (OSError, ValueError, KeyError, TypeError):
        rate = DEFAULT_RATE
    return max((len(s) for s in sources), default=0) / max(rate, 1.0)


def _record_rate(cache_dir: Path, size: int, seconds: float) -> None:
    if seconds > 0:
        tmp = cache_dir / f".{RATE_FILE}.{os.getpid()}"
        tmp.write_text(json.dumps({"bytes_per_s": size / seconds}))
        os.replace(tmp, cache_dir / RATE_FILE)


def compile_libraries(libraries: list[LibrarySource], cache_dir: Path, compiler: str,
                      flags: tuple[str, ...], link: tuple[str, ...] = (), *,
                      on_compile: Callable[[float], None] | None = None) -> list[Path]:
    """Return the cached shared library of each entry, building the missing ones
    concurrently (one compiler process each); ``link``: further inputs of the link (static
    archives such as DAQP's), after the source; ``on_compile(estimate_s)`` is called before
    a build (:func:`compile_estimate_s`).

    Raises
    ------
    SolverError
        If the compiler fails (its stderr is part of the message).
    """
    cache_dir.mkdir(parents=True, exist_ok=True)
    targets = [cache_dir / f"{lib.name}_{lib.key}.so" for lib in libraries]
    missing = [(lib, t) for lib, t in zip(libraries, targets, strict=True) if not t.exists()]
    if not missing:
        return targets
    if on_compile is not None:
        on_compile(compile_estimate_s([lib.source for lib, _ in missing], cache_dir))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=cache_dir, prefix=".build-") as tmp:
        jobs = []
        for lib, target in missing:
            c_file = Path(tmp) / f"{lib.name}.c"
            c_file.write_text(lib.source)
            so_tmp = Path(tmp) / f"{lib.name}.so"
            cmd = [compiler, *flags, str(c_file), *link, "-o", str(so_tmp), "-lm"]
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    text=True)
            jobs.append((lib, target, so_tmp, cmd, proc))
        failures = []
        for _, _, _, cmd, proc in jobs:
            _, stderr = proc.communicate()
            if proc.returncode != 0:
                failures.append(f"{' '.join(cmd)}: {stderr.strip()}")
        if failures:
            raise SolverError("compiling generated C failed (" + "; ".join(failures) + ")")
        for lib, target, so_tmp, _, _ in jobs:
            os.replace(so_tmp, target)  # atomic on one filesystem
            (cache_dir / f"{lib.name}_{lib.key}.c").write_text(lib.source)
    _record_rate(cache_dir, max(len(lib.source) for lib, _ in missing),
                 time.perf_counter() - t0)
    return targets


def build_functions(groups: dict[str, list[ca.Function | CSource]], description: dict,
                    flags: tuple[str, ...], cache_dir: Path | str | None = None, *,
                    link: tuple[str, ...] = (),
                    on_compile: Callable[[float], None] | None = None
                    ) -> tuple[dict[str, CompiledFunction], tuple[Path, ...]] | None:
    """Compile (or load from the cache) each group of Functions as one library.

    Parameters
    ----------
    groups : dict
        Library name → the casadi Functions (and ``CSource`` parts) it holds.
    description : dict
        JSON-able description of what is computed (part of the cache key).
    flags : tuple of str
        Compiler flags (must build a shared library: ``-shared -fPIC``).
    cache_dir : path, optional
        Library cache (default :func:`default_cache_dir`).
    link : tuple of str
        Further inputs of the link (static archives), part of the cache key.
    on_compile : callable, optional
        ``on_compile(estimate_s)`` before libraries are compiled (not when all are cached).

    Returns
    -------
    (functions, libraries) or None
        Every Function by name, bound to its library, and the library paths; None when no
        C compiler is found (the caller falls back to interpreted evaluation).

    Raises
    ------
    SolverError
        If the compiler fails.
    """
    compiler = find_compiler()
    if compiler is None:
        return None
    sources = []
    for name, group in groups.items():
        source = generate_source(group, name)
        sources.append(LibrarySource(source, name,
                                     cache_key(source, description, compiler,
                                               flags + link)))
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    paths = compile_libraries(sources, directory, compiler, flags, link,
                              on_compile=on_compile)
    functions = {part_name(f): CompiledFunction(path, part_name(f), lib.name)
                 for lib, path in zip(sources, paths, strict=True) for f in groups[lib.name]}
    return functions, tuple(paths)


def build_kernel(function: ca.Function, library: str,
                 cache_dir: Path | str | None = None) -> CompiledFunction | None:
    """One small Function as its own library, compiled with :data:`KERNEL_FLAGS`.

    Parameters
    ----------
    function : casadi.Function
    library : str
        Name of the generated C file and library.
    cache_dir : path, optional
        Library cache (default :func:`default_cache_dir`).

    Returns
    -------
    CompiledFunction or None
        None when no C compiler is found (the caller falls back to numpy).
    """
    built = build_functions({library: [function]}, {"kernel": function.name()}, KERNEL_FLAGS,
                            cache_dir)
    return None if built is None else built[0][function.name()]
