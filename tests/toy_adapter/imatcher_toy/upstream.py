"""Access to the baseline's code: here an importable package, ``toy_baseline``."""

from __future__ import annotations

from types import ModuleType


def baseline() -> ModuleType:
    """The baseline's module (imported on first use, as an adapter imports its upstream lazily)."""
    import toy_baseline

    return toy_baseline
