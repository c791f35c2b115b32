"""Minimal PLY vertex-element reader and writer (binary little/big endian and ASCII).

Only the ``vertex`` element's scalar properties are read; other elements are skipped when they come after
it (binary) or parsed past (ASCII).  Every malformed input raises ``ValueError`` naming the file.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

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


def read_ply_vertices(path: str) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file -> {property name: float32 [N]}."""
    try:
        f = open(path, "rb")
    except OSError as e:
        raise ValueError(f"{path}: cannot open PLY ({e.strerror})") from None
    with f:
        first = f.readline()
        if first.strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file (first line is not 'ply')")
        fmt, elements = _read_header(f, path)
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise ValueError(f"{path}: PLY has no 'vertex' element")
        vi = names.index("vertex")
        _, n, props = elements[vi]
        if any(t == "list" for _, t in props):
            raise ValueError(f"{path}: list properties in the vertex element are not supported")
        seen = set()
        for name, _ in props:
            if name in seen:
                raise ValueError(f"{path}: vertex property '{name}' appears twice")
            seen.add(name)
        body = f.read()
    if fmt == "ascii":
        return _ascii_vertices(body, elements, vi, path)
    return _binary_vertices(body, elements, vi, fmt, path)


def _read_header(f, path: str) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]]]:
    """The PLY header after its first line, up to ``end_header``: (format, [(element, count, [(property, numpy type
    or "list")])]); ValueError naming the file and the line for anything malformed."""
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: PLY header has no 'end_header'")
        try:
            words = line.decode("ascii").split()
        except UnicodeDecodeError:
            raise ValueError(f"{path}: PLY header is not ASCII") from None
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            if len(words) < 2 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise ValueError(f"{path}: unknown PLY format line {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{path}: malformed PLY element line {line!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element")
            if words[1] == "list":
                if len(words) != 5:
                    raise ValueError(f"{path}: malformed PLY property line {line!r}")
                elements[-1][2].append((words[4], "list"))  # (name, type) like the scalar properties
            else:
                if len(words) != 3 or words[1] not in _TYPES:
                    raise ValueError(f"{path}: malformed PLY property line {line!r}")
                elements[-1][2].append((words[2], _TYPES[words[1]]))
        else:
            raise ValueError(f"{path}: unexpected PLY header line {line!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no 'format' line")
    return fmt, elements


def _ascii_vertices(body: bytes, elements, vi: int, path: str) -> dict[str, np.ndarray]:
    """The vertex rows of an ASCII PLY body (element ``vi``; the elements before it take one line per item)."""
    _, n, props = elements[vi]
    lines = body.decode("ascii", errors="replace").splitlines()
    start = sum(e[1] for e in elements[:vi])
    rows = lines[start : start + n]
    if len(rows) < n:
        raise ValueError(f"{path}: PLY is truncated: {len(rows)} of {n} vertex rows present")
    try:
        data = np.array([[float(v) for v in r.split()[: len(props)]] for r in rows], dtype=np.float64).reshape(
            n, len(props)
        )
    except ValueError:
        raise ValueError(f"{path}: a vertex row of the ASCII PLY is malformed") from None
    return {name: data[:, i].astype(np.float32) for i, (name, _) in enumerate(props)}


def _binary_vertices(body: bytes, elements, vi: int, fmt: str, path: str) -> dict[str, np.ndarray]:
    """The vertices of a binary PLY body (element ``vi``; only fixed-size elements before it can be skipped)."""
    _, n, props = elements[vi]
    offset = 0
    for _, cnt, pr in elements[:vi]:
        if any(t == "list" for _, t in pr):
            raise ValueError(f"{path}: cannot skip a list element before the vertex element")
        offset += cnt * sum(np.dtype(t).itemsize for _, t in pr)
    endian = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, endian + t) for name, t in props])
    need = offset + n * dtype.itemsize
    if len(body) < need:
        raise ValueError(f"{path}: PLY is truncated: {len(body)} bytes of vertex data, {need} needed for {n} vertices")
    arr = np.frombuffer(body, dtype=dtype, count=n, offset=offset)
    return {name: arr[name].astype(np.float32) for name, _ in props}


def current_umask() -> int:
    """The process's umask (read by setting and restoring it): what a file made by mkstemp (0600) is chmod-ed by to
    get the permissions :func:`open` would give it."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_ply_vertices(path: str, columns: dict[str, np.ndarray]) -> None:
    """Write float32 columns as a binary little-endian PLY vertex element, atomically (temp file + rename)."""
    names = list(columns)
    n = len(next(iter(columns.values()))) if columns else 0
    dtype = np.dtype([(k, "<f4") for k in names])
    arr = np.empty(n, dtype=dtype)
    for k in names:
        arr[k] = np.asarray(columns[k], dtype=np.float32).reshape(n)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {k}" for k in names]
    header += ["end_header"]
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".ply", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(arr.tobytes())
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; give the file the permissions open() would
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
