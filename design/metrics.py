"""Design metrics and constraint margins, computed from the arm models.

Every metric is written once, against a math namespace ``ops``
(:mod:`softctl.backend`), on top of the model's own ``equations``: with
:data:`~softctl.backend.NUMPY` and design values held in arrays of shape
``(batch,)`` it evaluates a whole batch of designs at once (the vectorised path
of the design sweep); with :data:`~softctl.backend.CASADI` and symbols it gives
the expressions whose exact derivatives the NLP optimiser uses. No metric keeps a
second copy of a model equation.

A *design problem* (one class per model type) declares

* the study variables it understands (:attr:`DesignProblem.variables`),
* its metrics with unit, description and *form* (:attr:`DesignProblem.metrics`):
  ``"closed"`` (an expression of the design: numbers and CasADi alike), ``"box"``
  (a maximum over the whole pressure box: numerically by
  :func:`design.boxmax.maximise_over_box`, in the NLP with the maximising pressures
  as decision variables), ``"lifted"`` (the payload capacity: in the NLP a decision
  variable bounded by the model's loss condition), ``"report"`` (reported, not
  optimised: no gradient), ``"closed_loop"`` (scores of a closed-loop tracking run,
  :mod:`design.closed_loop`);
* its built-in constraint margins (:attr:`DesignProblem.margins`; a design is
  feasible when every margin is >= 0): the physical limits every design must respect;
* tunable settings of the metric definitions (:attr:`DesignProblem.settings`).

Problems: :class:`ExtensaDesign` (below), :class:`FoldableDesign` (see its docstring) and
:class:`design.chain.ChainDesign` (a chain of identical foldable modules, ``n_segments`` an integer variable).

ExtenSA-type bellows arm (:class:`ExtensaDesign`)
-------------------------------------------------
``n`` bellows evenly spaced on a circle of radius ``R`` (the model's ``angle_offset``
rotates the layout and changes no metric; explicit ``angles`` are refused, since
``n_bellows`` is a design variable); pressures in the box ``[p_min, p_max]^n`` (the
model's pressure limits). Every metric is evaluated inside the box only.

*Extreme poses.* The bend vector, the centreline length and every bellows length
(eq. 2, ``l_i = l_m - alpha R cos(theta_i - beta)``, the model's ``bellows_lengths``)
are linear in the pressures, so their extremes over the box are at corners, and the
corners that matter are contiguous arcs: bellows ``i`` is longest with the bellows
within 120 deg of it at ``p_max`` (coefficient ``1 + 2 cos(theta_j - theta_i) > 0``),
shortest with the others; the bend is largest with a half-plane at ``p_max``. By the
rotational symmetry of evenly spaced bellows the arcs starting at bellows 1 with
``k = 0 .. n`` bellows at ``p_max`` cover every case when every bellows is checked at
each: these ``n + 1`` *corner poses* are the extreme poses.

Metrics:

* ``max_bending`` (rad): the largest bending angle over the box (corner poses).
* ``length_min`` / ``length_max`` (m): centreline length, all bellows at ``p_min`` / ``p_max``.
* ``bellows_length_min`` / ``bellows_length_max`` (m): shortest / longest single bellows
  over the whole box (every bellows at every corner pose).
* ``reach`` (m): largest base-to-tip distance over the box. The chord of a constant-
  curvature arc is ``l sqrt(2 (1 - cos a))/a <= l``, with equality only when straight,
  and ``l`` is largest with every bellows at ``p_max``, where the arm is straight: so
  the reach is the tip distance at that pose, exactly.
* ``lateral_reach`` (m): largest distance of the tip from the arm axis over the whole
  box (form "box": interior pressures count; for curled designs past ~120 deg the
  corners fall short by up to 30 %).
* ``payload_capacity`` (kg): the largest payload hanging from the end plate (the
  paper's mount) that keeps the bending loss ``1 - alpha'/alpha`` at most
  ``payload_loss`` at **every pose of the working envelope**. Envelope: every pose the
  pressure box reaches (with the limit margins below met, every such pose is within the
  mechanical limits, so this is also the envelope the MPC may use). The loss is
  smallest where the moment arm of the payload is shortest: by eq. 19,
  ``s [C1 + (m g/(A R)) l'(s) (1 - cos s alpha)/(s alpha)^2] = C1`` with ``s = alpha'/alpha``;
  ``s`` falls with ``l`` and rises with ``alpha`` (``(1 - cos x)/x^2`` decreases), so
  the **worst pose is the straight arm at its longest, every bellows at p_max**, where the
  loss is the limit of a small bend (the model's ``payload_scale`` output; closed form
  there: ``s = C1 / (C1 + m g (l + m g/(N k)) / (2 A R))``). Reported with
  ``payload_pose_bending`` (rad, 0) and ``payload_pose_length`` (m). The root
  ``s(m) = 1 - loss`` is found by bracketed Illinois regula falsi, batched; in the NLP
  the capacity is a decision variable ``m`` with the smooth constraint
  ``s(m) >= 1 - loss``, so maximising ``m`` gives the capacity with exact gradients.
* ``payload_capacity_bent`` (kg): the same condition at the maximum-bend corner poses
  only (both ties ``k = floor(n/2)``, ``ceil(n/2)`` for odd n; the smaller counts): the
  most favourable pose, the definition before issue 17 (report only).
* ``payload_capacity_approx`` (kg): ``payload_capacity`` with the paper's approximation
  eqs. 20-21 (``payload_model="approx"``), at the same worst pose (report only).
* ``axial_stiffness`` (N/m): payload weight over the elongation it causes at the
  straight pose (all bellows at ``p_min``), exact loaded model with a 1 kg probe (= N k).
* ``bending_stiffness`` (N m/rad): a unit bending moment over the bending angle it
  adds at the maximum-bend pose, from the corrected eq. 17
  (:func:`softctl.models.extensa.solve_wrench`); equals ``N k R^2 / 2``.
* ``mass`` (kg): ``n sigma_b pi d_out l0 + 2 sigma_p pi (R + d_out/2)^2``: bellows walls
  (areal density ``sigma_b``, cylinder of the outer diameter and rest length) and two
  end plates of radius ``R + d_out/2`` (areal density ``sigma_p``). With the default
  densities (2.0 kg/m^2 each) the ExtenSA defaults give 0.81 kg, Table I's 800 g.
* ``valve_count`` (-): one proportional pressure valve per bellows, ``n``.
* ``stroke_air_volume`` (m^3 of free air at ``atmospheric_pressure``): air one full
  stroke takes, every bellows from ``p_min`` to ``p_max``, isothermal:
  ``sum_i [(p_max + p_atm) V_i(p_max) - (p_min + p_atm) V_i(p_min)] / p_atm`` with
  ``V_i = A l_i + dead_volume`` (bellows volume from the model's bellows lengths, plus
  tubing and fittings per bellows).
* ``stroke_flow`` (m^3/s of free air): that volume over ``stroke_time``, the mean
  flow the supply must deliver to make the stroke in that time.
* ``workspace_volume`` (m^3): volume of the convex hull of the model's sampled tip
  workspace (seeded). The workspace is not convex, so this is an upper bound; it is
  reported for the Pareto designs only (sampling is per design and has no gradient).

Margins (feasible when >= 0), the physical limits every design must respect:

* ``fit_margin`` (m): bellows fit around the circle without overlap:
  ``2 R sin(pi/n) - (d_out + gap)``, the chord between neighbouring bellows axes minus
  the outer diameter and the clearance. ``d_out = ratio * sqrt(4 A / pi)``.
* ``alpha_margin = alpha_max - max_bending`` (rad): the model's bending limit (Table I:
  100 deg) at every pose of the box.
* ``bellows_length_min_margin = bellows_length_min - length_min`` and
  ``bellows_length_max_margin = length_max - bellows_length_max`` (m): **every bellows**
  stays within the mechanical length limits at every extreme pose (the centreline is the
  mean of the bellows lengths, so it is inside them too).
* ``curl_margin = pi - max_bending`` (rad): beyond half a turn the arc curls back through
  the base and eq. 19 has several solutions (matters only if ``alpha_max`` > pi).

A design must use its whole pressure box within the limits; one that would need the
controller to stay clear of a limit shows a negative margin (how far), and can be made
feasible with narrower ``p_min``/``p_max`` in the study's ``[params]``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from softctl.backend import CASADI, NUMPY
from softctl.errors import GeometryError

#: metric forms (module docstring)
FORMS = ("closed", "box", "lifted", "report", "closed_loop")


@dataclass(frozen=True)
class VariableSpec:
    """A design variable a problem understands: kind ``"int"`` or ``"float"``, SI unit."""

    name: str
    kind: str
    unit: str
    doc: str
    minimum: float = -math.inf      # physical lower limit of any bound


@dataclass(frozen=True)
class MetricSpec:
    """A metric: unit, description and form (module docstring)."""

    name: str
    unit: str
    doc: str
    form: str = "closed"

    @property
    def nlp(self) -> bool:
        """Whether the NLP can optimise or constrain it."""
        return self.form in ("closed", "box", "lifted")

    @property
    def max_only(self) -> bool:
        """A maximum (over the box) or a lifted capacity: only ``"max"`` objectives and
        ``min`` bounds keep the NLP's max-of-max formulation exact."""
        return self.form in ("box", "lifted")


def _cl_metrics() -> dict[str, MetricSpec]:
    from .closed_loop import CLOSED_LOOP_METRICS

    return {k: MetricSpec(k, u, d, "closed_loop") for k, (u, d) in CLOSED_LOOP_METRICS.items()}


class DesignProblem:
    """Base of the model-specific design problems (see the module docstring).

    A problem (e.g. :class:`design.chain.ChainDesign`, with the number of segments as an
    integer variable) declares the class attributes below and provides ``default_params()``,
    ``defaults()``, ``arm_params(ints)`` (validated model parameters for the integer
    values), ``n_pressures(params)``, ``_view(ops, params, values)`` (a parameter view with
    batched arrays or CasADi symbols), ``_numeric(ints, values, batch)`` and
    ``symbolic(ints, values)`` (closed-form metrics and margins, from one ``_common``
    definition), and, for box metrics, ``_box_value(ops, params, view, name, P)`` and
    ``_box_corners(params)`` (start points in [0, 1]^n); with ``has_payload``,
    ``payload_margin(ops, ints, values, m)``; ``model(ints, values)`` and
    ``workspace(ints, values)`` for one design. :meth:`numeric` adds the box maxima.
    """

    model_name: ClassVar[str] = ""
    variables: ClassVar[dict[str, VariableSpec]] = {}
    metrics: ClassVar[dict[str, MetricSpec]] = {}
    margins: ClassVar[dict[str, str]] = {}
    settings: ClassVar[dict[str, tuple[float, str, str]]] = {}
    #: variables that are alternatives of one another (at most one may be given)
    exclusive: ClassVar[tuple[tuple[str, ...], ...]] = ()
    #: variables a manufacturing tolerance may perturb (``[robustness]``)
    toleranced: ClassVar[tuple[str, ...]] = ()
    #: published model errors per metric/margin (``[robustness] model_error = "paper"``)
    paper_model_error: ClassVar[dict[str, dict[str, float]]] = {}
    #: the model carries a payload (payload capacity, closed-loop payload runs)
    has_payload: ClassVar[bool] = False

    def __init__(self, base_params, settings: dict[str, float] | None = None):
        from softctl.errors import ParameterError

        self.base = base_params
        self.opts = {k: v[0] for k, v in self.settings.items()}
        bad = sorted(set(settings or {}) - set(self.opts))
        if bad:
            raise ParameterError(f"unknown setting {bad[0]!r} of {type(self).__name__}; "
                                 f"allowed: {', '.join(self.settings)}")
        self.opts.update(settings or {})
        for name, (lo, hi, why) in self.setting_ranges.items():
            v = float(self.opts[name])
            if not (lo[0] < v if lo[1] else lo[0] <= v) or not (v < hi[0] if hi[1] else v <= hi[0]):
                left, right = "(" if lo[1] else "[", ")" if hi[1] else "]"
                raise ParameterError(f"{name} = {v:.6g} is outside {left}{lo[0]:g}, {hi[0]:g}{right}: {why}")

    #: settings restricted by the geometry: name -> ((low, open?), (high, open?), why)
    setting_ranges: ClassVar[dict[str, tuple[tuple[float, bool], tuple[float, bool], str]]] = {}

    def check_names(self, ints: dict, values: dict) -> None:
        """Refuse misspelt variable names (a typo must not silently fall back to a default)."""
        from softctl.errors import ParameterError

        for name, kind in [(n, "int") for n in ints] + [(n, "float") for n in values]:
            spec = self.variables.get(name)
            if spec is None or spec.kind != kind:
                allowed = [n for n, v in self.variables.items() if v.kind == kind]
                raise ParameterError(f"unknown {'integer' if kind == 'int' else 'continuous'} "
                                     f"design variable {name!r}; allowed: {', '.join(allowed)}")

    @classmethod
    def default_params(cls):  # pragma: no cover - overridden
        raise TypeError(f"{cls.__name__} must define default_params()")

    def defaults(self) -> dict[str, float]:
        """Values of the variables when a study neither fixes nor frees them."""
        raise TypeError(f"{type(self).__name__} must define defaults()")

    @classmethod
    def metric_names(cls, form: str | None = None) -> list[str]:
        return [m for m, s in cls.metrics.items() if form is None or s.form == form]

    # -- evaluation shared by the problems ------------------------------------------------
    def numeric(self, ints: dict[str, int], values: dict[str, Any], box=True,
                box_starts: dict[str, np.ndarray] | None = None,
                argmax: dict | None = None) -> dict[str, np.ndarray]:
        """Metrics and margins of a batch of designs sharing the integer values ``ints``.

        Parameters
        ----------
        values : continuous variables, arrays of shape (batch,) (SI units) or floats
        box : which "box" metrics (maxima over the pressure box) to compute: True (all),
            False (none) or names; the others are NaN (the optimiser computes those a study
            does not use for the Pareto designs only)
        box_starts : per box metric, extra start pressures (batch, n) scaled to [0, 1]
            (e.g. an NLP's maximising pressures)
        argmax : if a dict, filled with the maximising scaled pressures (batch, n) of
            every box metric

        Returns arrays of shape (batch,) for every metric of form closed, box, lifted
        and report (``workspace_volume`` excepted: NaN) and every margin.
        """
        vals = {k: np.asarray(v, float) for k, v in values.items()}
        batch = max([v.size for v in vals.values()] + [1])
        with np.errstate(invalid="ignore", divide="ignore"):
            out = self._numeric(ints, vals, batch)
            for name in self.metric_names("box"):
                if not (box is True or (box and name in box)):
                    out[name] = np.full(batch, math.nan)
                    continue
                starts = None if box_starts is None else box_starts.get(name)
                out[name], z = self._box_max(ints, vals, name, batch, starts)
                if "validity_margin" in out:      # outside the model's validity: NaN, as the rest
                    out[name] = np.where(np.asarray(out["validity_margin"]) < 0, math.nan, out[name])
                if argmax is not None:
                    argmax[name] = z
        out.setdefault("workspace_volume", math.nan)
        return {k: np.broadcast_to(np.asarray(v, float), (batch,)).copy() for k, v in out.items()}

    def _box_max(self, ints, vals, name, batch, starts):
        from .boxmax import interior_starts, maximise_over_box

        params = self.arm_params(ints)
        n = self.n_pressures(params)
        lo, hi = float(params.p_min), float(params.p_max)
        vals = {k: (v if v.size == batch or not v.ndim else np.broadcast_to(v, (batch,)))
                for k, v in vals.items()}
        ops = self._batch_ops()

        def f(Z, d):
            sub = {k: (v[d] if v.ndim else v) for k, v in vals.items()}
            pv = self._view(NUMPY, params, sub)
            P = [lo + (hi - lo) * Z[:, i] for i in range(n)]
            return np.asarray(self._box_value(ops, params, pv, name, P), float)

        corner = self._box_corners(params)
        extra = None if starts is None else np.asarray(starts, float)[None]
        return maximise_over_box(f, n, batch, list(corner) + list(interior_starts(n, 32)), extra)

    def box_value(self, ops, ints, values, name, P):
        """Box metric ``name`` at pressures ``P`` (list of n scalar-likes, Pa)."""
        params = self.arm_params(ints)
        return self._box_value(ops, params, self._view(ops, params, values), name, P)

    def _batch_ops(self):
        return NUMPY

    def n_pressures(self, params) -> int:
        raise TypeError(f"{type(self).__name__} must define n_pressures()")

    @classmethod
    def params_set_by(cls, names) -> dict[str, str]:
        """Model parameters a study's ``[params]`` may not set, because the design problem
        sets them from its variables or settings (``names``: the variables the study
        mentions): parameter -> what sets it. A value there would be silently replaced."""
        return {}

    def bound_limits(self, ints: dict[str, int], lower: dict[str, float],
                     upper: dict[str, float]) -> list[tuple[str, float, str]]:
        """Geometric validity limits a study's bounds must leave room for.

        ``lower`` / ``upper``: every continuous variable's smallest / largest value in the
        study (a fixed one's value twice), SI. Returns ``(variable, minimum, why)``: no
        design of this integer combination is valid unless ``variable`` reaches ``minimum``
        (SI), even with the other variables at their most favourable bounds; a study whose
        largest value of ``variable`` is below it is refused (:mod:`design.study`). Only
        limits monotone in every variable are listed, so the check is exact; a range that
        merely starts outside them is sampled, and its invalid designs are infeasible.
        """
        return []

    def upper_limits(self, ints: dict[str, int], lower: dict[str, float],
                     upper: dict[str, float]) -> list[tuple[str, float, str]]:
        """Largest physically meaningful value of each continuous variable.

        ``lower`` / ``upper`` as in :meth:`bound_limits`. Returns ``(variable, maximum, why)``
        for every continuous variable of the problem: above ``maximum`` no design of this
        integer combination is a meaningful arm (a limit of the model's validity, or an
        engineering bound the problem's docstring states and explains), whatever the other
        variables are within their bounds. A study whose largest value of a variable is
        above the most permissive maximum over its integer combinations is refused
        (:mod:`design.study`): a range up to ``1e30 m`` is a typing error, not a design space.
        """
        return []


# --------------------------------------------------------------------------------------
# ExtenSA-type bellows arm
# --------------------------------------------------------------------------------------

class ExtensaDesign(DesignProblem):
    """Design problem of the ExtenSA-type bellows arm (model ``extensa``)."""

    model_name = "extensa"
    variables = {
        "n_bellows": VariableSpec("n_bellows", "int", "-", "number of bellows (>= 3)", 3),
        "radius": VariableSpec("radius", "float", "m", "installation radius R", 0.0),
        "area": VariableSpec("area", "float", "m^2", "effective area A of one bellows", 0.0),
        "diameter": VariableSpec("diameter", "float", "m",
                                 "effective diameter d of one bellows, A = pi d^2/4", 0.0),
        "rest_length": VariableSpec("rest_length", "float", "m", "rest length l0", 0.0),
        "stiffness": VariableSpec("stiffness", "float", "N/m", "spring rate k of one bellows", 0.0),
    }
    exclusive = (("area", "diameter"),)
    toleranced = ("radius", "area", "diameter", "rest_length", "stiffness")
    has_payload = True
    metrics = {
        "max_bending": MetricSpec("max_bending", "rad", "largest bending angle over the pressure box"),
        "payload_capacity": MetricSpec(
            "payload_capacity", "kg", "largest hanging payload with bending loss <= payload_loss at "
            "every pose (worst: straight, all p_max)", "lifted"),
        "payload_capacity_bent": MetricSpec(
            "payload_capacity_bent", "kg", "the same at the maximum-bend pose only", "report"),
        "payload_capacity_approx": MetricSpec(
            "payload_capacity_approx", "kg", "payload_capacity with the eq. 20 approximation", "report"),
        "payload_pose_bending": MetricSpec("payload_pose_bending", "rad",
                                           "bending angle of the pose that limits the payload", "report"),
        "payload_pose_length": MetricSpec("payload_pose_length", "m",
                                          "centreline length of the pose that limits the payload", "report"),
        "reach": MetricSpec("reach", "m", "largest base-to-tip distance over the pressure box"),
        "lateral_reach": MetricSpec("lateral_reach", "m", "largest tip distance from the axis over the box",
                                    "box"),
        "length_min": MetricSpec("length_min", "m", "centreline length with all bellows at p_min"),
        "length_max": MetricSpec("length_max", "m", "centreline length with all bellows at p_max"),
        "bellows_length_min": MetricSpec("bellows_length_min", "m", "shortest single bellows over the box"),
        "bellows_length_max": MetricSpec("bellows_length_max", "m", "longest single bellows over the box"),
        "axial_stiffness": MetricSpec("axial_stiffness", "N/m", "payload weight per elongation"),
        "bending_stiffness": MetricSpec("bending_stiffness", "N m/rad", "external moment per bending angle"),
        "mass": MetricSpec("mass", "kg", "mass estimate: bellows walls and two end plates"),
        "valve_count": MetricSpec("valve_count", "-", "proportional valves (one per bellows)"),
        "stroke_air_volume": MetricSpec("stroke_air_volume", "m^3",
                                        "free air per full stroke (all bellows p_min -> p_max)"),
        "stroke_flow": MetricSpec("stroke_flow", "m^3/s", "free-air flow for a full stroke in stroke_time"),
        "workspace_volume": MetricSpec("workspace_volume", "m^3",
                                       "convex-hull volume of the sampled tip workspace", "report"),
        **_cl_metrics(),
    }
    margins = {
        "fit_margin": "m",
        "alpha_margin": "rad",
        "bellows_length_min_margin": "m",
        "bellows_length_max_margin": "m",
        "curl_margin": "rad",
    }
    settings = {
        "payload_loss": (0.10, "-", "bending loss threshold of payload_capacity (0 < loss < 1)"),
        "bellows_gap": (0.0, "m", "clearance between neighbouring bellows"),
        "outer_diameter_ratio": (1.0, "-", "outer diameter of a bellows over its effective diameter"),
        "bellows_areal_density": (2.0, "kg/m^2", "mass per wall area of a bellows"),
        "plate_areal_density": (2.0, "kg/m^2", "mass per area of one end plate"),
        "workspace_samples": (600, "-", "pressure samples of workspace_volume"),
        "atmospheric_pressure": (101325.0, "Pa", "ambient pressure (gauge pressures are relative to it)"),
        "stroke_time": (1.0, "s", "time of one full stroke, for stroke_flow"),
        "dead_volume": (0.0, "m^3", "tubing and fittings volume per bellows"),
    }
    setting_ranges = {
        "outer_diameter_ratio": ((1.0, False), (math.inf, True),
                                 "a bellows is at least as wide outside as its effective diameter"),
    }
    # paper 003, section IV: length max 38 mm / std 15 mm, bending max 17 deg / std 10 deg
    paper_model_error = {
        "paper": {"max_bending": math.radians(10.0), "alpha_margin": math.radians(10.0),
                  "length_min": 0.015, "length_max": 0.015, "reach": 0.015,
                  "bellows_length_min_margin": 0.015, "bellows_length_max_margin": 0.015},
        "paper_max": {"max_bending": math.radians(17.0), "alpha_margin": math.radians(17.0),
                      "length_min": 0.038, "length_max": 0.038, "reach": 0.038,
                      "bellows_length_min_margin": 0.038, "bellows_length_max_margin": 0.038},
    }

    @classmethod
    def default_params(cls):
        from softctl.models.extensa import BellowsArmParams

        return BellowsArmParams()

    def defaults(self):
        b = self.base
        return {"n_bellows": b.n_bellows, "radius": b.radius, "area": b.area,
                "rest_length": b.rest_length, "stiffness": b.stiffness}

    @classmethod
    def params_set_by(cls, names):
        """``arm_mass``: the metric ``mass`` is the problem's own estimate (module docstring)."""
        return {"arm_mass": "the metric mass (bellows walls and end plates: [metrics].bellows_areal_density, "
                            "plate_areal_density)"}

    # -- shared helpers -------------------------------------------------------------
    def arm_params(self, ints: dict[str, int]):
        """Model parameters for the integer part of a design (validated by the model)."""
        n = int(ints.get("n_bellows", self.base.n_bellows))
        return self.base.replace(n_bellows=n)

    def n_pressures(self, params) -> int:
        return params.n_bellows

    def _view(self, ops, params, values: dict[str, Any]):
        over = {k: values[k] for k in ("radius", "area", "rest_length", "stiffness") if k in values}
        if "diameter" in values:
            over["area"] = math.pi * values["diameter"] * values["diameter"] / 4
        return params.view(**over)

    def bound_limits(self, ints, lower, upper):
        """Bellows fit round the circle (``fit_margin``): the radius for the smallest bellows."""
        n = self.arm_params(ints).n_bellows
        if "diameter" in lower:
            d = lower["diameter"]
        else:
            d = math.sqrt(4 * lower.get("area", self.base.area) / math.pi)
        d_out = self.opts["outer_diameter_ratio"] * d
        gap = self.opts["bellows_gap"]
        need = (d_out + gap) / (2 * math.sin(math.pi / n))
        chord = (d_out + gap) / (2 * upper["radius"])
        n_fit = math.floor(math.pi / math.asin(chord) + 1e-9) if chord <= 1 else 0
        fewer = (f"; at radius {upper['radius']:.4g} m at most {n_fit} fit" if n_fit >= 3 else
                 f"; at radius {upper['radius']:.4g} m not even 3 fit")
        return [("radius", need, f"{n} bellows of outer diameter {d_out:.4g} m (the smallest the bounds "
                                 f"allow) and gap {gap:.4g} m fit round the circle only if "
                                 f"2 R sin(pi/{n}) >= d_out + gap{fewer}")]

    def max_radius(self, params) -> float:
        """Largest meaningful installation radius (m) of ``params``' arm (:meth:`upper_limits`).

        Every bellows length ``l_m - alpha R cos(theta_i - beta)`` (eq. 2) of a feasible design
        lies in ``[length_min, length_max]``, and the longest and the shortest bellows of any
        pose differ by at least ``alpha R s(n)`` (``s = 2 cos(pi/n)`` for even n,
        ``1 + cos(pi/n)`` for odd n: the bellows nearest to the bending direction and to its
        opposite), so no feasible design bends more than ``(length_max - length_min) / (R s)``.
        At this radius that bound equals the paper's standard deviation of the bending error
        (10 deg, paper 003 section IV): beyond it the model cannot tell the arm's largest bend
        from a straight arm.
        """
        n = params.n_bellows
        spread = 2 * math.cos(math.pi / n) if n % 2 == 0 else 1 + math.cos(math.pi / n)
        return (params.length_max - params.length_min) / (spread * self.paper_model_error["paper"]["max_bending"])

    def upper_limits(self, ints, lower, upper):
        """Largest meaningful values (decisions; no published upper radius exists):

        * ``radius`` <= :meth:`max_radius`: the length limits leave no design beyond it more
          bending than the model's own published error (10 deg std). With Table I's limits
          (0.1-0.5 m) 1.32 m for six bellows, 1.53 m for three: twelve to fourteen times the
          published 0.11 m, over six times the largest radius of any shipped study (0.2 m);
        * ``diameter`` (``area``): the outer diameter and the gap fit round the circle of
          that largest radius, ``d_out + gap <= 2 max_radius sin(pi/n)``: a wider bellows
          overlaps its neighbours at every meaningful radius;
        * ``rest_length`` <= ``length_max``: a bellows longer at zero gauge pressure than
          the arm's mechanical length limit is not a bellows of this arm;
        * ``stiffness`` <= ``A (p_max - p_min) / 15 mm`` with the study's largest area: the
          full stroke of the centreline (eq. 18, ``A dP / k``) would be below the model's
          published length error (15 mm std, paper 003 section IV).
        """
        p = self.arm_params(ints)
        n = p.n_bellows
        r_max = self.max_radius(p)
        bend = self.paper_model_error["paper"]["max_bending"]
        out = [("radius", r_max, f"with length limits [{p.length_min:.4g}, {p.length_max:.4g}] m no design "
                                 f"of radius R bends more than (length_max - length_min) / (R s), s = "
                                 f"{'2 cos' if n % 2 == 0 else '1 + cos'}(pi/{n}); beyond this radius that "
                                 f"is below the model's bending error of {math.degrees(bend):.4g} deg "
                                 "(paper 003, section IV)")]
        ratio, gap = self.opts["outer_diameter_ratio"], self.opts["bellows_gap"]
        d_max = max(0.0, (2 * r_max * math.sin(math.pi / n) - gap) / ratio)
        fit = (f"{n} bellows of outer diameter {ratio:.4g} d and gap {gap:.4g} m fit round the circle "
               f"of the largest meaningful radius {r_max:.4g} m only if 2 R sin(pi/{n}) >= d_out + gap")
        if "diameter" in upper:
            out.append(("diameter", d_max, fit))
            a_hi = math.pi * upper["diameter"] ** 2 / 4
        else:
            out.append(("area", math.pi * d_max ** 2 / 4, fit + " (A = pi d^2 / 4)"))
            a_hi = upper.get("area", self.base.area)
        out.append(("rest_length", p.length_max, f"a bellows longer at rest than the length limit "
                                                 f"length_max = {p.length_max:.4g} m ([params].length_max)"))
        err = self.paper_model_error["paper"]["length_max"]
        dp = p.p_max - p.p_min
        out.append(("stiffness", a_hi * dp / err,
                    f"the largest area {a_hi:.4g} m^2 over the pressure range {dp:.4g} Pa strokes the arm "
                    f"by A dP / k, below the model's length error of {err * 1e3:.4g} mm (paper 003, section IV)"))
        return out

    def _corner_pressures(self, params) -> list[list[float]]:
        n = params.n_bellows
        return [[params.p_max if i < k else params.p_min for i in range(n)] for k in range(n + 1)]

    def _box_corners(self, params):
        n = params.n_bellows
        return [np.array([1.0 if i < k else 0.0 for i in range(n)]) for k in range(n + 1)]

    def _bent_poses(self, params):
        n = params.n_bellows
        return sorted({n // 2, n - n // 2})

    def _common(self, ops, ints, values):
        """Closed-form metrics and margins: ``(dict of scalar-likes, (params, view, poses))``."""
        from softctl.models.extensa import extensa_equations, solve_wrench

        self.check_names(ints, values)
        params = self.arm_params(ints)
        pv = self._view(ops, params, values)
        n = params.n_bellows
        corners = self._corner_pressures(params)
        poses = [extensa_equations(ops, P, pv, payload_model="none") for P in corners]
        fmax, fmin = _reduce_max(ops), _reduce_min(ops)
        bend2 = [q["bend"][0] ** 2 + q["bend"][1] ** 2 for q in poses]
        lengths = [li for q in poses for li in q["bellows_lengths"]]
        top = poses[n]["tip"]
        out = {
            "max_bending": ops.sqrt(fmax(bend2[1:n])),
            "length_min": poses[0]["length"],
            "length_max": poses[n]["length"],
            "bellows_length_min": fmin(lengths),
            "bellows_length_max": fmax(lengths),
            "reach": ops.sqrt(top[0] ** 2 + top[1] ** 2 + top[2] ** 2),
        }
        # Axial stiffness from the exact loaded model at the straight all-p_min pose.
        probe = 1.0
        loaded = extensa_equations(ops, corners[0], pv, payload=probe, payload_model="exact")
        out["axial_stiffness"] = probe * pv.gravity / (loaded["length"] - poses[0]["length"])
        # Bending stiffness: extra bending from a unit moment at the max-bend pose (eq. 17).
        phi = poses[n // 2]["phi"]
        a1, _, _ = solve_wrench(ops, phi[0], phi[1], phi[2], pv, torque_alpha=1.0)
        a0, _, _ = solve_wrench(ops, phi[0], phi[1], phi[2], pv)
        out["bending_stiffness"] = 1.0 / (a1 - a0)
        d_out = self.opts["outer_diameter_ratio"] * ops.sqrt(4 * pv.area / math.pi)
        out["mass"] = (n * self.opts["bellows_areal_density"] * math.pi * d_out * pv.rest_length
                       + 2 * self.opts["plate_areal_density"] * math.pi * (pv.radius + d_out / 2) ** 2)
        out["valve_count"] = float(n) + 0 * pv.radius
        vol = [sum(pv.area * li + self.opts["dead_volume"] for li in q["bellows_lengths"])
               for q in (poses[0], poses[n])]
        out["stroke_air_volume"] = _free_air(vol[0], vol[1], params.p_min, params.p_max,
                                             self.opts["atmospheric_pressure"])
        out["stroke_flow"] = out["stroke_air_volume"] / self.opts["stroke_time"]
        out["fit_margin"] = (2 * pv.radius * math.sin(math.pi / n)
                             - (d_out + self.opts["bellows_gap"]))
        out["alpha_margin"] = params.alpha_max - out["max_bending"]
        out["bellows_length_min_margin"] = out["bellows_length_min"] - params.length_min
        out["bellows_length_max_margin"] = params.length_max - out["bellows_length_max"]
        out["curl_margin"] = math.pi - out["max_bending"]
        return out, (params, pv, poses)

    def _box_value(self, ops, params, pv, name, P):
        from softctl.models.extensa import extensa_equations

        t = extensa_equations(ops, P, pv, payload_model="none")["tip"]
        return ops.sqrt(t[0] ** 2 + t[1] ** 2)        # lateral_reach, the only box metric here

    def payload_margin(self, ops, ints, values, payload):
        """``s(m) - (1 - payload_loss)`` at the worst pose: >= 0 iff ``payload <= capacity``."""
        from softctl.models.extensa import extensa_equations

        params = self.arm_params(ints)
        pv = self._view(ops, params, values)
        worst = self._corner_pressures(params)[params.n_bellows]
        s = extensa_equations(ops, worst, pv, payload=payload, payload_model="exact")["payload_scale"]
        return s - (1 - self.opts["payload_loss"])

    # -- numeric, batched --------------------------------------------------------------
    def _numeric(self, ints, vals, batch):
        out, (params, pv, poses) = self._common(NUMPY, ints, vals)
        corners = self._corner_pressures(params)
        n = params.n_bellows
        worst = corners[n]
        out["payload_capacity"] = self._capacity(pv, worst, poses[n], batch)
        out["payload_capacity_approx"] = self._capacity(pv, worst, poses[n], batch, "approx")
        out["payload_capacity_bent"] = np.min(
            [self._capacity(pv, corners[k], poses[k], batch) for k in self._bent_poses(params)], axis=0)
        out["payload_pose_bending"] = np.hypot(*poses[n]["bend"])
        out["payload_pose_length"] = poses[n]["length"]
        return out

    def _capacity(self, pv, P, pose, batch, payload_model="exact", iters: int = 40):
        """Root of ``s(m) = 1 - loss`` in ``m`` at pressures ``P`` (``s`` decreases with m).

        Bracketed from the eq. 20 estimate (widened until it brackets), then the
        Illinois variant of regula falsi, vectorised over the batch; it stops when every
        design's residual is below 1e-14 or its step below 1e-14 relative (superlinear:
        about ten evaluations).
        """
        from softctl.models.extensa import bending_constant, extensa_equations

        t = self.opts["payload_loss"]
        target = 1 - t
        c1 = bending_constant(pv)
        m0 = 2 * c1 * pv.area * pv.radius * t / ((1 - t) * pv.gravity * pose["length"])
        m0 = np.broadcast_to(np.asarray(m0, float), (batch,)).copy()
        b0 = pose["bend"]
        # eq. 19 has one solution only below half a turn (see curl_margin); the
        # iteration's stopping test ignores the designs beyond it
        valid = np.broadcast_to(b0[0] ** 2 + b0[1] ** 2 < math.pi ** 2, (batch,))

        def f(m):
            s = extensa_equations(NUMPY, P, pv, payload=m, payload_model=payload_model)["payload_scale"]
            return np.broadcast_to(s - target, (batch,))

        lo, hi = m0 / 2, m0 * 2
        flo, fhi = f(lo), f(hi)
        for _ in range(60):   # widen until bracketed: f(lo) >= 0 >= f(hi)
            bad_lo, bad_hi = flo < 0, fhi > 0
            if not (bad_lo.any() or bad_hi.any()):
                break
            lo = np.where(bad_lo, lo / 4, lo)
            hi = np.where(bad_hi, hi * 4, hi)
            flo, fhi = np.where(bad_lo, f(lo), flo), np.where(bad_hi, f(hi), fhi)
        side = np.zeros(batch)
        c = 0.5 * (lo + hi)
        for _ in range(iters):
            denom = fhi - flo
            prev = c
            c = np.where(denom != 0, (lo * fhi - hi * flo) / np.where(denom != 0, denom, 1.0), lo)
            fc = f(c)
            done = (np.abs(fc) < 1e-14) | (np.abs(c - prev) < 1e-14 * c) | ~valid
            if done.all():
                break
            left = fc >= 0
            lo, flo_new = np.where(left, c, lo), np.where(left, fc, flo)
            hi, fhi_new = np.where(left, hi, c), np.where(left, fhi, fc)
            # Illinois: the end kept twice in a row gets its residual halved
            fhi = np.where(left & (side == 1), fhi_new / 2, fhi_new)
            flo = np.where(~left & (side == -1), flo_new / 2, flo_new)
            side = np.where(left, 1.0, -1.0)
        return c

    # -- CasADi --------------------------------------------------------------------------
    def symbolic(self, ints: dict[str, int], values: dict[str, Any]) -> dict[str, Any]:
        """CasADi expressions of the closed-form metrics and the margins for symbolic
        ``values`` (box and lifted metrics: :meth:`box_value`, :meth:`payload_margin`)."""
        out, _ = self._common(CASADI, ints, values)
        return out

    # -- per design, not vectorised ----------------------------------------------------
    def model(self, ints, values):
        """The model instance of one design (floats), e.g. for its workspace."""
        from softctl.models.extensa import BellowsArm

        p = self.arm_params(ints)
        over = {k: float(values[k]) for k in ("radius", "area", "rest_length", "stiffness") if k in values}
        if "diameter" in values:
            over["area"] = math.pi * float(values["diameter"]) ** 2 / 4
        return BellowsArm(p.replace(**over))

    def workspace(self, ints, values, samples=None, seed=0):
        """Sampled tip workspace of one design (:class:`softctl.workspace.Workspace`)."""
        n = int(samples if samples is not None else self.opts["workspace_samples"])
        return self.model(ints, values).sample_workspace(samples=n, seed=seed)


def _free_air(v_lo, v_hi, p_lo, p_hi, p_atm):
    """Free air (m^3 at ``p_atm``) to go from volume ``v_lo`` at gauge ``p_lo`` to ``v_hi``
    at ``p_hi``, isothermal (mass of air proportional to absolute pressure times volume)."""
    return ((p_hi + p_atm) * v_hi - (p_lo + p_atm) * v_lo) / p_atm


# --------------------------------------------------------------------------------------
# foldable module
# --------------------------------------------------------------------------------------

#: numpy under another name: the foldable model refuses (raises) a call in which any
#: sample breaks D <= a^2, which would sink a whole batch of designs for one bad one;
#: under this name it computes every design and the validity margin flags the bad ones
#: (the model's documented behaviour for non-numpy backends, NaN beyond the limit).
_BATCH = None


def _batch_ops():
    global _BATCH
    if _BATCH is None:
        from types import SimpleNamespace

        _BATCH = SimpleNamespace(**{**vars(NUMPY), "name": "numpy-design-batch"})
    return _BATCH


class FoldableDesign(DesignProblem):
    """Design problem of the foldable module (model ``foldable``, paper 000).

    Three bellows at the corners of an equilateral triangle of side ``a = sqrt(3) R``
    (``R``: installation radius, the distance of each bellows axis from the centroid),
    ``N`` slices, a straight arm of deployed length ``L_full`` that folds to
    ``L_empty = arm_fold_ratio * L_full``. The bellows' inner (pressurised) diameter is
    ``diameter`` (or ``area = pi d^2 / 4``), the outer one ``outer_diameter_ratio`` times it
    (default 0.05/0.0488, Table 1). From :func:`softctl.models.foldable.foldable_equations`,
    over the pressure box ``[p_min, p_max]^3``:

    * ``reach`` (m): largest distance of the arm tip from the base centroid (deployed arm),
      over the **whole box** (form "box"); ``lateral_reach`` (m): largest distance of the tip
      from the module axis, the size of the workspace, over the whole box. Above ~100 deg of
      top-plate tilt the arm curls back and the maximum is at interior pressures (for
      N = 24, R = 31 mm the box's corners give 0.38 m, the box 0.88 m);
    * ``max_bending`` (rad): largest top-plate tilt ``N theta``; ``theta = 1.5 u`` grows with
      ``D``, a convex quadratic of the elongations, so the corners give it exactly;
    * ``deployed_length`` / ``stowed_length`` (m): unpressurised module length with the arm
      inflated / evacuated, ``N T + L_full`` / ``N T + L_empty`` (``T`` = slice height);
      ``fold_ratio`` = stowed / deployed;
    * ``axial_stiffness`` (N/m): the force ``3 S dP`` of a uniform pressure step over the
      tip's rise, from the model's straight poses at ``p_min`` and ``p_max`` (= 3 k / N);
    * ``beam_stiffness`` (N m/rad): the model's *internal* beam moment ``W = R_2 L_2`` (the
      lateral force on bellows B times its length, eq. 12) over the top-plate tilt, at the
      one-bellows corner (= 1 / (1.5 N M), M of eq. 6). It depends on the bellows wall and
      k, not on the radius: it is not a stiffness against an external moment (the model
      has no external load), and was called ``bending_stiffness`` before issue 17;
    * ``mass`` (kg): ``3 N sigma_b pi d_out L0 + (N + 1) sigma_p (sqrt(3)/4)(a + d_out)^2
      + lambda_arm L_full``: bellows walls, triangular plates that clear the bellows, and
      the arm. The paper gives no masses; the default densities (1.0 kg/m^2, 2.0 kg/m^2,
      0.2 kg/m) are assumptions for relative comparisons;
    * ``valve_count`` (-): 4, one per bellows and one to inflate/evacuate the straight arm;
    * ``stroke_air_volume`` (m^3 free air) / ``stroke_flow`` (m^3/s): as for the bellows
      arm, with the bellows volume ``N S L_i`` of each of the three bellows columns (the
      straight arm is filled once when deployed, not per stroke: not counted);
    * ``workspace_volume`` (m^3): convex hull of the sampled workspace (Pareto designs only).

    Margins: ``validity_margin = min over the corners of (a^2 - D)`` (m^2, the paper's
    validity condition, the model's ``margin`` output; ``D`` is convex, so the corners
    bound the whole box); ``fit_margin = a - (d_out + gap)`` (m): neighbouring bellows axes
    are ``a = 2 R sin(pi/3)`` apart, the same formula as the bellows arm's with ``n = 3``;
    ``curl_margin = 2 pi - max_bending`` (rad): the curl limit (decision; the paper and
    MODELS.md give none). Every slice is the same rigid transform, a tilt ``theta`` about
    an axis in the plate plus a translation (eqs. 15, 18), so the N slices are a regular
    polygon of N sides turning by ``theta`` each: at ``N theta = 2 pi`` the polygon closes
    and the top plate lands on the base plate; past it the slices pass through the
    earlier ones. Slices of finite width collide somewhat before a full turn, so a full
    turn is the least a real design must stay under (the shipped study's designs reach
    226 deg; N = 128 slices of Table 1 bend 517.6 deg and are infeasible by it).
    A curl past half a turn is kept: the module's own plates do not meet there.

    Upper limits of the variables (:meth:`upper_limits`, decisions; the paper builds one
    module, a = 0.1 m, and publishes no ranges): ``radius`` <= :data:`MAX_RADIUS` (1 m,
    a = 1.73 m, 17 times the paper's side: beyond it a module is a platform whose rigid
    constraint plates, mass ~ a^2, crush the 2 cm slices of a chain of them, see
    :mod:`design.chain`); ``diameter`` / ``area``: the bellows fit in the triangle of
    that radius, ``d_out + gap <= sqrt(3) MAX_RADIUS``; ``rest_length`` <= the slice
    height ``T`` (``[params].slice_height``: a bellows slice sits in its bending unit,
    the module is ``N T + L`` long; Table 1: ``L0 = T = 20 mm``); ``stiffness`` <=
    ``N S (p_max - p_min) / 8 mm`` with the study's largest N and S: a stiffer actuator's
    full stroke would be below the paper's repeatability (8 mm, section 4.2);
    ``arm_length`` <= :data:`MAX_ARM_LENGTH` (2 m, 4.5 times Table 1's 0.442 m: the
    model's straight arm is rigid and weightless, while an inflated beam's sag under its
    own weight grows as ``L^4``, 400 times the paper's arm's at 2 m).
    """

    #: largest installation radius R of a module, m (decision: class docstring)
    MAX_RADIUS: ClassVar[float] = 1.0
    #: longest deployed straight arm, m (decision: class docstring)
    MAX_ARM_LENGTH: ClassVar[float] = 2.0
    #: paper 000, section 4.2: repeatability of the module's positions, m
    REPEATABILITY: ClassVar[float] = 0.008

    model_name = "foldable"
    variables = {
        "n_bellows": VariableSpec("n_bellows", "int", "-", "number of bellows (exactly 3)", 3),
        "radius": VariableSpec("radius", "float", "m", "installation radius R, side a = sqrt(3) R", 0.0),
        "n_slices": VariableSpec("n_slices", "int", "-", "number of slices N (>= 1)", 1),
        "diameter": VariableSpec("diameter", "float", "m", "inner bellows diameter d_in", 0.0),
        "area": VariableSpec("area", "float", "m^2", "pressurised area S = pi d_in^2 / 4", 0.0),
        "rest_length": VariableSpec("rest_length", "float", "m", "slice rest length L0", 0.0),
        "stiffness": VariableSpec("stiffness", "float", "N/m", "spring rate k of one slice", 0.0),
        "arm_length": VariableSpec("arm_length", "float", "m", "deployed straight-arm length L_full", 0.0),
    }
    exclusive = (("area", "diameter"),)
    toleranced = ("radius", "diameter", "area", "rest_length", "stiffness", "arm_length")
    metrics = {
        "reach": MetricSpec("reach", "m", "largest tip distance from the base centroid over the box", "box"),
        "lateral_reach": MetricSpec("lateral_reach", "m", "largest tip distance from the axis over the box",
                                    "box"),
        "max_bending": MetricSpec("max_bending", "rad", "largest top-plate tilt"),
        "deployed_length": MetricSpec("deployed_length", "m", "module length, arm inflated"),
        "stowed_length": MetricSpec("stowed_length", "m", "module length, arm folded"),
        "fold_ratio": MetricSpec("fold_ratio", "-", "stowed / deployed length"),
        "axial_stiffness": MetricSpec("axial_stiffness", "N/m", "axial force per tip rise"),
        "beam_stiffness": MetricSpec("beam_stiffness", "N m/rad",
                                     "the model's internal beam moment per top-plate tilt"),
        "mass": MetricSpec("mass", "kg", "mass estimate: bellows, plates, arm"),
        "valve_count": MetricSpec("valve_count", "-", "valves: three bellows and the arm"),
        "stroke_air_volume": MetricSpec("stroke_air_volume", "m^3",
                                        "free air per full stroke (all bellows p_min -> p_max)"),
        "stroke_flow": MetricSpec("stroke_flow", "m^3/s", "free-air flow for a full stroke in stroke_time"),
        "workspace_volume": MetricSpec("workspace_volume", "m^3",
                                       "convex-hull volume of the sampled tip workspace", "report"),
        **_cl_metrics(),
    }
    margins = {"validity_margin": "m^2", "fit_margin": "m", "curl_margin": "rad"}
    settings = {
        "bellows_gap": (0.0, "m", "clearance between neighbouring bellows"),
        "outer_diameter_ratio": (0.05 / 0.0488, "-", "outer over inner bellows diameter"),
        "arm_fold_ratio": (0.2 / 0.442, "-", "folded over deployed straight-arm length"),
        "bellows_areal_density": (1.0, "kg/m^2", "mass per wall area of a bellows slice"),
        "plate_areal_density": (2.0, "kg/m^2", "mass per area of one constraint plate"),
        "arm_linear_density": (0.2, "kg/m", "mass per length of the straight arm"),
        "workspace_samples": (600, "-", "pressure samples of workspace_volume"),
        "atmospheric_pressure": (101325.0, "Pa", "ambient pressure (gauge pressures are relative to it)"),
        "stroke_time": (1.0, "s", "time of one full stroke, for stroke_flow"),
        "dead_volume": (0.0, "m^3", "tubing and fittings volume per bellows"),
    }
    setting_ranges = {
        "outer_diameter_ratio": ((1.0, True), (math.inf, True),
                                 "the outer bellows diameter d_out must exceed the inner one d_in"),
        "arm_fold_ratio": ((0.0, True), (1.0, False),
                           "the folded straight arm is shorter than the deployed one, and longer than 0"),
    }
    # paper 000 publishes tip errors only (23-33 mm with one bellows, < 16 mm with two), and
    # the reach metrics are maxima over the box, which have no robust variant: no preset
    paper_model_error: ClassVar[dict[str, dict[str, float]]] = {}

    @classmethod
    def default_params(cls):
        from softctl.models.foldable import FoldableParams

        return FoldableParams()

    def defaults(self):
        b = self.base
        return {"n_bellows": 3, "n_slices": b.n_slices, "radius": b.side / math.sqrt(3),
                "diameter": b.d_in, "rest_length": b.rest_length, "stiffness": b.stiffness,
                "arm_length": b.arm_length_full}

    def arm_params(self, ints):
        n_b = int(ints.get("n_bellows", 3))
        if n_b != 3:
            raise GeometryError(f"n_bellows = {n_b}: the foldable module has exactly 3 bellows")
        return self.base.replace(n_slices=int(ints.get("n_slices", self.base.n_slices)))

    def n_pressures(self, params) -> int:
        return 3

    def _batch_ops(self):
        return _batch_ops()

    def _view(self, ops, params, values):
        over = {}
        if "radius" in values:
            over["side"] = math.sqrt(3) * values["radius"]
        d = values.get("diameter")
        if "area" in values:
            d = ops.sqrt(4 * values["area"] / math.pi)
        if d is not None:
            over["d_in"] = d
            over["d_out"] = self.opts["outer_diameter_ratio"] * d
        for k in ("rest_length", "stiffness"):
            if k in values:
                over[k] = values[k]
        full = values.get("arm_length", params.arm_length_full)
        over.update(arm_length_full=full, arm_length=full,
                    arm_length_empty=self.opts["arm_fold_ratio"] * full)
        return params.view(**over)

    @classmethod
    def params_set_by(cls, names):
        """``d_out`` and ``arm_length_empty`` always (from ``d_in`` and ``arm_length`` by the
        settings ``outer_diameter_ratio``, ``arm_fold_ratio``); ``side``, ``d_in`` and
        ``arm_length_full`` when the study sets ``radius``, ``diameter`` / ``area`` or
        ``arm_length`` (otherwise the parameter is the variable's default); the mass densities
        (``mass`` takes them from ``[metrics]``)."""
        names = set(names)
        out = {"d_out": "[metrics].outer_diameter_ratio (d_out = ratio d_in)",
               "arm_length_empty": "[metrics].arm_fold_ratio (L_empty = ratio L_full)"}
        # the module's mass metric takes its densities from the settings of the same names
        for k in ("bellows_areal_density", "plate_areal_density", "arm_linear_density"):
            out[k] = f"[metrics].{k} (the mass metric's density)"
        if "radius" in names:
            out["side"] = "[variables].radius (a = sqrt(3) R)"
        for v in ("diameter", "area"):
            if v in names:
                out["d_in"] = f"[variables].{v}" + (" (S = pi d_in^2 / 4)" if v == "area" else "")
        if "arm_length" in names:
            out["arm_length_full"] = "[variables].arm_length (L_full)"
        return out

    def bound_limits(self, ints, lower, upper):
        """The bellows fit (``fit_margin``) and the paper's validity ``D <= a^2`` at the
        pressure corners (``validity_margin``), each for the most favourable bounds."""
        return self._fit_limit(lower) + self._validity_limit(ints, lower, upper)

    def upper_limits(self, ints, lower, upper):
        """Largest meaningful values of the module's variables (class docstring)."""
        p = self.arm_params(ints)
        ratio, gap = self.opts["outer_diameter_ratio"], self.opts["bellows_gap"]
        r_max = self.MAX_RADIUS
        d_max = max(0.0, (math.sqrt(3) * r_max - gap) / ratio)
        fit = (f"three bellows of outer diameter {ratio:.4g} d_in and gap {gap:.4g} m fit in the triangle "
               f"of the largest module radius {r_max:.4g} m only if sqrt(3) R >= d_out + gap")
        out = [("radius", r_max, f"a module of radius R = {r_max:.4g} m (side {math.sqrt(3) * r_max:.4g} m) is "
                                 f"17 times the paper's (a = 0.1 m); wider, its rigid plates outweigh its "
                                 f"slices (the design problem's bound, design.metrics.FoldableDesign)")]
        if "diameter" in upper:
            out.append(("diameter", d_max, fit))
            d_hi = upper["diameter"]
        else:
            out.append(("area", math.pi * d_max ** 2 / 4, fit + " (S = pi d_in^2 / 4)"))
            d_hi = math.sqrt(4 * upper.get("area", math.pi * p.d_in ** 2 / 4) / math.pi)
        out.append(("rest_length", p.slice_height,
                    f"a bellows slice sits in its bending unit of height T = slice_height = {p.slice_height:.4g} m "
                    "(the module is N T + L long; set [params].slice_height for longer slices)"))
        dp = p.p_max - p.p_min
        s_hi = math.pi * d_hi * d_hi / 4
        out.append(("stiffness", p.n_slices * s_hi * dp / self.REPEATABILITY,
                    f"{p.n_slices} slices of area {s_hi:.4g} m^2 over {dp:.4g} Pa stroke the actuator by "
                    f"N S dP / k, below the paper's repeatability of {self.REPEATABILITY * 1e3:.4g} mm "
                    "(paper 000, section 4.2)"))
        out.append(("arm_length", self.MAX_ARM_LENGTH,
                    f"the model's straight arm is rigid and weightless; an inflated arm of "
                    f"{self.MAX_ARM_LENGTH:.4g} m (4.5 times the paper's 0.442 m) already sags 400 times as "
                    "much under its own weight (~ L^4)"))
        return out

    def _smallest_diameter(self, lower):
        if "diameter" in lower:
            return lower["diameter"]
        if "area" in lower:
            return math.sqrt(4 * lower["area"] / math.pi)
        return self.base.d_in

    def _fit_limit(self, lower):
        d_out = self.opts["outer_diameter_ratio"] * self._smallest_diameter(lower)
        gap = self.opts["bellows_gap"]
        need = (d_out + gap) / math.sqrt(3)
        return [("radius", need, f"three bellows of outer diameter {d_out:.4g} m (the smallest the "
                                 f"bounds allow) and gap {gap:.4g} m fit in the triangle of side "
                                 f"a = sqrt(3) R only if a >= d_out + gap")]

    def _validity_limit(self, ints, lower, upper):
        params = self.arm_params(ints)
        d = self._smallest_diameter(lower)
        k = upper.get("stiffness", params.stiffness)
        # one bellows at p_max, the others at p_min: D = 4/3 dL^2 (MODELS.md), the largest D
        dl = (params.p_max - params.p_min) * (math.pi * d * d / 4) / k
        need = 2 * dl / 3
        return [("radius", need, f"one bellows at p_max = {params.p_max:.4g} Pa elongates a slice by "
                                 f"dL = {dl:.4g} m (inner diameter {d:.4g} m, stiffness {k:.4g} N/m: "
                                 f"the most favourable bounds); the model is valid only for "
                                 f"dL/a <= sqrt(3)/2 (paper 000, D <= a^2), a = sqrt(3) R")]

    def _corners(self, params):
        lo, hi = params.p_min, params.p_max
        return [[hi if (c >> i) & 1 else lo for i in range(3)] for c in range(8)]

    def _box_corners(self, params):
        return [np.array([float((c >> i) & 1) for i in range(3)]) for c in range(8)]

    def _common(self, ops, ints, values):
        from softctl.models.foldable import foldable_equations

        self.check_names(ints, values)
        params = self.arm_params(ints)
        pv = self._view(ops, params, values)
        lo, hi = params.p_min, params.p_max
        eq_ops = _batch_ops() if ops.name == "numpy" else ops
        poses = [foldable_equations(eq_ops, P, pv) for P in self._corners(params)]
        fmax, fmin = _reduce_max(ops), _reduce_min(ops)
        n = params.n_slices
        bent = poses[1:7]
        out = {
            "max_bending": ops.sqrt(fmax([q["bend"][0] ** 2 + q["bend"][1] ** 2 for q in bent])),
            "deployed_length": n * pv.slice_height + pv.arm_length_full,
            "stowed_length": n * pv.slice_height + pv.arm_length_empty,
        }
        out["fold_ratio"] = out["stowed_length"] / out["deployed_length"]
        s_area = math.pi * pv.d_in * pv.d_in / 4
        out["axial_stiffness"] = 3 * s_area * (hi - lo) / (poses[7]["tip"][2] - poses[0]["tip"][2])
        one = poses[1]    # bellows 1 alone at p_max
        moment = one["lateral_force"][1] * (pv.rest_length + one["elongations"][1])
        out["beam_stiffness"] = moment / ops.sqrt(one["bend"][0] ** 2 + one["bend"][1] ** 2)
        a = pv.side
        out["mass"] = (3 * n * self.opts["bellows_areal_density"] * math.pi * pv.d_out * pv.rest_length
                       + (n + 1) * self.opts["plate_areal_density"] * (math.sqrt(3) / 4) * (a + pv.d_out) ** 2
                       + self.opts["arm_linear_density"] * pv.arm_length_full)
        out["valve_count"] = 4.0 + 0 * pv.side
        vol = [sum(n * s_area * (pv.rest_length + d) + self.opts["dead_volume"] for d in q["elongations"])
               for q in (poses[0], poses[7])]
        out["stroke_air_volume"] = _free_air(vol[0], vol[1], lo, hi, self.opts["atmospheric_pressure"])
        out["stroke_flow"] = out["stroke_air_volume"] / self.opts["stroke_time"]
        out["validity_margin"] = fmin([q["margin"] for q in poses])
        out["fit_margin"] = a - (pv.d_out + self.opts["bellows_gap"])
        out["curl_margin"] = 2 * math.pi - out["max_bending"]
        return out, (params, pv, poses)

    def _box_value(self, ops, params, pv, name, P):
        from softctl.models.foldable import foldable_equations

        t = foldable_equations(ops, P, pv)["tip"]
        sq = t[0] ** 2 + t[1] ** 2 + (t[2] ** 2 if name == "reach" else 0)
        return ops.sqrt(sq)

    def _numeric(self, ints, vals, batch):
        """Designs outside the model's validity get NaN metrics and a negative
        ``validity_margin``."""
        out, _ = self._common(NUMPY, ints, vals)
        return out

    def symbolic(self, ints, values):
        """CasADi expressions of the closed-form metrics and margins (box metrics:
        :meth:`box_value`)."""
        out, _ = self._common(CASADI, ints, values)
        return out

    def model(self, ints, values):
        from softctl.models.foldable import FoldableModule

        params = self.arm_params(ints)
        v = {k: float(x) for k, x in values.items()}
        pv = self._view(NUMPY, params, v)
        fields = ("side", "d_in", "d_out", "rest_length", "stiffness", "arm_length_full",
                  "arm_length", "arm_length_empty")
        over = {k: float(getattr(pv, k)) for k in fields}
        # arm_length_full first: the model checks arm_length <= arm_length_full
        return FoldableModule(params.replace(arm_length=0.0).replace(**over))

    def workspace(self, ints, values, samples=None, seed=0):
        n = int(samples if samples is not None else self.opts["workspace_samples"])
        return self.model(ints, values).sample_workspace(samples=n, seed=seed)


def _reduce_min(ops):
    def fmin(items):
        items = list(items)
        m = items[0]
        for x in items[1:]:
            m = ops.fmin(m, x)
        return m
    return fmin


def _reduce_max(ops):
    def fmax(items):
        items = list(items)
        m = items[0]
        for x in items[1:]:
            m = ops.fmax(m, x)
        return m
    return fmax


def workspace_volume(ws) -> float:
    """Convex-hull volume (m^3) of a sampled workspace; 0 for a degenerate (flat) one."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(ws.tips).volume)
    except (QhullError, ValueError):
        return 0.0


#: model name -> design problem class
PROBLEMS: dict[str, type[DesignProblem]] = {"extensa": ExtensaDesign, "foldable": FoldableDesign}


def problem_class(model: str) -> type[DesignProblem]:
    from softctl.errors import UnknownNameError

    try:
        return PROBLEMS[model]
    except KeyError:
        raise UnknownNameError(f"no design problem for model {model!r}; "
                               f"allowed: {', '.join(PROBLEMS)}") from None


# the chain of identical modules builds on the foldable problem above and registers itself
# in PROBLEMS; importing the module (not a name from it) works whichever is imported first
from . import chain  # noqa: E402,F401
