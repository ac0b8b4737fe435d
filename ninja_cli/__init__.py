"""RoboNinja: learning an adaptive cutting policy for multi-material objects."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("roboninja")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
