"""Read a point cloud file of any common format, and a 4×4 transform file.

Formats (by suffix, case-insensitive):

* ``.ply``: ASCII and binary (little / big endian), through :func:`imatcher_core.data.read_ply`; its
  ``nx, ny, nz`` vertex properties are kept as normals.
* ``.pcd``: PCL's format, ``DATA ascii`` and ``DATA binary`` (``binary_compressed`` is refused with a hint);
  ``normal_x, normal_y, normal_z`` fields are kept as normals.
* ``.npy``: an :math:`(N, C)` array, ``C >= 3`` (the first three columns are x, y, z; ``C >= 6``: columns
  3-5 are kept as normals only when they are unit vectors).
* ``.npz``: the array under ``points`` / ``xyz`` / ``pcd`` / ``pc`` / ``cloud`` (else the only array), normals
  under ``normals`` when present.
* ``.xyz`` / ``.txt`` / ``.csv``: one point a line, whitespace or comma separated, the first three columns
  x, y, z; lines starting with ``#`` and a non-numeric header line are skipped.
* ``.bin``: a KITTI velodyne scan, float32 ``x, y, z, reflectance`` records.

Every problem (missing or empty file, unknown format, unreadable content, NaN / Inf coordinates) raises
:class:`~imatcher_core.data.DatasetFormatError` (a ``ValueError``) whose message starts with the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.errors import DatasetFormatError, format_error

__all__ = ["CLOUD_SUFFIXES", "Cloud", "read_cloud", "read_transform"]

#: The suffixes :func:`read_cloud` reads.
CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".npz", ".xyz", ".txt", ".csv", ".bin")
_NPZ_KEYS = ("points", "xyz", "pcd", "pc", "cloud")
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


@dataclass
class Cloud:
    """A point cloud read from a file.

    Attributes:
        points: :math:`(N, 3)` float64 coordinates.
        normals: :math:`(N, 3)` float64 normals stored in the file, or None.
        path: the file (None for a cloud given as an array).
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    path: Path | None = None


def _check_file(path: Path) -> None:
    if not path.exists():
        raise format_error(path, "no such file")
    if path.is_dir():
        raise format_error(path, "a folder, not a point cloud file")
    if path.stat().st_size == 0:
        raise format_error(path, "empty file (0 bytes)")


def _finish(path: Path, points: np.ndarray, normals: np.ndarray | None = None) -> Cloud:
    """Checks shared by every format: (N, 3), at least one point, finite coordinates."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise format_error(path, f"expected (N, 3) coordinates, got shape {tuple(points.shape)}")
    if len(points) == 0:
        raise format_error(path, "no points")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise format_error(path, f"{int(bad.sum())} point(s) with NaN or Inf coordinates (the first: row "
                           f"{int(np.argmax(bad))}); remove them first")  # fmt: skip
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape or not np.isfinite(normals).all():
            normals = None  # unusable normals: estimated later where the model needs them
    return Cloud(points, normals, path)


def _read_ply(path: Path) -> Cloud:
    from ..data.ply import read_ply

    mesh = read_ply(path)
    return _finish(path, mesh.vertices, mesh.normals)


def _pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The header fields of a PCD file and the byte offset of its data."""
    fields: dict[str, list[str]] = {}
    pos = 0
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            return fields, pos
    raise format_error(path, "not a PCD file (no DATA line in its header)", "header")


def _read_pcd(path: Path) -> Cloud:
    raw = path.read_bytes()
    head, start = _pcd_header(path, raw)
    names = head.get("FIELDS", [])
    if not all(k in names for k in "xyz"):
        raise format_error(path, f"no x, y, z fields (FIELDS {' '.join(names)})", "header")
    count = len(names)
    sizes = [int(s) for s in head.get("SIZE", ["4"] * count)]
    types = head.get("TYPE", ["F"] * count)
    counts = [int(c) for c in head.get("COUNT", ["1"] * count)]
    points = int(head.get("POINTS", [str(int(head.get("WIDTH", ["0"])[0]) * int(head.get("HEIGHT", ["1"])[0]))])[0])
    kind = head["DATA"][0].lower() if head["DATA"] else ""
    if not (len(sizes) == len(types) == len(counts) == count):
        raise format_error(path, "FIELDS, SIZE, TYPE and COUNT have different lengths", "header")
    if kind == "ascii":
        text = raw[start:].decode("ascii", errors="replace").split()
        width = sum(counts)
        if len(text) < points * width:
            raise format_error(path, f"{points} points announced, {len(text) // max(width, 1)} found", "DATA ascii")
        table = np.asarray(text[: points * width], dtype=np.float64).reshape(points, width)
        cols = {n: table[:, sum(counts[:i])] for i, n in enumerate(names)}
    elif kind == "binary":
        try:
            dtype = np.dtype([(f"{n}_{i}", "<" + _PCD_TYPES[(t.upper(), s)], (c,))
                              for i, (n, t, s, c) in enumerate(zip(names, types, sizes, counts))])  # fmt: skip
        except KeyError:
            raise format_error(path, f"unsupported field types {types} / sizes {sizes}", "header") from None
        if len(raw) - start < points * dtype.itemsize:
            raise format_error(path, f"truncated: {points} points of {dtype.itemsize} bytes announced", "DATA binary")
        rec = np.frombuffer(raw, dtype=dtype, count=points, offset=start)
        cols = {n: rec[f"{n}_{i}"][:, 0].astype(np.float64) for i, n in enumerate(names)}
    else:
        raise format_error(path, f"PCD 'DATA {kind}' is not supported (ascii and binary are; convert it, e.g. "
                           "with pcl_convert_pcd_ascii_binary)", "header")  # fmt: skip
    xyz = np.stack([cols[k] for k in "xyz"], axis=1)
    keep = np.isfinite(xyz).all(axis=1)  # organised clouds mark missing returns with NaN
    normals = None
    if all(f"normal_{k}" in cols for k in "xyz"):
        normals = np.stack([cols[f"normal_{k}"] for k in "xyz"], axis=1)[keep]
    return _finish(path, xyz[keep] if head.get("HEIGHT", ["1"])[0] != "1" else xyz, normals)


def _columns(path: Path, table: np.ndarray) -> Cloud:
    if table.ndim != 2 or table.shape[1] < 3:
        raise format_error(path, f"expected an (N, 3) or (N, C >= 3) array, got shape {tuple(table.shape)}")
    normals = table[:, 3:6] if table.shape[1] >= 6 else None
    if normals is not None and not np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3):
        normals = None  # colours or other columns, not unit normals
    return _finish(path, table[:, :3], normals)


def _read_npy(path: Path) -> Cloud:
    try:
        table = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        raise format_error(path, f"not a readable .npy array ({' '.join(str(err).split())[:120]})") from None
    return _columns(path, np.asarray(table, dtype=np.float64))


def _read_npz(path: Path) -> Cloud:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (ValueError, OSError) as err:
        raise format_error(path, f"not a readable .npz archive ({' '.join(str(err).split())[:120]})") from None
    key = next((k for k in _NPZ_KEYS if k in arrays), None)
    if key is None and len(arrays) == 1:
        key = next(iter(arrays))
    if key is None:
        raise format_error(path, f"no point array: expected one of {list(_NPZ_KEYS)} (or a single array), found "
                           f"{sorted(arrays)}")  # fmt: skip
    cloud = _columns(path, np.asarray(arrays[key], dtype=np.float64))
    if "normals" in arrays:
        cloud = _finish(path, cloud.points, np.asarray(arrays["normals"], dtype=np.float64))
    return cloud


def _read_text(path: Path) -> Cloud:
    rows = []
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            rows.append([float(v) for v in parts[:3]])
        except ValueError:
            if rows:  # a header line is allowed first only
                raise format_error(path, f"line {number} is not numeric: {line[:60]!r}") from None
            continue
        if len(rows[-1]) < 3:
            raise format_error(path, f"line {number} has {len(rows[-1])} column(s), x, y, z need 3")
    return _finish(path, np.asarray(rows, dtype=np.float64).reshape(-1, 3))


def _read_bin(path: Path) -> Cloud:
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise format_error(path, f"not a KITTI scan: {path.stat().st_size} bytes is not a whole number of float32 "
                           "(x, y, z, reflectance) records")  # fmt: skip
    return _finish(path, raw.reshape(-1, 4)[:, :3])


_READERS = {".ply": _read_ply, ".pcd": _read_pcd, ".npy": _read_npy, ".npz": _read_npz, ".xyz": _read_text,
            ".txt": _read_text, ".csv": _read_text, ".bin": _read_bin}  # fmt: skip


def read_cloud(path: str | Path) -> Cloud:
    """Read a point cloud file (see the module docstring for the formats).

    Args:
        path: the file.

    Returns:
        A :class:`Cloud`: ``points`` :math:`(N, 3)` float64 and the file's normals :math:`(N, 3)` or None.

    Raises:
        DatasetFormatError: a missing, empty or unreadable file, an unknown suffix, or NaN / Inf
            coordinates; the message starts with the file.
    """
    path = Path(path)
    _check_file(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise format_error(path, f"unknown point cloud format {path.suffix!r}; readable: {', '.join(CLOUD_SUFFIXES)}")
    try:
        return reader(path)
    except DatasetFormatError:
        raise
    except (OSError, ValueError) as err:
        raise format_error(path, f"cannot read it ({' '.join(str(err).split())[:160]})") from None


def read_transform(path: str | Path) -> np.ndarray:
    """Read a 4×4 rigid transform: a text file of 4 rows of 4 numbers (or 3 rows: ``[R | t]``), or a ``.npy``.

    Returns:
        :math:`(4, 4)` float64.

    Raises:
        DatasetFormatError: a missing / empty file, another shape, non-finite values, or a matrix that is
            not a rotation and translation; the message starts with the file.
    """
    path = Path(path)
    _check_file(path)
    try:
        if path.suffix.lower() == ".npy":
            mat = np.load(path, allow_pickle=False).astype(np.float64)
        else:
            mat = np.loadtxt(path, dtype=np.float64, comments="#", delimiter=None, ndmin=2)
    except (OSError, ValueError) as err:
        raise format_error(path, f"not a 4x4 matrix ({' '.join(str(err).split())[:120]})") from None
    if mat.shape == (3, 4):
        mat = np.vstack([mat, [0.0, 0.0, 0.0, 1.0]])
    if mat.shape != (4, 4):
        raise format_error(path, f"expected a 4x4 (or 3x4) matrix, got shape {mat.shape}")
    if not np.isfinite(mat).all():
        raise format_error(path, "NaN or Inf in the matrix")
    rot = mat[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0 or \
            not np.allclose(mat[3], [0.0, 0.0, 0.0, 1.0]):  # fmt: skip
        raise format_error(path, "not a rigid transform (its 3x3 block must be a rotation, its last row 0 0 0 1)")
    return mat
