"""The one version string of the package (``pyproject.toml``), for the API, health and CLI."""

from __future__ import annotations

from functools import cache
from importlib.metadata import PackageNotFoundError, version


@cache
def package_version() -> str:
    try:
        return version("trirod")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"
