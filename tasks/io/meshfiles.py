"""PLY and OBJ mesh files as the scene datasets ship them (no plyfile / trimesh dependency).

``read_ply`` reads ascii, binary_little_endian and binary_big_endian PLY with any scalar vertex
properties (ScanNet's ``label`` ushort, 3RScan's ``objectId`` / ``globalId`` / ``NYU40``) and list
properties (``face vertex_indices``). ``read_obj`` reads ``v`` and ``f`` records (``f a/b/c ...``,
1-based or negative indices), fan-triangulating polygons.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tasks.io.images import read_bytes

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list  # (name, dtype) for scalars, (name, count dtype, item dtype) for lists


def _parse_header(data: bytes, path: Path) -> tuple[str, list[PlyElement], int]:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    body = data.index(b"\n", end) + 1
    fmt, elements = None, []
    for line in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append(PlyElement(tok[1], int(tok[2]), []))
            elif tok[0] == "property" and tok[1] == "list":
                elements[-1].properties.append((tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            elif tok[0] == "property":
                elements[-1].properties.append((tok[2], _PLY_TYPES[tok[1]]))
        except (IndexError, KeyError, ValueError):
            raise ValueError(f"{path}: malformed PLY header line {line!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements, body


def _binary_element(el: PlyElement, data: bytes, pos: int, endian: str, path: Path):
    """(dict of arrays, new position). Lists are fixed-size when every row has the same length."""
    if not el.properties:
        return {}, pos
    lists = [p for p in el.properties if len(p) == 3]
    if not lists:
        dt = np.dtype([(p[0], endian + p[1]) for p in el.properties])
        if pos + dt.itemsize * el.count > len(data):
            raise ValueError(f"{path}: truncated in element '{el.name}'")
        arr = np.frombuffer(data, dtype=dt, count=el.count, offset=pos)
        return {n: arr[n] for n in arr.dtype.names}, pos + dt.itemsize * el.count
    if el.count == 0:
        return {p[0]: np.zeros((0, 3) if len(p) == 3 else 0, p[-1]) for p in el.properties}, pos
    # Read the first row's list lengths, assume them for all rows, then verify.
    fields, off = [], pos
    for p in el.properties:
        if len(p) == 3:
            cnt = int(np.frombuffer(data, endian + p[1], 1, off)[0])
            fields += [(p[0] + "#n", endian + p[1]), (p[0], endian + p[2], (cnt,))]
            off += np.dtype(p[1]).itemsize + cnt * np.dtype(p[2]).itemsize
        else:
            fields.append((p[0], endian + p[1]))
            off += np.dtype(p[1]).itemsize
    dt = np.dtype(fields)
    if pos + dt.itemsize * el.count <= len(data):
        arr = np.frombuffer(data, dtype=dt, count=el.count, offset=pos)
        if all(np.all(arr[p[0] + "#n"] == arr[p[0]].shape[1]) for p in lists):
            return {p[0]: arr[p[0]] for p in el.properties}, pos + dt.itemsize * el.count
    out = {p[0]: [] for p in el.properties}  # variable-length rows: the slow, exact path
    for _ in range(el.count):
        for p in el.properties:
            try:
                if len(p) == 3:
                    cnt = int(np.frombuffer(data, endian + p[1], 1, pos)[0])
                    pos += np.dtype(p[1]).itemsize
                    out[p[0]].append(np.frombuffer(data, endian + p[2], cnt, pos))
                    pos += cnt * np.dtype(p[2]).itemsize
                else:
                    out[p[0]].append(np.frombuffer(data, endian + p[1], 1, pos)[0])
                    pos += np.dtype(p[1]).itemsize
            except ValueError:
                raise ValueError(f"{path}: truncated in element '{el.name}'") from None
    return {k: (v if len(p) == 3 else np.array(v, dtype=p[1])) for (k, v), p in zip(out.items(), el.properties)}, pos


def _ascii_elements(elements: list[PlyElement], text: str, path: Path) -> dict:
    lines = text.splitlines()
    result, row = {}, 0
    for el in elements:
        rows = [ln.split() for ln in lines[row : row + el.count]]
        row += el.count
        if len(rows) < el.count:
            raise ValueError(f"{path}: truncated in element '{el.name}' ({len(rows)} of {el.count} rows)")
        cols, out = 0, {}
        try:
            if not any(len(p) == 3 for p in el.properties):
                table = np.array(rows, dtype=np.float64).reshape(el.count, len(el.properties))
                out = {p[0]: table[:, j].astype(p[1]) for j, p in enumerate(el.properties)}
            else:
                per_row: dict = {p[0]: [] for p in el.properties}
                for r in rows:
                    cols = 0
                    for p in el.properties:
                        if len(p) == 3:
                            n = int(r[cols])
                            per_row[p[0]].append([float(x) for x in r[cols + 1 : cols + 1 + n]])
                            cols += 1 + n
                        else:
                            per_row[p[0]].append(float(r[cols]))
                            cols += 1
                for p in el.properties:
                    vals = per_row[p[0]]
                    if len(p) == 3 and len({len(v) for v in vals}) <= 1:
                        out[p[0]] = np.array(vals, dtype=p[2]).reshape(el.count, -1)
                    elif len(p) == 3:
                        out[p[0]] = [np.array(v, dtype=p[2]) for v in vals]
                    else:
                        out[p[0]] = np.array(vals).astype(p[1])
        except (ValueError, IndexError):
            raise ValueError(f"{path}: malformed ascii data in element '{el.name}'") from None
        result[el.name] = out
    return result


def read_ply(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """``{element: {property: array}}`` of a PLY file (list properties: (N, k) arrays when every
    row has k items, else a list of arrays)."""
    path = Path(path)
    data = read_bytes(path, "PLY file")
    fmt, elements, pos = _parse_header(data, path)
    if fmt == "ascii":
        return _ascii_elements(elements, data[pos:].decode("ascii", errors="replace"), path)
    endian = "<" if fmt == "binary_little_endian" else ">"
    result = {}
    for el in elements:
        try:
            result[el.name], pos = _binary_element(el, data, pos, endian, path)
        except ValueError as e:
            if str(path) in str(e):
                raise
            raise ValueError(f"{path}: truncated or malformed element '{el.name}' ({e})") from None
    return result


def ply_triangles(faces, path: Path | str = "") -> np.ndarray:
    """(M, 3) int64 triangles of a PLY ``vertex_indices`` list property (polygons fan-split)."""
    if isinstance(faces, np.ndarray) and faces.ndim == 2 and faces.shape[1] == 3:
        return faces.astype(np.int64)
    tris = []
    for poly in faces:
        poly = np.asarray(poly, dtype=np.int64)
        if len(poly) < 3:
            raise ValueError(f"{path}: face with {len(poly)} vertices")
        tris += [(poly[0], poly[j], poly[j + 1]) for j in range(1, len(poly) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def read_ply_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict]:
    """A PLY mesh: vertices (N, 3) float64, triangles (M, 3) int64 (polygons fan-split), vertex
    colours (N, 3) uint8 or None, and every vertex property by name (labels, ids, ...)."""
    path = Path(path)
    ply = read_ply(path)
    v = ply.get("vertex", {})
    if not all(k in v for k in "xyz"):
        raise ValueError(f"{path}: vertices have no x, y, z properties")
    verts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    faces = ply_triangles(ply.get("face", {}).get("vertex_indices", np.zeros((0, 3))), path)
    colors = np.stack([v[c] for c in ("red", "green", "blue")], 1).astype(np.uint8) if "red" in v else None
    return verts, faces, colors, v


def read_obj(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64, triangles (M, 3) int64) of a Wavefront OBJ file."""
    path = Path(path)
    verts, tris = [], []
    text = read_bytes(path, "OBJ file").decode("utf-8", errors="replace")
    for lineno, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            try:
                verts.append([float(x) for x in line.split()[1:4]])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: malformed vertex {line!r}") from None
        elif line.startswith("f "):
            try:
                ids = [int(t.split("/")[0]) for t in line.split()[1:]]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: malformed face {line!r}") from None
            ids = [i - 1 if i > 0 else len(verts) + i for i in ids]
            tris += [(ids[0], ids[j], ids[j + 1]) for j in range(1, len(ids) - 1)]
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{path}: face index out of range (file has {len(v)} vertices)")
    return v, f
