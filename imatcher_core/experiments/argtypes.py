"""Argument types of the ``imatcher`` command that check range and type while parsing.

Each factory returns an ``argparse`` ``type=`` callable; a bad value becomes argparse's usual
one-line ``error: argument --epochs: ...`` (exit status 2) before anything runs.
"""

from __future__ import annotations

import argparse
import ast
import math
from collections.abc import Callable
from typing import Any

__all__ = ["MAX_SEED", "float_in", "int_at_least", "int_list_at_least", "key_value", "seed_value"]

#: The largest training seed: numpy's legacy global stream takes seeds below 2**32, and every seed of a
#: run feeds it (``seed_everything``).
MAX_SEED = 2**32 - 1


def int_at_least(low: int) -> Callable[[str], int]:
    """An integer ``>= low`` (``int_at_least(1)``: a positive count)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def seed_value(text: str) -> int:
    """A training seed: an integer in ``[0, MAX_SEED]``."""
    value = int_at_least(0)(text)
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer <= {MAX_SEED} (2**32 - 1), got {value}")
    return value


seed_value.__name__ = "seed"


def int_list_at_least(low: int) -> Callable[[str], list[int]]:
    """A comma-separated, non-empty list of integers ``>= low``."""
    one = int_at_least(low)

    def parse(text: str) -> list[int]:
        values = [one(x.strip()) for x in text.split(",") if x.strip()]
        if not values:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of integers >= {low}, got {text!r}")
        return values

    parse.__name__ = f"list of integers >= {low}"
    return parse


def float_in(low: float | None = None, high: float | None = None, *, low_open: bool = True,
             high_open: bool = False) -> Callable[[str], float]:  # fmt: skip
    """A finite float in the interval from ``low`` to ``high`` (open or closed at each end; None: unbounded)."""
    left = "-inf" if low is None else f"{low:g}"
    right = "inf" if high is None else f"{high:g}"
    interval = f"{'(' if low_open or low is None else '['}{left}, {right}{')' if high_open or high is None else ']'}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number in {interval}, got {text}")
        below = low is not None and (value <= low if low_open else value < low)
        above = high is not None and (value >= high if high_open else value > high)
        if below or above:
            raise argparse.ArgumentTypeError(f"must be in {interval}, got {value:g}")
        return value

    parse.__name__ = f"number in {interval}"
    return parse


def key_value(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` as ``(key, value)``.

    The value is a Python literal (``12``, ``True``, ``None``, ``'a'``), ``torch.<dtype>``
    (``torch.float32``) as that dtype, or else the text itself.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE with KEY a Python name, got {text!r}")
    raw = raw.strip()
    if raw.startswith("torch."):
        import torch

        value = getattr(torch, raw[len("torch."):], None)
        if not isinstance(value, torch.dtype):
            raise argparse.ArgumentTypeError(f"{raw!r} is not a torch dtype")
        return key, value
    try:
        return key, ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return key, raw
