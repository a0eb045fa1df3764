"""Helpers shared by the command modules: the data root, JSON output, consoles."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from rich.console import Console

stderr_console = Console(stderr=True)


class _AppState:
    """Process-wide CLI state set by the root callback (the data root)."""

    def __init__(self) -> None:
        self._home: str | None = None

    def set_home(self, home: str | None) -> None:
        self._home = home

    @property
    def home(self) -> Path:
        """The data root: ``--home``, else ``$KNEEAAN_HOME``, else the current directory."""
        raw = self._home or os.environ.get("KNEEAAN_HOME") or os.getcwd()
        return Path(raw).expanduser().resolve()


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
    print(json.dumps(_jsonable(obj), indent=2, sort_keys=False))
