"""The installed package's version (PEP 440), read from its metadata."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("jaxyield")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
