"""Helpers shared by the command modules: the data root, JSON output, consoles."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from rich.console import Console

from kneeaan.errors import ConfigError, allowed_values

stderr_console = Console(stderr=True)


def show_path(label: str, path: object) -> None:
    """``label: path`` on stderr, soft-wrapped: rich would otherwise break a path longer
    than the console (80 columns without a terminal) inside its name, and a path split over
    two lines cannot be copied; the terminal wraps it instead."""
    stderr_console.print(f"[bold]{label}:[/] {path}", soft_wrap=True)


class _AppState:
    """Process-wide CLI state: the data root (set by the root callback) and whether the
    command has printed its JSON object (then an error prints no second one)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget the previous command's state (``main`` may run several times in-process)."""
        self._home: str | None = None
        self.emitted = False

    def set_home(self, home: str | None) -> None:
        self._home = home

    @property
    def home(self) -> Path:
        """The data root: ``--home``, else ``$KNEEAAN_HOME``, else the current directory.

        Raises
        ------
        ConfigError
            It exists and is not a directory.
        """
        if self._home is not None:
            source, raw = "--home", self._home
        elif os.environ.get("KNEEAAN_HOME"):
            source, raw = "$KNEEAAN_HOME", os.environ["KNEEAAN_HOME"]
        else:
            source, raw = "the current directory", os.getcwd()
        path = Path(raw).expanduser().resolve()
        if path.exists() and not path.is_dir():
            raise ConfigError(f"{source} {path}: exists and is not a directory (the data "
                              "root must be one)")
        return path


app_state = _AppState()


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "model_dump"):
        return _jsonable(obj.model_dump(mode="json"))
    return obj


def emit_json(obj) -> None:
    """Print one JSON object on stdout and nothing else (the ``--json`` contract)."""
    print(json.dumps(_jsonable(obj), indent=2, sort_keys=False), flush=True)
    app_state.emitted = True


def choice_option(default, *names: str, allowed: tuple[str, ...], help: str):
    """A ``typer.Option`` taking one of ``allowed`` in any case (``AAN`` is ``aan``, ``ea``
    is ``EA``); the command receives the canonical spelling."""
    import typer

    canonical = {value.lower(): value for value in allowed}

    def canon(value):
        if value is None:
            return None
        try:
            return canonical[value.strip().lower()]
        except KeyError:
            raise typer.BadParameter(f"allowed values are {allowed_values(allowed)} (any "
                                     f"case), but got {value!r}") from None

    return typer.Option(default, *names, callback=canon, metavar="|".join(allowed),
                        help=help)


def examples(*lines: str) -> str:
    """The ``Examples`` epilog of a command's ``--help`` (one command per line)."""
    return "Examples:\n\n" + "\n\n".join(f"  {line}" for line in lines)
