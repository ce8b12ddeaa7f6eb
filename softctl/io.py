"""User files: numeric CSV with line/column errors, TOML parameter files, safe output paths."""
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
    text = read_text(path)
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


def read_text(path) -> str:
    """A text file's contents (UTF-8; a leading byte-order mark, as spreadsheets write it, is no
    part of the text); a file that cannot be read, or is not UTF-8 text (a binary file, a
    spreadsheet export in Latin-1), is :class:`FileFormatError` naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FileFormatError(f"cannot read {path}: {e.strerror}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise FileFormatError(f"{path} line {line}: not UTF-8 text (byte 0x{data[e.start]:02x}); "
                              "save it as UTF-8") from None


def read_toml(path) -> dict:
    """Parse a TOML file; errors become :class:`FileFormatError` with the file name."""
    import tomllib

    try:
        return tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as e:
        raise FileFormatError(f"{Path(path)}: invalid TOML: {e}") from None


def check_output_path(out, inputs=(), force: bool = False, what: str = "--out",
                      exists_hint: str = "use --force to replace it", suffixes=None,
                      others=()) -> Path:
    """Where a command may write ``out``, checked before any work starts.

    Refused (:class:`~softctl.errors.InputError` naming the option, the path and the rule):
    one of the command's ``inputs``; another output of the same command (``others``); a
    symbolic link (never written through); a directory or other non-regular file; an existing
    file unless ``force``; a name whose extension is not one of ``suffixes`` (lower-case, with
    the dot, e.g. ``(".csv", ".parquet")``; None: any); a folder that does not exist (never
    created) or that this process cannot write to.

    Parameters
    ----------
    out : path to write
    inputs : paths the command reads (None entries are skipped)
    force : allow replacing an existing regular file
    what : the option's name in messages (``--log``, ``--plot``)
    exists_hint : what the message tells the user to do about an existing file
    suffixes : allowed extensions, or None
    others : paths of the command's other outputs

    Returns
    -------
    pathlib.Path
    """
    import os

    from .errors import InputError

    p = Path(out)
    for kind, paths in (("an input of this command", inputs), ("another output of this command", others)):
        for i in paths:
            if i is None:
                continue
            try:
                same = p.exists() and Path(i).exists() and p.samefile(i)
            except OSError:
                same = False
            if same or p.resolve() == Path(i).resolve():
                raise InputError(f"{what} {out}: it is {kind} ({i}); write to another file")
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise InputError(f"{what} {out}: unsupported extension {p.suffix or '(none)'!r}; use "
                         f"{', '.join(suffixes)}")
    if p.is_symlink():
        raise InputError(f"{what} {out} is a symbolic link; refusing to write through it")
    if p.exists() and not p.is_file():
        raise InputError(f"{what} {out} is not a regular file")
    if p.exists() and not force:
        raise InputError(f"{what} {out} exists; {exists_hint}")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{what} {out}: folder {folder} does not exist (it is not created)")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{what} {out}: folder {folder} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise InputError(f"{what} {out} is not writable")
    # os.access answers "yes" for root and knows nothing of read-only mounts or /proc: create
    # (and remove) a file there, so that a run is never lost to an output it cannot write
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".softctl-probe-")
    except OSError as e:
        raise InputError(f"{what} {out}: folder {folder} is not writable ({e.strerror})") from None
    os.close(fd)
    os.unlink(probe)
    return p


def open_output(path, force: bool = False):
    """Open ``path`` for writing bytes without following a symbolic link, as a raw file descriptor.

    A new file is created exclusively (``O_EXCL``: a file or link that appeared since the check
    is refused, not overwritten); with ``force`` an existing regular file is replaced by a new
    one. Returns the descriptor (``os.open``); raises :class:`~softctl.errors.InputError`.
    """
    import errno
    import os

    from .errors import InputError

    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    if force and p.is_file() and not p.is_symlink():
        p.unlink()
    try:
        return os.open(p, flags, 0o666)
    except OSError as e:
        if e.errno in (errno.EEXIST, errno.ELOOP):
            raise InputError(f"{path} appeared (or became a symbolic link) after it was checked; "
                             "not written") from None
        raise


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder (whole or not at all).

    The final rename replaces the name itself: a symbolic link planted there is replaced, never
    followed.
    """
    import os
    import tempfile

    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=str(path.parent or Path(".")))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)       # as an ordinary file, not mkstemp's 0600
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder (whole or not at all)."""
    write_bytes_atomic(path, text.encode())


#: extensions of the figures the commands write (matplotlib writes these without extra packages)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def save_figure(fig, path) -> Path:
    """Save a matplotlib figure to ``path`` atomically (see :func:`write_bytes_atomic`); the
    format follows the extension."""
    import io as _io

    path = Path(path)
    buf = _io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".").lower() or "png", dpi=110)
    write_bytes_atomic(path, buf.getvalue())
    return path
