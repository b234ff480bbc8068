"""Small, defensive readers for point files (PLY, OBJ, XYZ, NPY) and a PLY writer.

Only vertex positions are read. Every problem with a file is reported as a
:class:`~primocap.errors.PrimocapError` that names the file and what is wrong; no other
exception type escapes the readers, whatever bytes the file holds.

PLY support: ``format ascii 1.0``, ``binary_little_endian 1.0`` and
``binary_big_endian 1.0``; a ``vertex`` element with ``x``, ``y``, ``z`` properties of any
numeric PLY type (``char uchar short ushort int uint float double`` or ``int8 ... float64``),
other properties ignored. Elements after ``vertex`` (faces, ...) are ignored. Elements
before ``vertex`` are skipped, except, in binary files, elements with list properties
(their size is not known without parsing them), which are reported as unsupported.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path

__all__ = [
    "POINT_FILE_SUFFIXES",
    "read_ply_vertices",
    "read_obj_vertices",
    "read_xyz",
    "read_npy_points",
    "read_vertices",
    "write_ply",
]

#: File name suffixes that :func:`read_vertices` understands (lower case).
POINT_FILE_SUFFIXES = (".ply", ".xyz", ".npy", ".obj")

_PLY_TYPES = {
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
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise PrimocapError("file does not exist", path) from None
    except IsADirectoryError:
        raise PrimocapError("is a folder, expected a file", path) from None
    except OSError as e:
        raise PrimocapError(f"cannot read file: {e.strerror or e}", path) from None


class _Element:
    def __init__(self, name: str, count: int, line: int):
        self.name = name
        self.count = count
        self.line = line
        # (name, dtype code) for scalars, (name, count code, item code) for lists
        self.props: list[tuple] = []

    @property
    def has_list(self) -> bool:
        return any(len(p) == 3 for p in self.props)


def _parse_ply_header(data: bytes, path: Path):
    """Return (format name, elements, byte offset of the data, number of header lines)."""
    nl = data.find(b"\n")
    first = data[: nl if nl >= 0 else len(data)].strip()
    if first != b"ply":
        raise PrimocapError("not a PLY file (it does not start with 'ply')", path)
    if re.search(rb"(^|\n)[ \t]*end_header[ \t\r]*(\n|$)", data) is None:
        raise PrimocapError("PLY header has no 'end_header' line", path)
    pos = nl + 1
    lineno = 1
    fmt = None
    elements: list[_Element] = []
    while True:
        if pos >= len(data):
            raise PrimocapError("PLY header has no 'end_header' line", path)
        nl = data.find(b"\n", pos)
        end = len(data) if nl < 0 else nl
        raw = data[pos:end]
        pos = end + 1
        lineno += 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PrimocapError(f"PLY header line {lineno} is not ASCII text", path) from None
        if not line:
            continue
        words = line.split()
        key = words[0]
        if key == "end_header":
            if len(words) != 1:
                raise PrimocapError(f"PLY header line {lineno}: malformed 'end_header'", path)
            break
        if nl < 0:
            raise PrimocapError("PLY header has no 'end_header' line", path)
        if key in ("comment", "obj_info"):
            continue
        if key == "format":
            if fmt is not None:
                raise PrimocapError(f"PLY header line {lineno}: second 'format' line", path)
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise PrimocapError(
                    f"PLY header line {lineno}: unsupported format {' '.join(words[1:])!r} "
                    "(expected ascii, binary_little_endian or binary_big_endian 1.0)",
                    path,
                )
            if words[2] not in ("1.0", "1"):
                raise PrimocapError(f"PLY header line {lineno}: unsupported PLY version {words[2]!r}", path)
            fmt = words[1]
        elif key == "element":
            if len(words) != 3:
                raise PrimocapError(f"PLY header line {lineno}: malformed element line {line!r}", path)
            try:
                count = int(words[2])
            except ValueError:
                raise PrimocapError(
                    f"PLY header line {lineno}: element count {words[2]!r} is not an integer", path
                ) from None
            if count < 0:
                raise PrimocapError(f"PLY header line {lineno}: negative element count {count}", path)
            elements.append(_Element(words[1], count, lineno))
        elif key == "property":
            if not elements:
                raise PrimocapError(f"PLY header line {lineno}: property before any element", path)
            el = elements[-1]
            if len(words) >= 2 and words[1] == "list":
                if len(words) != 5 or words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise PrimocapError(f"PLY header line {lineno}: malformed list property {line!r}", path)
                if _PLY_TYPES[words[2]][0] == "f":
                    raise PrimocapError(f"PLY header line {lineno}: list count type must be an integer", path)
                prop = (words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]])
            else:
                if len(words) != 3 or words[1] not in _PLY_TYPES:
                    raise PrimocapError(f"PLY header line {lineno}: malformed property {line!r}", path)
                prop = (words[2], _PLY_TYPES[words[1]])
            if any(p[0] == prop[0] for p in el.props):
                raise PrimocapError(
                    f"PLY header line {lineno}: duplicate property {prop[0]!r} in element {el.name!r}", path
                )
            el.props.append(prop)
        else:
            raise PrimocapError(f"PLY header line {lineno}: unknown keyword {key!r}", path)
    if fmt is None:
        raise PrimocapError("PLY header has no 'format' line", path)
    return fmt, elements, min(pos, len(data)), lineno


def _vertex_element(elements: list[_Element], path: Path) -> tuple[int, _Element]:
    for i, el in enumerate(elements):
        if el.name == "vertex":
            names = [p[0] for p in el.props]
            missing = [c for c in ("x", "y", "z") if c not in names]
            if missing:
                raise PrimocapError(
                    f"PLY vertex element has no {'/'.join(missing)} propert{'y' if len(missing) == 1 else 'ies'}",
                    path,
                )
            for c in ("x", "y", "z"):
                if len(el.props[names.index(c)]) == 3:
                    raise PrimocapError(f"PLY vertex property {c!r} is a list, expected a number", path)
            return i, el
    raise PrimocapError("PLY file has no 'vertex' element", path)


def read_ply_vertices(path: str | Path) -> np.ndarray:
    """Vertex positions of a PLY file as an (N, 3) float64 array (N may be 0)."""
    path = Path(path)
    data = _read_bytes(path)
    fmt, elements, start, header_lines = _parse_ply_header(data, path)
    vi, vel = _vertex_element(elements, path)
    if fmt == "ascii":
        return _read_ply_ascii(data, start, header_lines, elements, vi, vel, path)
    return _read_ply_binary(data, start, _PLY_FORMATS[fmt], elements, vi, vel, path)


def _read_ply_binary(data, start, order, elements, vi, vel, path) -> np.ndarray:
    offset = start
    for el in elements[:vi]:
        if el.has_list:
            raise PrimocapError(
                f"unsupported PLY layout: element {el.name!r} with a list property comes before "
                "'vertex' in a binary file (write the vertex element first)",
                path,
            )
        itemsize = sum(np.dtype(p[1]).itemsize for p in el.props)
        offset += el.count * itemsize
    if vel.has_list:
        raise PrimocapError("unsupported PLY layout: the vertex element has a list property", path)
    dtype = np.dtype([(p[0], order + p[1]) for p in vel.props])
    need = vel.count * dtype.itemsize
    avail = max(0, len(data) - offset)
    if need > avail:
        found = avail // dtype.itemsize if dtype.itemsize and offset <= len(data) else 0
        raise PrimocapError(f"PLY file is truncated: header says {vel.count} vertices, the data holds {found}", path)
    if vel.count == 0:
        return np.zeros((0, 3), np.float64)
    rec = np.frombuffer(data, dtype=dtype, count=vel.count, offset=offset)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)


def _read_ply_ascii(data, start, header_lines, elements, vi, vel, path) -> np.ndarray:
    text = data[start:].decode("latin-1")
    lines = text.split("\n")
    # (line number, content) of non-blank lines
    rows = [(header_lines + 1 + i, ln) for i, ln in enumerate(lines) if ln.strip()]
    skip = sum(el.count for el in elements[:vi])
    if skip > len(rows):
        raise PrimocapError(f"PLY file is truncated: header says {vel.count} vertices, the data holds 0", path)
    names = [p[0] for p in vel.props]
    first_list = next((i for i, p in enumerate(vel.props) if len(p) == 3), len(vel.props))
    idx = [names.index(c) for c in ("x", "y", "z")]
    if max(idx) > first_list:
        raise PrimocapError("unsupported PLY layout: a list property comes before x/y/z in 'vertex'", path)
    vrows = rows[skip : skip + vel.count]
    if len(vrows) < vel.count:
        raise PrimocapError(
            f"PLY file is truncated: header says {vel.count} vertices, the data holds {len(vrows)}", path
        )
    out = np.empty((vel.count, 3), np.float64)
    ix, iy, iz = idx
    for k, (lineno, ln) in enumerate(vrows):
        tok = ln.split()
        if len(tok) < first_list:
            raise PrimocapError(f"line {lineno}: vertex {k} has {len(tok)} values, expected {first_list}", path)
        try:
            out[k, 0] = float(tok[ix])
            out[k, 1] = float(tok[iy])
            out[k, 2] = float(tok[iz])
        except ValueError:
            bad = next(t for t in (tok[ix], tok[iy], tok[iz]) if not _is_float(t))
            raise PrimocapError(f"line {lineno}: non-numeric value {bad[:40]!r} in vertex {k}", path) from None
    return out


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def read_obj_vertices(path: str | Path) -> np.ndarray:
    """Positions of the ``v x y z`` lines of a Wavefront OBJ file, (N, 3) float64."""
    path = Path(path)
    text = _read_bytes(path).decode("utf-8", errors="replace")
    pts = []
    for lineno, ln in enumerate(text.splitlines(), start=1):
        tok = ln.split()
        if not tok or tok[0] != "v":
            continue
        if len(tok) < 4:
            raise PrimocapError(f"line {lineno}: malformed vertex line (expected 'v x y z')", path)
        try:
            pts.append((float(tok[1]), float(tok[2]), float(tok[3])))
        except ValueError:
            raise PrimocapError(f"line {lineno}: non-numeric vertex coordinate in {ln.strip()[:60]!r}", path) from None
    return np.asarray(pts, np.float64).reshape(-1, 3)


_XYZ_SPLIT = re.compile(r"[,\s]+")


def read_xyz(path: str | Path) -> np.ndarray:
    """Points of a text file with 3 or more whitespace- or comma-separated columns.

    The first 3 columns are x, y, z; blank lines and lines starting with ``#`` or ``//``
    are skipped, and so is a first line without any number (a column header).
    """
    path = Path(path)
    text = _read_bytes(path).decode("utf-8", errors="replace")
    pts = []
    seen_row = False
    for lineno, ln in enumerate(text.splitlines(), start=1):
        s = ln.strip()
        if not s or s.startswith("#") or s.startswith("//"):
            continue
        tok = [t for t in _XYZ_SPLIT.split(s) if t]
        if not seen_row and tok and not any(_is_float(t) for t in tok):
            seen_row = True  # header line such as "x,y,z"
            continue
        seen_row = True
        if len(tok) < 3:
            raise PrimocapError(f"line {lineno}: expected at least 3 columns (x y z), found {len(tok)}", path)
        try:
            pts.append((float(tok[0]), float(tok[1]), float(tok[2])))
        except ValueError:
            raise PrimocapError(f"line {lineno}: non-numeric value in {s[:60]!r}", path) from None
    return np.asarray(pts, np.float64).reshape(-1, 3)


def read_npy_points(path: str | Path) -> np.ndarray:
    """An (N, 3) numeric ``.npy`` array as float64 (no pickled objects)."""
    path = Path(path)
    if not path.exists():
        raise PrimocapError("file does not exist", path)
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any failure of np.load means a bad file
        raise PrimocapError(f"cannot read .npy file: {e}", path) from None
    if not isinstance(arr, np.ndarray):
        raise PrimocapError("expected a single .npy array", path)
    if arr.dtype.kind not in "iuf":
        raise PrimocapError(f"points must be numeric, got dtype {arr.dtype}", path)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise PrimocapError(f"points must have shape (N, 3), got {arr.shape}", path)
    return arr.astype(np.float64)


def read_vertices(path: str | Path) -> np.ndarray:
    """Read points from a ``.ply``, ``.obj``, ``.xyz`` or ``.npy`` file by its suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return read_ply_vertices(path)
    if suffix == ".obj":
        return read_obj_vertices(path)
    if suffix == ".xyz":
        return read_xyz(path)
    if suffix == ".npy":
        return read_npy_points(path)
    raise PrimocapError(f"unsupported point file type {suffix!r} (supported: {', '.join(POINT_FILE_SUFFIXES)})", path)


def ply_bytes(vertices: np.ndarray, faces: np.ndarray | None, binary: bool) -> bytes:
    n = len(vertices)
    header = [
        "ply",
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
        "comment written by primocap",
        f"element vertex {n}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    v32 = np.ascontiguousarray(vertices, dtype="<f4")
    if binary:
        body = [v32.tobytes()]
        if faces is not None:
            rec = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
            rec["n"] = 3
            rec["v"] = faces
            body.append(rec.tobytes())
        return head + b"".join(body)
    lines = [f"{x!r} {y!r} {z!r}" for x, y, z in v32.astype(np.float64).tolist()]
    if faces is not None:
        lines += [f"3 {a} {b} {c}" for a, b, c in faces.tolist()]
    return head + ("\n".join(lines) + ("\n" if lines else "")).encode("ascii")


def _check_mesh_arrays(vertices, faces, path):
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3 or v.dtype.kind not in "iuf":
        raise PrimocapError(f"vertices must be a numeric (N, 3) array, got shape {v.shape} dtype {v.dtype}", path)
    f = None
    if faces is not None:
        f = np.asarray(faces)
        if f.size == 0:
            f = f.reshape(0, 3).astype(np.int64) if f.dtype.kind in "iuf" else f
        if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
            raise PrimocapError(f"faces must be an integer (F, 3) array, got shape {f.shape} dtype {f.dtype}", path)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise PrimocapError(f"face indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]", path)
    return v, f


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None, binary: bool = True) -> Path:
    """Write vertices (float32) and optional triangles to a PLY file, atomically.

    An existing file at ``path`` is replaced (check with ``check_output_path`` first
    where the user must pass ``--force``).
    """
    path = Path(path)
    v, f = _check_mesh_arrays(vertices, faces, path)
    data = ply_bytes(v, f, binary)
    with atomic_path(path, force=True) as tmp:
        tmp.write_bytes(data)
    return path
