"""``imatcher run``: an upstream script, unmodified, with the matcher of its models swapped.

::

    imatcher run --adapter NAME --matcher imatcher --k 12 -- main.py --exp_name x --eval

runs ``main.py`` as ``python main.py --exp_name x --eval`` would (:func:`run_script`), with every
model of the adapter's construction targets patched as soon as it is built
(:func:`imatcher_core.plugin.construction.patch_on_construction`); one line on stderr per patched
model unless ``--quiet``. An adapter's optional ``RUN_COMPAT`` (a context-manager factory, e.g. shims for
upstream code's incompatibilities with current torch / scipy) wraps the run unless ``--no-compat``, one
line on stderr per thing it changes. The script's own ``state_dict`` checkpoints then hold the iMatcher weights
and its own evaluation runs the patched model; a checkpoint written that way loads back under
``imatcher run`` with the same options.

The last line on stderr says what happened, and the exit status tells it apart:

* the script's own exit status when it ran with its models patched (``0`` on success; ``1`` and its
  traceback when it crashed; ``sys.exit(n)``: ``n``), also when it failed before building one;
* :data:`PATCH_FAILED` (121): the patch of a model the script built raised ("patch failed", with the
  model's class and the cause; the script's traceback above);
* :data:`NOTHING_PATCHED` (120): the script succeeded but built no model the adapter patches, so its
  numbers are upstream's own (``--allow-unpatched``: the script's status, with a warning).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import runpy
import sys
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from ..plugin.construction import patch_on_construction
from ..plugin.provenance import ALLOW_UNTRAINED_ENV
from . import registry
from .argtypes import int_at_least, key_value

__all__ = ["NOTHING_PATCHED", "PATCH_FAILED", "add_arguments", "patch_options", "run", "run_script"]


def _exit_status(code: Any) -> int:
    """The exit status of ``SystemExit(code)``, as the interpreter computes it (a message is printed)."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def _script_traceback(tb: TracebackType | None, script: str) -> TracebackType | None:
    """``tb`` from the script's first frame on (the runner's and runpy's frames dropped)."""
    current = tb
    while current is not None and current.tb_frame.f_code.co_filename != script:
        current = current.tb_next
    return current if current is not None else tb


def run_script(script: str | os.PathLike[str], args: Sequence[str] = (), *, keep_path: bool = False) -> int:
    """Run ``script`` in this process as ``python script *args`` would, and return its exit status.

    ``sys.argv`` is ``[script, *args]`` (the path as given), the script runs as ``__main__`` (its
    ``__file__`` is the path as given: runpy's, not absolute as ``python`` >= 3.9 makes it, so that
    ``sys.argv[0]`` stays exact), ``sys.path[0]`` is its folder (symlinks resolved, as the interpreter
    does), replacing the runner's own first entry (the ``imatcher`` console script's folder, or the
    working directory of ``python -m``), or inserted before it with ``keep_path=True``; ``sys.argv``
    and ``sys.path`` are put back afterwards.
    ``SystemExit`` gives its code (``None``: 0; a message is printed on stderr, 1); an uncaught
    exception goes to ``sys.excepthook`` (the traceback from the script's frames on) and
    gives 1. ``KeyboardInterrupt`` propagates.

    Raises:
        FileNotFoundError: ``script`` is not a file.
    """
    return _run_script(script, args, keep_path=keep_path)[0]


def _run_script(script: str | os.PathLike[str], args: Sequence[str] = (), *,
                keep_path: bool = False) -> tuple[int, str | None]:  # fmt: skip
    """:func:`run_script`, and how the script ended: None (it returned), ``"exit"`` (``SystemExit``), ``"crash"``."""
    path = str(script)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"script {path!r}: no such file")
    saved_argv, saved_path = sys.argv, list(sys.path)
    sys.argv = [path, *args]
    folder = os.path.dirname(os.path.realpath(path))
    if sys.path and not keep_path:
        sys.path[0] = folder
    else:
        sys.path.insert(0, folder)
    try:
        runpy.run_path(path, run_name="__main__")
    except SystemExit as exc:
        return _exit_status(exc.code), "exit"
    except Exception as exc:
        tb = _script_traceback(exc.__traceback__, path)
        sys.excepthook(type(exc), exc.with_traceback(tb), tb)
        return 1, "crash"
    finally:
        sys.argv = saved_argv
        sys.path[:] = saved_path
    return 0, None


def patch_options(k: int | None = None, d: int | None = None, estimator: str | None = None,
                  options: Sequence[tuple[str, Any]] = ()) -> dict[str, Any]:  # fmt: skip
    """The adapter's patch options of ``--k``, ``--d`` (``feature_dim``), ``--estimator`` and ``--option``s.

    Raises:
        ValueError: an option given twice.
    """
    out: dict[str, Any] = {}
    named = [("k", k), ("feature_dim", d), ("estimator", estimator)]
    for key, value in [*((n, v) for n, v in named if v is not None), *options]:
        if key in out:
            raise ValueError(f"matcher option {key!r} given twice")
        out[key] = value
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``imatcher run`` options: adapter, matcher and its options, then ``-- SCRIPT [ARGS...]``."""
    p.epilog = (f"exit status: the script's own (0 on success, 1 with its traceback when it crashed, n for its "
                f"sys.exit(n)); {PATCH_FAILED} when patching a model it built raised (patch failed); {NOTHING_PATCHED} "
                "when it succeeded without building a model the adapter patches (nothing patched; --allow-unpatched: "
                "the script's status). The last line on stderr says which.")
    p.usage = ("imatcher run --adapter NAME [--matcher M] [--k K] [--d D] [-o KEY=VALUE ...] [--quiet] "
               "[--allow-unpatched] [--allow-untrained] -- SCRIPT [ARGS]")
    p.add_argument("--adapter", required=True, choices=registry.adapter_names(), help="the baseline the script builds")
    p.add_argument("--matcher", default="imatcher", help="imatcher (default), sinkhorn, ... (the adapter's matchers)")
    p.add_argument("--k", type=int_at_least(1), default=None, help="iMatcher graph neighbours k")
    p.add_argument("--d", type=int_at_least(1), default=None, help="iMatcher feature width d (feature_dim)")
    p.add_argument("--estimator", choices=("default", "mutual_top1", "native"), default=None,
                   help="evaluation pose, for adapters with an estimator option (their README)")  # fmt: skip
    p.add_argument("-o", "--option", type=key_value, action="append", default=[], metavar="KEY=VALUE",
                   help="any other option of the adapter's patch(), e.g. -o preset=tudl -o verify=False")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no line on stderr per patched model")
    p.add_argument("--allow-unpatched", action="store_true",
                   help=f"exit with the script's status even when it built no model the adapter patches (default: "
                        f"{NOTHING_PATCHED}, an error)")  # fmt: skip
    p.add_argument("--allow-untrained", action="store_true",
                   help="evaluate the matcher although a checkpoint without its weights was loaded (an upstream "
                        "checkpoint: the matcher as initialised, to fine-tune it); default: that raises")  # fmt: skip
    p.add_argument("--no-compat", action="store_true",
                   help="do not apply the adapter's compatibility shims for the upstream code (its RUN_COMPAT, e.g. "
                   "old torch / scipy calls)")  # fmt: skip
    p.add_argument("script", help="the script, run as `python SCRIPT ARGS` would run it")
    p.add_argument("script_args", nargs=argparse.REMAINDER, help="the script's own arguments")


#: Exit status of ``imatcher run`` when the script succeeded but built no model the adapter patches.
NOTHING_PATCHED = 120
#: Exit status of ``imatcher run`` when patching a model the script built raised.
PATCH_FAILED = 121


def run(args: argparse.Namespace) -> int:
    """Run ``args.script`` with ``args.adapter``'s models patched as they are built.

    Returns:
        The script's exit status; :data:`PATCH_FAILED` when patching a model it built raised;
        :data:`NOTHING_PATCHED` when it succeeded without building a model the adapter patches
        (unless ``--allow-unpatched``): its numbers are then upstream's own, not the matcher's asked for.
    """
    adapter = registry.get_adapter(args.adapter)
    options = patch_options(args.k, args.d, args.estimator, args.option)
    if not Path(args.script).is_file():
        raise FileNotFoundError(f"script {args.script!r}: no such file")

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    saved = os.environ.get(ALLOW_UNTRAINED_ENV)
    if args.allow_untrained:
        os.environ[ALLOW_UNTRAINED_ENV] = "1"
    compat = getattr(adapter, "RUN_COMPAT", None)
    shims = compat() if compat is not None and not getattr(args, "no_compat", False) else contextlib.nullcontext([])
    try:
        with shims as changed, patch_on_construction(adapter, args.matcher, log=None if args.quiet else log,
                                                     **options) as hook:  # fmt: skip
            if not args.quiet:
                for line in changed or ():
                    log(f"imatcher run: compatibility shim: {line}")
            status, ending = _run_script(args.script, args.script_args)
    finally:
        if args.allow_untrained:
            if saved is None:
                os.environ.pop(ALLOW_UNTRAINED_ENV, None)
            else:
                os.environ[ALLOW_UNTRAINED_ENV] = saved
    sys.stdout.flush()
    return _report(args, hook, status, ending, log)


def _report(args: argparse.Namespace, hook: Any, status: int, ending: str | None, log: Any) -> int:
    """The last line on stderr (what happened) and the exit status of :func:`run`."""
    built, name = hook.patched_classes, hook.adapter.name
    how = {"crash": f"crashed (exit status {status}; its traceback above)",
           "exit": f"exited with status {status}"}.get(ending or "", f"ended with status {status}")  # fmt: skip
    if hook.patch_failures:
        cls, err = hook.patch_failures[0]
        cause = " ".join(f"{type(err).__name__}: {err}".split())[:300]
        log(f"imatcher run: error: patch failed: {name} raised patching the {cls} the script built ({cause}); "
            f"the script {how}")  # fmt: skip
        return PATCH_FAILED
    if built:
        counts = {c: built.count(c) for c in dict.fromkeys(built)}
        shown = ", ".join(f"{c}" + (f" x{n}" if n > 1 else "") for c, n in counts.items())
        log(f"imatcher run: patched {len(built)} model(s) with {name} (matcher={args.matcher!r}): {shown}"
            + ("" if status == 0 and ending != "crash" else f"; the script {how}"))  # fmt: skip
        return status
    if status != 0 or ending == "crash":
        log(f"imatcher run: the script {how} before building a model that {name} patches")
        return status
    targets = ", ".join(hook.adapter.construction_targets)
    log(f"imatcher run: {'warning' if args.allow_unpatched else 'error'}: the script built no model that "
        f"{name} patches (its targets: {targets}), so nothing ran with matcher={args.matcher!r}; "
        f"check --adapter{'' if args.allow_unpatched else ' (--allow-unpatched to accept this)'}")
    return status if args.allow_unpatched else NOTHING_PATCHED
