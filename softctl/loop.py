"""The run loop: controller + estimator + plant at a fixed rate, every step logged.

One step ``k`` at time ``t_k`` reads::

    x = estimator.make_step(y)        # Measurement y_k -> Estimate
    u = controller.make_step(x)       # Estimate -> pressure command, Pa, (n,)
    y = plant.make_step(u)            # safety layer -> driver; tick; read -> y_{k+1}

The plant is a :class:`~softctl.hardware.plant.HardwarePlant`, so the command
always goes through the safety layer (a bare driver given to :func:`run_loop` is
wrapped in one); the loop has no other way to the hardware.

Conventions the loop relies on (all optional):

* ``controller.info`` / ``estimator.info``: a mapping of scalars updated by
  ``make_step``, logged as ``ctrl_<key>`` / ``estinfo_<key>`` columns. Keys with a
  fixed meaning: ``status`` (str, e.g. the solver's return status), ``solve_time``
  (s), ``fallback`` (bool: the command is the previous plan's next input, not a
  fresh solve). The columns ``ctrl_status``, ``ctrl_solve_time``, ``ctrl_fallback``
  are always in the log (empty when the controller gives none).
* reference preview: with ``reference`` given (a callable ``r(times) -> (len(times), d)``,
  times in s from the start of the run), a controller with
  ``set_reference(times, values)`` gets, before every ``make_step``, the grid
  ``t_k + dt * arange(H + 1)`` and the reference on it, where ``H`` is the
  controller's ``horizon`` attribute (0 if absent). ``r(t_k)`` is logged as ``ref_<j>``
  (``j = 1 .. d``; for tracking, the tip's x, y, z).
* ``Estimate.extra`` entries are logged as ``est_<key>``.

Log: one row per step, written to the operating system when the step ends (also
when the step fails: the row then has the fault in the ``fault`` column), so a
crash loses at most the step in progress. Rows are written whole or not at all:
each row is one ``write`` of its complete text, and a write that fails part-way
(a full disk, a file-size limit) is cut back to the end of the previous row. A
failed log write is a fault like any other: the run stops and vents. A run that
ends on a fault not already in a row (a stop request before the first step, the
failed write itself, a vent that failed on shutdown) gets a final *fault row*:
``step`` and ``t`` empty, ``wall`` and ``fault`` filled. :func:`read_log` refuses
a file whose last row is cut, naming its line. Numbered columns are
1-based, as people and the papers number bellows: ``i = 1 .. N`` is bellows ``i``
(the model's input ``i - 1`` in the 0-based Python API). Columns: ``step, t``
(s, loop time), ``wall`` (s since start), ``cmd_<i>`` (the controller's request,
Pa), ``sent_<i>`` (what the safety layer sent, Pa; empty if nothing was sent),
``meas_<i>`` (measured, Pa), ``sens_<key>`` (SI), ``est_p_<i>``, ``est_payload``
(kg), ``est_payload_std`` (kg), ``est_<extra>``, ``ref_<j>``, controller/estimator
info, ``est_time, ctrl_time, plant_time, compute_time, lateness`` (s), ``miss``
(0/1), ``clamped``, ``slewed`` (channels changed by the safety layer), ``fault``,
for a simulated rig its hidden truth at ``t`` as ``true_<key>`` (tip ``true_x``,
``true_y``, ``true_z`` in m, ``true_length``, ``true_alpha``, ``true_beta``,
``true_payload``, ``true_p_<i>`` the pressure in bellows ``i``), and ``extra`` (JSON
of any key first seen after the first row, which fixed the header). With a channel
map that is not one to one (:mod:`softctl.hardware.wiring`) the log also has, per
*driver* channel ``c = 1 .. M`` (where limits, slew and vents act), ``drv_sent_<c>``
and ``drv_meas_<c>`` (Pa, the raw reading before sensor gains are divided out).

``sensor_rejects`` counts the non-finite sensor values left out so far (per sensor and
key in :attr:`RunResult.sensor_rejects_by_key`).

Sensor columns: the keys the sensors declare and, for sensors that declare none,
the keys of the reading the plant takes when it opens
(:class:`~softctl.hardware.plant.HardwarePlant`); the header is fixed after that,
so a key first reported later goes to ``extra``. CSV by default; Parquet (``log_format="parquet"`` or a ``.parquet``
path, needs pyarrow) is written from a CSV journal (``<path>.journal.csv``)
when the run ends, so the flush guarantee holds for Parquet too; the journal is
removed once the Parquet file is written. The Parquet file carries the columns' SI units
(:func:`column_units`) as field metadata ``unit``, as the file's ``softctl.units`` and as
pandas' ``attrs["units"]``. MCAP (``.mcap``, needs ``mcap``;
:mod:`softctl.mcap_log`) writes the same rows as typed channels for Foxglove and
ROS 2 tools, under the same rules. The log file is never written through a
symbolic link, no folder is created for it, and an existing file is replaced only
with ``overwrite=True`` (the default of the Python API; the CLI asks for ``--force``).

Deadline misses: in simulated time a step misses when its compute time
(estimator + controller) exceeds ``dt``; against the wall clock, when it ends
after its tick. Deadlines are enforced only against the wall clock, where a late
command reaches real valves late: there a step whose compute time (or lateness)
exceeds ``overrun_limit`` (default: the watchdog period) aborts the run with
:class:`~softctl.errors.SafetyError` before its late command is sent. In simulated
time nothing waits for the controller, so a slow step (the first IPOPT solve, a loaded
machine) is not a deadline abort: it is counted (:attr:`RunResult.deadline_misses`,
the ``miss`` column), and :meth:`RunResult.summary` says when the controller could not
keep up with real time (``keeps_real_time``). The safety layer's watchdog still runs on
the wall clock, on the simulated rig too (it is the same layer that guards hardware): a
step longer than its period (``--safety watchdog``, default 1 s) vents and ends the run
with :class:`~softctl.errors.SafetyError`.

``progress(done, total)``, if given, is called after every step (steps done, steps in
all): a progress bar's hook (:class:`softctl.progress.Progress` throttles it).

An estimator with a ``check_sensor_keys(keys)`` method (the payload EKF) is given the
sensors' keys once the plant is open (vented, sensor keys probed) and before the first
command, and refuses sensors that cannot serve it before anything is pressurised.
``before_start(plant)``, if given, is called next: a place for further such checks.

Any exception vents and closes the plant; the rows already written stay in the
log. A stop request (SIGINT/Ctrl-C, SIGTERM, SIGHUP, when the loop runs in the
main thread; :mod:`softctl.stopping`) first lets the current step finish, so its
row is complete, and then stops the run with :class:`~softctl.stopping.Interrupted`
(a :class:`KeyboardInterrupt`; the row's ``fault`` says which signal); a second
request interrupts at once, for a driver call that hangs. A request wins over a fault
that came after it: a run that fails on its own while a stop is pending (an open that
timed out, a step's exception) still ends as the stop, with exit status 128 + signal, the
other fault named in its message (and in its step's row); only a failed vent stays the
fault (the worse news; the stop is named in it). Nothing interrupts the
vent. Bound: the vent is sent at most one step after the request, i.e. within
``dt`` plus the step's compute time (which ``overrun_limit`` caps) plus the
driver's own call time. A vent that fails is tried again
(:data:`~softctl.hardware.plant.VENT_PAUSES`); if every try fails, the run raises
:class:`~softctl.hardware.plant.VentFailed` (the fault that ended the run is its
context and is named in its message), :attr:`RunResult.vent_failure` says so and
the log's final row too.
"""
from __future__ import annotations

import csv
import errno
import gc
import io
import json
import math
import numbers
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from . import stopping
from .errors import FileFormatError, InputError, ParameterError, SafetyError
from .interfaces import PassThrough

LOG_FORMATS = ("csv", "parquet", "mcap")
#: log file extensions and their formats
LOG_SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".mcap": "mcap"}


class LogWriteError(OSError):
    """Writing a row to the run log failed (full disk, file-size limit, I/O error).

    An :class:`OSError` with the original ``errno``; the run stops and vents.
    """


# -- log writing -----------------------------------------------------------------------

def _cell(v):
    """A value as the csv module should write it: bools as 0/1 (floats and None as they are:
    csv writes floats with repr, None as an empty cell; NaN becomes "nan")."""
    t = type(v)
    if t is float or t is str or v is None or t is int:
        return v
    if t is bool or t is np.bool_:
        return 1 if v else 0
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


#: units of the run log's own columns (README, "The run loop"); see :func:`column_units`
_UNIT_OF = {"t": "s", "wall": "s", "est_time": "s", "ctrl_time": "s", "plant_time": "s", "compute_time": "s",
            "lateness": "s", "ctrl_solve_time": "s", "est_payload": "kg", "est_payload_std": "kg"}
_UNIT_PREFIXES = (("drv_sent_", "Pa"), ("drv_meas_", "Pa"), ("est_p_", "Pa"), ("cmd_", "Pa"), ("sent_", "Pa"),
                  ("meas_", "Pa"), ("true_p_", "Pa"))
#: units of sensor and truth keys, by the key's last dotted part (a chain's ``s1.length``)
_KEY_UNITS = {"length": "m", "x": "m", "y": "m", "z": "m", "alpha": "rad", "beta": "rad", "payload": "kg"}


def column_units(columns) -> dict[str, str]:
    """``{column: SI unit}`` of the log columns whose unit the log knows: pressures (Pa), times
    (s), the payload estimate (kg), and the sensor and truth keys ``length``, ``x``, ``y``, ``z``
    (m), ``alpha``, ``beta`` (rad), ``payload`` (kg). Counts, flags, text, references (their
    meaning depends on the trajectory) and keys a plug-in chose are left out."""
    out = {}
    for c in columns:
        unit = _UNIT_OF.get(c)
        if unit is None:
            for prefix, u in _UNIT_PREFIXES:
                if c.startswith(prefix) and c[len(prefix):].isdigit():
                    unit = u
                    break
        if unit is None and c.startswith(("sens_", "true_")):
            unit = _KEY_UNITS.get(c.split("_", 1)[1].rsplit(".", 1)[-1])
        if unit is not None:
            out[c] = unit
    return out


def log_format(path, fmt: str | None = None) -> str:
    """The log format of ``path``: ``fmt`` if given, else from the extension (CSV for any other)."""
    if fmt is None:
        fmt = LOG_SUFFIXES.get(Path(path).suffix.lower(), "csv")
    if fmt not in LOG_FORMATS:
        raise ParameterError(f"log format {fmt!r}; allowed: {', '.join(LOG_FORMATS)}")
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise ParameterError("a Parquet log needs pyarrow (pip install 'softctl[parquet]'); "
                                 "or write CSV") from None
    if fmt == "mcap":
        from .mcap_log import require_mcap

        require_mcap()
    return fmt


class RowFile:
    """An append-only file of whole records: each :meth:`append` is written completely or not at
    all (a write that fails part-way is cut back to the end of the previous record).

    Opened without following a symbolic link and exclusively (``O_EXCL``) unless ``overwrite``
    (then an existing regular file is replaced). ``os.write`` goes to the operating system at
    once: a crash of the process loses nothing appended.
    """

    def __init__(self, path, overwrite: bool = True):
        from .io import open_output

        self.path = Path(path)
        self.fd = open_output(self.path, force=overwrite)
        self.size = 0

    def append(self, data: bytes) -> None:
        """Write ``data`` whole; on failure the file ends where it did before, and
        :class:`LogWriteError` is raised."""
        done = 0
        try:
            while done < len(data):
                n = os.write(self.fd, data[done:] if done else data)
                if n <= 0:
                    raise OSError(errno.EIO, "short write")
                done += n
        except OSError as e:
            try:
                os.ftruncate(self.fd, self.size)
                os.lseek(self.fd, self.size, os.SEEK_SET)
            except OSError:
                pass
            raise LogWriteError(e.errno or errno.EIO, f"writing the log failed: {e.strerror or e}",
                                str(self.path)) from None
        self.size += done

    def drop_last(self, size: int) -> None:
        """Cut the file back to ``size`` bytes (the end of an earlier record)."""
        os.ftruncate(self.fd, size)
        os.lseek(self.fd, size, os.SEEK_SET)
        self.size = size

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class StepLog:
    """Row-per-step log file; the header is fixed by the first row.

    Parameters
    ----------
    path : output file (never written through a symbolic link; its folder must exist)
    fmt : "csv", "parquet" or "mcap" (default: from the extension; parquet needs pyarrow,
        mcap the mcap package: checked here, before any run starts)
    overwrite : replace an existing file (False: an existing file is an error)

    Attributes
    ----------
    rows : rows written
    fault_row_lost : the final fault row could not be written (the file is whole up to the
        row before it)
    """

    def __init__(self, path, fmt: str | None = None, overwrite: bool = True):
        from .io import check_output_path

        self.path = check_output_path(path, force=overwrite, what="log")
        self.fmt = log_format(self.path, fmt)
        self.columns: list[str] | None = None
        self.rows = 0
        self.fault_row_lost = False
        if self.fmt == "mcap":
            from .mcap_log import McapRows

            self.journal = self.path
            self._out = McapRows(self.path, overwrite)
        else:
            self.journal = self.path if self.fmt == "csv" else self.path.with_name(self.path.name + ".journal.csv")
            if self.fmt == "parquet":
                from .io import check_output_path

                check_output_path(self.journal, force=overwrite, what="log journal")
            self._out = _CsvRows(self.journal, overwrite)

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row (whole or not at all; :class:`LogWriteError` on failure)."""
        if self.columns is None:
            self.columns = [k for k in row if k != "extra"] + ["extra"]
            self._known = set(self.columns)
            self._out.start(self.columns, row)
        known = self._known
        extra = {k: v for k, v in row.items() if k not in known}
        if "extra" in row and row["extra"]:
            extra.update(row["extra"])
        get = row.get
        vals = [get(c) for c in self.columns[:-1]]
        vals.append(json.dumps(extra, default=_json_default) if extra else "")
        self._out.append(vals)
        self.rows += 1

    def write_fault(self, message: str, wall: float) -> bool:
        """Append a final fault row (``step`` and ``t`` empty). If the file has no room for it,
        the last data row is dropped to make room once; returns False if it still failed
        (:attr:`fault_row_lost`)."""
        row = {"step": None, "t": None, "wall": wall, "fault": message}
        if self.columns is None:
            row = {**row, **dict.fromkeys(_FIXED_TAIL), "fault": message}
        try:
            self.write(row)
            return True
        except LogWriteError:
            pass
        if self._out.drop_last_row():
            self.rows -= 1
            try:
                self.write({**row, "fault": f"{message} (the last step's row was dropped to make room "
                                            "for this one)"})
                return True
            except LogWriteError:
                pass
        self.fault_row_lost = True
        return False

    def close(self) -> Path:
        """Close the file; for Parquet convert the journal. Returns the log path."""
        self._out.close()
        if self.fmt == "parquet":
            import pyarrow.csv as pacsv
            import pyarrow.parquet as pq

            if self.rows == 0 and self.columns is None:
                self.journal.write_text("step\n")
            table = pacsv.read_csv(str(self.journal))
            table = _with_units(table)
            from .io import write_bytes_atomic

            sink = io.BytesIO()
            pq.write_table(table, sink)
            write_bytes_atomic(self.path, sink.getvalue())
            self.journal.unlink()
        return self.path


def _with_units(table):
    """The Parquet table with its columns' units (:func:`column_units`): per field as metadata
    ``unit``, and for the whole file as ``softctl.units`` and as pandas' ``attrs`` (so
    ``pandas.read_parquet(path).attrs["units"]["meas_1"] == "Pa"``)."""
    import pyarrow as pa

    units = column_units(table.column_names)
    fields = [f.with_metadata({**(f.metadata or {}), b"unit": units[f.name].encode()}) if f.name in units else f
              for f in table.schema]
    text = json.dumps(units).encode()
    meta = {**(table.schema.metadata or {}), b"softctl.units": text,
            b"PANDAS_ATTRS": json.dumps({"units": units}).encode()}
    return table.cast(pa.schema(fields, metadata=meta))


class _CsvRows:
    """CSV rows on a :class:`RowFile`: the header, then one record per row."""

    def __init__(self, path, overwrite: bool):
        self.file = RowFile(path, overwrite)
        self._buf = io.StringIO()
        self._w = csv.writer(self._buf)
        self._ends = [0, 0]           # file size at the end of the last two rows

    def _record(self, vals) -> None:
        buf = self._buf
        buf.seek(0)
        buf.truncate()
        self._w.writerow(vals)
        self.file.append(buf.getvalue().encode())
        self._ends = [self._ends[1], self.file.size]

    def start(self, columns, first_row) -> None:
        self._record(columns)
        self._ends = [self.file.size, self.file.size]

    def append(self, vals) -> None:
        self._record([_cell(v) for v in vals])

    def drop_last_row(self) -> bool:
        prev, last = self._ends
        if last <= prev:
            return False
        self.file.drop_last(prev)
        self._ends = [prev, prev]
        return True

    def close(self) -> None:
        self.file.close()


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)


def _read_parquet(path: Path):
    """The pyarrow table of a Parquet log, with unique column names; a file pyarrow cannot read
    (not Parquet, empty, cut short: no footer) is :class:`FileFormatError` naming it."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ParameterError(f"{path}: reading a Parquet log needs pyarrow (pip install "
                             "'softctl[parquet]')") from None
    try:
        t = pq.read_table(str(path))
    except (pa.ArrowException, OSError, EOFError) as e:
        why = " ".join(str(e).split())
        why = why.split("': ", 1)[1] if why.startswith("Could not open Parquet input source '") else why
        raise FileFormatError(f"{path}: not a readable Parquet file (file size {path.stat().st_size} bytes: "
                              f"{why}): not Parquet, or cut short, e.g. written when the disk was full") from None
    seen: dict[str, int] = {}
    for j, h in enumerate(t.column_names):
        if h in seen:
            raise FileFormatError(f"{path}: column name {h!r} appears twice (columns {seen[h] + 1} and {j + 1})")
        seen[h] = j
    return t


def read_log(path) -> dict[str, np.ndarray]:
    """Columns of a run log (CSV, Parquet or MCAP) as arrays: numbers as float (empty -> nan), text as str.

    A CSV log whose last row is cut (no line end) or has a different number of cells than the
    header is refused with :class:`~softctl.errors.FileFormatError` naming the line; an MCAP
    log likewise names the cut record or the incomplete step (:func:`softctl.mcap_log.read_mcap`).
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such log file")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        from .mcap_log import read_mcap

        return read_mcap(path)
    if suffix in (".parquet", ".pq"):
        t = _read_parquet(path)
        out = {}
        for name in t.column_names:
            col = t.column(name).to_pylist()
            try:
                out[name] = np.array([np.nan if v is None else float(v) for v in col])
            except (TypeError, ValueError):
                out[name] = np.array(["" if v is None else str(v) for v in col])
        return out
    from .io import read_text

    text = read_text(path)              # names a file that is not UTF-8 text and its line
    if not text:
        raise FileFormatError(f"{path}: empty log")
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
        body, lines = [], []
        for r in reader:
            body.append(r)
            lines.append(reader.line_num)
    except csv.Error as e:
        raise FileFormatError(f"{path} line {reader.line_num}: {e} (a cut row?)") from None
    if not text.endswith(("\n", "\r")):
        raise FileFormatError(f"{path} line {reader.line_num}: the last row is cut (no line end): a partial "
                              "row, e.g. written when the disk was full; the rows before it are whole")
    for r, line in zip(body, lines):
        if len(r) != len(header):
            raise FileFormatError(f"{path} line {line}: {len(r)} cells, the header has {len(header)}: a "
                                  "partial or malformed row")
    out = {}
    for j, name in enumerate(header):
        cells = [r[j] for r in body]
        try:
            out[name] = np.array([float(c) if c != "" else np.nan for c in cells])
        except ValueError:
            out[name] = np.array(cells)
    return out


# -- plot helpers (also used by TrackingResult.plot) ------------------------------------

def _channel_styles(n: int) -> list[tuple[tuple, str]]:
    """``(colour, line style)`` for ``n`` channel traces, no two colours alike: tab10 up to 10
    channels; up to 20 tab20's ten dark shades, then its light ones dashed (a chain's
    ``s2.P6`` no longer repeats ``s1.P2``'s orange); beyond 20 a continuous colour map with
    the line styles cycling."""
    import matplotlib

    if n <= 10:
        return [(tuple(c), "-") for c in matplotlib.colormaps["tab10"].colors[:n]]
    if n <= 20:
        c = matplotlib.colormaps["tab20"].colors
        order = [*range(0, 20, 2), *range(1, 20, 2)]
        return [(tuple(c[order[k]]), "-" if k < 10 else "--") for k in range(n)]
    cmap = matplotlib.colormaps["turbo"]
    return [(tuple(cmap(k / (n - 1))), ("-", "--", "-.", ":")[k % 4]) for k in range(n)]


def _middle(text: str, keep: int) -> str:
    """``text`` shortened to ``keep`` characters by an ellipsis in its middle."""
    if len(text) <= keep:
        return text
    head = (keep - 1) // 2
    return text[:head] + "\u2026" + text[len(text) - (keep - 1 - head):]


def _fit_suptitle(fig, paragraphs, max_lines: int = 2, width: float = 0.96):
    """Set ``fig``'s suptitle to ``paragraphs`` (one string each), every paragraph wrapped at
    spaces (a long path broken where it must) to fit ``width`` of the figure's width, one
    that needs more than ``max_lines`` lines shortened in its middle. Returns the Text."""
    import textwrap

    title = fig.suptitle("")
    avail = width * fig.bbox.width
    out = []
    for text in paragraphs:
        text = " ".join(str(text).split())
        while True:
            fitted = None
            for chars in range(len(text), 9, -2):
                lines = textwrap.wrap(text, chars, break_on_hyphens=False) or [""]
                if len(lines) > max_lines:
                    break
                title.set_text("\n".join(lines))
                if title.get_window_extent().width <= avail:
                    fitted = lines
                    break
            if fitted is not None or len(text) <= 12:
                out.extend(fitted or [text])
                break
            text = _middle(text, int(len(text) * 0.85))
    title.set_text("\n".join(out))
    return title


def _legend_above(ax, handles=None, labels=None, fontsize: float = 8):
    """A legend above ``ax``, outside its data, in as many columns as the axes' width takes
    (the figure's layout engine makes room for its rows)."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    if not labels:
        return None
    fig = ax.get_figure()
    # the axes' width once laid out: about 80 % of its grid column (labels and margins the rest)
    spec = ax.get_subplotspec()
    cols = spec.colspan.stop - spec.colspan.start
    avail = 0.8 * fig.bbox.width * cols / spec.get_gridspec().ncols
    for ncol in range(len(labels), 0, -1):
        leg = ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=ncol,
                        fontsize=fontsize, borderaxespad=0.0, frameon=False)
        if leg.get_window_extent().width <= avail:
            break
    return leg


def _legend_right(ax, handles=None, labels=None, fontsize: float = 8):
    """A legend right of ``ax``, outside its data (two columns past 14 entries)."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    if not labels:
        return None
    return ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=fontsize,
                     borderaxespad=0.0, ncol=1 if len(labels) <= 14 else 2)


def _numbers(column) -> np.ndarray:
    """A log column as floats; all nan for a column of text (a plug-in's own key)."""
    try:
        return np.asarray(column, dtype=float)
    except (TypeError, ValueError):
        return np.full(len(column), np.nan)


def _unwrap(a: np.ndarray) -> np.ndarray:
    """``np.unwrap`` over the finite samples of ``a`` (rad), non-finite ones left in place."""
    a = np.array(a, dtype=float)
    ok = np.isfinite(a)
    a[ok] = np.unwrap(a[ok])
    return a


#: bend (alpha) below which the run plot leaves the bending direction (beta) out, rad
_STRAIGHT_RAD = math.radians(2.0)
#: how a sensor panel of the run plot shows an SI unit: (label unit, scale from SI)
_PLOT_UNITS = {"m": ("mm", 1e3), "rad": ("deg", 180 / math.pi), "kg": ("kg", 1.0)}


# -- result ----------------------------------------------------------------------------

def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"median": math.nan, "p95": math.nan, "p99": math.nan, "max": math.nan}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


@dataclass
class RunResult:
    """What a run did.

    Attributes
    ----------
    steps : steps completed (rows in the log with a sent command)
    rows : rows written to the log (steps + the failed one, if any)
    rate : loop rate, Hz
    realtime : True if run against the wall clock
    wait : how its steps waited for their ticks against the wall clock, ``"sleep"`` or ``"spin"``
        (:class:`~softctl.hardware.plant.HardwarePlant`; None in simulated time)
    deadline_misses : steps that missed their deadline (see the module docstring)
    compute_time, ctrl_time, est_time, plant_time, lateness : per-row timings, s, shape (rows,)
    solve_time : the controller's ``info["solve_time"]`` per row (s; nan where absent)
    fallbacks : rows whose controller info had ``fallback`` true
    clamps, slew_limited : values changed by the safety layer's limits / slew limit
    log_path : the log file (None if no log was written)
    fault : message of the exception that ended the run (None if it ran to the end)
    wall_time : wall-clock duration of the run, s
    safety : the safety layer's counters (:meth:`SafeController.stats`)
    stop_signal : the signal that stopped the run (``"SIGTERM"``, ...; None otherwise)
    vent_failure : message when every vent on shutdown failed (None: vented, or nothing to vent)
    opened : the controller opened (and was vented at open), so the shut-down vented it or
        :attr:`vent_failure` says why not; False: its open (or the vent right after it) failed,
        nothing was sent and the shut-down had nothing to vent (a one-line message should not
        say "vented" then)
    sensor_rejects : non-finite sensor values left out
    sensor_rejects_by_key : ``{"<sensor>.<key>": count}`` of those
    log_rows : rows in the log file (None without a log)
    fault_row_lost : the final fault row could not be written to the log (full disk)
    recorded : per-step arrays of the columns asked for with ``run_loop(record=...)``,
        shape (steps logged,) each; ``t`` and ``wall`` float64, the others float32
    """

    steps: int
    rows: int
    rate: float
    realtime: bool
    deadline_misses: int
    compute_time: np.ndarray
    ctrl_time: np.ndarray
    est_time: np.ndarray
    plant_time: np.ndarray
    lateness: np.ndarray
    solve_time: np.ndarray
    fallbacks: int
    clamps: int
    slew_limited: int
    log_path: Path | None
    fault: str | None = None
    wall_time: float = 0.0
    safety: dict = field(default_factory=dict)
    stop_signal: str | None = None
    vent_failure: str | None = None
    sensor_rejects: int = 0
    sensor_rejects_by_key: dict = field(default_factory=dict)
    log_rows: int | None = None
    fault_row_lost: bool = False
    recorded: dict = field(default_factory=dict)
    wait: str | None = None
    opened: bool = True

    @property
    def miss_rate(self) -> float:
        return self.deadline_misses / self.rows if self.rows else 0.0

    def summary(self) -> dict:
        """JSON-ready summary (timings in ms)."""
        ms = lambda x: {k: v * 1e3 for k, v in _stats(x).items()}  # noqa: E731
        return {"steps": self.steps, "rows": self.rows, "rate_hz": self.rate, "realtime": self.realtime,
                "wait": self.wait, "deadline_misses": self.deadline_misses, "miss_rate": self.miss_rate,
                "compute_ms": ms(self.compute_time), "solve_ms": ms(self.solve_time),
                "lateness_ms": ms(self.lateness), "fallbacks": self.fallbacks,
                "clamps": self.clamps, "slew_limited": self.slew_limited,
                "log": str(self.log_path) if self.log_path else None, "fault": self.fault,
                "wall_time_s": self.wall_time, "safety": self.safety, **self.timing_summary(),
                **self.stop_summary()}

    def timing_summary(self) -> dict:
        """Whether the controller kept up with real time: ``late_steps`` (the deadline misses:
        in simulated time, steps that computed longer than ``dt``) and ``keeps_real_time``."""
        return {"late_steps": int(self.deadline_misses), "keeps_real_time": self.deadline_misses == 0}

    def real_time_note(self) -> str | None:
        """One sentence when steps were late (None when every step kept its deadline)."""
        if not self.deadline_misses:
            return None
        c = np.asarray(self.compute_time, float)
        c = c[np.isfinite(c)] * 1e3
        times = f" (compute median {np.median(c):.3g} ms, max {np.max(c):.3g} ms)" if c.size else ""
        dt_ms = 1e3 / self.rate
        if self.realtime:
            return (f"{self.deadline_misses} of {self.rows} steps missed their {dt_ms:g} ms deadline{times}")
        return (f"the controller could not keep up with real time: {self.deadline_misses} of {self.rows} "
                f"steps computed longer than the {dt_ms:g} ms period{times}; in simulated time the run "
                "went on, against the wall clock these steps would be late")

    def stop_summary(self) -> dict:
        """How the run ended, for ``--json`` of every command that runs the loop."""
        return {"stop_signal": self.stop_signal, "vent_failure": self.vent_failure,
                "sensor_rejects": self.sensor_rejects, "sensor_rejects_by_key": dict(self.sensor_rejects_by_key),
                "log_rows": self.log_rows, "fault_row_lost": self.fault_row_lost}

    def load_log(self) -> dict[str, np.ndarray]:
        if self.log_path is None:
            raise InputError("this run wrote no log")
        return read_log(self.log_path)

    def plot(self, path) -> Path:
        """Write :meth:`figure` to ``path`` (PNG, PDF or SVG by the extension)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig = self.figure()
        from .io import save_figure

        out = save_figure(fig, path)
        plt.close(fig)
        return out

    def figure(self):
        """Pressures (measured, sent), the sensors (one panel per unit: lengths in mm, angles in
        deg, unwrapped so that an azimuth crossing 2 pi stays continuous, keys of unknown unit
        on their own), the payload estimate and the step timings, from the log; a matplotlib
        ``Figure`` (not saved). A series with no finite value is left out, and so is the
        bending direction beta where the bend alpha is under 2 deg (there it is noise)."""
        import matplotlib.pyplot as plt
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        d = self.load_log()
        t = d["t"]
        n = len([c for c in d if c.startswith("meas_")])
        units = column_units(d)
        groups: dict[str, list[str]] = {}
        for c in d:
            if c.startswith("sens_") and np.any(np.isfinite(_numbers(d[c]))):
                groups.setdefault(units.get(c, ""), []).append(c)
        s = d.get("est_payload_std")
        payload = bool(s is not None and np.any(np.isfinite(s)))    # an estimator that estimates the payload
        rows = 2 + len(groups) + payload
        fig, axes = plt.subplots(rows, 1, figsize=(9, 1.5 + 2.2 * rows), sharex=True, layout="constrained")
        ax = axes[0]
        for i, (color, ls) in zip(range(1, n + 1), _channel_styles(n)):
            ax.plot(t, d[f"meas_{i}"] / 1e3, lw=1, color=color, ls=ls, label=f"bellows {i}")
            if f"sent_{i}" in d:
                ax.plot(t, d[f"sent_{i}"] / 1e3, lw=0.8, ls=(0, (2, 2)), color=color, alpha=0.8)
        handles, labels = ax.get_legend_handles_labels()
        if any(f"sent_{i}" in d for i in range(1, n + 1)):
            handles.append(Line2D([], [], color="0.3", lw=0.8, ls=(0, (2, 2))))
            labels.append("sent (dashed)")
        ax.set_ylabel("pressure [kPa]")
        _legend_right(ax, handles, labels)
        for ax, (unit, cols) in zip(axes[1:], groups.items()):
            shown, scale = _PLOT_UNITS.get(unit, (unit, 1.0))
            for c in cols:
                v, label = _numbers(d[c]), c[5:]
                bend = c[:-len("beta")] + "alpha"
                if c.endswith("beta") and bend in d:
                    # the bending direction of a (nearly) straight arm is noise: left out, or its
                    # unwrapped random walk would drift by whole turns
                    v = np.where(np.abs(_numbers(d[bend])) >= _STRAIGHT_RAD, v, np.nan)
                    label = f"{label} (where {bend[5:]} > {math.degrees(_STRAIGHT_RAD):g} deg)"
                if not np.any(np.isfinite(v)):
                    continue
                ax.plot(t, (_unwrap(v) if unit == "rad" else v) * scale, lw=1, label=label)
            keys = {c[5:].rsplit(".", 1)[-1] for c in cols}          # a chain's s1.length: length
            if unit == "rad":
                ax.set_ylabel(f"angle [{shown}]\n(unwrapped)")
            elif unit == "m":
                what = "length" if keys == {"length"} else "position" if keys <= set("xyz") else "length, position"
                ax.set_ylabel(f"{what} [{shown}]")
            elif unit:
                ax.set_ylabel(f"sensor [{shown}]")
            else:
                ax.set_ylabel("sensor [unit not\ndeclared by its plug-in]")
            _legend_right(ax)
        if payload:
            ax = axes[-2]
            m = d["est_payload"]
            ax.plot(t, m, lw=1, color="g", label="payload estimate")
            # the estimate is held at >= 0 kg: so is its band
            ax.fill_between(t, np.maximum(m - 2 * s, 0.0), m + 2 * s, color="g", alpha=0.2, lw=0)
            handles, labels = ax.get_legend_handles_labels()
            handles.append(Patch(color="g", alpha=0.2))
            labels.append("2-sigma band")
            if "true_payload" in d and np.any(np.isfinite(d["true_payload"])):
                handles += ax.plot(t, d["true_payload"], lw=0.8, color="k", ls=":")
                labels.append("true payload")
            ax.set_ylim(bottom=0.0)
            ax.set_ylabel("payload [kg]")
            _legend_right(ax, handles, labels)
        ax = axes[-1]
        for c, lab in (("compute_time", "compute"), ("ctrl_solve_time", "solve")):
            if c in d and np.any(np.asarray(d[c], float) > 0):
                ax.plot(t, d[c] * 1e3, lw=0.8, label=lab)
        ax.axhline(1e3 / self.rate, color="k", ls=":", label="dt")
        ax.set_yscale("log")
        ax.set_ylabel("time per step [ms]")
        ax.set_xlabel("t [s]")
        _legend_right(ax)
        _fit_suptitle(fig, [f"run: {self.rows} steps at {self.rate:g} Hz, {self.deadline_misses} deadline misses"]
                      + ([f"fault: {self.fault}"] if self.fault else []))
        return fig


# -- the loop --------------------------------------------------------------------------

#: value types of an ``info`` entry that go into the log (others, such as arrays, are left out)
_INFO_TYPES = (str, bool, int, float, np.floating, np.integer, np.bool_)


def _info(obj) -> dict:
    info = getattr(obj, "info", None)
    if not isinstance(info, Mapping):
        return {}
    return {str(k): v for k, v in info.items() if v is None or isinstance(v, _INFO_TYPES)}


def _freeze_heap() -> bool:
    """Before a wall-clock loop opens its plant: collect once, then move every object alive
    now (modules, models, compiled functions, the controller's matrices) out of the cyclic collector's
    reach (:func:`gc.freeze`), so a collection during the run scans only what the loop
    allocates instead of the whole heap, which showed up as steps late by a millisecond at
    1 kHz. Not done when the program froze its own heap or turned the collector off (it has
    its own policy); returns whether it froze (the run then unfreezes at its end)."""
    if not gc.isenabled() or gc.get_freeze_count():
        return False
    gc.collect()
    gc.freeze()
    return True


class _Run:
    """State of one run; :func:`run_loop` is the public entry point."""

    def __init__(self, plant, controller, estimator, steps, reference, logw, overrun_limit,
                 log_truth, observer, before_start=None, record=(), progress=None):
        self.plant, self.controller, self.estimator = plant, controller, estimator
        self.progress = progress
        self.steps, self.reference, self.logw = steps, reference, logw
        self.overrun_limit, self.log_truth, self.observer = overrun_limit, log_truth, observer
        self.before_start = before_start
        n = plant.n_channels
        self.n, self.dt = n, plant.dt
        self.horizon = int(getattr(controller, "horizon", 0) or 0)
        self.set_ref = getattr(controller, "set_reference", None)
        # per-step constants of the hot path: the preview's time offsets, its log columns
        self._offsets = self.dt * np.arange(self.horizon + 1)
        self._ref_keys: list[str] = []
        self.keys = {p: [f"{p}_{i + 1}" for i in range(n)] for p in ("cmd", "sent", "meas", "est_p")}
        self.mapped = not plant.channel_map.is_identity
        m = plant.driver_channels
        self.drv_keys = {p: [f"drv_{p}_{c + 1}" for c in range(m)] for p in ("sent", "meas")} if self.mapped \
            else {}
        self.blank: dict = {}
        self.timings = {k: np.full(steps, np.nan) for k in ("compute", "ctrl", "est", "plant", "lateness",
                                                            "solve")}
        self.recorded = {c: np.full(steps, np.nan, dtype=np.float64 if c in ("t", "wall") else np.float32)
                         for c in dict.fromkeys(record)}
        self.misses = self.fallbacks = self.done = self.rows = 0
        self.fault_logged = False          # the exception that ended the run is in a row
        self.opened = False                # the plant opened (the controller was vented at open)
        self.wall0 = time.perf_counter()

    def run(self) -> None:
        """All steps; the plant is vented and closed however this ends (a stop request waits
        for the end of the step in progress, :func:`softctl.stopping.deferred`)."""
        plant = self.plant
        # before open: a full collection takes a while, and once the device is open its own
        # watchdog counts the time to the first command
        frozen = plant.realtime and _freeze_heap()
        try:
            plant.open()
        except BaseException:
            if frozen:
                gc.unfreeze()
            raise
        self.opened = True
        try:
            self.blank = self._blank_row()
            # an estimator that can say whether these sensors serve it (the payload EKF) does so
            # now, vented, before the first command: never a run whose estimate stays its prior
            check = getattr(self.estimator, "check_sensor_keys", None)
            if callable(check):
                check(plant.sensor_keys())
            if self.before_start is not None:
                self.before_start(plant)
            self._check_stop("before the first step")
            y = plant.measure()
            progress = self.progress
            for k in range(self.steps):
                y = self.step(k, y)
                if progress is not None:
                    progress(k + 1, self.steps)
        except BaseException:
            plant.close(failing=True)
            raise
        finally:
            if frozen:
                gc.unfreeze()
        plant.close()
        self._check_stop(f"while closing, after the last step ({self.steps - 1})")

    def _check_stop(self, when: str) -> None:
        signum = stopping.take_pending()
        if signum is not None:
            raise stopping.Interrupted(signum, when)

    def _blank_row(self) -> dict:
        """Columns every row has, so that the first row (which fixes the header) names them all;
        built once the plant is open and the sensors' keys are known."""
        k = self.keys
        row = {"step": None, "t": None, "wall": None, **dict.fromkeys(k["cmd"]), **dict.fromkeys(k["sent"]),
               **dict.fromkeys(k["meas"]), **{f"sens_{key}": None for key in self.plant.sensor_keys()},
               "est_payload": None, "est_payload_std": None, **dict.fromkeys(k["est_p"])}
        for cols in self.drv_keys.values():
            row.update(dict.fromkeys(cols))
        return row

    def step(self, k: int, y):
        """One step: estimate, reference, control, plant; the row is logged whatever happens."""
        plant = self.plant
        row = dict(self.blank)
        row.update(step=k, t=y.t, wall=time.perf_counter() - self.wall0)
        row.update(zip(self.keys["meas"], np.asarray(y.pressures, float).tolist()))
        if self.mapped:
            row.update(zip(self.drv_keys["meas"], np.asarray(plant.driver_pressures, float).tolist()))
        row.update({f"sens_{key}": v for key, v in y.sensors.items()})
        if self.log_truth:
            row.update({f"true_{key}": v for key, v in plant.truth().items()})
        commands_before = plant.safe.commands
        miss = False
        try:
            t0 = time.perf_counter()
            x = self.estimator.make_step(y)
            t1 = time.perf_counter()
            self._log_estimate(row, x)
            if self.reference is not None:
                self._preview(row, x.t)
            t2 = time.perf_counter()
            u = self.controller.make_step(x)
            t3 = time.perf_counter()
            self._log_command(row, k, u)
            compute = (t1 - t0) + (t3 - t2)
            tm = self.timings
            tm["est"][k], tm["ctrl"][k], tm["compute"][k] = t1 - t0, t3 - t2, compute
            row.update(est_time=t1 - t0, ctrl_time=t3 - t2, compute_time=compute)
            miss = plant.simulated and compute > self.dt
            if plant.realtime and compute > self.overrun_limit:
                raise SafetyError(f"deadline overrun at step {k}: the step took {compute:.4g} s, limit "
                                  f"{self.overrun_limit:.4g} s (dt {self.dt:.4g} s); late command not sent")
            t4 = time.perf_counter()
            y = plant.make_step(u)
            t5 = time.perf_counter()
            tm["plant"][k], tm["lateness"][k] = t5 - t4, plant.lateness
            row.update(plant_time=t5 - t4, lateness=plant.lateness)
            if plant.realtime:
                miss = plant.lateness > 0
                if plant.lateness > self.overrun_limit:
                    raise SafetyError(f"deadline overrun at step {k}: {plant.lateness:.4g} s late, "
                                      f"limit {self.overrun_limit:.4g} s")
            self._check_stop(f"after step {k}")
            return y
        except BaseException as e:
            row["fault"] = _fault_text(e)
            self.fault_logged = True
            raise
        finally:
            if plant.safe.commands > commands_before:
                row.update(zip(self.keys["sent"], plant.last_command.tolist()))
                if self.mapped:
                    row.update(zip(self.drv_keys["sent"], plant.safe.last_command.tolist()))
                row.update(clamped=plant.safe.last_clamped, slewed=plant.safe.last_slewed)
                self.done += 1
            row["miss"] = bool(miss)
            row["sensor_rejects"] = plant.sensor_rejects
            self.misses += bool(miss)
            _order_row(row)
            if self.logw is not None:
                try:
                    self.logw.write(row)
                except LogWriteError:
                    self.fault_logged = False     # the row with the fault (if any) is not in the file
                    raise
            for c, arr in self.recorded.items():
                arr[k] = as_float(row.get(c))
            self.rows += 1
            if self.observer is not None:
                self.observer(row)

    def _log_estimate(self, row, x) -> None:
        row["est_payload"] = x.payload
        row["est_payload_std"] = x.payload_std
        row.update(zip(self.keys["est_p"], np.asarray(x.pressures, float).ravel().tolist()[:self.n]))
        row.update({f"est_{key}": v for key, v in dict(x.extra).items()})
        row.update({f"estinfo_{key}": v for key, v in _info(self.estimator).items()})

    def _preview(self, row, t) -> None:
        h = self.horizon
        times = t + self._offsets          # a fresh array: the controller may keep it
        r = np.asarray(self.reference(times), float)
        if r.ndim == 1:
            r = r[:, None]
        if r.ndim != 2 or r.shape[0] != h + 1:
            raise InputError(f"reference returned shape {np.shape(r)} for {h + 1} times; "
                             f"expected ({h + 1}, d)")
        d = r.shape[1]
        if len(self._ref_keys) != d:
            self._ref_keys = [f"ref_{j + 1}" for j in range(d)]
        row.update(zip(self._ref_keys, r[0].tolist()))
        if callable(self.set_ref):
            self.set_ref(times, r)

    def _log_command(self, row, k, u) -> None:
        info = _info(self.controller)
        status, solve, fallback = info.pop("status", None), info.pop("solve_time", None), info.pop("fallback", None)
        row.update(ctrl_status=status, ctrl_solve_time=solve, ctrl_fallback=fallback)
        row.update({f"ctrl_{key}": v for key, v in info.items()})
        self.fallbacks += bool(fallback)
        if solve is not None:
            self.timings["solve"][k] = float(solve)
        if np.size(u) == self.n:
            row.update(zip(self.keys["cmd"], np.asarray(u, float).ravel().tolist()))

    def result(self, log_path, fault, logw=None) -> "RunResult":
        r, tm, safe, plant = self.rows, self.timings, self.plant.safe, self.plant
        k = min(r, self.steps)
        stop = None
        for e in (fault, getattr(fault, "__context__", None)):     # a failed vent names what came first
            if isinstance(e, KeyboardInterrupt):
                stop = stopping.signal_name(stopping.signum_of(e)).split(" ")[0]
                break
        rej = {f"{name}.{key}": c for name, per in plant.rejects.items() for key, c in per.items()}
        return RunResult(
            steps=self.done, rows=r, rate=plant.rate, realtime=plant.realtime,
            wait=getattr(plant, "wait", None) if plant.realtime else None,
            deadline_misses=self.misses, compute_time=tm["compute"][:k], ctrl_time=tm["ctrl"][:k],
            est_time=tm["est"][:k], plant_time=tm["plant"][:k], lateness=tm["lateness"][:k],
            solve_time=tm["solve"][:k], fallbacks=self.fallbacks, clamps=int(safe.clamp_counts.sum()),
            slew_limited=int(safe.slew_counts.sum()), log_path=log_path,
            fault=None if fault is None else _fault_text(fault),
            wall_time=time.perf_counter() - self.wall0, safety=safe.stats(), stop_signal=stop,
            vent_failure=plant.vent_failure, sensor_rejects=int(plant.sensor_rejects),
            sensor_rejects_by_key=rej, log_rows=None if logw is None else logw.rows,
            fault_row_lost=bool(logw is not None and logw.fault_row_lost),
            recorded={c: a[:k] for c, a in self.recorded.items()},
            opened=bool(getattr(plant, "controller_opened", self.opened)))


def _fault_text(e: BaseException) -> str:
    """The ``fault`` cell of an exception: ``"Type: message"``."""
    return f"{type(e).__name__}: {e}"


def as_float(v) -> float:
    """A log row's value as a float: nan when empty (None, "") or not a number."""
    if v is None or v == "":
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


_FIXED_TAIL = ("est_time", "ctrl_time", "plant_time", "compute_time", "lateness", "miss",
               "clamped", "slewed", "sensor_rejects", "ctrl_status", "ctrl_solve_time", "ctrl_fallback",
               "fault")


def _order_row(row: dict) -> dict:
    """Fixed columns always present, in a stable order (the first row fixes the header)."""
    for k in _FIXED_TAIL:
        row.setdefault(k, None)
    return row


def run_loop(plant, controller, estimator=None, *, steps: int | None = None,
             duration: float | None = None, reference: Callable | None = None,
             log=None, log_format: str | None = None, overrun_limit: float | None = None,
             rate: float = 100.0, on_fault: str = "raise", log_truth: bool = True,
             observer: Callable[[dict], None] | None = None,
             before_start: Callable[[Any], None] | None = None, overwrite: bool = True,
             record: Sequence[str] = (), progress: Callable[[int, int], None] | None = None) -> RunResult:
    """Run ``controller`` and ``estimator`` on ``plant`` for ``steps`` (or ``duration`` s).

    Parameters
    ----------
    plant : :class:`~softctl.hardware.plant.HardwarePlant` (its rate and clock are used),
        or a bare PressureController driver (wrapped at ``rate``)
    controller : object with ``make_step(Estimate) -> (n,)`` Pa
    estimator : object with ``make_step(Measurement) -> Estimate`` (default :class:`PassThrough`)
    steps, duration : length of the run (exactly one; duration in s)
    reference : ``r(times (m,)) -> (m, d)``, see the module docstring
    log : log file path (None: no file; timings are still returned)
    log_format : "csv", "parquet" or "mcap" (default: from the suffix)
    overrun_limit : s; against the wall clock, a step whose compute time or lateness exceeds
        it aborts the run (default: the safety layer's watchdog period); in simulated time
        late steps are counted, never fatal (module docstring)
    on_fault : "raise" (default: vent, close, finish the log, re-raise with the partial
        result as the exception's ``run_result``) or "return" (return the result with
        ``fault`` set). Stop requests (:class:`~softctl.stopping.Interrupted`) and a failed
        vent (:class:`~softctl.hardware.plant.VentFailed`) always raise.
    log_truth : log a simulated rig's hidden truth as ``true_<key>`` columns (tip ``x, y, z``,
        ``length``, ``alpha``, ``beta``, ``payload``, ``p_<i>``) at the time of the row
    observer : called with every row (a dict, the log's columns) right after it is logged
    before_start : called with the plant once it is open (vented; sensor keys known) and
        before the first command; an exception there ends the run with nothing pressurised
    overwrite : replace an existing log file (False: refuse it, :class:`~softctl.errors.InputError`)
    record : log columns to keep per step as float arrays (:attr:`RunResult.recorded`), so a
        caller needs neither the rows nor the log file afterwards; memory is allocated once,
        before the run, and does not grow with it (checked first against the memory limit,
        :func:`softctl.budget.check_loop`)
    progress : called as ``progress(steps done, steps)`` after every step

    Returns
    -------
    RunResult
    """
    from .hardware.plant import HardwarePlant, VentFailed

    if on_fault not in ("raise", "return"):
        raise ParameterError(f"on_fault = {on_fault!r}; allowed: raise, return")
    if not isinstance(plant, HardwarePlant):
        plant = HardwarePlant(plant, rate=rate)
    if (steps is None) == (duration is None):
        raise InputError("give exactly one of steps or duration")
    if steps is None:
        d = float(duration)
        if not (math.isfinite(d) and d > 0):
            raise InputError(f"duration = {duration!r} s must be finite and > 0")
        n = d * plant.rate
        steps = round(n) if math.isfinite(n) else n
    from .budget import check_loop

    if isinstance(steps, bool) or not isinstance(steps, numbers.Real) or not steps >= 1:
        raise InputError(f"steps = {steps!r} must be a positive integer")
    steps = check_loop(steps, record)          # whole, and within the memory limit
    if overrun_limit is None:
        overrun_limit = plant.safe.watchdog
    if not overrun_limit > 0:
        raise InputError(f"overrun_limit = {overrun_limit!r} s must be > 0")
    logw = StepLog(log, log_format, overwrite=overwrite) if log is not None else None
    run = _Run(plant, controller, estimator if estimator is not None else PassThrough(), int(steps),
               reference, logw, float(overrun_limit), log_truth, observer, before_start, record, progress)
    fault: BaseException | None = None
    log_path = None
    undo = stopping.install()
    stopping.take_pending()           # a request older than this run was acted on already
    stopping.mark_stopped(False)
    try:
        with stopping.deferred():
            try:
                run.run()
            except BaseException as e:
                fault = e
            fault = _stop_wins(fault, run)
            if isinstance(fault, VentFailed) and fault.__context__ is not None:
                # the vent failed while the run was already stopping: report both, the vent first
                first = fault.__context__
                fault = VentFailed(f"{fault}; the run had stopped on {_fault_text(first)}", fault.attempts,
                                   fault.cause)
                fault.__context__ = first
            if logw is not None:
                with stopping.shielded():
                    log_path = _finish_log(logw, run, fault, plant)
                    if isinstance(log_path, BaseException):
                        fault, log_path = (fault or log_path), logw.journal
            late = stopping.take_pending()      # a request during the shutdown: already stopping
            if late is not None and fault is None:
                fault = stopping.Interrupted(late, "while closing, after the last step")
    finally:
        if isinstance(fault, KeyboardInterrupt):
            stopping.mark_stopped()   # before undo(): a request from here on must not replace this stop
        undo()
    res = run.result(log_path, fault, logw)
    if fault is not None and (on_fault == "raise" or not isinstance(fault, Exception)
                              or isinstance(fault, VentFailed)):
        try:
            fault.run_result = res
        except AttributeError:
            pass
        raise fault
    return res


def _stop_wins(fault: BaseException | None, run: _Run) -> BaseException | None:
    """The fault a run ends with when a stop request is pending: the request, as
    :class:`~softctl.stopping.Interrupted` (exit status 128 + signal), also when the run failed
    on its own meanwhile (an open that timed out, a step's fault), since the user asked it to
    stop; the other fault is its ``__context__`` and is named in its message. A failed vent
    (:class:`~softctl.hardware.plant.VentFailed`) stays the fault: the worse news (the stop is
    named in it); a stop that already raised stays as it is."""
    from .hardware.plant import VentFailed

    if fault is None or isinstance(fault, KeyboardInterrupt):
        return fault
    signum = stopping.take_pending()
    if signum is None:
        return fault
    first = fault.__context__ if isinstance(fault, VentFailed) else fault
    also = f"; the run had also failed meanwhile: {_fault_text(first)}" if first is not None else ""
    if isinstance(fault, VentFailed):
        stop = stopping.Interrupted(signum, f"(a stop request{also})")
        stop.__context__ = first
        fault.__context__ = stop
        return fault
    where = ("while the controller opened" if not run.opened else
             "before the first step" if run.rows == 0 else f"after {run.rows} steps")
    stop = stopping.Interrupted(signum, where + also)
    stop.__context__ = fault
    run.fault_logged = False          # the stop is not in a row yet: the final fault row names it
    return stop


def _finish_log(logw: StepLog, run: _Run, fault, plant):
    """The final fault row(s) and closing the log; returns the log path, or the exception
    that closing raised (the CSV journal is kept then)."""
    wall = time.perf_counter() - run.wall0
    vent = plant.vent_failure
    if fault is not None and not (run.fault_logged and vent is None):
        # the fault that ended the run is not in a row yet, or the vent failed after it
        logw.write_fault(_fault_text(fault), wall)
    try:
        return logw.close()
    except Exception as e:  # noqa: BLE001 - e.g. a full disk while converting to Parquet
        return e


def run(controller, estimator=None, *, plant: str | Any = "sim", options: Mapping[str, Any] | None = None,
        sensors=(), rate: float = 100.0, realtime: bool | None = None, safety=None,
        **kwargs) -> RunResult:
    """Build a plant from plug-in names and run the loop on it (see :func:`run_loop`).

    ``plant``: controller plug-in name (default the simulated rig) or a driver object;
    ``options``: its keyword options; ``sensors``: sensor names or ``(name, options)``.
    """
    from .hardware.plant import build_plant

    p = build_plant(plant, options, sensors, rate=rate, realtime=realtime, safety=safety)
    return run_loop(p, controller, estimator, **kwargs)
