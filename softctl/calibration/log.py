"""Reading logged runs for calibration: column names, units, missing and bad cells.

A log is a table with a header (SI units unless ``pressure_unit`` says otherwise):
a CSV file, read here so that a bad cell is named by its line and column, or any
other format :func:`softctl.loop.read_log` reads (Parquet, MCAP; chosen by the
file's suffix), whose rows are named by their number. Columns, with the aliases
accepted for each (case-sensitive; ``i`` = 1..N):

=====================  ==================================================================
quantity               column names
=====================  ==================================================================
measured pressure i    the run loop's ``meas_{i}``, ``P{i}`` (the model's input names), ``p{i}``,
                       ``p_meas_{i}``, ``p{i}_meas``, ``meas_P{i}``, ``pressure_{i}``, ``p_{i}``, Pa
commanded pressure i   the run loop's ``sent_{i}`` (after the safety layer), ``cmd_{i}``, ``u{i}``,
                       ``cmd{i}``, ``p_cmd_{i}``, ``p{i}_cmd``, ``cmd_P{i}``, ``u_{i}``
length                 ``length``, ``length_m``, ``l_m``, ``sens_length`` (run loop)
bending angle          ``alpha``, ``alpha_rad``, ``sens_alpha`` (needs beta too)
bending-plane angle    ``beta``, ``beta_rad``, ``sens_beta``
tip position           ``tip_x``, ``tip_y``, ``tip_z`` or ``sens_x``, ``sens_y``, ``sens_z``
segment sensors        a chain's per-segment sensor keys (:meth:`Chain.sensor_outputs`): ``s{k}.length``,
                       ``s{k}.alpha``, ``s{k}.beta`` or, as the run loop logs them, ``sens_s{k}.length``,
                       ``sens_s{k}.alpha``, ``sens_s{k}.beta`` (segment k, 1-based; m, rad)
payload (known)        ``payload``, ``payload_kg``, ``ctrl_known_payload`` (a pressure program's
                       known weight, :mod:`softctl.control.program`), ``true_payload``
                       (kg; else ``payload=``; a chain's: :func:`tool_payload`)
=====================  ==================================================================

All of them are 1-based, as the log, the papers and the model's input names number
the bellows. Logs of earlier softctl versions numbered the run loop's columns from 0
(``meas_0 .. meas_{N-1}``); such a log is still read, 0-based, when that is
unambiguous (``meas_0`` present and ``meas_{N}`` absent, and likewise for ``sent_`` /
``cmd_``); a log with both ``meas_0`` and ``meas_{N}`` is refused, naming the columns.
So a log of :func:`softctl.loop.run_loop` is read as it is. Any other column (time,
text columns such as ``fault``) is ignored. Pressures: ``pressures="auto"`` uses the
measured ones if the log has all N, else the commanded ones.

The file itself (a :class:`~softctl.errors.FileFormatError` naming the file and, for CSV, the
line): a CSV log is UTF-8 text; every row has as many cells as the header (a row with fewer
or more, e.g. the last row cut part-way by a full disk, is refused: "line N: 5 values,
expected 60"; blank lines are no rows); a run loop's log (header ``step`` .. ``extra``) also
ends its last row with a line end, else that row is cut; no column name appears twice (CSV
and Parquet). A Parquet file that pyarrow cannot read (not Parquet, empty, cut short) and an
MCAP file cut short are refused naming the file.

Cells of the used columns (decision for issue 12, "nothing silently ignored"):

* an **empty** cell is a missing value (the run loop leaves a sensor's cell empty when
  it had no fresh value): the row is skipped and counted in :attr:`RunLog.skipped`;
* a **NaN** cell (``nan``) is skipped too, but named: the count and the first line and
  column are in :attr:`RunLog.skipped` and the CLI prints them as a warning on stderr,
  because a NaN usually means a failed sensor or conversion rather than "no value"
  (formats other than CSV store both as NaN; they count as missing there);
* an **infinite** cell, a cell that is not a number, and a value outside any plausible
  range (a pressure beyond 10 times the model's pressure limits, e.g. ``1e300`` or a
  log in kPa read as Pa; a length, tip coordinate or angle beyond 1000 m or rad) are a
  :class:`~softctl.errors.FileFormatError` naming line (row) and column.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InputError

#: channel prefixes of the run loop's log (1-based now; 0-based in logs of earlier versions)
LOOP_MEASURED = ("meas_", "p_meas_")
LOOP_COMMANDED = ("sent_", "cmd_", "p_cmd_")

_MEASURED = ("meas_{i}", "P{i}", "p{i}", "p_meas_{i}", "p{i}_meas", "meas_P{i}", "pressure_{i}", "p_{i}")
_COMMANDED = ("sent_{i}", "cmd_{i}", "u{i}", "cmd{i}", "p_cmd_{i}", "p{i}_cmd", "cmd_P{i}", "u_{i}")
_COLUMNS = {
    "length": ("length", "length_m", "l_m", "sens_length"),
    "alpha": ("alpha", "alpha_rad", "sens_alpha"),
    "beta": ("beta", "beta_rad", "sens_beta"),
    "tip_x": ("tip_x", "sens_x"), "tip_y": ("tip_y", "sens_y"), "tip_z": ("tip_z", "sens_z"),
    "payload": ("payload", "payload_kg", "ctrl_known_payload", "true_payload"),
}
#: measured outputs, in the order the fit stacks them
MEASURED = ("length", "alpha", "beta", "tip_x", "tip_y", "tip_z")
#: quantities of a segment-qualified sensor key (``s2.alpha``: segment 2's IMU)
SEGMENT_QUANTITIES = ("length", "alpha", "beta")
#: formats read by this module's CSV reader (line and column in errors); others go to softctl.loop.read_log
CSV_SUFFIXES = (".csv", ".txt", "")
#: a pressure beyond this many times the model's largest limit is not a measurement
PRESSURE_SANITY = 10.0
#: lengths, tip coordinates (m) and angles (rad) beyond this are not measurements
OUTPUT_SANITY = 1e3


def segment_keys(model) -> list[str]:
    """The model's segment-qualified sensor keys (``s<k>.length``, ``s<k>.alpha``, ``s<k>.beta``,
    :meth:`~softctl.models.base.ArmModel.sensor_outputs`), in order; empty for a single module."""
    out = []
    for so in model.sensor_outputs():
        out += [k for k in so.keys if "." in k and k.rsplit(".", 1)[1] in SEGMENT_QUANTITIES]
    return out


def _columns(model) -> dict:
    """Quantity -> accepted column names for ``model``: :data:`_COLUMNS`; for a chain its
    segment keys instead of a single module's length and angles (its tip and payload as ever)."""
    seg = segment_keys(model)
    if not seg:
        return dict(_COLUMNS)
    return {**{q: c for q, c in _COLUMNS.items() if q not in SEGMENT_QUANTITIES},
            **{k: (k, f"sens_{k}") for k in seg}}


@dataclass
class RunLog:
    """A logged run, columns resolved (SI). Arrays over the n samples used.

    Attributes
    ----------
    pressures : (n, N) Pa; pressure_source : "measured" or "commanded"
    payload : (n,) kg, the known payload of each row
    measured : dict name -> (n,) array, names among length, alpha, beta, tip_x/y/z
    columns : which log column each quantity came from
    path : the log file (several joined by ", " for :func:`read_logs`)
    segment : (n,) int, which log each sample comes from (:func:`read_logs`; default: all 0)
    index : (n,) int, position of each sample in the joined log (consecutive samples of a
        segment have consecutive indices; a held-out subset has gaps)
    lines : (n,) int, the row's line in its file (CSV; the header is line 1) or row number
    t : (n,) s, the log's ``t`` column (NaN where the log has none)
    skipped : counts of rows left out: ``{"empty": n, "nan": n, "first_nan": "line .., column .. (name)"}``
    """

    pressures: np.ndarray
    pressure_source: str
    payload: np.ndarray
    measured: dict
    columns: dict = field(default_factory=dict)
    path: str = ""
    segment: np.ndarray | None = None
    index: np.ndarray | None = None
    lines: np.ndarray | None = None
    t: np.ndarray | None = None
    skipped: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.pressures)
        if self.segment is None:
            self.segment = np.zeros(n, int)
        if self.index is None:
            self.index = np.arange(n)
        if self.lines is None:
            self.lines = np.arange(2, n + 2)
        if self.t is None:
            self.t = np.full(n, np.nan)

    def __len__(self) -> int:
        return len(self.pressures)

    def subset(self, rows) -> "RunLog":
        """The samples ``rows`` (indices or a boolean mask), everything else as it is."""
        rows = np.asarray(rows)
        return replace(self, pressures=self.pressures[rows], payload=self.payload[rows],
                       measured={k: v[rows] for k, v in self.measured.items()},
                       segment=self.segment[rows], index=self.index[rows], lines=self.lines[rows],
                       t=self.t[rows], skipped=dict(self.skipped))

    def groups(self) -> np.ndarray:
        """(n,) int: runs of consecutive samples (same segment, consecutive index); the
        autocorrelation of residuals is taken within a group only."""
        if len(self) == 0:
            return np.zeros(0, int)
        brk = np.r_[True, (np.diff(self.index) != 1) | (np.diff(self.segment) != 0)]
        return np.cumsum(brk) - 1

    def payload_values(self) -> list[float]:
        """Distinct known payloads in the log, kg, ascending."""
        return [float(v) for v in np.unique(self.payload)]


def tool_payload(model) -> float:
    """kg a chain carries at its tip always (its file's ``payload``: a tool); 0 for a single model.

    A chain's log payload is the whole weight at the tip: a ``payload``, ``payload_kg`` or
    ``true_payload`` column or ``--payload`` gives it; a log without one has the tool's; a
    plan's known weight (``ctrl_known_payload``, :func:`~softctl.calibration.plan.make_plan`)
    hangs on the tool, and the two are added.
    """
    p = getattr(model, "params", None)
    return float(p.payload) if hasattr(p, "segments") else 0.0


def _find(header, candidates, i=None):
    for c in candidates:
        name = c.format(i=i) if i is not None else c
        if name in header:
            return name
    return None


def _pressure_columns(header, patterns, n, path=""):
    """Column of each bellows 1..n (None where missing), 1-based.

    A run-loop prefix with a channel 0 in the header (``meas_0``) is a log of an earlier
    version, numbered from 0: read 0-based if that is unambiguous (no ``meas_{n}``), else
    refused with :class:`FileFormatError` (module docstring).
    """
    loop = LOOP_MEASURED if patterns is _MEASURED else LOOP_COMMANDED
    for pre in loop:
        if f"{pre}0" in header:
            if f"{pre}{n}" in header:
                raise FileFormatError(
                    f"{path} line 1: columns {pre}0 and {pre}{n} are both present: the log numbers its "
                    f"{n}-bellows pressure columns neither from 1 (this version) nor from 0 (earlier versions); "
                    f"rename them {pre}1..{pre}{n}")
            return [f"{pre}{i}" if f"{pre}{i}" in header else None for i in range(n)]
    return [_find(header, patterns, i) for i in range(1, n + 1)]


class _Table:
    """Header and cells of a log; numbers per column with the cell's place for messages."""

    def __init__(self, path):
        self.path = Path(path)
        if self.path.suffix.lower() in CSV_SUFFIXES:
            self._read_csv()
        else:
            self._read_other()

    def _read_csv(self):
        import csv
        import io

        from ..io import read_text

        text = read_text(self.path)
        reader = csv.reader(io.StringIO(text, newline=""))
        rows = []
        try:
            while True:
                start = reader.line_num + 1
                try:
                    r = next(reader)
                except StopIteration:
                    break
                if len(r) > 1 or (r and r[0].strip()):       # a blank line is no row
                    rows.append((start, r))
        except csv.Error as e:
            raise FileFormatError(f"{self.path} line {reader.line_num}: {e}") from None
        if not rows:
            raise FileFormatError(f"{self.path}: no data rows")
        self.header = [c.strip() for c in rows[0][1]]
        sep = next((s for s in (";", "\t") if len(self.header) == 1 and s in self.header[0]), None)
        if sep is not None:
            # a spreadsheet's export in a locale with decimal commas: the columns would be read as
            # one, and "P1" reported missing while the header plainly shows it
            shown = {";": "';'", "\t": "tabs"}[sep]
            raise FileFormatError(f"{self.path} line {rows[0][0]}: the header is one column "
                                  f"{self.header[0][:60]!r}: the file is separated by {shown}, not commas (a "
                                  "spreadsheet's export?); save it as CSV with ',' between the values and '.' "
                                  "as the decimal point")
        if any(_is_number(c) for c in self.header):
            raise FileFormatError(f"{self.path} line 1: the log needs a header row naming its columns")
        seen = {}
        for j, h in enumerate(self.header):
            if h and h in seen:
                raise FileFormatError(f"{self.path} line {rows[0][0]}: column name {h!r} appears twice "
                                      f"(columns {seen[h] + 1} and {j + 1})")
            seen[h] = j
        body = rows[1:]
        if not body:
            raise FileFormatError(f"{self.path}: no data rows after the header")
        width = len(self.header)
        whole = text.endswith(("\n", "\r"))
        for k, (line, r) in enumerate(body):
            last = k == len(body) - 1 and not whole
            if len(r) != width:
                cut = (": the last row is cut (no line end), e.g. written when the disk was full; the rows "
                       "before it are whole") if last else ""
                raise FileFormatError(f"{self.path} line {line}: {len(r)} values, expected {width}{cut}")
            if last and self.header[0] == "step" and self.header[-1] == "extra":
                raise FileFormatError(f"{self.path} line {line}: the last row is cut (no line end; the run "
                                      "loop ends every row with one), e.g. written when the disk was full; "
                                      "the rows before it are whole")
        self.lines = np.array([ln for ln, _ in body])
        self._cells = {h: [r[j].strip() for _, r in body] for j, h in enumerate(self.header)}
        self._col = {h: j + 1 for j, h in enumerate(self.header)}
        self.csv = True

    def _read_other(self):
        from ..loop import read_log

        data = read_log(self.path)          # names a Parquet or MCAP file it cannot read whole
        self.header = list(data)
        n = len(next(iter(data.values()))) if data else 0
        if n == 0:
            raise FileFormatError(f"{self.path}: no data rows")
        self.lines = np.arange(1, n + 1)
        self._data = data
        self._col = {h: j + 1 for j, h in enumerate(self.header)}
        self.csv = False

    def where(self, name: str, k: int) -> str:
        """The place of cell ``k`` of column ``name``, as people find it in the file."""
        kind = "line" if self.csv else "row"
        return f"{self.path} {kind} {self.lines[k]}, column {self._col[name]} ({name})"

    def numbers(self, name: str):
        """``(values, missing)``: floats (NaN where missing) and a mask of the NaN cells
        (as opposed to empty ones); non-numbers and infinities raise FileFormatError."""
        if self.csv:
            cells = self._cells[name]
            out = np.full(len(cells), np.nan)
            nan = np.zeros(len(cells), bool)
            for k, c in enumerate(cells):
                if c == "":
                    continue
                try:
                    v = float(c)
                except ValueError:
                    raise FileFormatError(f"{self.where(name, k)}: {c!r} is not a number") from None
                if math.isnan(v):
                    nan[k] = True
                elif math.isinf(v):
                    raise FileFormatError(f"{self.where(name, k)}: {c!r} is not finite")
                out[k] = v
            return out, nan
        col = np.asarray(self._data[name])
        if col.dtype.kind not in "fiub":
            bad = next(k for k, c in enumerate(col) if c != "" and not _is_number(str(c)))
            raise FileFormatError(f"{self.where(name, bad)}: {str(col[bad])!r} is not a number")
        out = col.astype(float)
        inf = np.flatnonzero(np.isinf(out))
        if inf.size:
            raise FileFormatError(f"{self.where(name, int(inf[0]))}: {out[inf[0]]!r} is not finite")
        return out, np.zeros(len(out), bool)


def _is_number(s):
    try:
        float(s)
        return True
    except ValueError:
        return False


def read_log(path, model, pressures: str = "auto", pressure_unit: str = "Pa",
             payload: float | None = None) -> RunLog:
    """Read a run log for ``model`` (see the module docstring for columns and cells).

    ``payload`` (kg): the known payload of a log without a payload column (default 0; an
    error if the log has one). Raises :class:`~softctl.errors.FileFormatError` naming the
    missing column, or the line and column of a bad cell.
    """
    from ..units import pressure_scale

    if pressures not in ("auto", "measured", "commanded"):
        raise InputError(f"pressures = {pressures!r}; allowed: auto, measured, commanded")
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such log file")
    tab = _Table(path)
    header = tab.header
    n = model.n_inputs
    meas = _pressure_columns(header, _MEASURED, n, path)
    cmd = _pressure_columns(header, _COMMANDED, n, path)
    if pressures == "auto":
        use = "commanded" if (not all(meas) and all(cmd)) else "measured"
    else:
        use = pressures
    cols = meas if use == "measured" else cmd
    if not all(cols):
        i = cols.index(None) + 1
        pats = _MEASURED if use == "measured" else _COMMANDED
        want = f"{pats[1].format(i=i)!r} or {pats[0].format(i=i)!r}"
        other = (f" (or commanded {_COMMANDED[2].format(i=i)!r} or {_COMMANDED[0].format(i=i)!r})"
                 if pressures == "auto" else "")
        raise FileFormatError(
            f"{path} line 1: missing {use} pressure column of bellows {i}, {want}{other}, for model "
            f"{model.name} with {n} bellows; have {', '.join(header)}")
    scale = pressure_scale(pressure_unit)
    found = {}
    used = {f"pressure_{i + 1}": c for i, c in enumerate(cols)}
    columns = _columns(model)
    for q, cands in columns.items():
        c = _find(header, cands)
        if c is not None:
            found[q] = c
            used[q] = c
    for pre in [""] + sorted({k.rsplit(".", 1)[0] + "." for k in columns if "." in k}):
        if (pre + "alpha" in found) != (pre + "beta" in found):
            miss = pre + ("beta" if pre + "alpha" in found else "alpha")
            raise FileFormatError(f"{path} line 1: missing column {miss!r} (the angles are used as a pair)")
    quantities = list(MEASURED) + [q for q in columns if "." in q]
    tips = [q for q in ("tip_x", "tip_y", "tip_z") if q in found]
    if tips and len(tips) < 3:
        miss = [q for q in ("tip_x", "tip_y", "tip_z") if q not in found][0]
        raise FileFormatError(f"{path} line 1: missing column {miss!r} (tip positions need x, y and z)")
    if not any(q in found for q in quantities):
        seg = segment_keys(model)
        want = (f"a segment sensor ({', '.join(f'sens_{k}' for k in seg)}) or the tip (sens_x/sens_y/sens_z)"
                if seg else "'length' (or 'alpha' + 'beta', or tip_x/tip_y/tip_z)")
        raise FileFormatError(f"{path} line 1: missing measured column {want}; have {', '.join(header)}")
    used_cols = list(cols) + [found[q] for q in found]
    values, nans = {}, {}
    for c in dict.fromkeys(used_cols):
        values[c], nans[c] = tab.numbers(c)
    _check_ranges(tab, model, cols, scale, found, values)
    finite = np.all([np.isfinite(values[c]) for c in used_cols], axis=0)
    nan_any = np.any([nans[c] for c in used_cols], axis=0)
    skipped = {"empty": int(np.sum(~finite & ~nan_any)), "nan": int(np.sum(nan_any))}
    if nan_any.any():
        k = int(np.argmax(nan_any))
        c = next(c for c in used_cols if nans[c][k])
        skipped["first_nan"] = tab.where(c, k)
    keep = finite
    if not keep.any():
        raise FileFormatError(f"{path}: no row has all of {', '.join(dict.fromkeys(used_cols))}")
    P = np.stack([values[c][keep] for c in cols], axis=1) * scale
    measured = {q: values[found[q]][keep] for q in quantities if q in found}
    tool = tool_payload(model)
    if "payload" in found:
        m = values[found["payload"]][keep]
        if payload is not None:
            raise InputError(f"{path} has a payload column ({found['payload']}); do not also give --payload")
        if found["payload"] == "ctrl_known_payload":
            m = m + tool                    # a plan's known weight hangs on the chain's own tool
    else:
        m = np.full(len(P), tool if payload is None else float(payload))
    if np.any(m < 0):
        raise FileFormatError(f"{path}: payload column has negative values")
    if m.any() and not getattr(model, "supports_payload", False):
        raise InputError(f"model {model.name} has no payload; the log's payload must be 0")
    t = None
    if "t" in header:
        try:
            t_all = tab.numbers("t")[0]
        except FileFormatError:            # a text column named t: not a time, and not used
            t_all = None
        if t_all is not None:
            _check_time_order(tab, t_all, keep)
            t = t_all[keep]
    return RunLog(pressures=P, pressure_source=use, payload=m, measured=measured, columns=used,
                  path=str(path), lines=tab.lines[keep], t=t, skipped=skipped)


def _check_time_order(tab, t, keep) -> None:
    """The used rows in time order, where the log has a time column ``t``: the fit holds out
    time *blocks* and takes the residuals' correlation over consecutive rows, so a log whose
    rows were sorted by another column (a spreadsheet) or that holds two runs one after the
    other would validate on pressure ranges and misjudge the noise. Refused, never re-sorted."""
    rows = np.flatnonzero(keep & np.isfinite(t))
    back = np.flatnonzero(np.diff(t[rows]) < 0)
    if back.size:
        a, b = int(rows[back[0]]), int(rows[back[0] + 1])
        kind = "line" if tab.csv else "row"
        raise FileFormatError(f"{tab.where('t', b)}: t = {t[b]:g} s comes after t = {t[a]:g} s ({kind} "
                              f"{tab.lines[a]}): "
                              "the rows are not in time order (sorted by another column, or two runs in one "
                              "file?); the fit holds out time blocks of consecutive rows: sort the rows by t, "
                              "or give each run as its own log")


def _check_ranges(tab, model, cols, scale, found, values) -> None:
    """Values no sensor can have (module docstring) are errors naming their place."""
    lo, hi = model.pressure_limits()
    bound = PRESSURE_SANITY * float(max(np.max(np.abs(lo)), np.max(np.abs(hi))))
    for c in cols:
        v = values[c] * scale
        bad = np.flatnonzero(np.abs(v) > bound)
        if bad.size:
            k = int(bad[0])
            raise FileFormatError(
                f"{tab.where(c, k)}: {v[k]:.6g} Pa is not a plausible pressure (the model's limits are "
                f"{float(np.min(lo)) / 1e3:g}..{float(np.max(hi)) / 1e3:g} kPa; is the unit right? "
                f"--unit kPa etc.)")
    for q, c in found.items():
        if q == "payload":
            continue
        bad = np.flatnonzero(np.abs(values[c]) > OUTPUT_SANITY)
        if bad.size:
            k = int(bad[0])
            unit = "rad" if q.rsplit(".", 1)[-1] in ("alpha", "beta") else "m"
            raise FileFormatError(f"{tab.where(c, k)}: {values[c][k]:.6g} {unit} is not a plausible "
                                  f"{q} (SI units: {unit})")


def read_logs(paths, model, pressures: str = "auto", pressure_unit: str = "Pa",
              payload: float | None = None) -> RunLog:
    """Several logs of one arm read with :func:`read_log` and joined, each its own segment
    (in time order as given); ``payload`` is for logs without a payload column (an error if one has one)."""
    paths = list(paths)
    if not paths:
        raise InputError("no log given")
    logs = [read_log(p, model, pressures, pressure_unit, payload) for p in paths]
    if len(logs) == 1:
        return logs[0]
    sources = {lg.pressure_source for lg in logs}
    if len(sources) > 1:
        raise InputError("the logs mix measured and commanded pressures; give --pressures measured or commanded")
    keys = set(logs[0].measured)
    for lg in logs[1:]:
        if set(lg.measured) != keys:
            raise FileFormatError(f"{lg.path} measures {', '.join(sorted(lg.measured))}, but {logs[0].path} "
                                  f"measures {', '.join(sorted(keys))}: logs joined in one fit must measure "
                                  "the same outputs")
    cat = np.concatenate
    skipped = {"empty": sum(lg.skipped.get("empty", 0) for lg in logs),
               "nan": sum(lg.skipped.get("nan", 0) for lg in logs)}
    first = [lg.skipped["first_nan"] for lg in logs if "first_nan" in lg.skipped]
    if first:
        skipped["first_nan"] = first[0]
    return RunLog(pressures=cat([lg.pressures for lg in logs]), pressure_source=logs[0].pressure_source,
                  payload=cat([lg.payload for lg in logs]),
                  measured={k: cat([lg.measured[k] for lg in logs]) for k in logs[0].measured},
                  columns=logs[0].columns, path=", ".join(lg.path for lg in logs),
                  segment=cat([np.full(len(lg), i) for i, lg in enumerate(logs)]),
                  index=np.arange(sum(len(lg) for lg in logs)),
                  lines=cat([lg.lines for lg in logs]), t=cat([lg.t for lg in logs]), skipped=skipped)
