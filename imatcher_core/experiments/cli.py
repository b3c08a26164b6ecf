"""The ``imatcher`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; this file only wires them together.

Errors: a bad option is argparse's one-line usage error (exit status 2, before anything runs); an
error while running prints as one line, ``imatcher <command>: error: <message>``, without a
traceback (exit status 1). ``--debug`` (before or after the subcommand) or ``IMATCHER_DEBUG=1``
lets the exception propagate with its traceback instead. ``KeyboardInterrupt`` always propagates.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("imatcher_core.experiments.bench.matcher", "time and memory of IMatcher against the Sinkhorn layers"),
    "train": ("imatcher_core.experiments.train.command", "train a patched baseline (gap loss, or its own)"),
    "compare": ("imatcher_core.experiments.compare.command",
                "A/B: Sinkhorn vs iMatcher on the same model, data and seed"),
    "data-stats": ("imatcher_core.experiments.datasets.stats",
                   "share of points the gap loss labels matched, per radius"),
    "run": ("imatcher_core.experiments.run", "run an upstream script unmodified, its models' matcher swapped"),
    "register": ("imatcher_core.inference.cli_register", "register your own point clouds with a trained model"),
}


def build_parser() -> argparse.ArgumentParser:
    """The ``imatcher`` parser with one subparser per shipped subcommand."""
    parser = argparse.ArgumentParser(
        prog="imatcher",
        description="iMatcher, a learned matcher for point cloud registration: benchmark it, train a "
        "patched baseline, run a Sinkhorn vs iMatcher A/B comparison, run an upstream script with "
        "the matcher swapped, or register your own clouds with a trained model.",
    )
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (or IMATCHER_DEBUG=1)")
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
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error (or IMATCHER_DEBUG=1)")  # fmt: skip
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``imatcher`` console script: parse ``argv`` and run the subcommand; returns its exit status."""
    args = build_parser().parse_args(argv)
    debug = bool(getattr(args, "debug", False)) or os.environ.get("IMATCHER_DEBUG", "") not in ("", "0")
    try:
        return int(args._run(args) or 0)
    except Exception as err:
        if debug:
            raise
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"imatcher {args.command}: error: {message} (--debug or IMATCHER_DEBUG=1 shows the traceback)",
              file=sys.stderr)  # fmt: skip
        return 1


if __name__ == "__main__":
    sys.exit(main())
