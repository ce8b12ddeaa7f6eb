"""Mixed-integer, multi-objective design optimiser.

The integer variables (bellows count, slice count) are few and structural: every
combination of them is enumerated, and its continuous variables are optimised by
IPOPT through CasADi with the exact gradients of the model expressions. The work is
split into stages; within a stage every integer combination is one independent task,
so tasks spread over a process pool or a Dask cluster (:mod:`design.executors`), and
between stages the parent filters all designs found so far once, with the sort-based
filter of :mod:`design.pareto`:

1. **Sampling and anchors.** The free continuous variables are sampled
   (:mod:`design.sampling`: grid, Sobol' or Latin hypercube) and evaluated in one
   vectorised numpy call of the metrics. Then one *anchor* NLP per objective (that
   objective alone, the others weighted 1e-3 so that the anchor is not weakly
   dominated), each from the three best sampled designs.
2. **Common epsilon levels.** From the global front of stage 1 the parent sets
   ``epsilon_points`` levels of each further objective, evenly between its extremes on
   that front, the **same levels for every combination** (levels a combination cannot
   reach, or that its primary anchor already meets, are skipped). Each combination
   optimises the primary objective with the others bounded by each level (a product
   grid of levels for three or more objectives), warm-started from the best sampled
   design meeting the level and from the previous level's solution. Per-combination
   levels, as before issue 17, let a worse combination fill the gaps of a better one
   with designs the better one dominates at points it never tried.
3. **Polish** (``[optimiser].polish``, default on). For every design of the global front
   and every combination that can reach its levels, one more NLP maximises the primary
   objective with the others held at least at that design's values. A design of one
   combination that another combination beats at the same levels is thereby dominated
   by a design that is evaluated, and the filter removes it; a design of the front is
   also pushed onto its own combination's front.
4. **Gap refinement** (``[optimiser].refine`` rounds, default 2; two objectives): where
   neighbouring front designs lie farther apart than 0.5 / ``epsilon_points`` in objective
   space normalised over the front, one more level half-way between them, solved in the
   combinations of both neighbours (a discrete front covers less of the true front's
   hypervolume the sparser it is).

Variables are scaled to [0, 1] on their bounds. Maxima over the pressure box (metric
form ``"box"``) enter the NLP with the maximising pressures as extra decision
variables (``max over x of max over P`` is one maximum), the payload capacity as a
decision variable bounded by the model's loss condition (form ``"lifted"``); both are
therefore allowed only as "max" objectives or with min bounds. Every NLP solution is
re-evaluated with the numeric metrics (box maxima from the NLP's own pressures and the
usual starts) and kept with its feasibility; the feasibility check of the numeric
re-evaluation is the one that counts.

5. **Closed-loop scores** (studies with ``[closed_loop]``): the candidate designs (the
   front and the best design of each combination) are scored by a closed-loop tracking
   run each (:mod:`design.closed_loop`), in parallel over designs; closed-loop
   constraints then apply to them and closed-loop objectives join the final filter.

The *chosen* design is the Pareto design nearest to the ideal point in objective space
normalised to [0, 1] over the Pareto set. :class:`StudyResult` also says, per design,
which constraints and bounds are active, the best design of each integer combination,
and, when nothing is feasible, which constraint rules out how many designs.
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .pareto import DOM_TOL, non_dominated

#: relative tolerance of the feasibility check of the numeric re-evaluation
FEAS_TOL = 1e-6
#: IPOPT return statuses whose point is taken as a solution
_GOOD = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: a margin, constraint or bound within this (scaled) distance is reported as active (a variable
#: bound: relative to the bound's value and to the span, design.report.at_bound)
ACTIVE_TOL = 1e-4

__all__ = ["run_study", "StudyResult", "evaluate_combination", "finish", "non_dominated",
           "violations", "is_feasible", "DOM_TOL", "FEAS_TOL"]


# --------------------------------------------------------------------------------------
# feasibility
# --------------------------------------------------------------------------------------

def _margin_scale(name: str) -> float:
    # margins are lengths (m), areas (m^2) or angles (rad); judged relative to
    # 1 mm, 1 mm^2 and 1 mrad
    return 1e-6 if name.startswith("validity") else 1e-3


def _bound_scale(lo, hi):
    return max(1.0, abs(lo) if math.isfinite(lo) else abs(hi))


def violation_terms(study, problem, metrics: dict[str, np.ndarray],
                    closed_loop: bool = True) -> dict[str, np.ndarray]:
    """Scaled violation of each margin and constraint, (batch,) each (0 where met).

    Keys: margin names, and ``"<metric> >= <lo>"`` / ``"<metric> <= <hi>"`` per bound.
    ``closed_loop=False`` leaves out constraints on closed-loop scores (not computed yet).
    """
    from .closed_loop import CLOSED_LOOP_METRICS

    out = {}
    for name in problem.margins:
        out[name] = np.maximum(0.0, -np.asarray(metrics[name], float)) / _margin_scale(name)
    for name, (lo, hi) in study.constraints.items():
        if not closed_loop and name in CLOSED_LOOP_METRICS:
            continue
        v = np.asarray(metrics[name], float)
        s = _bound_scale(lo, hi)
        with np.errstate(invalid="ignore"):
            if math.isfinite(lo):
                out[f"{name} >= {lo:.6g}"] = np.where(np.isnan(v), np.inf, np.maximum(0.0, lo - v) / s)
            if math.isfinite(hi):
                out[f"{name} <= {hi:.6g}"] = np.where(np.isnan(v), np.inf, np.maximum(0.0, v - hi) / s)
    return out


def violations(study, problem, metrics: dict[str, np.ndarray], closed_loop: bool = True) -> np.ndarray:
    """Total scaled constraint violation per design (0 when feasible), shape (batch,)."""
    terms = violation_terms(study, problem, metrics, closed_loop)
    total = sum(terms.values()) if terms else np.zeros(len(next(iter(metrics.values()))))
    return np.asarray(total, float)


def is_feasible(study, problem, metrics, closed_loop: bool = True) -> np.ndarray:
    return violations(study, problem, metrics, closed_loop) <= FEAS_TOL


def to_minimise(study, metrics: dict[str, np.ndarray], objectives=None) -> np.ndarray:
    """Objective matrix (batch, k), every column to be minimised (max objectives negated)."""
    objs = study.objectives if objectives is None else objectives
    cols = [(-1.0 if s == "max" else 1.0) * np.asarray(metrics[m], float) for m, s in objs]
    return np.stack(cols, axis=1)


# --------------------------------------------------------------------------------------
# evaluation of a batch of designs of one combination
# --------------------------------------------------------------------------------------

def evaluate(study, problem, combo, values, box_starts=None, argmax=None) -> dict[str, np.ndarray]:
    """Numeric metrics, margins and robust metrics of a batch of designs."""
    from .robustness import robust_numeric

    metrics = problem.numeric(combo, values, box=_box_names(study, problem), box_starts=box_starts,
                              argmax=argmax)
    if study.robustness is not None:
        batch = len(next(iter(metrics.values())))
        metrics.update(robust_numeric(problem, study.robustness, combo, values, batch))
    return metrics


def _rows(combo, values, metrics, feasible, source, stage, status=None, argmax=None):
    """One dict per design. The maximising pressures of the box metrics ride along under
    ``_box_<metric>`` (scaled, for warm starts; not reported)."""
    n = len(feasible)
    rows = []
    for i in range(n):
        r: dict[str, Any] = {"source": source, "stage": stage}
        r.update(combo)
        for k, v in values.items():
            r[k] = float(np.broadcast_to(v, (n,))[i])
        for k, v in metrics.items():
            r[k] = float(v[i])
        r["feasible"] = bool(feasible[i])
        r["status"] = status[i] if status is not None else ""
        for k, z in (argmax or {}).items():
            r[f"_box_{k}"] = [float(x) for x in z[i]]
        rows.append(r)
    return rows


def _box_names(study, problem):
    return [m for m in study.metric_names if m in problem.metrics and problem.metrics[m].form == "box"]


@dataclass
class CombinationState:
    """What stage 1 learnt about one integer combination, passed to its later stages.

    ``z`` (points, nz): sampled designs scaled to [0, 1]; ``metrics``: their values of the
    objectives, constrained metrics and capacities; ``viol`` (points,): total violation;
    ``argmax``: per box metric, the maximising scaled pressures (points, n); ``best``: per
    geometric objective, the best feasible value found in this combination; ``designs``:
    objective vectors of its feasible NLP designs so far.
    """

    combo: dict
    z: np.ndarray
    metrics: dict
    viol: np.ndarray
    argmax: dict
    best: dict = field(default_factory=dict)
    designs: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


def _state(study, problem, combo, sample, metrics, argmax) -> CombinationState:
    free = [study.variables[n] for n in study.free_names]
    npts = len(next(iter(metrics.values())))
    z = np.stack([(np.broadcast_to(sample[v.name], (npts,)) - v.lower) / (v.upper - v.lower)
                  for v in free], axis=1) if free else np.zeros((npts, 0))
    keep = set(study.metric_names) | {"payload_capacity", "payload_capacity_low"}
    viol = violations(study, problem, metrics, closed_loop=False)
    return CombinationState(combo=combo, z=z,
                            metrics={k: np.asarray(v, float) for k, v in metrics.items() if k in keep},
                            viol=np.where(np.isnan(viol), np.inf, viol), argmax=argmax)


def evaluate_combination(study, combo: dict[str, int]) -> list[dict]:
    """Every stage for one integer combination alone (no other combination's levels):
    the sampling stage, the anchors and an epsilon sweep over this combination's own
    front. Module-level (picklable); :func:`run_study` runs the stages study-wide."""
    rows, state = sample_stage(study, combo)
    levels = epsilon_levels(study, [state])
    if levels:
        rows += epsilon_stage(study, combo, state, levels)
    return rows


def sample_stage(study, combo):
    """Stage 1 for one combination: sampled designs and the anchor NLPs.

    Returns ``(rows, CombinationState)``. Module-level (picklable).
    """
    from .sampling import sample_values

    problem = study.problem()
    fixed = study.fixed_values()
    sample = sample_values(study)
    values = {**fixed, **sample}
    argmax: dict = {}
    metrics = evaluate(study, problem, combo, values, argmax=argmax)
    feas = is_feasible(study, problem, metrics, closed_loop=False)
    method = study.optimiser.get("sampling", "grid")
    rows = _rows(combo, {**{k: np.asarray(v) for k, v in fixed.items()}, **sample}, metrics, feas,
                 "sample", method, argmax=argmax)
    state = _state(study, problem, combo, sample, metrics, argmax)
    objs = study.geometric_objectives()
    needs_nlp = bool(study.free_names) or any(
        problem.metrics.get(m) is not None and problem.metrics[m].form == "lifted"
        for m in study.metric_names)
    if needs_nlp and objs:
        nlp = _nlp_for(study, combo, state)
        k = len(objs)
        for j in range(k):
            wts = [1e-3] * k
            wts[j] = 1.0
            nlp.best(wts, {}, nlp.starts({}, j, 3))
        anchor_rows = nlp.rows("anchor")
        _update_best(study, state, anchor_rows)
        rows += anchor_rows
    _update_best(study, state, rows)
    return rows, state


def _update_best(study, state, rows):
    """Record, per geometric objective, the best feasible value of this combination, and
    the objective vectors of its feasible NLP designs (for the common levels)."""
    objs = study.geometric_objectives()
    ok = [r for r in rows if r["feasible"] and all(math.isfinite(r[m]) for m, _ in objs)]
    for m, s in objs:
        vals = [r[m] for r in ok]
        if vals:
            b = max(vals) if s == "max" else min(vals)
            old = state.best.get(m)
            state.best[m] = b if old is None else (max(old, b) if s == "max" else min(old, b))
    nlp = [[r[m] for m, _ in objs] for r in ok if r["source"] == "nlp"]
    if nlp:
        state.designs = np.vstack([state.designs, np.array(nlp)]) if state.designs.size else np.array(nlp)


def epsilon_levels(study, states) -> list[dict[str, float]]:
    """Common epsilon levels: per further objective, ``epsilon_points`` values evenly
    between its extremes on the global front of the designs in ``states`` (sampled
    designs and anchors)."""
    objs = study.geometric_objectives()
    if len(objs) < 2:
        return []
    pts = []
    for st in states:
        ok = st.viol <= FEAS_TOL
        if ok.any():
            pts.append(np.stack([st.metrics[m][ok] for m, _ in objs], axis=1))
        if st.designs.size:
            pts.append(st.designs)
    if not pts:
        return []
    P = np.vstack(pts)
    P = P[np.all(np.isfinite(P), axis=1)]
    if not len(P):
        return []
    sgn = np.array([-1.0 if s == "max" else 1.0 for _, s in objs])
    front = P[non_dominated(P * sgn)]
    axes = []
    for i in range(1, len(objs)):
        lo, hi = float(front[:, i].min()), float(front[:, i].max())
        # an objective constant on the front (a fixed design, valve_count of one bellows
        # count) has one level, not epsilon_points copies of it: copies would multiply the
        # NLP solves (epsilon_points ** (k - 1) identical ones) and the designs reported
        axes.append(np.unique(np.linspace(lo, hi, int(study.optimiser["epsilon_points"]))))
    names = [m for m, _ in objs[1:]]
    return [dict(zip(names, lv)) for lv in itertools.product(*axes)]


def _reachable(study, state, levels):
    """Levels this combination can meet (by its best value of each objective)."""
    for m, s in study.geometric_objectives()[1:]:
        b = state.best.get(m)
        if b is None or m not in levels:
            continue
        if (s == "max" and levels[m] > b * (1 + 1e-9) + 1e-15) or (s == "min" and levels[m] < b * (1 - 1e-9) - 1e-15):
            return False
    return True


def epsilon_stage(study, combo, state, levels, stage: str = "epsilon") -> list[dict]:
    """Stage 2 for one combination: the primary objective at every common level it can
    reach (also the gap refinement, ``stage="refine"``). Module-level (picklable)."""
    nlp = _nlp_for(study, combo, state)
    k = len(study.geometric_objectives())
    wts = [1.0] + [1e-4] * (k - 1)
    prev = None
    for lv in levels:
        if not _reachable(study, state, lv):
            continue
        x0s = nlp.starts(lv) + ([prev] if prev is not None else [])
        prev = list(nlp.best(wts, lv, x0s)[0])
    return nlp.rows(stage)


def polish_stage(study, combo, state, targets) -> list[dict]:
    """Stage 3 for one combination: for every target (levels of a front design, and its
    values when it is of this combination), the primary objective at those levels.
    Module-level (picklable)."""
    nlp = _nlp_for(study, combo, state)
    k = len(study.geometric_objectives())
    wts = [1.0] + [1e-4] * (k - 1)
    for lv, own in targets:
        if not _reachable(study, state, lv):
            continue
        # its own design is the natural start in its own combination; elsewhere the best
        # sampled design meeting the levels
        x0s = [nlp.start_from(own)] if own is not None else nlp.starts(lv, count=1)
        nlp.best(wts, lv, x0s)
    return nlp.rows("polish")


# --------------------------------------------------------------------------------------
# the NLP of one combination
# --------------------------------------------------------------------------------------

_NLP_CACHE: dict = {}


def _nlp_for(study, combo, state):
    """The NLP of a combination, built once per process and study."""
    key = (repr(study), tuple(sorted(combo.items())))
    nlp = _NLP_CACHE.get(key)
    if nlp is None:
        if len(_NLP_CACHE) > 32:
            _NLP_CACHE.clear()
        nlp = _CombinationNLP(study, combo, state)
        _NLP_CACHE[key] = nlp
    nlp.reset(state)
    return nlp


class _CombinationNLP:
    """IPOPT on one integer combination: decision vector ``[z, lifted, box pressures]``
    (all scaled to [0, 1] or by the capacity scale), parameters ``[weights, levels]``."""

    def __init__(self, study, combo, state):
        import casadi as ca

        from softctl.backend import CASADI

        from .robustness import robust_names, robust_symbolic

        self.study, self.combo = study, combo
        self.problem = problem = study.problem()
        self.fixed = study.fixed_values()
        self.free = [study.variables[n] for n in study.free_names]
        self.objs = study.geometric_objectives()
        names = [m for m in study.metric_names if m not in _closed_loop_names()]
        rnames = robust_names(problem) if study.robustness is not None else {}
        ref = state.viol <= FEAS_TOL
        ref = ref if ref.any() else np.ones_like(ref)
        self.scale = np.array([_finite_max(np.abs(state.metrics[m][ref]), 1e-12) for m, _ in self.objs])
        self.sgn = np.array([1.0 if s == "max" else -1.0 for _, s in self.objs])
        nz = len(self.free)
        z = ca.SX.sym("z", nz)
        vals: dict[str, Any] = dict(self.fixed)
        for i, v in enumerate(self.free):
            vals[v.name] = v.lower + (v.upper - v.lower) * z[i]
        closed = problem.symbolic(combo, vals)
        robust = robust_symbolic(problem, study.robustness, combo, vals,
                                 [n for n in names if n in rnames]) if rnames else {}
        # lifted capacities: one decision variable each, scaled by the best sampled value
        self.lifted = [m for m in ("payload_capacity", "payload_capacity_low")
                       if m in names and m in state.metrics]
        self.lift_scale = {m: _finite_max(state.metrics[m][ref], 1e-3) for m in self.lifted}
        lv = ca.SX.sym("m", len(self.lifted))
        # box metrics: the maximising pressures as decision variables
        self.box = [m for m in names if m in problem.metrics and problem.metrics[m].form == "box"]
        params = problem.arm_params(combo)
        self.n_p = problem.n_pressures(params)
        lo_p, hi_p = float(params.p_min), float(params.p_max)
        pz = ca.SX.sym("pz", self.n_p * len(self.box))
        expr = dict(closed)
        expr.update(robust)
        for i, m in enumerate(self.lifted):
            expr[m] = self.lift_scale[m] * lv[i]
        for b, m in enumerate(self.box):
            P = [lo_p + (hi_p - lo_p) * pz[b * self.n_p + j] for j in range(self.n_p)]
            expr[m] = problem.box_value(CASADI, combo, vals, m, P)
        k = len(self.objs)
        w = ca.SX.sym("w", k)
        eps = ca.SX.sym("eps", max(k - 1, 0))
        fs = [self.sgn[i] * expr[m] / self.scale[i] for i, (m, _) in enumerate(self.objs)]
        f = -sum(w[i] * fs[i] for i in range(k))
        g, lbg, ubg = [], [], []
        for name in problem.margins:
            g.append(closed[name] / _margin_scale(name)); lbg.append(0.0); ubg.append(math.inf)
        for name, (lo, hi) in study.constraints.items():
            if name in _closed_loop_names():
                continue
            s = _bound_scale(lo, hi)
            g.append(expr[name] / s); lbg.append(lo / s); ubg.append(hi / s)
        for i, m in enumerate(self.lifted):
            if m == "payload_capacity":
                cons = [problem.payload_margin(CASADI, combo, vals, expr[m])]
            else:
                rob = study.robustness
                cons = [problem.payload_margin(CASADI, combo, rob.perturb(vals, off), expr[m])
                        for off in rob.scenarios()]
            for c in cons:
                g.append(c); lbg.append(0.0); ubg.append(math.inf)
        for i in range(1, k):
            g.append(fs[i] - eps[i - 1]); lbg.append(0.0); ubg.append(math.inf)
        x = ca.vertcat(z, lv, pz)
        nlp = {"x": x, "p": ca.vertcat(w, eps), "f": f, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": float(study.optimiser["tolerance"]),
                "ipopt.constr_viol_tol": 1e-9,
                # warm starts from sampled designs: a small initial barrier and bound push
                # keep IPOPT near the start's basin instead of re-centring it (which, with
                # the non-concave capacity and box maxima, can land on a poorer local optimum)
                "ipopt.mu_init": 1e-3, "ipopt.bound_push": 1e-6, "ipopt.bound_frac": 1e-6,
                "ipopt.max_iter": int(study.optimiser["max_iter"]),
                # a design without an equilibrium evaluates to NaN, which IPOPT answers by a shorter
                # step: CasADi's own warning per evaluation would be hundreds of stderr lines
                "show_eval_warnings": False,
                "calc_lam_p": False}         # not used; after a failed solve it warns on stderr too
        self.solver = ca.nlpsol("design_nlp", "ipopt", nlp, opts)
        self.lbg, self.ubg = lbg, ubg
        self.lbx = [0.0] * (nz + len(self.lifted) + len(self.box) * self.n_p)
        self.ubx = [1.0] * nz + [1e4] * len(self.lifted) + [1.0] * (len(self.box) * self.n_p)
        self.fvals = ca.Function("design_objectives", [x], [ca.vertcat(*fs)])
        self.nz = nz

    def reset(self, state):
        self.state = state
        self.solutions, self.statuses = [], []
        self.gobj = np.stack([self.sgn[i] * state.metrics[m] / self.scale[i]
                              for i, (m, _) in enumerate(self.objs)], axis=1)
        self.feas = state.viol <= FEAS_TOL

    def _level_vector(self, levels):
        out = []
        for i, (m, _) in enumerate(self.objs[1:], 1):
            v = levels.get(m)
            out.append(-1e6 if v is None else self.sgn[i] * v / self.scale[i])
        return out

    def _x0(self, j):
        st = self.state
        x0 = list(st.z[j])
        for m in self.lifted:
            c = st.metrics[m][j]
            x0.append(max(0.99 * c, 0.0) / self.lift_scale[m] if math.isfinite(c) else 0.0)
        for m in self.box:
            x0.extend(st.argmax[m][j] if m in st.argmax else [0.5] * self.n_p)
        return x0

    def starts(self, levels, primary=0, count=1):
        """Start points: the best ``count`` sampled designs meeting ``levels`` (else the
        least infeasible)."""
        ok = self.feas.copy()
        lv = self._level_vector(levels)
        for i, v in enumerate(lv):
            ok &= self.gobj[:, i + 1] >= v
        if ok.any():
            order = np.argsort(-np.where(ok, self.gobj[:, primary], -np.inf), kind="stable")
            picks = [int(j) for j in order[:count] if ok[j]]
        else:
            picks = [int(np.argmin(self.state.viol))]
        return [self._x0(j) for j in picks]

    def start_from(self, row: dict):
        """Start point at an evaluated design (a row of this combination)."""
        x0 = [(float(row[v.name]) - v.lower) / (v.upper - v.lower) for v in self.free]
        for name in self.lifted:
            c = float(row[name])
            x0.append(max(0.99 * c, 0.0) / self.lift_scale[name] if math.isfinite(c) else 0.0)
        for name in self.box:
            x0.extend(row.get(f"_box_{name}", [0.5] * self.n_p))
        return x0

    def solve(self, weights, levels, x0):
        sol = self.solver(x0=x0, p=list(weights) + self._level_vector(levels), lbx=self.lbx,
                          ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        xs = np.array(sol["x"]).ravel()
        self.solutions.append(xs)
        self.statuses.append(self.solver.stats()["return_status"])
        return xs, np.array(self.fvals(xs)).ravel()

    def best(self, weights, levels, x0s):
        res = [self.solve(weights, levels, x0) for x0 in x0s]
        score = [float(np.dot(weights, fv)) if st in _GOOD else -np.inf
                 for (_, fv), st in zip(res, self.statuses[-len(res):])]
        return res[int(np.argmax(score))]

    def rows(self, stage) -> list[dict]:
        """Every solution so far, re-evaluated with the numeric metrics."""
        if not self.solutions:
            return []
        X = np.array(self.solutions)
        values = dict(self.fixed)
        for i, v in enumerate(self.free):
            values[v.name] = np.clip(v.lower + (v.upper - v.lower) * X[:, i], v.lower, v.upper)
        batch = X.shape[0]
        values = {kk: np.broadcast_to(np.asarray(vv, float), (batch,)).copy() for kk, vv in values.items()}
        off = self.nz + len(self.lifted)
        starts = {m: np.clip(X[:, off + b * self.n_p: off + (b + 1) * self.n_p], 0, 1)
                  for b, m in enumerate(self.box)}
        argmax: dict = {}
        metrics = evaluate(self.study, self.problem, self.combo, values, box_starts=starts, argmax=argmax)
        feas = is_feasible(self.study, self.problem, metrics, closed_loop=False)
        return _rows(self.combo, values, metrics, feas, "nlp", stage, self.statuses, argmax)


def _closed_loop_names():
    from .closed_loop import CLOSED_LOOP_METRICS

    return CLOSED_LOOP_METRICS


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
        ``feasible``, ``source`` "sample"/"nlp", ``stage`` (sampling method, "anchor",
        "epsilon", "polish"), ``status`` of the NLP solve, ``pareto``, ``id``);
        ``workspace_volume`` is computed for the Pareto designs only, closed-loop scores
        for the candidate designs only (NaN elsewhere)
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

    def active(self, index: int) -> list[str]:
        """Active constraints, margins and variable bounds of ``rows[index]`` (see
        :func:`design.report.active_limits`)."""
        from .report import active_limits

        return active_limits(self, index)

    def best_per_combination(self) -> list[dict]:
        """Per integer combination: its best feasible design by the primary objective
        (:func:`design.report.best_per_combination`)."""
        from .report import best_per_combination

        return best_per_combination(self)

    def infeasibility(self) -> list[dict]:
        """Per constraint and margin: how many evaluated designs it rules out
        (:func:`design.report.infeasibility`)."""
        from .report import infeasibility

        return infeasibility(self)

    def summary(self) -> dict:
        """JSON-ready: study, counts, objectives, the Pareto set with active limits, the
        chosen design, the best design per combination, and what rules designs out."""
        from .report import summary

        return summary(self)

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


def _fmt(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return v


class _Ticks:
    """Progress over all stages: ``progress(done, total)`` with a running total."""

    def __init__(self, progress):
        self.progress = progress
        self.done = 0
        self.total = 0

    def stage(self, n):
        base = self.done
        self.total += n

        def tick(done, _total):
            self.done = base + done
            if self.progress is not None:
                self.progress(self.done, self.total)
        return tick


def run_study(study, executor: str = "local", workers: int = 2, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None, runner=None) -> StudyResult:
    """Run a study: the stages of the module docstring, each spread over the executor.

    Parameters
    ----------
    study : :class:`~design.study.Study`
    executor : ``"local"`` (process pool of ``workers`` processes; in-process for one
        worker or one task), ``"dask"`` (Dask distributed: the scheduler at
        ``scheduler``, or a local cluster of ``workers`` processes on 127.0.0.1)
    progress : called as ``progress(done, total)`` after each finished task (the total
        grows as later stages are planned)
    runner : a :class:`~design.executors.TaskRunner` to use (and leave open) instead
    """
    from .executors import TaskRunner

    t0 = time.perf_counter()
    combos = study.integer_combinations()
    ticks = _Ticks(progress)
    own = runner is None
    runner = runner if runner is not None else TaskRunner(executor=executor, workers=workers,
                                                          scheduler=scheduler)
    try:
        out = runner.map(sample_stage, [(study, c) for c in combos], ticks.stage(len(combos)))
        rows = [r for part, _ in out for r in part]
        states = [st for _, st in out]
        levels = epsilon_levels(study, states)
        if levels:
            per = [[lv for lv in levels if _reachable(study, st, lv)] for st in states]
            rows += _chunked_stage(runner, ticks, epsilon_stage, study, states, per, update=True)
        if study.optimiser.get("polish", True) and len(study.geometric_objectives()) >= 2:
            targets = _polish_targets(study, rows)
            per = [[(lv, own if _same_combo(study, own, st.combo) else None) for lv, own in targets
                    if _reachable(study, st, lv)] for st in states]
            rows += _chunked_stage(runner, ticks, polish_stage, study, states, per)
        for _ in range(int(study.optimiser.get("refine", 0))):
            per = _gap_levels(study, rows, states)
            if not any(per):
                break
            rows += _chunked_stage(runner, ticks, epsilon_stage, study, states, per, extra=("refine",))
        for i, r in enumerate(rows):
            r["id"] = i
        result = finish(study, rows, report=False)
        if study.closed_loop is not None:
            result = _closed_loop_stage(study, result, runner, ticks)
        _report_parallel(study, result, runner, ticks)
        result.executor = runner.description
    finally:
        if own:
            runner.close()
    result.elapsed = time.perf_counter() - t0
    return result


def _design_key(study, row):
    return tuple(int(row[n]) for n in study.integer_names) + tuple(
        float(f"{row[n]:.9g}") for n in study.free_names)


#: NLP solves per task in the later stages: a combination's work is split into chunks of
#: this size so that tasks balance over the workers (a fixed size, so that the designs
#: found do not depend on the executor or the worker count)
CHUNK = 6


def _chunked_stage(runner, ticks, fn, study, states, per, extra=(), update=False):
    """Run ``fn(study, combo, state, items, *extra)`` over chunks of every state's items;
    return the rows in a fixed order (states, then chunks)."""
    tasks = [(i, items[j: j + CHUNK]) for i, items in enumerate(per) for j in range(0, len(items), CHUNK)]
    if not tasks:
        return []
    parts = runner.map(fn, [(study, states[i].combo, states[i], chunk, *extra) for i, chunk in tasks],
                       ticks.stage(len(tasks)))
    if update:
        for (i, _), part in zip(tasks, parts):
            _update_best(study, states[i], part)
    return [r for part in parts for r in part]


def _gap_levels(study, rows, states) -> list[list[dict]]:
    """Gap refinement (two objectives): where neighbouring designs of the global front are
    farther apart than 0.5 / epsilon_points in objective space normalised over the front,
    a level of the second objective half-way between them, for the combinations of both
    neighbours. Returns the levels per state."""
    objs = study.geometric_objectives()
    per: list[list[dict]] = [[] for _ in states]
    if len(objs) != 2:
        return per
    targets = _polish_targets(study, rows)
    if len(targets) < 2:
        return per
    front = [own for _, own in targets]
    F = to_minimise(study, {m: np.array([r[m] for r in front]) for m, _ in objs}, objs)
    span = np.ptp(F, axis=0)
    Z = (F - F.min(axis=0)) / np.where(span > 0, span, 1.0)
    order = np.argsort(Z[:, 0])
    (m2, _), gap = objs[1], 0.5 / int(study.optimiser["epsilon_points"])
    for a, b in zip(order[:-1], order[1:]):
        if np.linalg.norm(Z[b] - Z[a]) <= gap:
            continue
        level = {m2: 0.5 * (front[a][m2] + front[b][m2])}
        for i, st in enumerate(states):
            if _same_combo(study, front[a], st.combo) or _same_combo(study, front[b], st.combo):
                per[i].append(level)
    for lv in per:
        lv.sort(key=lambda d: d[m2])
    return per


def _same_combo(study, row, combo):
    return all(int(row[n]) == v for n, v in combo.items())


def _polish_targets(study, rows):
    """``(levels, row)`` of every design on the current global front."""
    objs = study.geometric_objectives()
    feas = [r for r in rows if r["feasible"]]
    if not feas:
        return []
    F = to_minimise(study, {m: np.array([r[m] for r in feas]) for m, _ in objs}, objs)
    ok = np.all(np.isfinite(F), axis=1)
    idx = np.flatnonzero(ok)
    mask = non_dominated(F[idx])
    return [({m: feas[i][m] for m, _ in objs[1:]}, feas[i]) for i in idx[mask]]


def _front(study, rows, idx, objectives):
    if not idx:
        return []
    F = to_minimise(study, {m: np.array([rows[i][m] for i in idx]) for m, _ in objectives}, objectives)
    ok = np.all(np.isfinite(F), axis=1)
    sub = np.flatnonzero(ok)
    mask = non_dominated(F[sub])
    return [idx[i] for i in sub[mask]]


def finish(study, rows: list[dict], objectives=None, report: bool = True) -> StudyResult:
    """Pareto set (one global filter), chosen design, CSV columns; with ``report`` the
    report-only figures of the Pareto designs too (:func:`report_stage`, in this process).
    ``objectives`` default to the geometric ones."""
    problem = study.problem()
    objs = study.geometric_objectives() if objectives is None else objectives
    for i, r in enumerate(rows):
        r.setdefault("id", i)
        r["pareto"] = False
        r.setdefault("workspace_volume", math.nan)
    feas_idx = [i for i, r in enumerate(rows) if r["feasible"]]
    pareto = _front(study, rows, feas_idx, objs) if objs else []
    chosen = None
    if pareto:
        m0, s0 = objs[0]
        pareto.sort(key=lambda i: rows[i][m0] * (-1 if s0 == "max" else 1))
        Fp = to_minimise(study, {m: np.array([rows[i][m] for i in pareto]) for m, _ in objs}, objs)
        span = np.ptp(Fp, axis=0)
        norm = (Fp - Fp.min(axis=0)) / np.where(span > 0, span, 1.0)
        chosen = pareto[int(np.argmin(np.linalg.norm(norm, axis=1)))]
    if report:
        pending = _report_groups(study, rows, pareto)
        for key, idx in pending.items():
            _apply_report(rows, idx, report_stage(study, dict(zip(study.integer_names, key)),
                                                  [rows[i] for i in idx]))
    for i in pareto:
        rows[i]["pareto"] = True
    var_cols = study.integer_names + [n for n, v in study.variables.items() if v.kind == "float"]
    extra = [k for k in (rows[0] if rows else {}) if k.endswith(("_low", "_high"))]
    metric_cols = [m for m in problem.metrics] + extra
    cols = ["id", "source", "stage", *var_cols, *metric_cols, *problem.margins, "feasible", "pareto",
            "status"]
    return StudyResult(study=study, rows=rows, pareto=pareto, chosen=chosen, columns=cols)


def _report_groups(study, rows, pareto) -> dict:
    """Pareto designs still missing report figures, by integer combination."""
    problem = study.problem()
    names = [m for m in problem.metric_names("box") if m not in _box_names(study, problem)]
    if "workspace_volume" in problem.metrics:
        names.append("workspace_volume")
    groups: dict = {}
    for i in pareto:
        if any(math.isnan(rows[i].get(m, math.nan)) for m in names):
            groups.setdefault(tuple(int(rows[i][n]) for n in study.integer_names), []).append(i)
    return groups


def report_stage(study, combo, designs) -> dict[str, list[float]]:
    """Report-only figures of some designs of one combination: the maxima over the
    pressure box the study does not optimise (one batched call) and the workspace volume.
    Module-level (picklable): :func:`run_study` runs one task per combination."""
    problem = study.problem()
    unused = [m for m in problem.metric_names("box") if m not in _box_names(study, problem)]
    cont = {n: np.array([r[n] for r in designs]) for n, v in study.variables.items() if v.kind == "float"}
    out: dict[str, list[float]] = {}
    if unused:
        extra = problem.numeric(combo, cont, box=unused)
        out.update({m: [float(x) for x in extra[m]] for m in unused})
    if "workspace_volume" in problem.metrics:
        from .metrics import workspace_volume

        out["workspace_volume"] = [workspace_volume(problem.workspace(
            combo, {n: float(r[n]) for n in cont})) for r in designs]
    return out


def _apply_report(rows, idx, figures):
    for m, vals in figures.items():
        for i, v in zip(idx, vals):
            rows[i][m] = v


def _report_parallel(study, result, runner, ticks):
    groups = _report_groups(study, result.rows, result.pareto)
    # chunks of designs, so that one combination's front does not make one long task
    tasks = [(k, idx[j: j + 4 * CHUNK]) for k, idx in groups.items() for j in range(0, len(idx), 4 * CHUNK)]
    if not tasks:
        return
    args = [(study, dict(zip(study.integer_names, k)), [result.rows[i] for i in idx]) for k, idx in tasks]
    for (_, idx), figures in zip(tasks, runner.map(report_stage, args, ticks.stage(len(args)))):
        _apply_report(result.rows, idx, figures)


def _closed_loop_stage(study, result, runner, ticks):
    """Score the candidate designs in closed loop, apply closed-loop constraints, filter
    again with every objective."""
    from .closed_loop import CLOSED_LOOP_METRICS, score_design

    rows = result.rows
    task = study.closed_loop
    cand: list[int] = []
    if task.designs in ("front", "both"):
        cand += list(result.pareto)
    if task.designs in ("combinations", "both"):
        cand += [b["id"] for b in result.best_per_combination() if b.get("id") is not None]
    if task.candidates:
        m0, s0 = study.objectives[0]
        for combo in study.integer_combinations():
            ok = [i for i, r in enumerate(rows) if r["feasible"] and _same_combo(study, r, combo)
                  and math.isfinite(r.get(m0, math.nan))]
            ok.sort(key=lambda i: -rows[i][m0] if s0 == "max" else rows[i][m0])
            distinct = list({_design_key(study, rows[i]): i for i in reversed(ok)}.values())[::-1]
            cand += distinct[: task.candidates]
    # one score per distinct design (the NLP often returns one design from several starts)
    first = {}
    for i in cand:
        first.setdefault(_design_key(study, rows[i]), i)
    same = {i: first[_design_key(study, rows[i])] for i in cand}
    cand = list(dict.fromkeys(first.values()))
    for r in rows:
        for k in CLOSED_LOOP_METRICS:
            r.setdefault(k, math.nan)
    if cand:
        args = [(study, *result.design_values(i)) for i in cand]
        scores = runner.map(score_design, args, ticks.stage(len(args)))
        by = {_design_key(study, rows[i]): sc for i, sc in zip(cand, scores)}
        for i, r in enumerate(rows):
            if _design_key(study, r) in by:
                r.update(by[_design_key(study, r)])
                same[i] = i
    problem = study.problem()
    uses = bool(study.closed_loop_names())
    for i, r in enumerate(rows):
        r["scored"] = i in same
        if uses:
            m = {k: np.array([v]) for k, v in r.items() if isinstance(v, float)}
            r["feasible"] = bool(r["feasible"] and r["scored"] and is_feasible(study, problem, m)[0])
    out = finish(study, rows, objectives=study.objectives if uses else None, report=False)
    out.columns = out.columns + [k for k in CLOSED_LOOP_METRICS if k not in out.columns] + ["scored"]
    return out
