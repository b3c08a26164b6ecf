"""Read and write PLY triangle meshes (ASCII, binary little- and big-endian).

Reads the ``vertex`` element (``x, y, z`` and, when present, ``nx, ny, nz``) and the ``face``
element (a list property ``vertex_indices`` or ``vertex_index``; polygons are fan-triangulated).
Other elements and properties are parsed and skipped. Every malformed input raises
:class:`DatasetFormatError` naming the file and the element.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import DatasetFormatError, format_error
from .meshes import Mesh

__all__ = ["read_ply", "write_ply"]

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class _Property:
    name: str
    dtype: str
    count_dtype: str | None = None  # set for list properties


@dataclass
class _Element:
    name: str
    count: int
    props: list[_Property] = field(default_factory=list)


def _parse_header(path: Path, raw: bytes) -> tuple[str, list[_Element], int]:
    """Return (format, elements, byte offset of the body)."""
    if not raw.startswith(b"ply"):
        raise format_error(path, "not a PLY file (missing the 'ply' magic line)", "header")
    end = raw.find(b"end_header")
    if end < 0:
        raise format_error(path, "no 'end_header' line", "header")
    nl = raw.find(b"\n", end)
    body_start = len(raw) if nl < 0 else nl + 1
    try:
        lines = raw[:end].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError as exc:
        raise format_error(path, f"header is not ASCII text ({exc})", "header") from None
    fmt: str | None = None
    elements: list[_Element] = []
    for line in lines:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in _FORMATS:
                raise format_error(path, f"unsupported format line {line.strip()!r}", "header")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise format_error(path, f"bad element line {line.strip()!r}", "header")
            elements.append(_Element(tok[1], int(tok[2])))
        elif tok[0] == "property":
            if not elements:
                raise format_error(path, f"property before any element: {line.strip()!r}", "header")
            el = elements[-1]
            if len(tok) == 5 and tok[1] == "list" and tok[2] in _TYPES and tok[3] in _TYPES:
                el.props.append(_Property(tok[4], _TYPES[tok[3]], _TYPES[tok[2]]))
            elif len(tok) == 3 and tok[1] in _TYPES:
                el.props.append(_Property(tok[2], _TYPES[tok[1]]))
            else:
                raise format_error(path, f"bad property line {line.strip()!r}", f"element {el.name}")
        else:
            raise format_error(path, f"unknown header line {line.strip()!r}", "header")
    if fmt is None:
        raise format_error(path, "no 'format' line", "header")
    return fmt, elements, body_start


def _read_ascii(path: Path, body: bytes, elements: list[_Element]) -> dict[str, dict[str, object]]:
    lines = body.decode("ascii", errors="replace").splitlines()
    out: dict[str, dict[str, object]] = {}
    pos = 0
    for el in elements:
        chunk = [ln for ln in lines[pos : pos + el.count]]
        if len(chunk) < el.count:
            raise format_error(
                path, f"truncated: expected {el.count} lines, found {len(chunk)}", f"element {el.name}"
            )
        pos += el.count
        if all(p.count_dtype is None for p in el.props):
            try:
                vals = np.array(" ".join(chunk).split(), dtype=np.float64)
            except ValueError as exc:
                raise format_error(path, f"non-numeric value ({exc})", f"element {el.name}") from None
            if vals.size != el.count * len(el.props):
                raise format_error(
                    path,
                    f"expected {el.count} x {len(el.props)} values, found {vals.size}",
                    f"element {el.name}",
                )
            table = vals.reshape(el.count, len(el.props))
            out[el.name] = {p.name: table[:, i] for i, p in enumerate(el.props)}
            continue
        out[el.name] = _parse_rows_ascii(path, el, chunk)
    return out


def _parse_rows_ascii(path: Path, el: _Element, chunk: list[str]) -> dict[str, object]:
    """Parse an element with list properties; fast path when every row has the same length."""
    try:
        rows = [ln.split() for ln in chunk]
        if len(el.props) == 1 and rows and len({len(r) for r in rows}) == 1:
            table = np.array(rows, dtype=np.int64)
            if not np.all(table[:, 0] == table.shape[1] - 1):
                raise format_error(path, "list length does not match the row", f"element {el.name}")
            return {el.props[0].name: table[:, 1:]}
        cols: dict[str, list] = {p.name: [] for p in el.props}
        for r in rows:
            i = 0
            for p in el.props:
                if p.count_dtype is None:
                    cols[p.name].append(float(r[i]))
                    i += 1
                else:
                    n = int(r[i])
                    cols[p.name].append([int(float(x)) for x in r[i + 1 : i + 1 + n]])
                    if len(cols[p.name][-1]) != n:
                        raise IndexError
                    i += 1 + n
        return dict(cols)
    except (ValueError, IndexError) as exc:
        if isinstance(exc, DatasetFormatError):
            raise
        raise format_error(path, f"malformed row ({exc or 'too short'})", f"element {el.name}") from None


def _read_binary(
    path: Path, body: bytes, elements: list[_Element], endian: str
) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    pos = 0
    for el in elements:
        where = f"element {el.name}"
        if all(p.count_dtype is None for p in el.props):
            dt = np.dtype([(p.name, endian + p.dtype) for p in el.props])
            need = dt.itemsize * el.count
            if pos + need > len(body):
                raise format_error(path, f"truncated: needs {need} bytes, {len(body) - pos} left", where)
            arr = np.frombuffer(body, dtype=dt, count=el.count, offset=pos)
            pos += need
            out[el.name] = {p.name: arr[p.name].astype(np.float64) for p in el.props}
            continue
        if len(el.props) == 1 and el.count > 0:
            p = el.props[0]
            cdt = np.dtype(endian + str(p.count_dtype))
            if pos + cdt.itemsize > len(body):
                raise format_error(path, "truncated", where)
            n = int(np.frombuffer(body, dtype=cdt, count=1, offset=pos)[0])
            dt = np.dtype([("n", cdt), ("v", endian + p.dtype, (n,))])
            need = dt.itemsize * el.count
            if pos + need <= len(body):
                arr = np.frombuffer(body, dtype=dt, count=el.count, offset=pos)
                if np.all(arr["n"] == n):
                    pos += need
                    out[el.name] = {p.name: arr["v"].astype(np.int64).reshape(el.count, n)}
                    continue
        cols: dict[str, list] = {p.name: [] for p in el.props}
        for _ in range(el.count):
            for p in el.props:
                if p.count_dtype is None:
                    dt1 = np.dtype(endian + p.dtype)
                    if pos + dt1.itemsize > len(body):
                        raise format_error(path, "truncated", where)
                    cols[p.name].append(float(np.frombuffer(body, dt1, 1, pos)[0]))
                    pos += dt1.itemsize
                else:
                    cdt = np.dtype(endian + str(p.count_dtype))
                    if pos + cdt.itemsize > len(body):
                        raise format_error(path, "truncated", where)
                    n = int(np.frombuffer(body, cdt, 1, pos)[0])
                    pos += cdt.itemsize
                    vdt = np.dtype(endian + p.dtype)
                    if pos + n * vdt.itemsize > len(body):
                        raise format_error(path, "truncated", where)
                    cols[p.name].append(np.frombuffer(body, vdt, n, pos).astype(np.int64).tolist())
                    pos += n * vdt.itemsize
        out[el.name] = dict(cols)
    return out


def _triangulate(path: Path, faces: object, num_vertices: int) -> np.ndarray:
    if isinstance(faces, np.ndarray):
        if faces.shape[1] < 3:
            raise format_error(path, f"faces need >= 3 vertices, got {faces.shape[1]}", "element face")
        tris = np.concatenate([faces[:, [0, k, k + 1]] for k in range(1, faces.shape[1] - 1)])
    else:
        out = []
        for poly in faces:  # type: ignore[union-attr]
            if len(poly) < 3:
                raise format_error(path, f"a face has {len(poly)} vertices", "element face")
            out += [[poly[0], poly[k], poly[k + 1]] for k in range(1, len(poly) - 1)]
        tris = np.asarray(out, dtype=np.int64).reshape(-1, 3)
    if tris.size and (tris.min() < 0 or tris.max() >= num_vertices):
        raise format_error(path, f"vertex index out of range [0, {num_vertices})", "element face")
    return tris.astype(np.int64)


def read_ply(path: str | Path) -> Mesh:
    """Read a PLY mesh or point cloud.

    Args:
        path: the ``.ply`` file.

    Returns:
        :class:`Mesh` with vertices :math:`(V, 3)` float64, faces :math:`(F, 3)` int64
        (``(0, 3)`` for a point cloud) and normals :math:`(V, 3)` or ``None``.

    Raises:
        DatasetFormatError: missing file, bad header, truncated body, missing ``x/y/z``, or face
            indices out of range; the message names the file and the element.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise format_error(path, f"cannot read PLY file ({exc.strerror or exc})") from None
    fmt, elements, start = _parse_header(path, raw)
    body = raw[start:]
    data = (
        _read_ascii(path, body, elements)
        if fmt == "ascii"
        else _read_binary(path, body, elements, _FORMATS[fmt])
    )
    if "vertex" not in data:
        raise format_error(path, "no 'vertex' element", "element vertex")
    vert = data["vertex"]
    missing = [k for k in ("x", "y", "z") if k not in vert]
    if missing:
        raise format_error(path, f"missing properties {missing}", "element vertex")
    vertices = np.stack([np.asarray(vert[k], dtype=np.float64) for k in "xyz"], axis=1)
    normals = None
    if all(k in vert for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vert[k], dtype=np.float64) for k in ("nx", "ny", "nz")], axis=1)
    faces = np.zeros((0, 3), dtype=np.int64)
    if "face" in data:
        face_el = data["face"]
        key = next((k for k in ("vertex_indices", "vertex_index") if k in face_el), None)
        if key is None:
            raise format_error(path, "no 'vertex_indices' list property", "element face")
        faces = _triangulate(path, face_el[key], len(vertices))
    if not np.all(np.isfinite(vertices)):
        raise format_error(path, "non-finite vertex coordinates", "element vertex")
    return Mesh(vertices, faces, normals)


def write_ply(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    *,
    binary: bool = False,
    comment: str | None = None,
) -> Path:
    """Write a triangle mesh (or point cloud) as PLY.

    Args:
        path: output file.
        vertices: :math:`(V, 3)` positions (written as float32).
        faces: :math:`(F, 3)` vertex indices (written as ``list uchar int``), or ``None``.
        normals: :math:`(V, 3)` vertex normals, or ``None``.
        binary: ``binary_little_endian`` instead of ASCII.
        comment: optional header comment.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    cols = [v]
    names = ["x", "y", "z"]
    if normals is not None:
        cols.append(np.asarray(normals, dtype=np.float32).reshape(-1, 3))
        names += ["nx", "ny", "nz"]
    table = np.concatenate(cols, axis=1)
    f = (
        np.zeros((0, 3), dtype=np.int32)
        if faces is None
        else np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    )
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    if comment:
        header.append(f"comment {comment}")
    header.append(f"element vertex {len(v)}")
    header += [f"property float {n}" for n in names]
    if faces is not None:
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    with open(path, "wb") as fh:
        fh.write(head)
        if binary:
            fh.write(table.astype("<f4").tobytes())
            if faces is not None:
                rec = np.zeros(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
                rec["n"] = 3
                rec["v"] = f
                fh.write(rec.tobytes())
        else:
            np.savetxt(fh, table, fmt="%.6g")
            if faces is not None:
                np.savetxt(fh, np.concatenate([np.full((len(f), 1), 3), f], axis=1), fmt="%d")
    return path
