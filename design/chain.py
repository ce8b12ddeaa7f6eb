"""Design problem of a chain of identical foldable modules (model ``chain``, issue 15).

The foldable paper's next step is "a soft manipulator composed of three pneumatic
modules"; how many modules, and how long an arm each, is a trade between how far the arm
reaches, how small it stows and how much it sags under its own weight. This problem
builds the chain of :class:`softctl.models.chain.ChainParams` from ``n_segments``
identical foldable modules (each with its straight arm deployed, as the paper's module
and ``examples/chains/foldable_three.toml``) and evaluates every metric on the chain's
own equilibrium (:func:`softctl.models.chain.equilibrium.chain_equations`: numbers for
batches of designs, CasADi with exact second derivatives for the NLP, one definition).

Variables: ``n_segments`` (integer, >= 1) and those of the single module
(:class:`design.metrics.FoldableDesign`: ``n_slices``, ``radius``, ``diameter`` or
``area``, ``rest_length``, ``stiffness``, ``arm_length``), the same for every module.
The masses are the chain's estimate from the module geometry
(:func:`softctl.models.foldable.module_masses`, the densities of the module's
parameters, ``[params]`` in a study).

Metrics (SI):

* ``reach`` (m): base-to-tip distance of the weightless chain with every bellows at
  ``p_max``: the modules stand straight and as long as they get, so this is the length
  the arm reaches along its axis (``n_segments`` times the single module's tip height
  there: the chain of weightless modules is the product of the single modules' poses);
* ``deployed_length`` / ``stowed_length`` (m): ``n_segments`` times the single module's
  unpressurised length with the arm inflated / folded (stacked modules; the foldable
  problem's definitions);
* ``tip_sag`` (m): the chain mounted horizontally (``orientation = "horizontal"``: the
  base axis along the world's x) with gravity ``gravity`` and ``payload`` kg at the tip,
  every bellows at ``sag_pressure``: how far the tip hangs below the weightless chain's
  tip (world vertical);
* ``tip_deflection`` (m): the distance between the loaded and the weightless tip of that
  pose (the sag plus the pull back toward the wall);
* ``mass`` (kg): the chain's own mass (every module's base, top and arm masses);
* ``valve_count`` (-): four per module (three bellows and the arm).

Margins: ``validity_margin`` (m^2): the smallest foldable validity margin (``a^2 - D``)
of every module at the loaded sag pose and at the reach pose (the chain's ``limits``
rows), and of the module over its whole pressure box (weightless, the corners: the foldable
problem's ``validity_margin``; a module that leaves the model's validity with one bellows at
``p_max`` cannot be driven); ``slice_length_margin`` (m): the shortest bellows slice ``L_i = L0 + dL_i`` of every
module at the loaded sag pose, which the chain's weight compresses (the model needs
``L_i > 0``: a wide, heavy module crushes its slices, and such a design gets NaN
loaded-pose metrics, never a sag); ``fit_margin`` (m): the single module's bellows
clearance; ``curl_margin`` (rad): a full turn less the module's largest top-plate tilt over
its pressure box (the foldable problem's curl limit: past a full turn the slices pass through
one another); ``mass_margin`` (kg): the chain model's bound on one module's mass
(:data:`softctl.models.chain.params.MASS_MAX`, 50 kg) less the module's mass (a wide module of
many slices can weigh more: the chain model refuses such a module, so no design may have one). The variables' meaningful ranges are the single module's
(:meth:`design.metrics.FoldableDesign.upper_limits`: e.g. a radius of at most 1 m).

Chain length (decision): ``n_segments`` <= :data:`MAX_SEGMENTS` = 8. Measured on the
project's shared two-core machine (the shipped study's modules, one combination, serial, two
grid points and one to twelve NLPs): a study of one combination took 0.4 s with one segment,
0.8 s with 2, 2.5-3 s with 3-4, 4-11 s with 5-6, 7.6 s with 8, 11-13 s with 12 and 17 s with
16; almost all of it is building the combination's NLP (the chain's equilibrium in CasADi
with exact second derivatives, about :data:`NLP_SECONDS_PER_SEGMENT` s per segment, paid again
by every stage and worker that solves NLPs of the combination), while a sampled design costs
0.7 ms up to two segments and 15-65 ms from four (the equilibrium's Newton iterations). The
paper's arm has three modules; eight leaves room for more than twice that at under ten seconds
per combination and stage, where twelve segments took 20 s for three designs in review. A
study listing a larger count is refused up front (exit status 2) naming the value and the
limit.
"""
from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from softctl.backend import CASADI, NUMPY
from softctl.models.chain.params import MASS_MAX

from .metrics import (PROBLEMS, DesignProblem, FoldableDesign, MetricSpec, VariableSpec, _batch_ops, _reduce_max,
                      _reduce_min)

#: most modules of a chain design (decision: module docstring, "Chain length")
MAX_SEGMENTS = 8
#: measured time to build one combination's NLP, per segment, s (module docstring)
NLP_SECONDS_PER_SEGMENT = 0.9


class ChainDesign(DesignProblem):
    """Chain of ``n_segments`` identical foldable modules (module docstring)."""

    model_name = "chain"
    variables = {
        "n_segments": VariableSpec("n_segments", "int", "-", "number of identical modules in the chain (>= 1)", 1),
        **FoldableDesign.variables,
    }
    exclusive = FoldableDesign.exclusive
    toleranced = FoldableDesign.toleranced
    metrics = {
        "reach": MetricSpec("reach", "m", "tip distance of the straight weightless chain, every bellows at p_max"),
        "deployed_length": MetricSpec("deployed_length", "m", "stacked modules' length, arms inflated"),
        "stowed_length": MetricSpec("stowed_length", "m", "stacked modules' length, arms folded"),
        "tip_sag": MetricSpec("tip_sag", "m", "tip drop under own weight and payload, mounted horizontally"),
        "tip_deflection": MetricSpec("tip_deflection", "m", "loaded minus weightless tip distance, horizontal"),
        "mass": MetricSpec("mass", "kg", "the chain's own mass estimate"),
        "valve_count": MetricSpec("valve_count", "-", "four valves per module"),
    }
    margins = {"validity_margin": "m^2", "slice_length_margin": "m", "fit_margin": "m", "curl_margin": "rad",
               "mass_margin": "kg"}
    settings = {
        "payload": (0.0, "kg", "payload at the chain's tip in the sag pose"),
        "gravity": (9.81, "m/s^2", "gravitational acceleration of the sag pose"),
        "sag_pressure": (0.0, "Pa", "pressure of every bellows in the sag pose"),
        "bellows_gap": (0.0, "m", "clearance between neighbouring bellows"),
        "outer_diameter_ratio": (0.05 / 0.0488, "-", "outer over inner bellows diameter"),
        "arm_fold_ratio": (0.2 / 0.442, "-", "folded over deployed straight-arm length"),
    }
    paper_model_error: ClassVar[dict[str, dict[str, float]]] = {}

    @classmethod
    def params_set_by(cls, names):
        """As the single module's (:meth:`FoldableDesign.params_set_by`), but the chain's
        masses take the module's densities from ``[params]`` (the chain model's own
        estimate; the chain has no density settings)."""
        return {k: v for k, v in FoldableDesign.params_set_by(names).items() if not k.endswith("_density")}

    def __init__(self, base_params, settings: dict[str, float] | None = None):
        from softctl.errors import LimitError

        super().__init__(base_params, settings)
        sp = float(self.opts["sag_pressure"])
        lo, hi = float(base_params.p_min), float(base_params.p_max)
        if not lo <= sp <= hi:      # the sag pose must be a pose the module can be driven to
            raise LimitError(f"sag_pressure = {sp:.6g} Pa is outside the pressure limits "
                             f"[p_min, p_max] = [{lo:.6g}, {hi:.6g}] Pa of the module")
        # the single module's view of the design variables (diameter, arm lengths, side)
        self._module = FoldableDesign(base_params, {k: self.opts[k] for k in
                                                    ("bellows_gap", "outer_diameter_ratio", "arm_fold_ratio")})

    @classmethod
    def default_params(cls):
        from softctl.models.foldable import FoldableParams

        return FoldableParams()

    def defaults(self):
        return {"n_segments": 3, **self._module.defaults()}

    def arm_params(self, ints):
        """The module's parameters (every module the same); ``n_segments`` checked."""
        n = int(ints.get("n_segments", 3))
        if n < 1:
            from softctl.errors import GeometryError

            raise GeometryError(f"n_segments = {n}: a chain has at least one module")
        if n > MAX_SEGMENTS:
            from softctl.errors import LimitError

            raise LimitError(f"n_segments = {n} is above the limit {MAX_SEGMENTS} of a chain design: building "
                             f"a combination's NLP (the chain's equilibrium with exact second derivatives) "
                             f"takes about {NLP_SECONDS_PER_SEGMENT:g} s per segment and stage ({MAX_SEGMENTS} "
                             f"segments: {MAX_SEGMENTS * NLP_SECONDS_PER_SEGMENT:.2g} s); the paper's arm has "
                             f"three modules")
        return self._module.arm_params({k: v for k, v in ints.items() if k != "n_segments"})

    def n_pressures(self, params) -> int:
        return 3

    def bound_limits(self, ints, lower, upper):
        """The module's bellows fit (``fit_margin``) and its validity over its pressure box
        (``validity_margin``), as the foldable problem's; the crushing of slices under the
        chain's weight (``slice_length_margin``) is not monotone in the radius (bellows
        mass ~ 1/R, plate mass ~ R), so it is checked per design, not on the bounds."""
        module_ints = {k: v for k, v in ints.items() if k != "n_segments"}
        self.arm_params(ints)
        return self._module._fit_limit(lower) + self._module._validity_limit(module_ints, lower, upper)

    def upper_limits(self, ints, lower, upper):
        """The module's meaningful ranges (:meth:`design.metrics.FoldableDesign.upper_limits`)."""
        self.arm_params(ints)
        return self._module.upper_limits({k: v for k, v in ints.items() if k != "n_segments"}, lower, upper)

    def chain_params(self, ints, module=None):
        """:class:`~softctl.models.chain.ChainParams` of the sag pose: ``n_segments`` modules
        ``module`` (default :meth:`arm_params`), horizontal, with the settings' gravity and
        payload."""
        from softctl.models.chain import ChainParams, Segment

        module = self.arm_params(ints) if module is None else module
        n = int(ints.get("n_segments", 3))
        return ChainParams(segments=(Segment("foldable", module),) * n, orientation="horizontal",
                           gravity=float(self.opts["gravity"]), payload=float(self.opts["payload"]))

    def _chain_view(self, ops, ints, values):
        params = self.arm_params(ints)
        one = self._module._view(ops, params, values)
        names = ("side", "d_in", "d_out", "rest_length", "stiffness", "arm_length_full", "arm_length",
                 "arm_length_empty")
        over = {n: getattr(one, n) for n in names}
        cp = self.chain_params(ints, params)
        pv = cp.view(**{f"s{i + 1}.{k}": v for i in range(len(cp.segments)) for k, v in over.items()})
        return cp, pv, one

    def _common(self, ops, ints, values):
        from softctl.models.chain.equilibrium import chain_equations
        from softctl.models.foldable import foldable_equations

        self.check_names(ints, values)
        cp, pv, one = self._chain_view(ops, ints, values)
        n = len(cp.segments)
        p = cp.segments[0].params
        numeric = ops.name == "numpy"
        kw = {"unconverged": "nan"} if numeric else {"derivatives": "unrolled"}
        eq = NUMPY if numeric else CASADI
        # the reach pose without any weight: gravity 0 in the same view
        pv0 = _weightless(pv)
        straight = chain_equations(eq, [p.p_max] * (3 * n), pv0, payload=0.0, **kw)
        P = [float(self.opts["sag_pressure"])] * (3 * n)
        loaded = chain_equations(eq, P, pv, **kw)
        free = chain_equations(eq, P, pv0, payload=0.0, **kw)
        d = [loaded["tip"][i] - free["tip"][i] for i in range(3)]
        down = pv.down
        out = {
            "reach": ops.sqrt(sum(x * x for x in straight["tip"])),
            "deployed_length": n * (p.n_slices * one.slice_height + one.arm_length_full),
            "stowed_length": n * (p.n_slices * one.slice_height + one.arm_length_empty),
            "tip_sag": sum(d[i] * down[i] for i in range(3)),
            "tip_deflection": ops.sqrt(sum(x * x for x in d)),
            "valve_count": 4.0 * n + 0 * one.side,
        }
        masses = [sum(s.masses.values()) for s in pv.segments]
        out["mass"] = sum(masses)
        # the chain model's bound on one module's mass (every module is the same): a heavier
        # one is refused by softctl.models.chain (a unit slip there), so no design may have one
        out["mass_margin"] = MASS_MAX - masses[0]
        rows = list(loaded.get("limits", [])) + list(straight.get("limits", []))
        # the module driven over its whole pressure box (weightless, as the foldable problem:
        # D is convex in the pressures, so the corners bound it): a chain of modules that
        # leave the model's validity at one bellows at p_max cannot be driven
        eq_ops = _batch_ops() if numeric else ops
        corners = [foldable_equations(eq_ops, P, one) for P in self._module._corners(p)]
        box = [q["margin"] for q in corners]
        # the module's curl over its box (the foldable problem's curl_margin): past a full
        # turn of top-plate tilt its slices pass through one another
        tilt = ops.sqrt(_reduce_max(ops)([q["bend"][0] ** 2 + q["bend"][1] ** 2 for q in corners[1:7]]))
        out["curl_margin"] = 2 * math.pi - tilt
        out["validity_margin"] = _reduce_min(ops)(rows + box)
        out["slice_length_margin"] = _reduce_min(ops)(
            [x for i in range(n) for x in loaded[f"s{i + 1}.slice_lengths"]])
        if numeric and rows:
            # a crushed loaded pose has NaN rows (chain_equations): the slice margin says why,
            # the validity is that of the reach pose (not "no equilibrium")
            crushed = np.asarray(out["slice_length_margin"]) <= 0
            out["validity_margin"] = np.where(crushed, _reduce_min(ops)(list(straight["limits"]) + box),
                                              out["validity_margin"])
        out["fit_margin"] = one.side - (one.d_out + self.opts["bellows_gap"])
        return out

    def _numeric(self, ints, vals, batch):
        """Designs without an equilibrium (or outside the module's validity: ``D > a^2``, a
        slice crushed) get NaN loaded-pose metrics and a failing margin."""
        return self._common(NUMPY, ints, vals)

    def symbolic(self, ints, values):
        return self._common(CASADI, ints, values)

    def model(self, ints, values):
        """The :class:`~softctl.models.chain.Chain` of one design (horizontal, the settings'
        gravity and payload)."""
        from softctl.models.chain import Chain

        module = self._module.model({k: v for k, v in ints.items() if k != "n_segments"}, values).params
        return Chain(self.chain_params(ints, module))

    def workspace(self, ints, values, samples=None, seed=0):
        return self.model(ints, values).sample_workspace(samples=int(samples or 600), seed=seed)


PROBLEMS["chain"] = ChainDesign


def _weightless(pv):
    """The chain view ``pv`` without gravity (the weightless reference pose)."""
    from types import SimpleNamespace

    return SimpleNamespace(**{**vars(pv), "gravity": 0.0})
