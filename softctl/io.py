"""Reading user files: numeric CSV with line/column errors, TOML parameter files."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .errors import FileFormatError


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def read_numeric_csv(path, n_cols: int | None = None, required: list[str] | None = None,
                     allow_header: bool = True) -> tuple[np.ndarray, list[str] | None]:
    """Read a CSV of numbers; the header row is optional (detected: no cell is a number).

    Parameters
    ----------
    path : file path
    n_cols : if given, every data row must have exactly this many cells
    required : if given, a header is mandatory and must contain these columns; the
        returned array holds them in this order

    Returns
    -------
    data : array (rows, cols), float
    header : column names, or None when the file has no header

    Raises
    ------
    FileFormatError
        naming file, line (1-based) and column (1-based) of the first bad cell.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise FileFormatError(f"cannot read {path}: {e.strerror}") from None
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(text.splitlines())) if any(c.strip() for c in r)]
    if not rows:
        raise FileFormatError(f"{path}: no data rows")
    header = None
    first_line, first = rows[0]
    if allow_header and not any(_is_number(c.strip()) for c in first):
        header = [c.strip() for c in first]
        rows = rows[1:]
    if required is not None:
        if header is None:
            raise FileFormatError(
                f"{path} line 1: a header naming the columns {', '.join(required)} is required")
        missing = [c for c in required if c not in header]
        if missing:
            raise FileFormatError(
                f"{path} line 1: missing column {missing[0]!r} (have {', '.join(header)}; "
                f"need {', '.join(required)})")
    if not rows:
        raise FileFormatError(f"{path}: no data rows after the header")
    width = n_cols if n_cols is not None else (len(header) if header else len(rows[0][1]))
    data = np.empty((len(rows), width if required is None else len(header)))
    for j, (line, r) in enumerate(rows):
        cells = [c.strip() for c in r]
        expect = data.shape[1]
        if len(cells) != expect:
            raise FileFormatError(f"{path} line {line}: {len(cells)} values, expected {expect}")
        for c, cell in enumerate(cells):
            try:
                v = float(cell)
            except ValueError:
                raise FileFormatError(
                    f"{path} line {line}, column {c + 1}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise FileFormatError(f"{path} line {line}, column {c + 1}: {cell!r} is not finite")
            data[j, c] = v
    if required is not None:
        idx = [header.index(c) for c in required]
        return data[:, idx], list(required)
    return data, header


def read_toml(path) -> dict:
    """Parse a TOML file; errors become :class:`FileFormatError` with the file name."""
    import tomllib

    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise FileFormatError(f"cannot read {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise FileFormatError(f"{path}: invalid TOML: {e}") from None
