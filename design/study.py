"""Study files: what to vary, what to optimise, under which constraints (TOML).

Format (SI units; see ``design/studies/`` for complete examples)::

    [study]
    name = "extensa_bending_payload"
    model = "extensa"                 # a model with a design problem: extensa, foldable
    description = "..."               # optional

    [variables]                       # each variable: a number (fixed) or a table (free)
    n_bellows = { values = [4, 6, 8] }        # integer: listed values ...
    # n_bellows = { min = 3, max = 8 }        # ... or every integer in a range
    radius = { min = 0.06, max = 0.15 }       # continuous, free within bounds
    area = { min = 1.0e-3, max = 3.5e-3, grid = 9 }   # grid: points of the sampling stage
    rest_length = 0.25                        # fixed

    [objectives]                      # metric = "max" | "min"; the first is the primary
    max_bending = "max"
    payload_capacity = "max"

    [constraints]                     # metric = { min = ..., max = ... } (either or both);
    mass = { max = 1.5 }              # built-in margins (>= 0 always) may be tightened too

    [params]                          # fixed model parameters (names as in `softctl models`)
    length_max = 0.55

    [metrics]                         # settings of the metric definitions
    payload_loss = 0.10

    [optimiser]
    epsilon_points = 10               # epsilon-constraint levels per integer combination
    grid_points = 9                   # default sampling points per free continuous variable
    tolerance = 1e-8                  # IPOPT tolerance
    max_iter = 300                    # IPOPT iterations per solve

A variable the study does not mention keeps the model's default value. Every
error names the file, the key and the allowed values, as a
:class:`softctl.errors.FileFormatError`.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softctl.errors import FileFormatError, SoftctlError

SECTIONS = ("study", "variables", "objectives", "constraints", "params", "metrics", "optimiser")
STUDY_KEYS = ("name", "model", "description")
SENSES = ("max", "min")
OPTIMISER_DEFAULTS: dict[str, float] = {"epsilon_points": 10, "grid_points": 9,
                                        "tolerance": 1e-8, "max_iter": 300}


@dataclass(frozen=True)
class Variable:
    """One design variable of a study.

    Attributes
    ----------
    name : variable name (see the problem's ``variables``)
    kind : ``"int"`` or ``"float"``
    values : for integers, the enumerated values; for a fixed variable, its one value
    lower, upper : bounds of a free continuous variable (SI units)
    grid : sampling points of a free continuous variable in the grid stage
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
    ``optimiser``: see the module docstring.
    """

    name: str
    model: str
    description: str
    variables: dict[str, Variable]
    objectives: list[tuple[str, str]]
    constraints: dict[str, tuple[float, float]]
    params: dict[str, Any] = field(default_factory=dict)
    metric_settings: dict[str, float] = field(default_factory=dict)
    optimiser: dict[str, float] = field(default_factory=dict)
    source: str = ""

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
        return cls(base, self.metric_settings)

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


def _err(src, msg):
    return FileFormatError(f"{src}: {msg}")


def _number(src, key, v, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(src, f"{key} = {v!r} must be a finite {'integer' if integer else 'number'}")
    if integer:
        if isinstance(v, float) and not v.is_integer():
            raise _err(src, f"{key} = {v!r} must be an integer")
        return int(v)
    return float(v)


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

    optimiser = dict(OPTIMISER_DEFAULTS)
    opt = data.get("optimiser", {})
    _check_keys(src, "optimiser", opt, tuple(OPTIMISER_DEFAULTS))
    for k, v in opt.items():
        integer = k in ("epsilon_points", "grid_points", "max_iter")
        val = _number(src, f"[optimiser].{k}", v, integer)
        if val <= 0 or (k in ("epsilon_points", "grid_points") and val < 2):
            raise _err(src, f"[optimiser].{k} = {v!r} must be {'>= 2' if integer else '> 0'}")
        optimiser[k] = val

    variables = _parse_variables(src, data.get("variables", {}), cls, int(optimiser["grid_points"]))
    objectives = _parse_objectives(src, data.get("objectives"), cls)
    constraints = _parse_constraints(src, data.get("constraints", {}), cls)
    if "payload_capacity" in constraints and math.isfinite(constraints["payload_capacity"][1]):
        raise _err(src, "[constraints].payload_capacity takes only a min bound (allowed: min)")
    if any(m == "payload_capacity" and s == "min" for m, s in objectives):
        raise _err(src, "[objectives].payload_capacity = 'min'; allowed: max")

    params = data.get("params", {})
    base = cls.default_params()
    import dataclasses
    pnames = [f.name for f in dataclasses.fields(base)]
    _check_keys(src, "params", params, pnames)
    clash = sorted(set(params) & set(cls.variables))
    if clash:
        raise _err(src, f"[params].{clash[0]} is a design variable; set it in [variables]")
    typed = {}
    for k, v in params.items():
        typed[k] = _number(src, f"[params].{k}", v, isinstance(getattr(base, k), int))

    settings = data.get("metrics", {})
    _check_keys(src, "metrics", settings, tuple(cls.settings))
    msettings = {}
    for k, v in settings.items():
        msettings[k] = _number(src, f"[metrics].{k}", v)
    loss = msettings.get("payload_loss", cls.settings.get("payload_loss", (0.5,))[0])
    if "payload_loss" in cls.settings and not 0 < loss < 1:
        raise _err(src, f"[metrics].payload_loss = {loss!r}; allowed: 0 < payload_loss < 1")
    for k, v in msettings.items():
        if k != "payload_loss" and v < 0:
            raise _err(src, f"[metrics].{k} = {v!r} must be >= 0")

    study = Study(name=name, model=model, description=description, variables=variables,
                  objectives=objectives, constraints=constraints, params=typed,
                  metric_settings=msettings, optimiser=optimiser, source=src)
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
    _validate_design_space(study, problem)
    return study


def _parse_variables(src, table, cls, grid_default) -> dict[str, Variable]:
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
        if not isinstance(spec, dict):
            val = _number(src, key, spec, integer)
            if val < vs.minimum or (not integer and val <= 0):
                unit = "" if vs.unit == "-" else f" {vs.unit}"
                if integer:
                    raise _err(src, f"{key} = {spec!r} is below the allowed minimum {vs.minimum:g}")
                raise _err(src, f"{key} = {spec!r} must be > {vs.minimum:g}{unit}")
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
            else:
                if "min" not in spec or "max" not in spec:
                    raise _err(src, f"{key} needs values = [...] or both min and max")
                lo = _number(src, f"{key}.min", spec["min"], True)
                hi = _number(src, f"{key}.max", spec["max"], True)
                if hi < lo:
                    raise _err(src, f"{key}: min = {lo} must not exceed max = {hi}")
                ivals = list(range(lo, hi + 1))
            for v in ivals:
                if v < vs.minimum:
                    raise _err(src, f"{key} value {v} is below the allowed minimum {vs.minimum:g}")
            out[name] = Variable(name, "int", tuple(sorted(set(ivals))))
        else:
            if "min" not in spec or "max" not in spec:
                raise _err(src, f"{key} needs both min and max (or a single number to fix it)")
            lo = _number(src, f"{key}.min", spec["min"])
            hi = _number(src, f"{key}.max", spec["max"])
            if lo <= vs.minimum:
                raise _err(src, f"{key}.min = {lo!r} must be > {vs.minimum:g} {vs.unit}")
            if not lo < hi:
                raise _err(src, f"{key}: min = {lo!r} must be smaller than max = {hi!r}")
            grid = _number(src, f"{key}.grid", spec.get("grid", grid_default), True)
            if grid < 2:
                raise _err(src, f"{key}.grid = {grid} must be >= 2")
            out[name] = Variable(name, "float", (), lo, hi, grid)
    return out


def _parse_objectives(src, table, cls) -> list[tuple[str, str]]:
    usable = [m for m, s in cls.metrics.items() if s.nlp]
    if not table:
        raise _err(src, f"missing [objectives] (metric = \"max\"|\"min\"); metrics: {', '.join(usable)}")
    _check_keys(src, "objectives", table, usable)
    out = []
    for m, sense in table.items():
        if sense not in SENSES:
            raise _err(src, f"[objectives].{m} = {sense!r}; allowed: {', '.join(SENSES)}")
        out.append((m, sense))
    return out


def _parse_constraints(src, table, cls) -> dict[str, tuple[float, float]]:
    # any metric with a CasADi form, and the built-in margins (to tighten them)
    usable = [m for m, s in cls.metrics.items() if s.nlp] + list(cls.margins)
    _check_keys(src, "constraints", table, usable)
    out = {}
    for m, spec in table.items():
        key = f"[constraints].{m}"
        if not isinstance(spec, dict):
            raise _err(src, f"{key} = {spec!r} must be a table {{ min = ..., max = ... }}")
        _check_keys(src, f"constraints.{m}", spec, ("min", "max"))
        if not spec:
            raise _err(src, f"{key} needs min or max")
        lo = _number(src, f"{key}.min", spec["min"]) if "min" in spec else -math.inf
        hi = _number(src, f"{key}.max", spec["max"]) if "max" in spec else math.inf
        if lo > hi:
            raise _err(src, f"{key}: min = {lo!r} exceeds max = {hi!r}")
        out[m] = (lo, hi)
    return out


def _validate_design_space(study: Study, problem) -> None:
    """Let the model reject integer values it does not cover (e.g. n_bellows < 3)."""
    for combo in study.integer_combinations():
        try:
            problem.arm_params(combo)
        except SoftctlError as e:
            raise _err(study.source, f"[variables]: {e}") from None
