"""Point cloud files: KITTI ``.bin``, ``.npy``, ``.pcd`` (ascii/binary) and ``.ply`` (ascii/binary).

``read_points`` returns ``[N, 3]`` or ``[N, 4]`` float32 (x, y, z[, intensity]);
``write_points`` writes the same formats. Problems raise ``DataError`` naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hregnet_core.errors import DataError

PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
             ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
             "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
             "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
             "float64": "f8"}


def read_points(path: str | Path) -> np.ndarray:
    """Read a point cloud file by extension."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such point cloud file")
    readers = {".bin": _read_bin, ".npy": _read_npy, ".pcd": _read_pcd, ".ply": _read_ply}
    reader = readers.get(path.suffix.lower())
    if reader is None:
        raise DataError(f"{path}: unknown point cloud format (use .bin, .npy, .pcd or .ply)")
    try:
        points = reader(path)
    except DataError:
        raise
    except (ValueError, IndexError, KeyError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: malformed {path.suffix} file ({exc})") from None
    return np.ascontiguousarray(points, dtype=np.float32)


def _read_bin(path: Path) -> np.ndarray:
    if path.stat().st_size % 16:
        raise DataError(f"{path}: size is not a multiple of 16 bytes "
                        "(KITTI x, y, z, reflectance float32)")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


def _read_npy(path: Path) -> np.ndarray:
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 2 or arr.shape[1] not in (3, 4):
        raise DataError(f"{path}: expected an N x 3 or N x 4 array, got shape {arr.shape}")
    return arr


def _columns(names: list[str], table: np.ndarray) -> np.ndarray:
    for axis in "xyz":
        if axis not in names:
            raise DataError(f"no '{axis}' field")
    cols = ["x", "y", "z"] + [n for n in names if "intensity" in n or n == "reflectance"][:1]
    return np.stack([table[c].astype(np.float32) for c in cols], axis=1)


def _ascii_table(body: bytes, names: list[str], rows_max: int | None = None) -> np.ndarray:
    """Whitespace-separated rows -> a structured array with one float64 field per name."""
    rows = np.loadtxt(body.decode("ascii").splitlines()[:rows_max], ndmin=2)
    table = np.zeros(len(rows), dtype=np.dtype([(n, "f8") for n in names]))
    for i, n in enumerate(names):
        table[n] = rows[:, i]
    return table


def _binary_table(path: Path, data: bytes, dtype: np.dtype, num: int, offset: int) -> np.ndarray:
    """``num`` packed records of ``dtype`` from ``offset``; DataError when the file is short."""
    if len(data) - offset < num * dtype.itemsize:
        raise DataError(f"{path}: truncated ({len(data) - offset} bytes of data for {num} points)")
    return np.frombuffer(data, dtype=dtype, count=num, offset=offset)


def _read_pcd(path: Path) -> np.ndarray:
    data = path.read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    while "DATA" not in header:
        end = data.index(b"\n", offset)
        line = data[offset:end].decode("ascii").strip()
        offset = end + 1
        if line and not line.startswith("#"):
            key, *values = line.split()
            header[key.upper()] = values
    names = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
    dtype = np.dtype([(n, "<" + PCD_TYPES[(t, s)]) if c == 1 else (n, "<" + PCD_TYPES[(t, s)], (c,))
                      for n, t, s, c in zip(names, header["TYPE"], sizes, counts)])
    num = int(header.get("POINTS", [int(header["WIDTH"][0]) * int(header["HEIGHT"][0])])[0])
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        table = _ascii_table(data[offset:], names)
    elif kind == "binary":
        table = _binary_table(path, data, dtype, num, offset)
    else:
        raise DataError(f"{path}: PCD DATA '{kind}' is not supported (use ascii or binary)")
    return _columns(names, table)


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.index(b"end_header") + len(b"end_header")
    end = data.index(b"\n", end) + 1
    lines = data[:end].decode("ascii").splitlines()
    if not lines or lines[0].strip() != "ply":
        raise DataError(f"{path}: not a PLY file")
    fmt, num, props, in_vertex = None, 0, [], False
    for line in lines[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                num = int(parts[2])
        elif parts[0] == "property" and in_vertex:
            if parts[1] == "list":
                raise DataError(f"{path}: list properties in the vertex element are not supported")
            props.append((parts[2], PLY_TYPES[parts[1]]))
    names = [n for n, _ in props]
    if fmt == "ascii":
        table = _ascii_table(data[end:], names, num)
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, order + t) for n, t in props])
        table = _binary_table(path, data, dtype, num, end)
    else:
        raise DataError(f"{path}: unknown PLY format '{fmt}'")
    return _columns(names, table)


def write_points(path: str | Path, points: np.ndarray, binary: bool = True) -> Path:
    """Write ``[N, 3|4]`` points (the 4th column as intensity) in the format of the extension."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be N x 3 or N x 4, got {pts.shape}")
    names = ["x", "y", "z", "intensity"][: pts.shape[1]]
    suffix = path.suffix.lower()
    if suffix == ".bin":
        full = pts if pts.shape[1] == 4 else np.hstack([pts, np.zeros((len(pts), 1), np.float32)])
        full.astype("<f4").tofile(path)
    elif suffix == ".npy":
        np.save(path, pts)
    elif suffix == ".pcd":
        head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(names)}\n"
                f"SIZE {' '.join(['4'] * len(names))}\n"
                f"TYPE {' '.join(['F'] * len(names))}\nCOUNT {' '.join(['1'] * len(names))}\n"
                f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
                f"DATA {'binary' if binary else 'ascii'}\n")
        _write_with_header(path, head, pts, binary, "<f4")
    elif suffix == ".ply":
        fmt = "binary_little_endian" if binary else "ascii"
        head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(pts)}\n"
                + "".join(f"property float {n}\n" for n in names) + "end_header\n")
        _write_with_header(path, head, pts, binary, "<f4")
    else:
        raise ValueError(f"{path}: unknown point cloud format")
    return path


def _write_with_header(path: Path, head: str, pts: np.ndarray, binary: bool, dtype: str) -> None:
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        if binary:
            f.write(pts.astype(dtype).tobytes())
        else:
            np.savetxt(f, pts, fmt="%.6f")
