"""One helper for optional heavy dependencies: a missing one becomes an error naming the install."""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import MissingDependencyError


def require_package(module: str, package: str | None = None, extra: str | None = None) -> ModuleType:
    """Import ``module`` or raise MissingDependencyError naming the pip command."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingDependencyError(package or module, extra) from err
