"""The adapters shipped in this repository's ``adapters/`` folder, by name.

The experiment runner's registry (:mod:`imatcher_core.experiments.registry`) uses this table for each name no
installed ``imatcher.adapters`` entry point declares, so that a source checkout on ``PYTHONPATH`` (never
``pip install``-ed) finds the same adapters as an installed one. Its order is the runner's order: the first
entry is the default ``--adapter``. ``pyproject.toml`` declares the same table as entry points.
"""

from __future__ import annotations

__all__ = ["BUNDLED"]

#: Adapter name -> module name of the adapters bundled in ``adapters/``.
BUNDLED: dict[str, str] = {
    "dcp": "imatcher_dcp",
    "rpmnet": "imatcher_rpmnet",
    "geotransformer": "imatcher_geotransformer",
    "logdesc": "imatcher_logdesc",
}
