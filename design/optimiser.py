"""Mixed-integer, multi-objective design optimiser.

For every combination of the integer variables (enumerated; they are few and
structural: bellows count, slice count) one *task* runs, independently of the
others, so tasks spread over a process pool or a Dask cluster:

1. **Grid stage** -- the free continuous variables on a grid (``grid`` points each,
   the study's bounds) are evaluated in one vectorised numpy call of the metrics.
   These designs give the scales, the start points of the NLPs and a first
   estimate of the front.
2. **NLP stage** -- the continuous variables are optimised by IPOPT through CasADi,
   with the exact gradients of the model expressions (:meth:`symbolic` of the
   design problem). Variables are scaled to [0, 1] on their bounds.
   Multi-objective by the **epsilon-constraint method**: first one *anchor* solve
   per objective (that objective alone, the others weighted 1e-3 so that the anchor
   is not weakly dominated); then the primary objective (the first in the study)
   is optimised with each further objective bounded by a level ``eps`` swept
   evenly between its values at the anchors (``epsilon_points`` levels; a product
   grid of levels for three or more objectives). Each solve starts from the best
   grid design meeting its levels (or the least infeasible one).

Every design evaluated (grid and NLP solutions) is re-evaluated with the numeric
metrics and kept, with its feasibility. The Pareto set is the non-dominated set
of the feasible designs over all integer combinations. The *chosen* design is the
Pareto design nearest to the ideal point in objective space normalised to [0, 1]
over the Pareto set.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

#: relative tolerance of the feasibility check of the numeric re-evaluation
FEAS_TOL = 1e-6
#: IPOPT return statuses whose point is taken as a solution
_GOOD = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: relative tolerance of dominance (two designs closer than this are equal)
DOM_TOL = 1e-7


# --------------------------------------------------------------------------------------
# feasibility and dominance
# --------------------------------------------------------------------------------------

def violations(study, problem, metrics: dict[str, np.ndarray]) -> np.ndarray:
    """Total scaled constraint violation per design (0 when feasible), shape (batch,)."""
    total = 0.0
    for name in problem.margins:
        total = total + np.maximum(0.0, -metrics[name]) / _margin_scale(name)
    for name, (lo, hi) in study.constraints.items():
        v = metrics[name]
        if math.isfinite(lo):
            total = total + np.maximum(0.0, lo - v) / max(1.0, abs(lo))
        if math.isfinite(hi):
            total = total + np.maximum(0.0, v - hi) / max(1.0, abs(hi))
    return np.asarray(total, float)


def _margin_scale(name: str) -> float:
    # margins are lengths (m), areas (m^2) or angles (rad); judged relative to
    # 1 mm, 1 mm^2 and 1 mrad
    return 1e-6 if name.startswith("validity") else 1e-3


def is_feasible(study, problem, metrics) -> np.ndarray:
    return violations(study, problem, metrics) <= FEAS_TOL


def to_minimise(study, metrics: dict[str, np.ndarray]) -> np.ndarray:
    """Objective matrix (batch, k), every column to be minimised (max objectives negated)."""
    cols = [(-1.0 if s == "max" else 1.0) * np.asarray(metrics[m], float) for m, s in study.objectives]
    return np.stack(cols, axis=1)


def non_dominated(F: np.ndarray, tol: float = DOM_TOL) -> np.ndarray:
    """Mask of the non-dominated rows of ``F`` (n, k), all columns minimised.

    Row ``a`` dominates ``b`` if it is no worse in every column and better in one, by
    more than ``tol`` times the column's range. Of rows equal within ``tol`` only the
    first is kept.
    """
    F = np.asarray(F, float)
    n = F.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    span = np.ptp(F, axis=0)
    eps = tol * np.where(span > 0, span, 1.0)
    keep = np.ones(n, bool)
    for i in range(n):
        if not keep[i]:
            continue
        le = np.all(F <= F[i] + eps, axis=1)
        lt = np.any(F < F[i] - eps, axis=1)
        if np.any(le & lt):
            keep[i] = False
            continue
        same = np.all(np.abs(F - F[i]) <= eps, axis=1)
        same[: i + 1] = False
        keep &= ~same
    return keep


# --------------------------------------------------------------------------------------
# one task: one integer combination
# --------------------------------------------------------------------------------------

def grid_values(study) -> dict[str, np.ndarray]:
    """Full-factorial grid of the free continuous variables, arrays of shape (points,)."""
    free = [study.variables[n] for n in study.free_names]
    if not free:
        return {}
    axes = [np.linspace(v.lower, v.upper, v.grid) for v in free]
    mesh = np.meshgrid(*axes, indexing="ij")
    return {v.name: m.ravel() for v, m in zip(free, mesh)}


def _rows(study, combo, values, metrics, feasible, source, status=None):
    n = len(feasible)
    rows = []
    for i in range(n):
        r: dict[str, Any] = {"source": source}
        r.update(combo)
        for k, v in values.items():
            r[k] = float(np.broadcast_to(v, (n,))[i])
        for k, v in metrics.items():
            r[k] = float(v[i])
        r["feasible"] = bool(feasible[i])
        r["status"] = status[i] if status is not None else ""
        rows.append(r)
    return rows


def evaluate_combination(study, combo: dict[str, int]) -> list[dict]:
    """Grid and NLP stages for one integer combination; returns one dict per design.

    Module-level (picklable) so process pools and Dask workers can run it.
    """
    problem = study.problem()
    fixed = study.fixed_values()
    grid = grid_values(study)
    values = {**fixed, **grid}
    metrics = problem.numeric(combo, values)
    feas = is_feasible(study, problem, metrics)
    rows = _rows(study, combo, {**{k: np.asarray(v) for k, v in fixed.items()}, **grid},
                 metrics, feas, "grid")
    needs_nlp = bool(study.free_names) or "payload_capacity" in study.metric_names
    if needs_nlp:
        rows += _nlp_stage(study, problem, combo, fixed, grid, metrics)
    return rows


def _nlp_stage(study, problem, combo, fixed, grid, gmetrics) -> list[dict]:
    import casadi as ca

    free = [study.variables[n] for n in study.free_names]
    nz = len(free)
    objs = study.objectives
    k = len(objs)
    sgn = np.array([1.0 if s == "max" else -1.0 for _, s in objs])
    viol = violations(study, problem, gmetrics)
    viol = np.where(np.isnan(viol), np.inf, viol)      # NaN: outside the model's validity
    feas = viol <= FEAS_TOL
    ref = feas if feas.any() else np.ones_like(feas)
    scale = np.array([_finite_max(np.abs(gmetrics[m][ref]), 1e-12) for m, _ in objs])
    uses_payload = "payload_capacity" in study.metric_names
    m_scale = _finite_max(gmetrics["payload_capacity"][ref], 1e-3) if uses_payload else 1.0

    z = ca.SX.sym("z", nz)
    zm = ca.SX.sym("zm", 1 if uses_payload else 0)
    vals: dict[str, Any] = dict(fixed)
    for i, v in enumerate(free):
        vals[v.name] = v.lower + (v.upper - v.lower) * z[i]
    expr = problem.symbolic(combo, vals, payload=m_scale * zm[0] if uses_payload else None)
    w = ca.SX.sym("w", k)
    eps = ca.SX.sym("eps", max(k - 1, 0))
    fs = [sgn[i] * expr[m] / scale[i] for i, (m, _) in enumerate(objs)]
    f = -sum(w[i] * fs[i] for i in range(k))
    g, lbg, ubg = [], [], []
    for name in problem.margins:
        g.append(expr[name] / _margin_scale(name)); lbg.append(0.0); ubg.append(math.inf)
    for name, (lo, hi) in study.constraints.items():
        s = max(1.0, abs(lo) if math.isfinite(lo) else abs(hi))
        g.append(expr[name] / s); lbg.append(lo / s); ubg.append(hi / s)
    for c in expr.get("payload_constraints", []):
        g.append(c); lbg.append(0.0); ubg.append(math.inf)
    for i in range(1, k):
        g.append(fs[i] - eps[i - 1]); lbg.append(0.0); ubg.append(math.inf)
    x = ca.vertcat(z, zm)
    nlp = {"x": x, "p": ca.vertcat(w, eps), "f": f, "g": ca.vertcat(*g)}
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.tol": float(study.optimiser["tolerance"]),
            "ipopt.constr_viol_tol": 1e-9,
            # warm starts from grid designs: a small initial barrier and bound push keep
            # IPOPT near the start's basin instead of re-centring it (which, with the
            # non-concave payload capacity, can land on a poorer local optimum)
            "ipopt.mu_init": 1e-3, "ipopt.bound_push": 1e-6, "ipopt.bound_frac": 1e-6,
            "ipopt.max_iter": int(study.optimiser["max_iter"])}
    solver = ca.nlpsol("design_nlp", "ipopt", nlp, opts)
    lbx = [0.0] * nz + ([0.0] if uses_payload else [])
    ubx = [1.0] * nz + ([1e4] if uses_payload else [])

    gz = np.stack([(grid[v.name] - v.lower) / (v.upper - v.lower) for v in free], axis=1) \
        if nz else np.zeros((1, 0))
    gobj = np.stack([sgn[i] * gmetrics[m] / scale[i] for i, (m, _) in enumerate(objs)], axis=1)
    gm = gmetrics["payload_capacity"] / m_scale if uses_payload else None
    inactive = -1e6

    def starts(levels, primary=0, count=1):
        """Start points: the best ``count`` grid designs meeting ``levels`` (else least infeasible)."""
        ok = feas.copy()
        for i, lv in enumerate(levels):
            ok &= gobj[:, i + 1] >= lv
        if ok.any():
            order = np.argsort(-np.where(ok, gobj[:, primary], -np.inf), kind="stable")
            picks = [int(j) for j in order[:count] if ok[j]]
        else:
            picks = [int(np.argmin(viol))]
        out = []
        for j in picks:
            x0 = list(gz[j % gz.shape[0]])
            if uses_payload:
                # just inside the grid design's capacity: a feasible start on the constraint
                x0.append(float(gm[j % gm.shape[0]]) * 0.99)
            out.append(x0)
        return out

    solutions, statuses = [], []
    fvals_fn = ca.Function("design_objectives", [x], [ca.vertcat(*fs)])

    def solve(weights, levels, x0):
        p = list(weights) + list(levels)
        sol = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        xs = np.array(sol["x"]).ravel()
        solutions.append(xs)
        statuses.append(solver.stats()["return_status"])
        return xs, np.array(fvals_fn(xs)).ravel()

    def best(weights, levels, x0s):
        res = [solve(weights, levels, x0) for x0 in x0s]
        score = [float(np.dot(weights, fv)) if st in _GOOD else -np.inf
                 for (_, fv), st in zip(res, statuses[-len(res):])]
        return res[int(np.argmax(score))]

    anchors = []
    for j in range(k):
        wts = [1e-3] * k
        wts[j] = 1.0
        anchors.append(best(wts, [inactive] * (k - 1), starts([inactive] * (k - 1), j, 3))[1])
    if k > 1:
        A = np.array(anchors)
        axes = []
        for i in range(1, k):
            lo, hi = float(np.min(A[:, i])), float(np.max(A[:, i]))
            axes.append(np.linspace(lo, hi, int(study.optimiser["epsilon_points"])))
        wts = [1.0] + [1e-4] * (k - 1)
        prev = None
        for levels in itertools.product(*axes):
            x0s = starts(levels) + ([list(prev)] if prev is not None else [])
            prev = best(wts, list(levels), x0s)[0]

    X = np.array(solutions)
    values = dict(fixed)
    for i, v in enumerate(free):
        values[v.name] = np.clip(v.lower + (v.upper - v.lower) * X[:, i], v.lower, v.upper)
    batch = X.shape[0]
    values = {kk: np.broadcast_to(np.asarray(vv, float), (batch,)).copy() for kk, vv in values.items()}
    metrics = problem.numeric(combo, values)
    feas_n = is_feasible(study, problem, metrics)
    return _rows(study, combo, values, metrics, feas_n, "nlp", statuses)


def _finite_max(x, floor):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return max(float(x.max()), floor) if x.size else 1.0


# --------------------------------------------------------------------------------------
# the whole study
# --------------------------------------------------------------------------------------

@dataclass
class StudyResult:
    """Every evaluated design of a study, its Pareto set and the chosen design.

    Attributes
    ----------
    study : the :class:`~design.study.Study`
    rows : one dict per evaluated design (variables in SI units, metrics, margins,
        ``feasible``, ``source`` "grid"/"nlp", ``status`` of the NLP solve, ``pareto``);
        ``workspace_volume`` is computed for the Pareto designs only (NaN elsewhere)
    pareto : indices into ``rows`` of the Pareto set, sorted by the primary objective
    chosen : index into ``rows`` of the chosen (knee) design, or None if nothing is feasible
    elapsed : wall time of the run, s
    executor : description of where the tasks ran
    """

    study: Any
    rows: list[dict]
    pareto: list[int]
    chosen: int | None
    elapsed: float = 0.0
    executor: str = ""
    columns: list[str] = field(default_factory=list)

    def pareto_rows(self) -> list[dict]:
        return [self.rows[i] for i in self.pareto]

    def summary(self) -> dict:
        """JSON-ready: study, counts, objectives, the Pareto set and the chosen design."""
        return {"study": self.study.name, "model": self.study.model,
                "objectives": [{"metric": m, "sense": s} for m, s in self.study.objectives],
                "evaluated": len(self.rows),
                "feasible": sum(r["feasible"] for r in self.rows),
                "pareto": [_clean(r) for r in self.pareto_rows()],
                "chosen": _clean(self.rows[self.chosen]) if self.chosen is not None else None,
                "elapsed_s": self.elapsed, "executor": self.executor}

    def to_csv(self, path) -> None:
        """Every evaluated design, one row each, with metrics, feasibility and Pareto flag."""
        import csv

        with open(path, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=self.columns, extrasaction="ignore")
            wr.writeheader()
            for r in self.rows:
                wr.writerow({k: _fmt(r.get(k, "")) for k in self.columns})

    def plot(self, path=None):
        """Pareto front (first two objectives); see :func:`design.plots.plot_pareto`."""
        from .plots import plot_pareto

        return plot_pareto(self, path)

    def plot_workspace(self, path=None, index: int | None = None):
        """Tip workspace of the chosen design (or of ``rows[index]``)."""
        from .plots import plot_design_workspace

        return plot_design_workspace(self, self.chosen if index is None else index, path)

    def design_values(self, index: int) -> tuple[dict[str, int], dict[str, float]]:
        """``(integer values, continuous values)`` of ``rows[index]``."""
        r = self.rows[index]
        ints = {n: int(r[n]) for n in self.study.integer_names}
        cont = {n: float(r[n]) for n, v in self.study.variables.items() if v.kind == "float"}
        return ints, cont


def _clean(r: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}


def _fmt(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return v


def run_study(study, executor: str = "local", workers: int = 2, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> StudyResult:
    """Run a study: one task per integer combination on the chosen executor.

    Parameters
    ----------
    study : :class:`~design.study.Study`
    executor : ``"local"`` (process pool of ``workers`` processes; in-process for one
        worker or one task), ``"dask"`` (Dask distributed: the scheduler at
        ``scheduler``, or a local cluster of ``workers`` processes on 127.0.0.1)
    progress : called as ``progress(done, total)`` after each finished task
    """
    from .executors import run_tasks

    t0 = time.perf_counter()
    combos = study.integer_combinations()
    results, where = run_tasks(evaluate_combination, [(study, c) for c in combos],
                               executor=executor, workers=workers, scheduler=scheduler,
                               progress=progress)
    rows = [r for part in results for r in part]
    for i, r in enumerate(rows):
        r["id"] = i
    result = finish(study, rows)
    result.elapsed = time.perf_counter() - t0
    result.executor = where
    return result


def finish(study, rows: list[dict]) -> StudyResult:
    """Pareto set, chosen design, workspace volume of the Pareto designs, CSV columns."""
    problem = study.problem()
    feas_idx = [i for i, r in enumerate(rows) if r["feasible"]]
    pareto: list[int] = []
    chosen = None
    if feas_idx:
        F = to_minimise(study, {m: np.array([rows[i][m] for i in feas_idx]) for m, _ in study.objectives})
        mask = non_dominated(F)
        pareto = [feas_idx[i] for i in np.flatnonzero(mask)]
        m0, s0 = study.objectives[0]
        pareto.sort(key=lambda i: rows[i][m0] * (-1 if s0 == "max" else 1))
        Fp = to_minimise(study, {m: np.array([rows[i][m] for i in pareto]) for m, _ in study.objectives})
        span = np.ptp(Fp, axis=0)
        norm = (Fp - Fp.min(axis=0)) / np.where(span > 0, span, 1.0)
        chosen = pareto[int(np.argmin(np.linalg.norm(norm, axis=1)))]
    for r in rows:
        r["pareto"] = False
        r.setdefault("workspace_volume", math.nan)
    if "workspace_volume" in problem.metrics:
        from .metrics import workspace_volume

        for i in pareto:
            ints = {n: int(rows[i][n]) for n in study.integer_names}
            cont = {n: rows[i][n] for n, v in study.variables.items() if v.kind == "float"}
            rows[i]["workspace_volume"] = workspace_volume(problem.workspace(ints, cont))
    for i in pareto:
        rows[i]["pareto"] = True
    var_cols = study.integer_names + [n for n, v in study.variables.items() if v.kind == "float"]
    metric_cols = [m for m in problem.metrics]
    cols = ["id", "source", *var_cols, *metric_cols, *problem.margins, "feasible", "pareto", "status"]
    return StudyResult(study=study, rows=rows, pareto=pareto, chosen=chosen, columns=cols)
