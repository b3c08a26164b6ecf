"""Field validators shared by the dataset loaders: one helper per kind of value.

Every helper raises :class:`~imatcher_core.data.errors.DatasetFormatError` through
:func:`~imatcher_core.data.errors.format_error`, so the message names the file, the key and the index
(``field``). Helpers that check many items at once take ``field_of(i)``, a function building the
field text of item ``i``; it is only called on failure, so the happy path formats no strings.

Kinds: JSON numbers (:func:`json_number`, :func:`json_numbers`, :func:`json_number_rows`), rotations
(:func:`check_rotations`), rigid transforms (:func:`check_rigid_transforms`), pinhole intrinsics
(:func:`check_intrinsics`), numeric array dtypes (:func:`check_numeric_dtype`), point arrays
(:func:`check_points`) and integer labels (:func:`check_labels`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..gt_rotation import ROTATION_TOLERANCE, RotationProjectedWarning, RotationRepair, repair_rotations
from .errors import format_error

__all__ = [
    "ROTATION_TOL",
    "check_intrinsics",
    "check_labels",
    "check_numeric_dtype",
    "check_points",
    "check_rigid_transforms",
    "check_rotations",
    "json_number",
    "json_number_rows",
    "json_numbers",
]

ROTATION_TOL = ROTATION_TOLERANCE
"""Largest accepted ``|R^T R - I|`` entry: :data:`imatcher_core.gt_rotation.ROTATION_TOLERANCE`.

Real annotations are rounded (BOP19 TUD-L test poses: up to 7.8e-3; files with 8 digits: ~1e-8;
MVP-RG float32: ~1e-7). Up to this bound a matrix is replaced by the nearest rotation, with one
warning per file (:func:`check_rotations`); beyond it, and any reflection, it is refused.
"""

_NUMBER_TYPES = frozenset((int, float))
FieldOf = Callable[[int], str]


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def json_number(
    value: Any,
    path: str | Path,
    field: str,
    *,
    integer: bool = False,
    minimum: float | None = None,
    positive: bool = False,
) -> float:
    """A single JSON number (not a string, bool, null or NaN/inf).

    Args:
        value: the parsed JSON value.
        path: the file it was read from.
        field: key and index, for the message.
        integer: require a JSON integer (``3``, not ``3.0``).
        minimum: smallest accepted value, if any.
        positive: require a value > 0.

    Returns:
        ``value`` (an ``int`` when ``integer``, else a ``float``).
    """
    kind = type(value)
    if integer:
        if kind is not int:
            raise format_error(path, f"expected an integer, got {_describe(value)}", field)
    elif kind not in _NUMBER_TYPES:
        raise format_error(path, f"expected a number, got {_describe(value)}", field)
    else:
        try:
            value = float(value)
        except OverflowError:
            raise format_error(path, f"number out of range: {_describe(value)}", field) from None
        if not math.isfinite(value):
            raise format_error(path, f"expected a finite number, got {value}", field)
    if positive and not value > 0:
        raise format_error(path, f"must be > 0, got {value}", field)
    if minimum is not None and value < minimum:
        raise format_error(path, f"must be >= {minimum:g}, got {value}", field)
    return value


def json_numbers(value: Any, size: int, path: str | Path, field: str) -> np.ndarray:
    """A flat JSON list of exactly ``size`` finite numbers, as a float64 array.

    Args:
        value: the parsed JSON value.
        size: required length.
        path: the file it was read from.
        field: key and index, for the message.

    Returns:
        :math:`(size,)` float64 array.
    """
    if type(value) is not list:
        raise format_error(path, f"expected a list of {size} numbers, got {_describe(value)}", field)
    if len(value) != size:
        raise format_error(path, f"expected {size} numbers, got {len(value)}", field)
    if not _NUMBER_TYPES.issuperset(map(type, value)):
        bad = next(v for v in value if type(v) not in _NUMBER_TYPES)
        raise format_error(path, f"expected {size} numbers, found {_describe(bad)}", field)
    try:
        arr = np.array(value, dtype=np.float64)
    except OverflowError:
        raise format_error(path, "number out of range", field) from None
    if not np.isfinite(arr).all():
        raise format_error(path, f"expected {size} finite numbers, got {_describe(value)}", field)
    return arr


def json_number_rows(values: list[Any], size: int, path: str | Path, field_of: FieldOf) -> np.ndarray:
    """Many JSON lists of ``size`` finite numbers at once (vectorised; see :func:`json_numbers`).

    Args:
        values: the parsed JSON values, one per item.
        size: required length of each.
        path: the file they were read from.
        field_of: ``field_of(i)`` is the key and index of ``values[i]``, for the message.

    Returns:
        :math:`(len(values), size)` float64 array.
    """
    ok = all(type(v) is list and len(v) == size for v in values)
    if ok:
        flat = [x for v in values for x in v]
        ok = _NUMBER_TYPES.issuperset(map(type, flat))
    if ok:
        try:
            arr = np.array(flat, dtype=np.float64).reshape(len(values), size)
        except OverflowError:
            ok = False
    if ok:
        finite = np.isfinite(arr).all(axis=1)
        if finite.all():
            return arr
    for i, v in enumerate(values):  # slow path: find and describe the first bad row
        json_numbers(v, size, path, field_of(i))
    raise AssertionError("unreachable")  # pragma: no cover


def check_rotations(
    rots: np.ndarray, path: str | Path, field_of: FieldOf, tol: float = ROTATION_TOL
) -> tuple[np.ndarray, RotationRepair | None]:
    """Each of the :math:`(M, 3, 3)` finite ``rots`` is a rotation, as published: near ones projected.

    The rule of :func:`imatcher_core.gt_rotation.repair_rotations`: matrices orthonormal to float64
    precision (1e-6) are kept, those within ``tol`` replaced by the nearest rotation (SVD, det +1)
    with one :class:`~imatcher_core.gt_rotation.RotationProjectedWarning` for the file (how many, the
    largest error), and the first that is a reflection or beyond ``tol`` raises, naming the item.

    Args:
        rots: :math:`(M, 3, 3)` finite matrices.
        path: the file they were read from.
        field_of: ``field_of(i)`` is the key and index of ``rots[i]``, for the message.
        tol: accepted deviation (see :data:`ROTATION_TOL`).

    Returns:
        ``(rotations, repair)``: :math:`(M, 3, 3)` float64 rotations (``rots`` itself when none was
        projected) and what was found (None for ``M = 0``), for the caller's statistics.
    """
    if len(rots) == 0:
        return rots, None
    repair = repair_rotations(torch.from_numpy(np.asarray(rots, dtype=np.float64)), tol=tol)
    refused = repair.refused.numpy()
    if refused.any():
        i = int(np.argmax(refused))
        raise format_error(path, repair.reason(i, tol), field_of(i))
    if not bool(repair.projected.any()):
        return rots, repair
    warnings.warn(repair.summary(str(path)), RotationProjectedWarning, stacklevel=2)
    return repair.rotations.numpy(), repair


def check_rigid_transforms(
    transforms: np.ndarray, path: str | Path, field_of: FieldOf, tol: float = ROTATION_TOL
) -> tuple[np.ndarray, RotationRepair | None]:
    """Each of the :math:`(M, 4, 4)` or :math:`(M, 3, 4)` ``transforms`` is finite and rigid, as published.

    The 3x3 block must be a rotation (:func:`check_rotations`: near ones projected, one warning for
    the file) and a 4th row, when present, ``0 0 0 1`` (within ``tol``).

    Args:
        transforms: the matrices.
        path: the file they were read from.
        field_of: ``field_of(i)`` is the key and index of ``transforms[i]``, for the message.
        tol: accepted deviation.

    Returns:
        ``(transforms, repair)``: float64 transforms with the projected rotation blocks replaced, and
        what :func:`check_rotations` found.
    """
    t = np.asarray(transforms, dtype=np.float64)
    finite = np.isfinite(t).reshape(len(t), -1).all(axis=1)
    if not finite.all():
        raise format_error(path, "non-finite entries (NaN or inf)", field_of(int(np.argmin(finite))))
    if t.shape[1] == 4:
        last = np.abs(t[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) > tol
        if last.any():
            i = int(np.argmax(last))
            raise format_error(path, f"last row must be 0 0 0 1, got {t[i, 3].tolist()}", field_of(i))
    rots, repair = check_rotations(t[:, :3, :3], path, field_of, tol)
    if repair is not None and bool(repair.projected.any()):
        t = t.copy()
        t[:, :3, :3] = rots
    return t, repair


def check_intrinsics(k: np.ndarray, path: str | Path, field: str) -> np.ndarray:
    """A finite pinhole matrix ``[fx 0 cx; 0 fy cy; 0 0 1]`` with ``fx, fy > 0`` (row-major 9 or 3x3).

    Args:
        k: the matrix (already checked to hold 9 numbers).
        path: the file it was read from.
        field: key and index, for the message.

    Returns:
        :math:`(3, 3)` float64 matrix.
    """
    m = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if not np.isfinite(m).all():
        raise format_error(path, "non-finite camera intrinsics", field)
    if not (m[0, 0] > 0 and m[1, 1] > 0):
        raise format_error(path, f"focal lengths must be > 0, got fx={m[0, 0]:g}, fy={m[1, 1]:g}", field)
    if m[0, 1] != 0 or m[1, 0] != 0 or m[2, 0] != 0 or m[2, 1] != 0 or m[2, 2] != 1:
        raise format_error(path, f"expected [fx, 0, cx, 0, fy, cy, 0, 0, 1], got {m.reshape(-1).tolist()}", field)
    return m


def check_numeric_dtype(dtype: np.dtype, path: str | Path, field: str) -> None:
    """An array dtype is a real number type (float, signed or unsigned int; not bool, string, complex).

    Args:
        dtype: the (h5 or numpy) dtype.
        path: the file it was read from.
        field: key, for the message.
    """
    if np.dtype(dtype).kind not in "fiu":
        raise format_error(path, f"expected a numeric dataset, got dtype {dtype}", field)


def check_points(points: np.ndarray, path: str | Path, field: str) -> np.ndarray:
    """A non-empty :math:`(N, 3)` array of finite numbers, as float64.

    Args:
        points: the array read from the file.
        path: the file it was read from.
        field: key and index, for the message.

    Returns:
        :math:`(N, 3)` float64 array.
    """
    arr = np.asarray(points)
    check_numeric_dtype(arr.dtype, path, field)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise format_error(path, f"expected points of shape (N, 3), got {arr.shape}", field)
    if arr.shape[0] == 0:
        raise format_error(path, "no points (N = 0)", field)
    arr = arr.astype(np.float64)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise format_error(path, f"non-finite coordinates (first at point {i}: {arr[i].tolist()})", field)
    return arr


def check_labels(labels: np.ndarray, path: str | Path, field_of: FieldOf) -> np.ndarray:
    """A 1-D array of finite, non-negative integer labels (stored as ints or integral floats), as int64.

    Args:
        labels: :math:`(N,)` the values.
        path: the file they were read from.
        field_of: ``field_of(i)`` is the key and index of ``labels[i]``, for the message.

    Returns:
        :math:`(N,)` int64 array.
    """
    arr = np.asarray(labels)
    if arr.dtype.kind in "iu":
        bad = arr < 0
    else:
        arr = arr.astype(np.float64)
        bad = ~np.isfinite(arr) | (arr < 0) | (arr != np.round(arr))
    if bad.any():
        i = int(np.argmax(bad))
        raise format_error(path, f"expected a non-negative integer label, got {arr[i]}", field_of(i))
    return arr.astype(np.int64)
