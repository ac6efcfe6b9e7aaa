"""magsphere: online three-axis magnetometer calibration service for vehicles."""

from importlib.metadata import PackageNotFoundError, version

try:  # single source: the installed package's metadata (pyproject's version)
    __version__ = version("magsphere")
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
