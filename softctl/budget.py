"""What a request costs, computed before it is done: memory and work, refused over the limits.

Every function that allocates or computes in proportion to a number a user gives (samples,
loop steps, an MPC horizon, trajectory samples, design grid points, NLP solves) states here
what that number implies and calls :func:`refuse_over` *before* allocating anything, so
that ``--samples 1e12`` or a trajectory spanning 1e9 s is one line naming the figure and
the limit, not a ``MemoryError`` after minutes (or a process the kernel kills).

The limits (also in the README, section "Limits and bad input"):

* **memory**: the arrays one request keeps or builds at once, at most
  :data:`DEFAULT_MEMORY_LIMIT` (2 GiB); the environment variable ``SOFTCTL_MEMORY_LIMIT``
  sets another (bytes, or with a unit: ``8GiB``, ``500MB``). A 1e6-sample workspace of any
  model needs 40-80 MB; a tracking run of six bellows about 300 bytes a step (2 GiB: 7e6
  steps, 39 hours at 50 Hz or 2 hours at 1 kHz);
* **work**: at most :data:`MAX_EVALUATIONS` model evaluations (1e9: hours of computing)
  and :data:`MAX_NLP_SOLVES` NLP solves (1e5) per request;
* fixed ranges where a number has a physical meaning: the MPC horizon at most
  :data:`MAX_HORIZON` steps, the loop rate 50-1000 Hz
  (:func:`softctl.hardware.plant.check_rate`).

The figures are estimates from the sizes of the arrays each request allocates (written next
to each function); they are meant to refuse the impossible at once, not to predict the last
megabyte.
"""
from __future__ import annotations

import math
import os
import re

from .errors import InputError, LimitError

#: memory one request may take, bytes, unless ``SOFTCTL_MEMORY_LIMIT`` says otherwise
DEFAULT_MEMORY_LIMIT = 2 * 1024 ** 3
#: environment variable that sets the memory limit
MEMORY_ENV = "SOFTCTL_MEMORY_LIMIT"
#: model evaluations one request may need
MAX_EVALUATIONS = 1e9
#: NLP solves one design study may need
MAX_NLP_SOLVES = 1e5
#: longest MPC horizon, steps (``softctl track --horizon``, ``softctl export c --horizon``)
MAX_HORIZON = 2000

_UNITS = {"": 1, "b": 1, "kb": 1e3, "mb": 1e6, "gb": 1e9, "tb": 1e12,
          "kib": 1024, "mib": 1024 ** 2, "gib": 1024 ** 3, "tib": 1024 ** 4,
          "k": 1024, "m": 1024 ** 2, "g": 1024 ** 3, "t": 1024 ** 4}


def memory_limit() -> float:
    """The memory limit of one request, bytes (``SOFTCTL_MEMORY_LIMIT`` or 2 GiB)."""
    text = os.environ.get(MEMORY_ENV, "").strip()
    if not text:
        return float(DEFAULT_MEMORY_LIMIT)
    m = re.fullmatch(r"([0-9.eE+]+)\s*([A-Za-z]*)", text)
    value = None
    if m and m.group(2).lower() in _UNITS:
        try:
            value = float(m.group(1)) * _UNITS[m.group(2).lower()]
        except ValueError:
            value = None
    if value is None or not math.isfinite(value) or value <= 0:
        raise InputError(f"{MEMORY_ENV}={text!r} is not a size: give bytes, e.g. 4e9, 8GiB or 500MB")
    return value


def format_bytes(n: float) -> str:
    """``2147483648`` -> ``"2.0 GiB"``."""
    if not math.isfinite(n):
        return f"{n} bytes"
    for unit, size in (("TiB", 1024 ** 4), ("GiB", 1024 ** 3), ("MiB", 1024 ** 2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n:.0f} bytes"


def _count(v: float) -> str:
    return f"{v:.0f}" if abs(v) < 1e7 else f"{v:.3g}"


def refuse_over(what: str, *, memory: float = 0.0, work: float = 0.0,
                work_unit: str = "model evaluations", work_limit: float = MAX_EVALUATIONS,
                most: str = "") -> None:
    """Refuse a request before it starts when it needs more memory or work than allowed.

    Parameters
    ----------
    what : the request, as the user gave it (``"a workspace of 1e12 samples"``)
    memory : bytes it allocates
    work : amount of work, in ``work_unit``
    work_limit : the most ``work`` allowed
    most : what the user may ask for instead (``"at most 2.9e7 samples"``)

    Raises
    ------
    LimitError
        naming the figure, the limit and (``most``) what would fit.
    """
    tail = f"; {most}" if most else ""
    if not (math.isfinite(memory) and math.isfinite(work)):
        raise LimitError(f"{what} has no finite size{tail}")
    limit = memory_limit()
    if memory > limit:
        raise LimitError(f"{what} needs {format_bytes(memory)} of memory, more than the limit of "
                         f"{format_bytes(limit)} (environment variable {MEMORY_ENV}){tail}")
    if work > work_limit:
        raise LimitError(f"{what} needs {_count(work)} {work_unit}, more than the limit of "
                         f"{_count(work_limit)}{tail}")


def _most(per_unit: float, fixed: float, limit: float, unit: str) -> str:
    """``"at most N <unit>"``: the largest count whose ``fixed + N per_unit`` stays within ``limit``."""
    if per_unit <= 0:
        return ""
    n = max(0.0, (limit - fixed) / per_unit)
    return f"at most {_count(math.floor(n))} {unit}"


def check_count(what: str, count, unit: str, *, bytes_each: float, fixed_bytes: float = 0.0,
                work_each: float = 0.0, work_unit: str = "model evaluations",
                work_limit: float = MAX_EVALUATIONS) -> int:
    """A count that allocates ``bytes_each`` and costs ``work_each`` per item, checked.

    Returns the count as an int; refuses a count that is not a finite whole number >= 0
    and one over the memory or work limit (:func:`refuse_over`).
    """
    try:
        c = float(count)
    except (TypeError, ValueError):
        raise InputError(f"{what}: {count!r} {unit} is not a number") from None
    if c == math.inf:
        refuse_over(f"{what} (infinitely many {unit})", memory=math.inf)
    if not math.isfinite(c) or c < 0 or c != math.floor(c):
        raise InputError(f"{what}: {count!r} {unit} must be a whole number >= 0")
    mem = fixed_bytes + c * bytes_each
    work = c * work_each
    limit = memory_limit()
    if mem > limit:
        most = _most(bytes_each, fixed_bytes, limit, unit)
    elif work > work_limit:
        most = _most(work_each, 0.0, work_limit, unit)
    else:
        return int(c)
    refuse_over(f"{what} ({_count(c)} {unit})", memory=mem, work=work, work_unit=work_unit,
                work_limit=work_limit, most=most)
    return int(c)  # pragma: no cover - refuse_over raised


# -- what each allocating request costs --------------------------------------------------------

#: bytes a workspace keeps per sample beyond its pressures: tips (3 float64), the summary's
#: norms and a sort of the tips (3 more); the model's own working memory is bounded by
#: evaluating it in chunks of :data:`WORKSPACE_CHUNK` samples
WORKSPACE_BYTES_PER_SAMPLE = 6 * 8
#: samples a workspace evaluates at once (its working memory: a chain needs ~5 kB a sample)
WORKSPACE_CHUNK = 16384
#: working memory of one chunk, bytes (a bound over the models: 5 kB a sample)
WORKSPACE_CHUNK_BYTES = WORKSPACE_CHUNK * 5000


def check_workspace(n_inputs: int, samples) -> int:
    """A workspace of ``samples`` pressure samples of a model with ``n_inputs`` channels."""
    return check_count("a workspace", samples, "samples", bytes_each=8 * n_inputs + WORKSPACE_BYTES_PER_SAMPLE,
                       fixed_bytes=WORKSPACE_CHUNK_BYTES, work_each=1.0)


def loop_bytes_per_step(record) -> float:
    """Bytes the run loop preallocates per step: six float64 timing arrays and the recorded
    columns (``t``, ``wall`` float64, the others float32; :func:`softctl.loop.run_loop`)."""
    record = list(dict.fromkeys(record))
    wide = sum(1 for c in record if c in ("t", "wall"))
    return 6 * 8 + 8 * wide + 4 * (len(record) - wide)


def check_loop(steps, record=()) -> int:
    """A run of ``steps`` loop steps keeping the columns ``record``."""
    return check_count("a run", steps, "steps", bytes_each=loop_bytes_per_step(record), work_each=1.0)


def check_samples(what: str, samples, columns: int = 7) -> int:
    """A sampled signal of ``samples`` rows of ``columns`` float64 (a trajectory: t, tip, pose)."""
    return check_count(what, samples, "samples", bytes_each=8 * columns)


def mpc_bytes(n: int, horizon: int, n_knots: int, delay_steps: int = 1) -> float:
    """Arrays an RTI/IPOPT controller builds at set-up, bytes: the lag's impulse responses
    ``(n, N, N + d + 1)``, the condensed tip sensitivities ``(N, 3, K, n)``, the knot matrix
    ``(N, K)`` and two dense QP matrices ``(K n + N)^2`` (with slacks)."""
    N, K = float(horizon), float(n_knots)
    qp = K * n + N
    return 8 * (n * N * (N + delay_steps + 1) + N * 3 * K * n + N * K + 2 * qp * qp)


def check_horizon(horizon, what: str = "MPC horizon") -> int:
    """An MPC horizon in steps: a whole number in 2 .. :data:`MAX_HORIZON`."""
    try:
        h = float(horizon)
    except (TypeError, ValueError):
        raise InputError(f"{what} {horizon!r} is not a number of steps") from None
    if not math.isfinite(h) or h != math.floor(h) or not 2 <= h <= MAX_HORIZON:
        raise LimitError(f"{what} {horizon!r} steps must be a whole number in 2..{MAX_HORIZON}")
    return int(h)


def check_mpc(n: int, horizon: int, n_knots: int, delay_steps: int = 1, steps: int = 1,
              what: str = "the MPC") -> None:
    """An MPC of ``n`` channels over ``horizon`` steps with ``n_knots`` knots, run ``steps``
    times (each step evaluates the model over the horizon)."""
    check_horizon(horizon)
    refuse_over(f"{what} (horizon {horizon}, {n_knots} knots, {n} channels)",
                memory=mpc_bytes(n, horizon, n_knots, delay_steps), work=float(steps) * horizon,
                most="a shorter --horizon or fewer --knots")


def check_file(path, what: str, factor: float = 40.0) -> None:
    """A text file read whole and parsed into Python objects (about ``factor`` bytes of memory
    per byte of text); refused before it is read when that is over the limit."""
    try:
        size = os.stat(path).st_size
    except OSError:
        return                      # the reader names the missing file
    if size * factor > memory_limit():
        raise LimitError(f"{what} {path} is {format_bytes(size)}: reading it needs about "
                         f"{format_bytes(size * factor)} of memory, more than the limit of "
                         f"{format_bytes(memory_limit())} (environment variable {MEMORY_ENV})")
