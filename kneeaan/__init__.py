"""kneeaan: real-time assist-as-needed MPC control for knee exoskeletons."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kneeaan")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
