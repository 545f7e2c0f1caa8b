"""The software version, looked up in one place (it is written into every output's provenance)."""

from __future__ import annotations

from functools import cache
from importlib.metadata import PackageNotFoundError, version

DISTRIBUTION = "nlos-rig"


@cache
def package_version() -> str:
    """The installed ``nlos-rig`` version, or ``"unknown"`` when run from a source tree that is not installed."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:
        return "unknown"
