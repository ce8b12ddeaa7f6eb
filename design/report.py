"""What a designer needs from a study result: active limits, the best design of each
integer combination, and what rules designs out.

* :func:`active_limits`: the margins (physical limits), study constraints and variable
  bounds a design sits on (within :data:`design.optimiser.ACTIVE_TOL` of the scaled
  distance the optimiser works with; a variable bound within that tolerance relative to
  both the bound's value and the span, :func:`at_bound`). The limits that are active at the optimum are
  the ones to relax to do better.
* :func:`best_per_combination`: per integer combination (e.g. six or eight bellows), its
  best feasible design by the primary objective, with its active limits, and how many
  front designs it has; a combination without a feasible design says what rules it out.
* :func:`infeasibility`: per margin and constraint bound, how many evaluated designs break
  it, how many break it alone, and the best value any evaluated design reached.
"""
from __future__ import annotations

import math

import numpy as np

#: display factor and unit per SI unit (human output only; data stay SI)
DISPLAY = {"rad": (180 / math.pi, "deg"), "m^3": (1e3, "L"), "m^3/s": (6e4, "L/min")}


def display(unit: str) -> tuple[float, str]:
    return DISPLAY.get(unit, (1.0, unit))


def _metrics_of(row) -> dict:
    return {k: np.array([v], float) for k, v in row.items()
            if isinstance(v, (float, int)) and not isinstance(v, bool)}


def active_limits(result, index: int) -> list[dict]:
    """Active margins, constraint bounds and variable bounds of ``rows[index]``.

    Returns dicts ``{"limit", "kind", "value", "text"}`` (``kind``: "margin",
    "constraint" or "bound"; ``value`` in SI units).
    """
    from .optimiser import ACTIVE_TOL, _bound_scale, _margin_scale

    study = result.study
    problem = study.problem()
    r = result.rows[index]
    out = []
    limits = _margin_meaning(problem)
    for name in problem.margins:
        v = r.get(name, math.nan)
        if math.isfinite(v) and abs(v) / _margin_scale(name) <= ACTIVE_TOL:
            out.append({"limit": name, "kind": "margin", "value": v, "text": f"{name} ({limits.get(name, name)})"})
    for name, (lo, hi) in study.constraints.items():
        v = r.get(name, math.nan)
        if not math.isfinite(v):
            continue
        f, u = display(study.unit_of(name))
        s = _bound_scale(lo, hi)
        for side, b in ((">=", lo), ("<=", hi)):
            if math.isfinite(b) and abs(v - b) / s <= ACTIVE_TOL:
                out.append({"limit": f"{name} {side} {b:.6g}", "kind": "constraint", "value": v,
                            "text": f"{name} {side} {b * f:.4g} {u}"})
    for name in study.free_names:
        var = study.variables[name]
        x = r[name]
        for side, b in (("lower", var.lower), ("upper", var.upper)):
            if at_bound(x, b, var.lower, var.upper):
                unit = problem.variables[name].unit
                out.append({"limit": f"{name} {side} bound", "kind": "bound", "value": x,
                            "text": f"{name} at its {side} bound {b:.4g} {unit}"})
    return out


def at_bound(x: float, bound: float, lower: float, upper: float) -> bool:
    """Whether the value ``x`` of a variable with bounds ``[lower, upper]`` sits on ``bound``.

    Within :data:`design.optimiser.ACTIVE_TOL` relative to the span *and* to the bound's own
    magnitude: judged by the span alone, a design at 6.9e7 m of a range 0.05 m .. 1e30 m would
    be "at its lower bound 0.05 m" (its distance is 1e-22 of the span), and judged by the
    bound alone, a bound at 0 would need ``x == 0`` exactly.
    """
    from .optimiser import ACTIVE_TOL

    scale = min(upper - lower, abs(bound)) if bound != 0 else upper - lower
    return abs(x - bound) <= ACTIVE_TOL * scale


def _margin_meaning(problem) -> dict[str, str]:
    b = problem.base
    full = problem.model_name in ("foldable", "chain")
    out = {"fit_margin": "bellows touch their neighbours",
           "curl_margin": ("a full turn of top-plate tilt: the slices pass through one another" if full
                           else "half a turn of bending"),
           "validity_margin": "model validity D <= a^2",
           "slice_length_margin": "a bellows slice crushed to L_i <= 0 by the chain's weight",
           "mass_margin": "a module heavier than the chain model's 50 kg bound (MASS_MAX)"}
    if hasattr(b, "alpha_max"):
        out["alpha_margin"] = f"bending limit alpha_max = {math.degrees(b.alpha_max):.4g} deg"
        out["bellows_length_min_margin"] = f"a bellows at length_min = {b.length_min:.4g} m"
        out["bellows_length_max_margin"] = f"a bellows at length_max = {b.length_max:.4g} m"
    return out


def best_per_combination(result) -> list[dict]:
    """Per combination of the free integer variables: ``{"combination", "feasible",
    "id", <objective>: value, "active", "front_designs"}``; without a feasible design,
    ``"ruled_out_by"``: the limit that rules out most of its designs."""
    study = result.study
    names = [n for n in study.integer_names if study.variables[n].free] or study.integer_names
    objs = study.objectives
    m0, s0 = objs[0]
    pareto = set(result.pareto)
    out = []
    for combo in study.integer_combinations():
        key = {n: combo[n] for n in names}
        idx = [i for i, r in enumerate(result.rows) if all(int(r[n]) == v for n, v in key.items())]
        ok = [i for i in idx if result.rows[i]["feasible"] and math.isfinite(result.rows[i][m0])]
        entry = {"combination": key, "evaluated": len(idx), "feasible": len(ok),
                 "front_designs": sum(i in pareto for i in idx)}
        if ok:
            best = max(ok, key=lambda i: result.rows[i][m0] * (1 if s0 == "max" else -1))
            r = result.rows[best]
            entry["id"] = best
            entry["design"] = {n: r[n] for n in study.integer_names + study.free_names}
            entry["objectives"] = {m: r[m] for m, _ in objs}
            entry["active"] = [a["text"] for a in active_limits(result, best)]
        else:
            entry["id"] = None
            worst = infeasibility(result, idx)
            entry["ruled_out_by"] = worst[0]["limit"] if worst else None
        out.append(entry)
    return out


def infeasibility(result, indices=None) -> list[dict]:
    """Per margin and constraint bound: ``{"limit", "text", "violated", "only_this", "best"}``
    over ``rows[indices]`` (default: every evaluated design), most restrictive first.
    ``best`` is the value closest to the bound any of those designs reached (SI)."""
    from .optimiser import FEAS_TOL, violation_terms

    study = result.study
    problem = study.problem()
    rows = result.rows if indices is None else [result.rows[i] for i in indices]
    if not rows:
        return []
    keys = set.intersection(*[set(k for k, v in r.items() if isinstance(v, float)) for r in rows])
    metrics = {k: np.array([r[k] for r in rows], float) for k in keys}
    for name in list(problem.margins) + list(study.constraints):
        metrics.setdefault(name, np.full(len(rows), math.nan))
    terms = violation_terms(study, problem, metrics)
    bad = {k: np.where(np.isnan(v), True, v > FEAS_TOL) for k, v in terms.items()}
    if not bad:
        return []
    stack = np.stack(list(bad.values()))
    alone = stack.sum(axis=0) == 1
    out = []
    for k, b in bad.items():
        metric = k.split(" ")[0]
        vals = metrics.get(metric, np.full(len(rows), math.nan))
        vals = vals[np.isfinite(vals)]
        if " >= " in k or metric in problem.margins:
            best = float(vals.max()) if vals.size else math.nan
        else:
            best = float(vals.min()) if vals.size else math.nan
        f, u = display(study.unit_of(metric))
        if " >= " in k or " <= " in k:
            side = ">=" if " >= " in k else "<="
            bound = study.constraints[metric][0 if side == ">=" else 1]
            text = f"{metric} {side} {bound * f:.4g}{'' if u == '-' else ' ' + u}"
        else:
            text = f"{metric} >= 0 ({_margin_meaning(problem).get(metric, metric)})"
        out.append({"limit": k, "text": text, "violated": int(b.sum()), "only_this": int((b & alone).sum()),
                    "best": best})
    out.sort(key=lambda d: (-d["violated"], -d["only_this"]))
    return out


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items() if not str(k).startswith("_")}
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


def summary(result) -> dict:
    """The ``softctl design run --json`` object (SI units)."""
    study = result.study
    feasible = sum(r["feasible"] for r in result.rows)
    doc = {"study": study.name, "model": study.model,
           "objectives": [{"metric": m, "sense": s} for m, s in study.objectives],
           "constraints": [{"metric": m, "min": lo if math.isfinite(lo) else None,
                            "max": hi if math.isfinite(hi) else None}
                           for m, (lo, hi) in study.constraints.items()],
           "evaluated": len(result.rows), "feasible": feasible,
           "pareto": [dict(result.rows[i], active=[a["text"] for a in active_limits(result, i)])
                      for i in result.pareto],
           "chosen": (dict(result.rows[result.chosen],
                           active=[a["text"] for a in active_limits(result, result.chosen)])
                      if result.chosen is not None else None),
           "per_combination": best_per_combination(result),
           "ruled_out": infeasibility(result),
           "elapsed_s": result.elapsed, "executor": result.executor}
    return _clean(doc)
