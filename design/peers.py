"""Independent peers of the optimiser, for the tests and ``benchmarks/bench_design.py``.

Nothing in softctl or the optimiser imports this module; it needs pymoo (the ``peers``
extra, which the ``test`` and ``bench`` extras include).

* :func:`brute_force` evaluates a full-factorial grid of ``points`` per free continuous
  variable in every integer combination with the same metric code, no optimiser.
* :func:`nsga2` solves the same study with pymoo's NSGA-II: one population over the
  integer combination (a real variable floored to the combination's index) and the
  free continuous variables scaled to [0, 1]; objectives as the study's (minimised),
  one inequality constraint per margin and constraint bound, scaled as the optimiser
  scales them. A maximum over the pressure box used by the study is searched jointly
  with the design (its pressures are extra variables; a max over x of a max over P is
  one max, the formulation the NLP uses), and the final designs are re-evaluated with
  the numeric metrics (the true maximum over the box).

Both return :class:`PeerFront`: the feasible designs' objective matrix (minimised),
the evaluation count and the wall time.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .optimiser import _box_names, evaluate, is_feasible, to_minimise, violation_terms
from .pareto import non_dominated


@dataclass
class PeerFront:
    """Feasible designs found by a peer: objective matrix ``F`` (n, k), every column
    minimised (max objectives negated), the number of design evaluations, seconds."""

    F: np.ndarray
    evaluations: int
    seconds: float
    label: str

    def front(self) -> np.ndarray:
        F = self.F[np.all(np.isfinite(self.F), axis=1)]
        return F[non_dominated(F)]


def brute_force(study, points: int = 60) -> PeerFront:
    """The study's metrics on a ``points``-per-variable grid in every combination."""
    t0 = time.perf_counter()
    problem = study.problem()
    out, count = [], 0
    for combo in study.integer_combinations():
        axes = [np.linspace(study.variables[n].lower, study.variables[n].upper, points)
                for n in study.free_names]
        mesh = np.meshgrid(*axes, indexing="ij") if axes else []
        vals = {**study.fixed_values(), **{n: m.ravel() for n, m in zip(study.free_names, mesh)}}
        m = evaluate(study, problem, combo, vals)
        count += len(next(iter(m.values())))
        out.append(to_minimise(study, m)[is_feasible(study, problem, m)])
    return PeerFront(np.vstack(out), count, time.perf_counter() - t0, f"brute force ({points}/variable)")


def nsga2(study, pop_size: int = 80, generations: int = 80, seed: int = 0) -> PeerFront:
    """The study solved by pymoo's NSGA-II (module docstring)."""
    from pymoo.algorithms.moo.nsga2 import NSGA2
    from pymoo.core.problem import Problem
    from pymoo.optimize import minimize

    problem = study.problem()
    combos = study.integer_combinations()
    free = [study.variables[n] for n in study.free_names]
    box = _box_names(study, problem)
    n_p = problem.n_pressures(problem.arm_params(combos[0]))
    nz = len(free)
    nvar = 1 + nz + n_p * len(box)
    fixed = study.fixed_values()
    counter = {"n": 0}

    def metrics_of(X, combo):
        vals = dict(fixed)
        for i, v in enumerate(free):
            vals[v.name] = v.lower + (v.upper - v.lower) * X[:, 1 + i]
        m = evaluate(study, problem, combo, vals) if not box else _lifted(vals, X, combo)
        return m

    def _lifted(vals, X, combo):
        from .robustness import robust_numeric

        m = problem.numeric(combo, vals, box=False)
        params = problem.arm_params(combo)
        lo, hi = float(params.p_min), float(params.p_max)
        for b, name in enumerate(box):
            P = [lo + (hi - lo) * X[:, 1 + nz + b * n_p + j] for j in range(n_p)]
            with np.errstate(invalid="ignore"):
                m[name] = np.asarray(problem.box_value(problem._batch_ops(), combo, vals, name, P), float)
        if study.robustness is not None:
            m.update(robust_numeric(problem, study.robustness, combo, vals, X.shape[0]))
        return m

    k = len(study.objectives)

    class StudyProblem(Problem):
        def __init__(self):
            n_con = len(problem.margins) + sum(math.isfinite(lo) + math.isfinite(hi)
                                               for lo, hi in study.constraints.values())
            xu = np.ones(nvar)
            xu[0] = len(combos) - 1e-9
            super().__init__(n_var=nvar, n_obj=k, n_ieq_constr=n_con, xl=np.zeros(nvar), xu=xu)

        def _evaluate(self, X, out, *args, **kwargs):
            counter["n"] += X.shape[0]
            F = np.full((X.shape[0], k), np.inf)
            G = np.full((X.shape[0], self.n_ieq_constr), np.inf)
            idx = np.floor(X[:, 0]).astype(int)
            for c in np.unique(idx):
                sel = idx == c
                m = metrics_of(X[sel], combos[c])
                f = to_minimise(study, m)
                F[sel] = np.where(np.isfinite(f), f, 1e9)
                terms = violation_terms(study, problem, m)
                g = np.stack([terms[t] for t in terms], axis=1) if terms else np.zeros((sel.sum(), 0))
                G[sel] = np.where(np.isfinite(g), g - 1e-9, 1e9)
            out["F"] = F
            out["G"] = G

    t0 = time.perf_counter()
    res = minimize(StudyProblem(), NSGA2(pop_size=pop_size), ("n_gen", generations), seed=seed,
                   verbose=False)
    X = np.atleast_2d(res.X) if res.X is not None else np.zeros((0, nvar))
    # re-evaluate the final designs with the numeric metrics (box maxima over the whole box)
    rows = []
    idx = np.floor(X[:, 0]).astype(int) if len(X) else np.zeros(0, int)
    for c in np.unique(idx):
        sel = idx == c
        vals = dict(fixed)
        for i, v in enumerate(free):
            vals[v.name] = v.lower + (v.upper - v.lower) * X[sel, 1 + i]
        m = evaluate(study, problem, combos[c], vals)
        rows.append(to_minimise(study, m)[is_feasible(study, problem, m)])
    F = np.vstack(rows) if rows else np.zeros((0, k))
    return PeerFront(F, counter["n"], time.perf_counter() - t0,
                     f"pymoo NSGA-II (population {pop_size}, {generations} generations)")
