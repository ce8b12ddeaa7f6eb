"""Where the optimiser's tasks run: in-process, a local process pool, or Dask distributed.

All three run the same module-level task function on the same arguments and
return the results in task order, so a study gives the same rows wherever it runs.

* ``local``: :class:`concurrent.futures.ProcessPoolExecutor` with ``workers``
  processes (``spawn`` start method: CasADi and IPOPT state is never forked); in
  the calling process when there is one worker or one task.
* ``dask``: a :class:`distributed.Client` connected to ``scheduler`` (e.g.
  ``tcp://10.0.0.5:8786``; a malformed address is refused before anything runs, see
  :func:`check_scheduler_address`), or, without an address, to a throw-away
  :class:`distributed.LocalCluster` of ``workers`` single-threaded worker processes
  on 127.0.0.1 with the dashboard off. Needs the optional extra ``softctl[dask]``.

A study runs in stages (:mod:`design.optimiser`); :class:`TaskRunner` keeps one pool
or one cluster connection for all of them, so the workers (and what they cached:
the NLPs of each combination) live across stages. :func:`run_tasks` is the one-shot
form.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from softctl.errors import InputError

EXECUTORS = ("local", "dask")


#: schemes of a Dask scheduler address one can connect to from another process (all HOST:PORT)
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
SCHEDULER_FORM = "tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786)"


def check_scheduler_address(address) -> str:
    """``address`` if it is a well-formed Dask scheduler address, else :class:`InputError`.

    The form is Dask's: ``[SCHEME://]HOST:PORT`` with a scheme of
    :data:`SCHEDULER_SCHEMES` (default ``tcp``), an IPv6 host in brackets
    (``tcp://[::1]:8786``) and a port in 1..65535. Only the text is checked; nothing is
    resolved or connected to (an unreachable scheduler is reported when connecting). The
    error names the address, what is wrong with it and the expected form.
    """
    def bad(why: str):
        return InputError(f"--scheduler {address!r} is not a Dask scheduler address ({why}); "
                          f"expected {SCHEDULER_FORM}")

    if not isinstance(address, str) or not address.strip():
        raise bad("empty" if isinstance(address, str) else f"a {type(address).__name__}, not text")
    text = address.strip()
    if any(c.isspace() for c in text):
        raise bad("it contains white space")
    scheme, sep, loc = text.partition("://")
    if not sep:
        scheme, loc = "tcp", text
    if scheme.lower() not in SCHEDULER_SCHEMES:
        raise bad(f"unknown scheme {scheme!r}; allowed: {', '.join(SCHEDULER_SCHEMES)}")
    if loc.startswith("["):                     # IPv6: [ADDR]:PORT
        host, sep, tail = loc[1:].partition("]")
        if not sep:
            raise bad("no ']' after the IPv6 host")
        if not tail.startswith(":"):
            raise bad("missing :PORT")
        port = tail[1:]
    else:
        host, sep, port = loc.rpartition(":")
        if not sep:
            raise bad("missing :PORT")
        if ":" in host:
            raise bad("an IPv6 host must be in brackets, e.g. tcp://[::1]:8786")
    if not host or "/" in host:
        raise bad("missing HOST" if not host else f"host {host!r} is not a host name or IP address")
    if not (port.isascii() and port.isdigit()) or not 1 <= int(port) <= 65535:
        raise bad(f"port {port!r} is not a number in 1..65535")
    return address


def _check(executor, workers, scheduler):
    if executor not in EXECUTORS:
        raise InputError(f"executor = {executor!r}; allowed: {', '.join(EXECUTORS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers = {workers!r} must be an integer >= 1")
    if scheduler is not None and executor != "dask":
        raise InputError("--scheduler needs --executor dask")
    if scheduler is not None:
        check_scheduler_address(scheduler)


class TaskRunner:
    """Runs batches of tasks on one executor; a context manager (closes its pool/cluster).

    ``map(fn, args, progress)`` returns ``[fn(*a) for a in args]`` in order, calling
    ``progress(done, total)`` as tasks finish. The local pool starts on the first batch
    with more than one task (a study of one combination never starts processes).
    """

    def __init__(self, executor: str = "local", workers: int = 2, scheduler: str | None = None):
        _check(executor, workers, scheduler)
        self.executor, self.workers, self.scheduler = executor, workers, scheduler
        self._pool = None
        self._client = None
        self._cluster = None
        self.description = "local (in-process)"
        #: in-process runs: the wall time of every task, one list per ``map`` call
        self.task_times: list[list[float]] = []

    def __enter__(self):
        if self.executor == "dask":
            self._connect()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def _connect(self):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise InputError("executor 'dask' needs Dask distributed: "
                             "pip install 'softctl[dask]'") from None
        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout=10)
            except (OSError, TimeoutError) as e:
                raise InputError(f"cannot connect to the Dask scheduler {self.scheduler!r}: {e}") from None
            self.description = f"dask scheduler {self.scheduler}"
        else:
            self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                         host="127.0.0.1", dashboard_address=None)
            self._client = Client(self._cluster)
            self.description = f"dask LocalCluster ({self.workers} workers)"

    def map(self, fn: Callable, args: Sequence[tuple],
            progress: Callable[[int, int], None] | None = None) -> list[Any]:
        total = len(args)
        tick = progress or (lambda done, tot: None)
        tick(0, total)
        if self.executor == "dask":
            if self._client is None:
                self._connect()
            from distributed import as_completed

            futs = self._client.map(fn, *zip(*args), pure=False) if total else []
            index = {f.key: i for i, f in enumerate(futs)}
            results: list[Any] = [None] * total
            for done, f in enumerate(as_completed(futs), 1):
                results[index[f.key]] = f.result()
                tick(done, total)
            return results
        if self.workers == 1 or total <= 1:
            import time

            out, times = [], []
            for i, a in enumerate(args):
                t0 = time.perf_counter()
                out.append(fn(*a))
                times.append(time.perf_counter() - t0)
                tick(i + 1, total)
            self.task_times.append(times)
            return out
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            ctx = multiprocessing.get_context("spawn")
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx)
            self.description = f"local process pool ({self.workers} processes)"
        from concurrent.futures import as_completed as done_in_order

        futs = {self._pool.submit(fn, *a): i for i, a in enumerate(args)}
        results = [None] * total
        for done, f in enumerate(done_in_order(futs), 1):
            results[futs[f]] = f.result()
            tick(done, total)
        return results


def run_tasks(fn: Callable, args: Sequence[tuple], executor: str = "local", workers: int = 2,
              scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> tuple[list[Any], str]:
    """Run ``fn(*a)`` for every ``a`` in ``args``; return ``(results in order, description)``."""
    with TaskRunner(executor, workers, scheduler) as runner:
        out = runner.map(fn, args, progress)
        return out, runner.description
