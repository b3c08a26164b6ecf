"""The one exception raised for malformed dataset files."""

from __future__ import annotations

from pathlib import Path

__all__ = ["DatasetFormatError", "format_error"]


class DatasetFormatError(ValueError):
    """A dataset file is missing, unreadable or does not have the expected layout.

    The message always names the offending file and, where there is one, the key, field or
    element that is wrong.
    """


def format_error(path: str | Path, what: str, field: str | None = None) -> DatasetFormatError:
    """Build a :class:`DatasetFormatError` whose message names ``path`` (and ``field``).

    Args:
        path: the file (or folder) that is malformed.
        what: what is wrong with it.
        field: the key, field or element concerned, if any.
    """
    where = f"{path}" if field is None else f"{path} [{field}]"
    return DatasetFormatError(f"{where}: {what}")
