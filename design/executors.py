"""Where the optimiser's tasks run: in-process, a local process pool, or Dask distributed.

All three run the same module-level task function on the same arguments and
return the results in task order, so a study gives the same rows wherever it runs.

* ``local``: :class:`concurrent.futures.ProcessPoolExecutor` with ``workers``
  processes (``spawn`` start method: CasADi and IPOPT state is never forked); in
  the calling process when there is one worker or one task.
* ``dask``: a :class:`distributed.Client` connected to ``scheduler`` (e.g.
  ``tcp://10.0.0.5:8786``), or, without an address, to a throw-away
  :class:`distributed.LocalCluster` of ``workers`` single-threaded worker processes
  on 127.0.0.1 with the dashboard off. Needs the optional extra ``softctl[dask]``.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from softctl.errors import InputError

EXECUTORS = ("local", "dask")


def run_tasks(fn: Callable, args: Sequence[tuple], executor: str = "local", workers: int = 2,
              scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> tuple[list[Any], str]:
    """Run ``fn(*a)`` for every ``a`` in ``args``; return ``(results in order, description)``."""
    if executor not in EXECUTORS:
        raise InputError(f"executor = {executor!r}; allowed: {', '.join(EXECUTORS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers = {workers!r} must be an integer >= 1")
    if scheduler is not None and executor != "dask":
        raise InputError("--scheduler needs --executor dask")
    total = len(args)
    tick = progress or (lambda done, tot: None)
    if executor == "dask":
        return _run_dask(fn, args, workers, scheduler, tick)
    tick(0, total)
    if workers == 1 or total <= 1:
        out = []
        for i, a in enumerate(args):
            out.append(fn(*a))
            tick(i + 1, total)
        return out, "local (in-process)"
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    results: list[Any] = [None] * total
    with ProcessPoolExecutor(max_workers=min(workers, total), mp_context=ctx) as pool:
        futs = {pool.submit(fn, *a): i for i, a in enumerate(args)}
        for done, f in enumerate(as_completed(futs), 1):
            results[futs[f]] = f.result()
            tick(done, total)
    return results, f"local process pool ({min(workers, total)} processes)"


def _run_dask(fn, args, workers, scheduler, tick):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise InputError("executor 'dask' needs Dask distributed: "
                         "pip install 'softctl[dask]'") from None
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout=10)
            except (OSError, TimeoutError) as e:
                raise InputError(f"cannot connect to the Dask scheduler {scheduler!r}: {e}") from None
            where = f"dask scheduler {scheduler}"
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
            where = f"dask LocalCluster ({workers} workers)"
        try:
            tick(0, len(args))
            futs = client.map(fn, *zip(*args), pure=False)
            index = {f.key: i for i, f in enumerate(futs)}
            results: list[Any] = [None] * len(args)
            for done, f in enumerate(as_completed(futs), 1):
                results[index[f.key]] = f.result()
                tick(done, len(args))
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
    return results, where
