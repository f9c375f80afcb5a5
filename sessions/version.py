"""The installed version of bbw, as files, the API and the command line report it."""

from __future__ import annotations

from functools import cache
from importlib.metadata import PackageNotFoundError, version

__all__ = ["package_version"]


@cache  # the installed metadata is parsed once: ~1 ms a call, and every file written asks
def package_version() -> str:
    """Installed version of bbw (``"0+unknown"`` when run from a source tree)."""
    try:
        return version("bbw")
    except PackageNotFoundError:
        return "0+unknown"
