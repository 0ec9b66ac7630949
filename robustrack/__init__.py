"""robustrack: robust output-feedback linearisation of a 2-DOF arm with an augmented UKF in the loop."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("robustrack")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
