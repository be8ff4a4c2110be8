"""The installed package's version (from its metadata), for file headers and model files."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("agbr-rerun")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.0.0+unknown"
