"""Study files: what to vary, what to optimise, under which constraints (TOML).

Format (SI units; a bound may also be a string with a unit, e.g. ``"90 deg"``,
``"6 cm"``, ``"1.5 kg"``; see ``design/studies/`` for complete examples)::

    [study]
    name = "extensa_bending_payload"
    model = "extensa"                 # a model with a design problem: extensa, foldable, chain
    description = "..."               # optional

    [variables]                       # each variable: a number (fixed) or a table (free)
    n_bellows = { values = [4, 6, 8] }        # integer: listed values ...
    # n_bellows = { min = 3, max = 8 }        # ... or every integer in a range
    radius = { min = "6 cm", max = "12 cm" }  # continuous, free within bounds
    area = { min = 1.0e-3, max = 3.5e-3, grid = 9 }   # grid: points of the grid sampling
    rest_length = 0.25                        # fixed

    [objectives]                      # metric = "max" | "min"; the first is the primary
    max_bending = "max"
    payload_capacity = "max"

    [constraints]                     # metric = { min = ..., max = ... } (either or both);
    mass = { max = 1.5 }              # built-in margins (>= 0 always) may be tightened too
    max_bending = { min = "90 deg" }

    [params]                          # fixed model parameters (names as in `softctl models`)
    length_max = 0.55

    [metrics]                         # settings of the metric definitions
    payload_loss = 0.10

    [optimiser]
    sampling = "grid"                 # "grid" | "sobol" | "lhs" (design.sampling)
    samples = 64                      # sobol / lhs: points per integer combination
    seed = 0                          # sobol / lhs
    grid_points = 9                   # grid: default points per free continuous variable
    epsilon_points = 10               # epsilon-constraint levels, common to all combinations
    polish = true                     # polish the front against every combination
    refine = 2                        # rounds of filling the front's gaps (two objectives)
    tolerance = 1e-8                  # IPOPT tolerance
    max_iter = 300                    # IPOPT iterations per solve

    [robustness]                      # optional: design.robustness
    tolerances = { stiffness = 0.10, radius = { abs = 0.001 } }
    method = "corners"                # or "monte_carlo" (samples, seed)
    model_error = "paper"             # or a table metric = error (SI)

    [closed_loop]                     # optional: design.closed_loop (co-design scores)
    trajectory = "figure8"            # built-in or CSV file (relative to this file)
    duration = 4.0
    payload = 0.5

A variable the study does not mention keeps the model's default value. Every
error names the file, the key and the allowed values, as a
:class:`softctl.errors.FileFormatError`.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softctl.errors import FileFormatError, SoftctlError

SECTIONS = ("study", "variables", "objectives", "constraints", "params", "metrics", "optimiser",
            "robustness", "closed_loop")
STUDY_KEYS = ("name", "model", "description")
SENSES = ("max", "min")
#: most values an integer variable of a study may take (each one is an integer combination)
MAX_INTEGER_VALUES = 10_000

OPTIMISER_DEFAULTS: dict[str, Any] = {"sampling": "grid", "samples": 64, "seed": 0,
                                      "epsilon_points": 10, "grid_points": 9, "polish": True,
                                      "refine": 2,
                                      "tolerance": 1e-8, "max_iter": 300}
#: SI factor and SI unit of each unit a study file may write
UNITS: dict[str, tuple[float, str]] = {
    "rad": (1.0, "rad"), "deg": (math.pi / 180, "rad"),
    "m": (1.0, "m"), "cm": (1e-2, "m"), "mm": (1e-3, "m"),
    "m^2": (1.0, "m^2"), "cm^2": (1e-4, "m^2"), "mm^2": (1e-6, "m^2"),
    "m^3": (1.0, "m^3"), "L": (1e-3, "m^3"), "cm^3": (1e-6, "m^3"),
    "m^3/s": (1.0, "m^3/s"), "L/min": (1e-3 / 60, "m^3/s"),
    "kg": (1.0, "kg"), "g": (1e-3, "kg"),
    "N/m": (1.0, "N/m"), "N m/rad": (1.0, "N m/rad"),
    "Pa": (1.0, "Pa"), "kPa": (1e3, "Pa"), "MPa": (1e6, "Pa"), "bar": (1e5, "Pa"),
    "s": (1.0, "s"), "-": (1.0, "-"),
}


@dataclass(frozen=True)
class Variable:
    """One design variable of a study.

    Attributes
    ----------
    name : variable name (see the problem's ``variables``)
    kind : ``"int"`` or ``"float"``
    values : for integers, the enumerated values; for a fixed variable, its one value
    lower, upper : bounds of a free continuous variable (SI units)
    grid : points of a free continuous variable in the grid sampling
    """

    name: str
    kind: str
    values: tuple = ()
    lower: float = math.nan
    upper: float = math.nan
    grid: int = 0

    @property
    def free(self) -> bool:
        return len(self.values) != 1

    @property
    def fixed_value(self):
        return self.values[0] if len(self.values) == 1 else None


@dataclass(frozen=True)
class Study:
    """A parsed, validated study.

    ``objectives``: list of ``(metric, sense)``, the first is the primary objective.
    ``constraints``: metric -> ``(lower, upper)`` with ``-inf``/``inf`` for no bound.
    ``params``: model parameter overrides; ``metric_settings``: problem settings;
    ``optimiser``: see the module docstring; ``robustness``:
    :class:`design.robustness.Robustness` or None; ``closed_loop``:
    :class:`design.closed_loop.ClosedLoopTask` or None.
    """

    name: str
    model: str
    description: str
    variables: dict[str, Variable]
    objectives: list[tuple[str, str]]
    constraints: dict[str, tuple[float, float]]
    params: dict[str, Any] = field(default_factory=dict)
    metric_settings: dict[str, float] = field(default_factory=dict)
    optimiser: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    robustness: Any = None
    closed_loop: Any = None

    # -- derived -------------------------------------------------------------------
    def problem(self):
        """The model's design problem with this study's parameters and settings."""
        from .metrics import problem_class

        cls = problem_class(self.model)
        base = cls.default_params()
        try:
            base = base.replace(**self.params)
        except SoftctlError as e:
            raise FileFormatError(f"{self.source}: [params]: {e}") from None
        try:
            return cls(base, self.metric_settings)
        except SoftctlError as e:
            raise FileFormatError(f"{self.source}: [metrics]: {e}") from None

    @property
    def integer_names(self) -> list[str]:
        return [v.name for v in self.variables.values() if v.kind == "int"]

    @property
    def free_names(self) -> list[str]:
        """Free continuous variables, in study order."""
        return [v.name for v in self.variables.values() if v.kind == "float" and v.free]

    def integer_combinations(self) -> list[dict[str, int]]:
        """Every combination of the integer variables (enumeration order of the study)."""
        ints = [self.variables[n] for n in self.integer_names]
        return [dict(zip([v.name for v in ints], combo))
                for combo in itertools.product(*[v.values for v in ints])]

    def fixed_values(self) -> dict[str, float]:
        """Fixed continuous variables (study values and problem defaults), SI units."""
        out = {}
        for v in self.variables.values():
            if v.kind == "float" and not v.free:
                out[v.name] = float(v.fixed_value)
        return out

    @property
    def metric_names(self) -> list[str]:
        """Metrics the optimiser needs: objectives first, then constrained ones."""
        names = [m for m, _ in self.objectives]
        return names + [m for m in self.constraints if m not in names]

    def closed_loop_names(self) -> list[str]:
        """Closed-loop metrics among the objectives and constraints."""
        from .closed_loop import CLOSED_LOOP_METRICS

        return [m for m in self.metric_names if m in CLOSED_LOOP_METRICS]

    def geometric_objectives(self) -> list[tuple[str, str]]:
        """Objectives the NLP optimises (all but the closed-loop scores)."""
        from .closed_loop import CLOSED_LOOP_METRICS

        return [(m, s) for m, s in self.objectives if m not in CLOSED_LOOP_METRICS]

    def unit_of(self, metric: str) -> str:
        """SI unit of a metric, margin or robust variant."""
        cls = self.problem()
        base = metric
        for suf in ("_low", "_high"):
            if metric.endswith(suf) and metric[: -len(suf)] in {**cls.metrics, **cls.margins}:
                base = metric[: -len(suf)]
        if base in cls.metrics:
            return cls.metrics[base].unit
        return cls.margins.get(base, "-")


def _err(src, msg):
    return FileFormatError(f"{src}: {msg}")


def _number(src, key, v, integer=False, unit=None):
    """A finite number; with ``unit`` (the SI unit of the key) also a string
    ``"<number> <unit>"`` in any unit of that dimension (:data:`UNITS`)."""
    if isinstance(v, str) and unit is not None:
        return _with_unit(src, key, v, unit)
    if isinstance(v, list):
        raise _err(src, f"{key} = {v!r} is a list; a list of values is written {{ values = {v!r} }}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        what = "integer" if integer else "number"
        extra = f" (or a string with a unit, e.g. \"1 {unit}\")" if unit not in (None, "-") else ""
        raise _err(src, f"{key} = {v!r} must be a finite {what}{extra}")
    if integer:
        if isinstance(v, float) and not v.is_integer():
            raise _err(src, f"{key} = {v!r} must be an integer")
        return int(v)
    return float(v)


def _with_unit(src, key, text, unit):
    parts = text.strip().split(None, 1)
    try:
        value = float(parts[0])
    except (ValueError, IndexError):
        raise _err(src, f"{key} = {text!r}: write a number and a unit, e.g. \"90 deg\"") from None
    if len(parts) == 1:
        raise _err(src, f"{key} = {text!r}: write a number and a unit, e.g. \"90 deg\"")
    if not math.isfinite(value):     # "1e400 m" overflows, "nan m": a number was written
        raise _err(src, f"{key} = {text!r} must be a finite number")
    given = parts[1].strip()
    same = [u for u, (_, si) in UNITS.items() if si == unit]
    if given not in UNITS or UNITS[given][1] != unit:
        raise _err(src, f"{key} = {text!r}: unit {given!r} is not a unit of {unit}; allowed: "
                        f"{', '.join(same) or unit}")
    return value * UNITS[given][0]


def _check_keys(src, section, table, allowed):
    if not isinstance(table, dict):
        raise _err(src, f"[{section}] must be a table")
    for k in table:
        if k not in allowed:
            raise _err(src, f"unknown key [{section}].{k}; allowed: {', '.join(allowed)}")


def load_study(path) -> Study:
    """Read and validate a study file (see the module docstring for the format)."""
    from softctl.io import read_toml

    return parse_study(read_toml(path), str(path))


def parse_study(data: dict, source: str = "<study>") -> Study:
    """Validate a study given as a parsed TOML dict; errors name the key and allowed values."""
    from .metrics import PROBLEMS

    src = source
    _check_keys(src, "top level", data, SECTIONS)
    head = data.get("study")
    if head is None:
        raise _err(src, "missing [study] table (keys: name, model)")
    _check_keys(src, "study", head, STUDY_KEYS)
    model = head.get("model")
    if model not in PROBLEMS:
        raise _err(src, f"[study].model = {model!r}; allowed: {', '.join(PROBLEMS)}")
    cls = PROBLEMS[model]
    name = head.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise _err(src, f"[study].name = {name!r} must be a non-empty string")
    description = head.get("description", "")
    if not isinstance(description, str):
        raise _err(src, f"[study].description = {description!r} must be a string")

    optimiser = _parse_optimiser(src, data.get("optimiser", {}))
    variables = _parse_variables(src, data.get("variables", {}), cls, optimiser)

    robustness = None
    if "robustness" in data:
        robustness = _parse_robustness(src, data["robustness"], cls)
    closed_loop = None
    if "closed_loop" in data:
        closed_loop = _parse_closed_loop(src, data["closed_loop"], cls)
    usable = _usable_metrics(cls, robustness, closed_loop)
    hint = lambda m: _hint(cls, robustness, closed_loop, m)   # noqa: E731
    objectives = _parse_objectives(src, data.get("objectives"), cls, usable, hint)
    constraints = _parse_constraints(src, data.get("constraints", {}), cls, usable, hint)
    _check_max_only(src, cls, objectives, constraints)

    params = data.get("params", {})
    base = cls.default_params()
    pnames = [f.name for f in dataclasses.fields(base)]
    _check_keys(src, "params", params, pnames)
    clash = sorted(set(params) & set(cls.variables))
    if clash:
        raise _err(src, f"[params].{clash[0]} is a design variable; set it in [variables]")
    set_by = cls.params_set_by(data.get("variables", {}))
    taken = [k for k in params if k in set_by]
    if taken:
        k = taken[0]
        raise _err(src, f"[params].{k} = {params[k]!r} would be ignored: the design problem sets {k} "
                        f"from {set_by[k]}; set that instead")
    if "angles" in params:
        raise _err(src, "[params].angles: the design problem places the bellows evenly (n_bellows is a "
                        "design variable); only angle_offset may be set")
    typed = {}
    for k, v in params.items():
        typed[k] = _number(src, f"[params].{k}", v, isinstance(getattr(base, k), int))

    settings = data.get("metrics", {})
    _check_keys(src, "metrics", settings, tuple(cls.settings))
    msettings = {}
    for k, v in settings.items():
        msettings[k] = _number(src, f"[metrics].{k}", v, unit=cls.settings[k][1])
    loss = msettings.get("payload_loss", cls.settings.get("payload_loss", (0.5,))[0])
    if "payload_loss" in cls.settings and not 0 < loss < 1:
        raise _err(src, f"[metrics].payload_loss = {loss!r}; allowed: 0 < payload_loss < 1")
    for k, v in msettings.items():
        if k != "payload_loss" and v < 0:
            raise _err(src, f"[metrics].{k} = {v!r} must be >= 0")
    if msettings.get("stroke_time", 1.0) <= 0:
        raise _err(src, f"[metrics].stroke_time = {msettings['stroke_time']!r} s must be > 0")

    study = Study(name=name, model=model, description=description, variables=variables,
                  objectives=objectives, constraints=constraints, params=typed,
                  metric_settings=msettings, optimiser=optimiser, source=src,
                  robustness=robustness, closed_loop=closed_loop)
    problem = study.problem()   # model validation of the parameters
    # fill in the variables the study left out with the problem's defaults
    filled = dict(variables)
    for vname, value in problem.defaults().items():
        excl = [g for g in cls.exclusive if vname in g]
        if vname in filled or any(o in filled for g in excl for o in g):
            continue
        spec = cls.variables[vname]
        filled[vname] = Variable(vname, spec.kind, (value,))
    study = dataclasses.replace(study, variables=filled)
    if robustness is not None:
        for t in robustness.tolerances:
            if t not in filled:
                used = [o for g in cls.exclusive if t in g for o in g if o in filled]
                raise _err(src, f"[robustness.tolerances].{t}: the study sets {used[0] if used else '?'} "
                                f"instead; give the tolerance on it")
    if closed_loop is not None:
        study = dataclasses.replace(study, closed_loop=_resolve_trajectory(closed_loop, source))
    _validate_design_space(study, problem, set(variables))
    return study


def _parse_optimiser(src, opt) -> dict[str, Any]:
    from .sampling import SAMPLINGS

    optimiser = dict(OPTIMISER_DEFAULTS)
    _check_keys(src, "optimiser", opt, tuple(OPTIMISER_DEFAULTS))
    for k, v in opt.items():
        key = f"[optimiser].{k}"
        if k == "sampling":
            if v not in SAMPLINGS:
                raise _err(src, f"{key} = {v!r}; allowed: {', '.join(SAMPLINGS)}")
            optimiser[k] = v
            continue
        if k == "polish":
            if not isinstance(v, bool):
                raise _err(src, f"{key} = {v!r} must be true or false")
            optimiser[k] = v
            continue
        integer = k in ("epsilon_points", "grid_points", "max_iter", "samples", "seed", "refine")
        val = _number(src, key, v, integer)
        if k in ("seed", "refine"):
            if val < 0:
                raise _err(src, f"{key} = {v!r} must be >= 0")
        elif val <= 0 or (k in ("epsilon_points", "grid_points", "samples") and val < 2):
            raise _err(src, f"{key} = {v!r} must be {'>= 2' if integer else '> 0'}")
        optimiser[k] = val
    if optimiser["sampling"] == "sobol" and "samples" in opt:
        n = int(optimiser["samples"])
        if n & (n - 1):
            lo = 1 << (n.bit_length() - 1)
            raise _err(src, f"[optimiser].samples = {n}: Sobol' points are balanced only in powers of "
                            f"two; use {lo} or {2 * lo}")
    return optimiser


def _parse_variables(src, table, cls, optimiser) -> dict[str, Variable]:
    grid_default = int(optimiser["grid_points"])
    _check_keys(src, "variables", table, tuple(cls.variables))
    for group in cls.exclusive:
        given = [g for g in group if g in table]
        if len(given) > 1:
            raise _err(src, f"[variables]: give only one of {', '.join(group)} (got {', '.join(given)})")
    out = {}
    for name, spec in table.items():
        vs = cls.variables[name]
        key = f"[variables].{name}"
        integer = vs.kind == "int"
        unit = None if integer else vs.unit
        if not isinstance(spec, dict):
            val = _number(src, key, spec, integer, unit)
            if val < vs.minimum or (not integer and val <= 0):
                shown = "" if vs.unit == "-" else f" {vs.unit}"
                if integer:
                    raise _err(src, f"{key} = {spec!r} is below the allowed minimum {vs.minimum:g}")
                raise _err(src, f"{key} = {spec!r} must be > {vs.minimum:g}{shown}")
            out[name] = Variable(name, vs.kind, (val,))
            continue
        allowed = ("values", "min", "max") if integer else ("min", "max", "grid")
        _check_keys(src, f"variables.{name}", spec, allowed)
        if integer:
            if "values" in spec:
                if "min" in spec or "max" in spec:
                    raise _err(src, f"{key}: give either values or min/max, not both")
                vals = spec["values"]
                if not isinstance(vals, list) or not vals:
                    raise _err(src, f"{key}.values = {vals!r} must be a non-empty list of integers")
                ivals = [_number(src, f"{key}.values", v, True) for v in vals]
                dup = next((v for i, v in enumerate(ivals) if v in ivals[:i]), None)
                if dup is not None:
                    raise _err(src, f"{key}.values = {vals!r} names {dup} twice; give each value once")
            else:
                if "min" not in spec or "max" not in spec:
                    raise _err(src, f"{key} needs values = [...] or both min and max")
                lo = _number(src, f"{key}.min", spec["min"], True)
                hi = _number(src, f"{key}.max", spec["max"], True)
                if hi < lo:
                    raise _err(src, f"{key}: min = {lo} must not exceed max = {hi}")
                if hi - lo >= MAX_INTEGER_VALUES:
                    raise _err(src, f"{key}: min = {lo} to max = {hi} is {hi - lo + 1} values, more than the "
                                    f"{MAX_INTEGER_VALUES} an integer variable may take (each is a combination "
                                    "to optimise)")
                ivals = list(range(lo, hi + 1))
            for v in ivals:
                if v < vs.minimum:
                    raise _err(src, f"{key} value {v} is below the allowed minimum {vs.minimum:g}")
            out[name] = Variable(name, "int", tuple(sorted(set(ivals))))
        else:
            if "min" not in spec or "max" not in spec:
                raise _err(src, f"{key} needs both min and max (or a single number to fix it)")
            lo = _number(src, f"{key}.min", spec["min"], unit=unit)
            hi = _number(src, f"{key}.max", spec["max"], unit=unit)
            if lo <= vs.minimum:
                raise _err(src, f"{key}.min = {spec['min']!r} must be > {vs.minimum:g} {vs.unit}")
            if not lo < hi:
                fix = (f" (to fix {name} at one value, write {name} = {spec['min']!r})"
                       if lo == hi else "")
                raise _err(src, f"{key}: min = {spec['min']!r} must be smaller than max = {spec['max']!r}{fix}")
            if "grid" in spec and optimiser["sampling"] != "grid":
                raise _err(src, f"{key}.grid applies to sampling = \"grid\" only; this study samples "
                                f"with {optimiser['sampling']!r} ([optimiser].samples points)")
            grid = _number(src, f"{key}.grid", spec.get("grid", grid_default), True)
            if grid < 2:
                raise _err(src, f"{key}.grid = {grid} must be >= 2")
            out[name] = Variable(name, "float", (), lo, hi, grid)
    return out


def _usable_metrics(cls, robustness, closed_loop) -> dict[str, str]:
    """Metric names a study may optimise or constrain -> their SI unit."""
    out = {m: s.unit for m, s in cls.metrics.items() if s.nlp}
    out.update(cls.margins)
    if robustness is not None:
        from .robustness import robust_names

        problem = cls(cls.default_params())
        for name, (base, _) in robust_names(problem).items():
            out[name] = cls.metrics[base].unit if base in cls.metrics else cls.margins[base]
    if closed_loop is not None:
        from .closed_loop import PAYLOAD_METRICS

        for m, s in cls.metrics.items():
            if s.form == "closed_loop" and (m not in PAYLOAD_METRICS or cls.has_payload):
                out[m] = s.unit
    return out


def _hint(cls, robustness, closed_loop, name):
    from .closed_loop import CLOSED_LOOP_METRICS

    if name in CLOSED_LOOP_METRICS and closed_loop is None:
        return f" ({name} needs a [closed_loop] table)"
    if name.endswith(("_low", "_high")):
        if robustness is None:
            return f" ({name} needs a [robustness] table)"
        return " (robust variants exist for closed-form metrics, margins and payload_capacity_low)"
    if name in cls.metrics and cls.metrics[name].form == "report":
        return f" ({name} is reported only: it has no gradient)"
    return ""


def _parse_objectives(src, table, cls, usable, hint) -> list[tuple[str, str]]:
    if not table:
        raise _err(src, f"missing [objectives] (metric = \"max\"|\"min\"); metrics: "
                        f"{', '.join(m for m in usable if m not in cls.margins)}")
    if not isinstance(table, dict):
        raise _err(src, "[objectives] must be a table")
    out = []
    for m, sense in table.items():
        if m not in usable:
            raise _err(src, f"unknown key [objectives].{m}{hint(m)}; allowed: "
                            f"{', '.join(u for u in usable if u not in cls.margins)}")
        if sense not in SENSES:
            raise _err(src, f"[objectives].{m} = {sense!r}; allowed: {', '.join(SENSES)}")
        out.append((m, sense))
    return out


def _parse_constraints(src, table, cls, usable, hint) -> dict[str, tuple[float, float]]:
    if not isinstance(table, dict):
        raise _err(src, "[constraints] must be a table")
    out = {}
    for m, spec in table.items():
        key = f"[constraints].{m}"
        if m not in usable:
            raise _err(src, f"unknown key {key}{hint(m)}; allowed: {', '.join(usable)}")
        if not isinstance(spec, dict):
            raise _err(src, f"{key} = {spec!r} must be a table {{ min = ..., max = ... }}")
        _check_keys(src, f"constraints.{m}", spec, ("min", "max"))
        if not spec:
            raise _err(src, f"{key} needs min or max")
        unit = usable[m]
        lo = _number(src, f"{key}.min", spec["min"], unit=unit) if "min" in spec else -math.inf
        hi = _number(src, f"{key}.max", spec["max"], unit=unit) if "max" in spec else math.inf
        if unit == "rad":
            for side, raw, val in (("min", spec.get("min"), lo), ("max", spec.get("max"), hi)):
                if not isinstance(raw, str) and math.isfinite(val) and abs(val) > 2 * math.pi:
                    raise _err(src, f"{key}.{side} = {raw!r} rad is more than a full turn: angles are in "
                                    f"rad ({raw!r} deg = {math.radians(val):.6g} rad); write "
                                    f"\"{raw} deg\" for degrees")
        if lo > hi:
            raise _err(src, f"{key}: min = {spec.get('min')!r} exceeds max = {spec.get('max')!r}")
        out[m] = (lo, hi)
    return out


def _check_max_only(src, cls, objectives, constraints):
    """Maxima over the pressure box and the payload capacity enter the NLP as maxima:
    only "max" objectives and min bounds are exact."""
    def max_only(m):
        base = m[: -len("_low")] if m.endswith("_low") else m
        spec = cls.metrics.get(base)
        return spec is not None and spec.max_only

    for m, s in objectives:
        if max_only(m) and s == "min":
            raise _err(src, f"[objectives].{m} = 'min'; allowed: max ({m} is a largest value over the "
                            "pressure box or a capacity)")
    for m, (_, hi) in constraints.items():
        if max_only(m) and math.isfinite(hi):
            raise _err(src, f"[constraints].{m} takes only a min bound (allowed: min; {m} is a largest "
                            "value over the pressure box or a capacity)")


def _parse_robustness(src, table, cls):
    from .robustness import METHODS, Robustness, check_model_error

    _check_keys(src, "robustness", table, ("tolerances", "method", "samples", "seed", "model_error"))
    tol = table.get("tolerances", {})
    _check_keys(src, "robustness.tolerances", tol, cls.toleranced)
    tolerances = {}
    for k, v in tol.items():
        key = f"[robustness.tolerances].{k}"
        if isinstance(v, dict):
            _check_keys(src, f"robustness.tolerances.{k}", v, ("rel", "abs"))
            if len(v) != 1:
                raise _err(src, f"{key} needs one of rel = ... or abs = ...")
            kind = next(iter(v))
            w = _number(src, f"{key}.{kind}", v[kind], unit=cls.variables[k].unit if kind == "abs" else None)
        else:
            kind, w = "rel", _number(src, key, v)
        if not w >= 0 or (kind == "rel" and w >= 1):
            raise _err(src, f"{key} = {v!r}: a relative tolerance must be in [0, 1), an absolute one >= 0")
        tolerances[k] = (kind, w)
    method = table.get("method", "corners")
    if method not in METHODS:
        raise _err(src, f"[robustness].method = {method!r}; allowed: {', '.join(METHODS)}")
    samples = _number(src, "[robustness].samples", table.get("samples", 32), True)
    seed = _number(src, "[robustness].seed", table.get("seed", 0), True)
    if samples < 1 or seed < 0:
        raise _err(src, "[robustness].samples must be >= 1 and seed >= 0")
    if method == "corners" and len(tolerances) > 6:
        raise _err(src, f"[robustness]: {len(tolerances)} tolerances give {2 ** len(tolerances)} corners; "
                        "use method = \"monte_carlo\" for more than 6")
    err = check_model_error(cls(cls.default_params()), table.get("model_error", {}), src)
    return Robustness(tolerances=tolerances, method=method, samples=samples, seed=seed, model_error=err)


def _parse_closed_loop(src, table, cls):
    from softctl.control.trajectory import BUILTINS

    from .closed_loop import DESIGN_SETS, ClosedLoopTask

    keys = [f.name for f in dataclasses.fields(ClosedLoopTask)]
    _check_keys(src, "closed_loop", table, keys)
    kw: dict[str, Any] = {}
    for k, v in table.items():
        key = f"[closed_loop].{k}"
        if k == "trajectory":
            if not isinstance(v, str) or not v:
                raise _err(src, f"{key} = {v!r}: a built-in ({', '.join(BUILTINS)}) or a CSV file")
            kw[k] = v
        elif k == "sensors":
            if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
                raise _err(src, f"{key} = {v!r} must be a list of sensor names")
            kw[k] = tuple(v)
        elif k == "rig":
            if not isinstance(v, dict):
                raise _err(src, f"{key} must be a table of simulated-rig options")
            kw[k] = dict(v)
        elif k == "designs":
            if v not in DESIGN_SETS:
                raise _err(src, f"{key} = {v!r}; allowed: {', '.join(DESIGN_SETS)}")
            kw[k] = v
        elif k == "candidates":
            val = _number(src, key, v, True)
            if val < 0:
                raise _err(src, f"{key} = {v!r} must be an integer >= 0")
            kw[k] = val
        elif k == "solver":
            if v not in ("rti", "ipopt"):
                raise _err(src, f"{key} = {v!r}; allowed: rti, ipopt")
            kw[k] = v
        else:
            unit = {"rate": None, "payload": "kg"}.get(k, "s")
            val = _number(src, key, v, unit=unit)
            if val < 0 or (k in ("duration", "rate", "period") and val <= 0):
                raise _err(src, f"{key} = {v!r} must be {'> 0' if k in ('duration', 'rate', 'period') else '>= 0'}")
            kw[k] = val
    if not cls.has_payload:          # the other models carry no payload
        if kw.get("payload", 0.0) > 0:
            raise _err(src, f"[closed_loop].payload = {kw['payload']!r}: the model has no payload; set 0")
        kw["payload"] = 0.0
    return ClosedLoopTask(**kw)


def _resolve_trajectory(task, source):
    """The task with a CSV trajectory's path resolved from the study file's folder."""
    from softctl.control.trajectory import BUILTINS

    if task.trajectory in BUILTINS:
        return task
    p = Path(task.trajectory)
    if not p.is_absolute():
        p = Path(source).parent / p
    if not p.is_file():
        raise _err(source, f"[closed_loop].trajectory = {task.trajectory!r}: not a built-in "
                           f"({', '.join(BUILTINS)}) and no such file ({p})")
    return dataclasses.replace(task, trajectory=str(p))


def _validate_design_space(study: Study, problem, given=()) -> None:
    """Let the model reject integer values it does not cover (e.g. n_bellows < 3), and
    refuse bounds that leave no room for a valid geometry (:meth:`DesignProblem.bound_limits`:
    e.g. bellows that cannot fit at the largest radius). ``given``: the variables the study
    names (the others are the model's defaults)."""
    lower, upper = {}, {}
    for v in study.variables.values():
        if v.kind == "float":
            lower[v.name] = v.lower if v.free else float(v.fixed_value)
            upper[v.name] = v.upper if v.free else float(v.fixed_value)
    for combo in study.integer_combinations():
        try:
            problem.arm_params(combo)
            limits = problem.bound_limits(combo, lower, upper)
        except SoftctlError as e:
            raise _err(study.source, f"[variables]: {e}") from None
        for name, need, why in limits:
            if upper[name] >= need * (1 - 1e-12):
                continue
            key, unit = _upper_key(study, problem, name, upper[name], given)
            combo_text = ", ".join(f"{k} = {v}" for k, v in combo.items())
            raise _err(study.source, f"{key} is below the limit {need:.6g} {unit} of a valid design"
                                     f"{' with ' + combo_text if combo_text else ''}: {why}")
    _check_upper_limits(study, problem, lower, upper, given)


def _upper_key(study: Study, problem, name: str, value: float, given) -> tuple[str, str]:
    """How a refusal names the largest value ``value`` of variable ``name`` in the study (its
    range's ``max``, its fixed value, or the model's default it was left at), and its unit."""
    unit = problem.variables[name].unit
    if study.variables[name].free:
        return f"[variables].{name}.max = {value:.6g} {unit}", unit
    if name in given:
        return f"[variables].{name} = {value:.6g} {unit}", unit
    return f"[variables].{name} = {value:.6g} {unit} (not set: the model's default)", unit


def _check_upper_limits(study: Study, problem, lower, upper, given=()) -> None:
    """Refuse a variable whose largest value in the study is above the most permissive
    physically meaningful maximum over the integer combinations
    (:meth:`DesignProblem.upper_limits`: e.g. an ExtenSA radius range up to 1e30 m)."""
    best: dict[str, tuple[float, str, dict]] = {}
    seen: dict[str, set] = {}
    for combo in study.integer_combinations():
        try:
            limits = problem.upper_limits(combo, lower, upper)
        except SoftctlError as e:
            raise _err(study.source, f"[variables]: {e}") from None
        for name, most, why in limits:
            seen.setdefault(name, set()).add(most)
            if name in upper and (name not in best or most > best[name][0]):
                best[name] = (most, why, combo)
    for name, (most, why, combo) in best.items():
        if upper[name] <= most * (1 + 1e-12):
            continue
        key, unit = _upper_key(study, problem, name, upper[name], given)
        # the combination is named only where the limit depends on it
        free_ints = [n for n in study.integer_names if study.variables[n].free] if len(seen[name]) > 1 else []
        combo_text = ", ".join(f"{k} = {combo[k]}" for k in free_ints)
        raise _err(study.source, f"{key} is above the limit {most:.6g} {unit} of a meaningful design"
                                 f"{' (with ' + combo_text + ', the most permissive)' if combo_text else ''}: "
                                 f"{why}")
