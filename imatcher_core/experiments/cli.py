"""The ``imatcher`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; this file only wires them together.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("imatcher_core.experiments.bench", "time and memory of IMatcher against the Sinkhorn layers"),
    "train": ("imatcher_core.experiments.train", "train a patched DCP/RPMNet with the gap loss"),
    "compare": ("imatcher_core.experiments.compare", "A/B: Sinkhorn vs iMatcher on the same model, data and seed"),
    "data-stats": ("imatcher_core.experiments.data_stats", "share of points the gap loss labels matched, per radius"),
}


def build_parser() -> argparse.ArgumentParser:
    """The ``imatcher`` parser with one subparser per shipped subcommand."""
    parser = argparse.ArgumentParser(
        prog="imatcher",
        description="iMatcher, a learned matcher for point cloud registration: benchmark it, train a "
        "patched DCP/RPMNet, or run a Sinkhorn vs iMatcher A/B comparison.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:  # a subcommand whose module is not shipped yet
            if err.name != module_name:
                raise
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``imatcher`` console script: parse ``argv`` and run the subcommand; returns its exit status."""
    args = build_parser().parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
