"""Reading point pairs with covariances from files (the ``gtsam-rotfit fit`` formats).

Two formats are accepted, chosen by the file name's extension.

CSV (``.csv``, ``.txt``)
    Delimited text with one header row naming the columns, then one row per
    point pair. The delimiter is ``,``, ``;`` or a tab, recognised from the
    header row (the one of those that splits it into known column names).
    Column names are case-insensitive (``X,Y,Z`` is ``x,y,z``); a trailing
    delimiter (an empty last column, as spreadsheets write) is ignored.
    Everything from ``#`` to the end of a line is a comment; lines that are
    empty or only a comment are ignored (before and after the header). The
    columns may come in any order; these are required:

    ============================================  ==============================
    ``x, y, z``                                   point r_a before the motion
    ``xp, yp, zp``                                point r'_a after it
    ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz,     covariance V[r_a] (upper
    cov_zz``                                      triangle, absolute units^2)
    ``covp_xx, covp_xy, covp_xz, covp_yy,         covariance V[r'_a]
    covp_yz, covp_zz``
    ============================================  ==============================

    Every cell must be a finite decimal number with a decimal point
    (``1.5``, ``-2e-3``; not the decimal comma ``1,5``); extra columns are an
    error (so that a misspelt name is not silently ignored). The text must
    be UTF-8 (with or without a byte-order mark); UTF-16 is rejected with a
    message saying so.
    Example (two pairs, more are needed for a fit)::

        # r' = R r; covariances in m^2
        x,y,z,xp,yp,zp,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz,covp_xx,covp_xy,covp_xz,covp_yy,covp_yz,covp_zz
        0.1,0.2,3.0,0.12,0.18,3.01,1e-4,0,0,1e-4,0,2.5e-3,1e-4,0,0,1e-4,0,2.5e-3
        ...

NPZ (``.npz``)
    A NumPy archive (``numpy.savez``) with the arrays ``r`` (N, 3),
    ``r_prime`` (N, 3), ``cov`` (N, 3, 3) or (3, 3) and ``cov_prime`` (N, 3, 3)
    or (3, 3). Other arrays are ignored.

Errors in the file raise :class:`FileFormatError`, whose message is one line
naming the file, the line and the column (CSV) or the array and the index
(NPZ).
"""

from __future__ import annotations

import csv
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PointPairs", "FileFormatError", "read_pairs", "read_csv", "read_npz", "write_csv", "CSV_COLUMNS"]

_COMPONENTS = ("xx", "xy", "xz", "yy", "yz", "zz")
_SYM = {"xx": (0, 0), "xy": (0, 1), "xz": (0, 2), "yy": (1, 1), "yz": (1, 2), "zz": (2, 2)}
#: The required CSV columns, in the order :func:`write_csv` writes them.
CSV_COLUMNS = (
    ("x", "y", "z", "xp", "yp", "zp")
    + tuple(f"cov_{c}" for c in _COMPONENTS)
    + tuple(f"covp_{c}" for c in _COMPONENTS)
)


class FileFormatError(ValueError):
    """A point-pair file that cannot be read.

    Attributes
    ----------
    path : str
        The file.
    line : int or None
        1-based line number (CSV) where the problem is, if any.
    column : int or None
        1-based column number (CSV), if any.
    """

    def __init__(self, path, message: str, line: int | None = None, column: int | None = None):
        self.path = str(path)
        self.line = line
        self.column = column
        where = self.path
        if line is not None:
            where += f":{line}"
            if column is not None:
                where += f":{column}"
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class PointPairs:
    """Point pairs with covariances, as read from a file.

    Attributes
    ----------
    r, r_prime : ndarray, shape (N, 3)
    cov, cov_prime : ndarray, shape (N, 3, 3)
    lines : ndarray of int, shape (N,) or None
        For CSV input, the 1-based line of each pair (to point at a bad row).
    """

    r: np.ndarray
    r_prime: np.ndarray
    cov: np.ndarray
    cov_prime: np.ndarray
    lines: np.ndarray | None = None

    def __len__(self) -> int:
        return self.r.shape[0]

    def where(self, index: int) -> str:
        """'line L' (CSV) or 'index i' (NPZ) of pair ``index``."""
        if self.lines is not None:
            return f"line {int(self.lines[index])}"
        return f"index {index}"


def read_pairs(path) -> PointPairs:
    """Read point pairs with covariances from a CSV or NPZ file.

    Parameters
    ----------
    path : str or path-like
        A ``.npz`` file, or CSV text (any other extension); see the module
        docstring for the formats.

    Returns
    -------
    PointPairs

    Raises
    ------
    FileFormatError
        If the file is missing, empty, truncated or malformed; the message
        names the file and the line and column (CSV) or array (NPZ).
    """
    p = Path(path)
    if not p.exists():
        raise FileFormatError(p, "no such file")
    if p.is_dir():
        raise FileFormatError(p, "expected a file, got a directory")
    if p.suffix.lower() == ".npz":
        return read_npz(p)
    return read_csv(p)


def _parse_cell(text: str, path, line: int, col: int, name: str, delimiter: str = ",") -> float:
    s = text.strip()
    if not s:
        raise FileFormatError(path, f"expected a number in column '{name}', got an empty cell", line, col)
    try:
        v = float(s)
    except ValueError:
        hint = ""
        if delimiter != "," and "," in s and _is_number(s.replace(",", ".", 1)):
            hint = " (a decimal comma: expected a decimal point, e.g. 1.5)"
        raise FileFormatError(path, f"expected a number in column '{name}', got {s[:40]!r}{hint}", line, col) from None
    if not math.isfinite(v):
        raise FileFormatError(path, f"expected a finite number in column '{name}', got {s!r}", line, col)
    return v


def _sym_from_columns(values: np.ndarray, prefix: str, index: dict) -> np.ndarray:
    n = values.shape[0]
    C = np.empty((n, 3, 3))
    for comp, (i, j) in _SYM.items():
        c = values[:, index[f"{prefix}_{comp}"]]
        C[:, i, j] = c
        C[:, j, i] = c
    return C


_DELIMITERS = (",", ";", "\t")
_DELIMITER_NAMES = {",": "','", ";": "';'", "\t": "tab", "|": "'|'", " ": "space"}


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(path, f"cannot read: {exc.strerror or exc}") from None
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        order = "little" if raw[:2] == b"\xff\xfe" else "big"
        raise FileFormatError(
            path, f"expected UTF-8 text, got UTF-16 ({order}-endian byte-order mark): save the file as UTF-8 "
            "(e.g. 'CSV UTF-8' in a spreadsheet, or iconv -f UTF-16 -t UTF-8)")
    try:
        # utf-8-sig: a byte-order mark (Excel's "CSV UTF-8") is not part of the first column name
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(path, f"expected UTF-8 text, got undecodable bytes at offset {exc.start}") from None
    nul = text.find("\x00")
    if nul >= 0 and text.count("\x00") * 4 >= len(text):
        raise FileFormatError(path, "expected UTF-8 text, got NUL bytes between the characters (UTF-16 "
                                    "without a byte-order mark?): save the file as UTF-8")
    return text


def _strip_comment(line: str) -> str:
    """The line up to an inline ``# ...`` comment."""
    k = line.find("#")
    return line if k < 0 else line[:k]


def _sniff_delimiter(line: str) -> str:
    """The one of ',', ';', tab that splits the header into the most known
    column names (ties, and no known name at all: ',')."""
    def known(d):
        return sum(c.strip().lower() in CSV_COLUMNS for c in line.split(d))
    best = max(_DELIMITERS, key=lambda d: (known(d), d == ","))
    return best if known(best) > 0 else ","


def _separators_seen(line: str, expected: str) -> str:
    """'; found ';' separators' when the line holds other likely delimiters."""
    seen = [name for d, name in _DELIMITER_NAMES.items() if d != expected and d in line.strip()]
    if not seen:
        return ""
    return f"; found {' and '.join(seen)} separators"


def read_csv(path) -> PointPairs:
    """Read the CSV format (see the module docstring)."""
    path = Path(path)
    text = _read_text(path)
    header = None
    header_line = 0
    delimiter = ","
    rows: list[list[float]] = []
    lines: list[int] = []
    raw_lines = text.splitlines()
    for lineno, raw in enumerate(raw_lines, start=1):
        line = _strip_comment(raw)
        if not line.strip():
            continue
        if header is None:
            delimiter = _sniff_delimiter(line)
            cells = next(csv.reader([line], delimiter=delimiter))
            if len(cells) > 1 and not cells[-1].strip():
                cells = cells[:-1]  # a trailing delimiter on the header
            header = [c.strip().lower() for c in cells]
            header_line = lineno
            _check_header(path, header, lineno, line, delimiter)
            continue
        cells = next(csv.reader([line], delimiter=delimiter))
        if len(cells) == len(header) + 1 and not cells[-1].strip():
            cells = cells[:-1]  # a trailing delimiter on this row
        if all(not c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            sep = {",": "comma", ";": "semicolon", "\t": "tab"}[delimiter]
            raise FileFormatError(
                path,
                f"expected {len(header)} {sep}-separated values as in the header (line {header_line}), "
                f"got {len(cells)}" + (" (truncated row?)" if len(cells) < len(header) else "")
                + _separators_seen(line, delimiter),
                lineno,
            )
        rows.append([_parse_cell(c, path, lineno, k + 1, header[k], delimiter) for k, c in enumerate(cells)])
        lines.append(lineno)
    if header is None:
        raise FileFormatError(path, "expected a header row and point pairs, got an empty file")
    if not rows:
        raise FileFormatError(path, "expected point pairs after the header, got none", header_line)
    values = np.array(rows)
    index = {name: k for k, name in enumerate(header)}
    r = values[:, [index["x"], index["y"], index["z"]]]
    rp = values[:, [index["xp"], index["yp"], index["zp"]]]
    return PointPairs(
        np.ascontiguousarray(r),
        np.ascontiguousarray(rp),
        _sym_from_columns(values, "cov", index),
        _sym_from_columns(values, "covp", index),
        np.array(lines),
    )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_header(path, header: list[str], lineno: int, line: str = "", delimiter: str = ",") -> None:
    if any(_is_number(name) for name in header):
        k = next(k for k, name in enumerate(header, start=1) if _is_number(name))
        raise FileFormatError(
            path, f"expected a header row naming the columns ({', '.join(CSV_COLUMNS[:3])}, ...), got a number", lineno, k
        )
    if len(header) == 1 and header[0] not in CSV_COLUMNS:
        raise FileFormatError(
            path, f"expected a header row of column names separated by ',', ';' or tab, got {line.strip()[:60]!r}"
            + _separators_seen(line, delimiter), lineno)
    seen = {}
    for k, name in enumerate(header, start=1):
        if name in seen:
            raise FileFormatError(path, f"column '{name}' appears twice (columns {seen[name]} and {k})", lineno, k)
        seen[name] = k
    for k, name in enumerate(header, start=1):
        if name not in CSV_COLUMNS:
            raise FileFormatError(path, f"unknown column {name!r}; expected the columns {', '.join(CSV_COLUMNS)}", lineno, k)
    missing = [c for c in CSV_COLUMNS if c not in seen]
    if missing:
        raise FileFormatError(path, f"missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)}", lineno)


_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip archive's first entry, or an empty one
_NPY_MAGIC = b"\x93NUMPY"


def _describe(head: bytes) -> str:
    """What a file that starts with ``head`` looks like, in words."""
    if not head:
        return "an empty file"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return f"a binary file starting {head[:16]!r}"
    first = text.lstrip("\ufeff").splitlines()[0] if text.strip() else ""
    return f"a text file starting {first[:40]!r}"


def read_npz(path) -> PointPairs:
    """Read the NPZ format (see the module docstring)."""
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise FileFormatError(path, f"cannot read: {exc.strerror or exc}") from None
    # the file is opened here, not by np.load, which leaves its own handle
    # open when the archive turns out to be unreadable
    with fh:
        head = fh.read(64)
        fh.seek(0)
        if not head.startswith(_ZIP_MAGIC) and not head.startswith(_NPY_MAGIC):
            # np.load would try to unpickle it, and its error suggests allow_pickle: never do that
            raise FileFormatError(path, f"expected a .npz archive made by numpy.savez, got {_describe(head)}, "
                                        "which is not an NPZ archive")
        try:
            archive = np.load(fh, allow_pickle=False)
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
            why = "" if "pickle" in str(exc) else f" ({exc})"
            raise FileFormatError(path, f"expected a .npz archive made by numpy.savez, got a truncated or "
                                        f"corrupt archive{why}") from None
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise FileFormatError(path, "expected a NumPy .npz archive (numpy.savez), got a single .npy array")
        with archive:
            missing = [k for k in ("r", "r_prime", "cov", "cov_prime") if k not in archive.files]
            if missing:
                raise FileFormatError(
                    path,
                    f"missing array{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                    f"(has: {', '.join(archive.files) or 'none'})",
                )
            try:
                arrays = {k: np.asarray(archive[k]) for k in ("r", "r_prime", "cov", "cov_prime")}
            except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
                raise FileFormatError(path, f"truncated or corrupt archive ({exc})") from None
    out = {}
    n = None
    for key in ("r", "r_prime"):
        a = arrays[key]
        if a.dtype.kind not in "iuf":
            raise FileFormatError(path, f"array '{key}': expected numbers, got dtype {a.dtype}")
        if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
            want = "(N, 3)" if n is None else f"({n}, 3) to match 'r'"
            raise FileFormatError(path, f"array '{key}': expected shape {want}, got {a.shape}")
        n = a.shape[0]
        out[key] = a.astype(float)
    if n == 0:
        raise FileFormatError(path, "expected point pairs, got empty arrays")
    for key in ("cov", "cov_prime"):
        a = arrays[key]
        if a.dtype.kind not in "iuf":
            raise FileFormatError(path, f"array '{key}': expected numbers, got dtype {a.dtype}")
        if a.shape == (3, 3):
            a = np.broadcast_to(a, (n, 3, 3))
        elif a.shape != (n, 3, 3):
            raise FileFormatError(path, f"array '{key}': expected shape ({n}, 3, 3) or (3, 3), got {a.shape}")
        out[key] = np.array(a, dtype=float)
    for key, a in out.items():
        bad = ~np.isfinite(a.reshape(n, -1)).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise FileFormatError(path, f"array '{key}': expected finite numbers, got NaN or inf at index {i}")
    return PointPairs(out["r"], out["r_prime"], out["cov"], out["cov_prime"], None)


def write_csv(path, r, r_prime, cov, cov_prime, *, comment: str | None = None) -> None:
    """Write point pairs in the CSV format read by :func:`read_csv`.

    Parameters
    ----------
    path : str or path-like
    r, r_prime : array-like, shape (N, 3)
    cov, cov_prime : array-like, shape (N, 3, 3) or (3, 3)
    comment : str, optional
        Written first as ``# comment`` lines.
    """
    r = np.asarray(r, float)
    rp = np.asarray(r_prime, float)
    n = r.shape[0]
    C = np.broadcast_to(np.asarray(cov, float), (n, 3, 3))
    Cp = np.broadcast_to(np.asarray(cov_prime, float), (n, 3, 3))
    cols = [r, rp]
    for M in (C, Cp):
        cols.append(np.stack([M[:, i, j] for i, j in _SYM.values()], axis=1))
    table = np.concatenate(cols, axis=1)
    with open(path, "w", encoding="utf-8", newline="") as fh:
        if comment:
            for line in comment.splitlines():
                fh.write(f"# {line}\n")
        fh.write(",".join(CSV_COLUMNS) + "\n")
        for row in table:
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
