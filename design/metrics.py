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
* its metrics with unit and direction (:attr:`DesignProblem.metrics`),
* its built-in constraint margins (:attr:`DesignProblem.margins`; a design is
  feasible when every margin is >= 0),
* tunable settings of the metric definitions (:attr:`DesignProblem.settings`),

and evaluates them with :meth:`DesignProblem.numeric` (numpy, batched) and
:meth:`DesignProblem.symbolic` (CasADi). Problems: :class:`ExtensaDesign` (below) and
:class:`FoldableDesign` (see its docstring).

ExtenSA-type bellows arm (:class:`ExtensaDesign`)
-------------------------------------------------
``n`` bellows on a circle of radius ``R``; pressures in ``[p_min, p_max]``
(the model's pressure limits; every metric is evaluated inside them only).

* ``max_bending`` (rad): the largest bending angle over the pressure box. The
  bend vector is linear in the pressures, so its norm is largest at a corner of
  the box, and the largest corners are half-plane splits: a contiguous arc of
  ``k`` bellows at ``p_max``, the others at ``p_min``. By the rotational symmetry
  of evenly spaced bellows, the arcs starting at bellows 0 with ``k = 0 .. n``
  cover every case; the model is evaluated at these ``n + 1`` *corner poses*.
* ``length_min`` / ``length_max`` (m): centreline length with all bellows at
  ``p_min`` / ``p_max``.
* ``reach`` (m): largest base-to-tip distance over the corner poses;
  ``lateral_reach`` (m): largest distance of the tip from the arm axis over them.
* ``payload_capacity`` (kg): the largest payload hanging from the end plate that
  keeps the bending loss ``1 - alpha'/alpha`` under ``payload_loss`` at the
  maximum-bend corner poses (both ties ``k = floor(n/2)`` and ``ceil(n/2)`` for
  odd ``n``; the smaller capacity counts). ``alpha'`` comes from the model's exact
  eq. 19 (``payload_model="exact"``); the capacity is a 1-D root find on top of
  it (bracketed Illinois regula falsi, batched). In the NLP the payload is a decision
  variable ``m`` with the smooth constraints ``|b'(m)|^2 >= (1 - loss)^2 |b(0)|^2``
  at those poses, so maximising ``m`` gives the same capacity with exact gradients.
* ``payload_capacity_approx`` (kg): the same with the paper's approximation eqs. 20-21
  (``payload_model="approx"``), reported beside the exact value so that the
  approximation's error is visible per design (eq. 20 ignores that the moment arm
  ``l (1 - cos a)/a^2`` shrinks below ``l/2`` at large bending, so it underestimates the
  capacity there); report-only, not for the NLP.
* ``axial_stiffness`` (N/m): payload weight over the elongation it causes at the
  straight pose (all bellows at ``p_min``), from the exact loaded model with a
  1 kg probe (the elongation is exactly linear in the payload there: ``N k``).
* ``bending_stiffness`` (N m/rad): a unit bending moment over the bending angle
  it adds at the maximum-bend pose, from the corrected eq. 17
  (:func:`softctl.models.extensa.solve_wrench`); equals ``N k R^2 / 2``.
* ``mass`` (kg): ``n sigma_b pi d_out l0 + 2 sigma_p pi (R + d_out/2)^2``: bellows
  walls (areal density ``sigma_b``, cylinder of the outer diameter and rest length)
  and two end plates of radius ``R + d_out/2`` (areal density ``sigma_p``). With the
  default densities (2.0 kg/m^2 each) the ExtenSA defaults give 0.81 kg, Table I's
  800 g.
* ``workspace_volume`` (m^3): volume of the convex hull of the model's sampled
  tip workspace (``softctl`` ``sample_workspace``, seeded). The workspace is not
  convex, so this is an upper bound; it is reported for the Pareto designs only
  (sampling per design is not vectorised and has no gradient).

Margins (feasible when >= 0):

* ``fit_margin`` (m): bellows fit around the circle without overlap:
  ``2 R sin(pi/n) - (d_out + gap)``, the chord between neighbouring bellows axes
  minus the outer diameter plus the clearance. ``d_out = ratio * sqrt(4 A / pi)``:
  the diameter of the effective area ``A = pi d^2 / 4`` times ``outer_diameter_ratio``.
* ``length_min_margin = l(all p_min) - length_min`` and
  ``length_max_margin = length_max - l(all p_max)``: the pressure limits never
  drive the arm beyond its mechanical length limits (the model's ``length_min``
  and ``length_max``; a study overrides them in ``[params]``).
* ``curl_margin = pi - max_bending`` (rad): beyond half a turn the constant-curvature
  arc curls back through the base and eq. 19 has several solutions (checked against
  the full force balance :func:`softctl.models.extensa.equilibrium`: the capacity
  agrees to 1e-15 below 180 deg and not beyond), so such designs are infeasible.
* Pressure limits: every metric is evaluated at pressures inside
  ``[p_min, p_max]`` only, so no design is credited with a pose it cannot reach.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from softctl.backend import CASADI, NUMPY
from softctl.errors import GeometryError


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
    """A metric: unit, description, and whether the NLP can use it (has a CasADi form)."""

    name: str
    unit: str
    doc: str
    nlp: bool = True


class DesignProblem:
    """Base of the model-specific design problems (see the module docstring)."""

    model: ClassVar[str] = ""
    variables: ClassVar[dict[str, VariableSpec]] = {}
    metrics: ClassVar[dict[str, MetricSpec]] = {}
    margins: ClassVar[dict[str, str]] = {}
    settings: ClassVar[dict[str, tuple[float, str, str]]] = {}
    #: variables that are alternatives of one another (at most one may be given)
    exclusive: ClassVar[tuple[tuple[str, ...], ...]] = ()

    def __init__(self, base_params, settings: dict[str, float] | None = None):
        from softctl.errors import ParameterError

        self.base = base_params
        self.opts = {k: v[0] for k, v in self.settings.items()}
        bad = sorted(set(settings or {}) - set(self.opts))
        if bad:
            raise ParameterError(f"unknown setting {bad[0]!r} of {type(self).__name__}; "
                                 f"allowed: {', '.join(self.settings)}")
        self.opts.update(settings or {})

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


# --------------------------------------------------------------------------------------
# ExtenSA-type bellows arm
# --------------------------------------------------------------------------------------

class ExtensaDesign(DesignProblem):
    """Design problem of the ExtenSA-type bellows arm (model ``extensa``)."""

    model = "extensa"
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
    metrics = {
        "max_bending": MetricSpec("max_bending", "rad", "largest bending angle at the pressure limits"),
        "payload_capacity": MetricSpec("payload_capacity", "kg",
                                       "largest hanging payload with bending loss <= payload_loss"),
        "payload_capacity_approx": MetricSpec(
            "payload_capacity_approx", "kg", "payload_capacity with the eq. 20 approximation", nlp=False),
        "reach": MetricSpec("reach", "m", "largest base-to-tip distance over the corner poses"),
        "lateral_reach": MetricSpec("lateral_reach", "m", "largest tip distance from the axis"),
        "length_min": MetricSpec("length_min", "m", "length with all bellows at p_min"),
        "length_max": MetricSpec("length_max", "m", "length with all bellows at p_max"),
        "axial_stiffness": MetricSpec("axial_stiffness", "N/m", "payload weight per elongation"),
        "bending_stiffness": MetricSpec("bending_stiffness", "N m/rad", "moment per bending angle"),
        "mass": MetricSpec("mass", "kg", "mass estimate: bellows walls and two end plates"),
        "workspace_volume": MetricSpec("workspace_volume", "m^3",
                                       "convex-hull volume of the sampled tip workspace", nlp=False),
    }
    margins = {
        "fit_margin": "m",
        "curl_margin": "rad",
        "length_min_margin": "m",
        "length_max_margin": "m",
    }
    settings = {
        "payload_loss": (0.10, "-", "bending loss threshold of payload_capacity (0 < loss < 1)"),
        "bellows_gap": (0.0, "m", "clearance between neighbouring bellows"),
        "outer_diameter_ratio": (1.0, "-", "outer diameter of a bellows over its effective diameter"),
        "bellows_areal_density": (2.0, "kg/m^2", "mass per wall area of a bellows"),
        "plate_areal_density": (2.0, "kg/m^2", "mass per area of one end plate"),
        "workspace_samples": (600, "-", "pressure samples of workspace_volume"),
    }

    @classmethod
    def default_params(cls):
        from softctl.models.extensa import BellowsArmParams

        return BellowsArmParams()

    def defaults(self):
        b = self.base
        return {"n_bellows": b.n_bellows, "radius": b.radius, "area": b.area,
                "rest_length": b.rest_length, "stiffness": b.stiffness}

    # -- shared helpers -------------------------------------------------------------
    def arm_params(self, ints: dict[str, int]):
        """Model parameters for the integer part of a design (validated by the model)."""
        n = int(ints.get("n_bellows", self.base.n_bellows))
        return self.base.replace(n_bellows=n)

    def _view(self, ops, params, values: dict[str, Any]):
        over = {k: values[k] for k in ("radius", "area", "rest_length", "stiffness") if k in values}
        if "diameter" in values:
            over["area"] = math.pi * values["diameter"] * values["diameter"] / 4
        return params.view(**over)

    def _corner_pressures(self, params) -> list[list[float]]:
        n = params.n_bellows
        return [[params.p_max if i < k else params.p_min for i in range(n)] for k in range(n + 1)]

    def _common(self, ops, ints, values):
        """Everything but the payload capacity: ``(dict of scalar-likes, (params, view, poses))``."""
        from softctl.models.extensa import extensa_equations, solve_wrench

        self.check_names(ints, values)
        params = self.arm_params(ints)
        pv = self._view(ops, params, values)
        n = params.n_bellows
        poses = [extensa_equations(ops, P, pv, payload_model="none")
                 for P in self._corner_pressures(params)]
        fmax = _reduce_max(ops)
        bend2 = [q["bend"][0] ** 2 + q["bend"][1] ** 2 for q in poses]
        tips = [q["tip"] for q in poses]
        out = {
            "max_bending": ops.sqrt(fmax(bend2[1:n])),
            "length_min": poses[0]["length"],
            "length_max": poses[n]["length"],
            "reach": ops.sqrt(fmax([t[0] ** 2 + t[1] ** 2 + t[2] ** 2 for t in tips])),
            "lateral_reach": ops.sqrt(fmax([t[0] ** 2 + t[1] ** 2 for t in tips[1:n]])),
        }
        # Axial stiffness from the exact loaded model at the straight all-p_min pose.
        probe = 1.0
        straight = self._corner_pressures(params)[0]
        loaded = extensa_equations(ops, straight, pv, payload=probe, payload_model="exact")
        out["axial_stiffness"] = probe * pv.gravity / (loaded["length"] - poses[0]["length"])
        # Bending stiffness: extra bending from a unit moment at the max-bend pose (eq. 17).
        k = n // 2
        phi = poses[k]["phi"]
        a1, _, _ = solve_wrench(ops, phi[0], phi[1], phi[2], pv, torque_alpha=1.0)
        a0, _, _ = solve_wrench(ops, phi[0], phi[1], phi[2], pv)
        out["bending_stiffness"] = 1.0 / (a1 - a0)
        d_out = self.opts["outer_diameter_ratio"] * ops.sqrt(4 * pv.area / math.pi)
        out["mass"] = (n * self.opts["bellows_areal_density"] * math.pi * d_out * pv.rest_length
                       + 2 * self.opts["plate_areal_density"] * math.pi * (pv.radius + d_out / 2) ** 2)
        out["fit_margin"] = (2 * pv.radius * math.sin(math.pi / n)
                             - (d_out + self.opts["bellows_gap"]))
        out["curl_margin"] = math.pi - out["max_bending"]
        out["length_min_margin"] = poses[0]["length"] - params.length_min
        out["length_max_margin"] = params.length_max - poses[n]["length"]
        return out, (params, pv, poses)

    def _payload_poses(self, params):
        n = params.n_bellows
        return sorted({n // 2, n - n // 2})

    def _loss_ratio2(self, ops, params, pv, P, payload):
        """``|b'(m)|^2 / |b(0)|^2`` at pressures ``P`` (model, exact eq. 19)."""
        from softctl.models.extensa import extensa_equations

        free = extensa_equations(ops, P, pv, payload_model="none")["bend"]
        load = extensa_equations(ops, P, pv, payload=payload, payload_model="exact")["bend"]
        return (load[0] ** 2 + load[1] ** 2) / (free[0] ** 2 + free[1] ** 2)

    # -- numeric, batched --------------------------------------------------------------
    def numeric(self, ints: dict[str, int], values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Metrics and margins of a batch of designs sharing the integer values ``ints``.

        ``values``: continuous variables, arrays of shape (batch,) (SI units) or floats.
        Returns arrays of shape (batch,) for every metric (except ``workspace_volume``)
        and every margin.
        """
        vals = {k: np.asarray(v, float) for k, v in values.items()}
        batch = max([v.size for v in vals.values()] + [1])
        out, (params, pv, poses) = self._common(NUMPY, ints, vals)
        cap = None
        corners = self._corner_pressures(params)
        approx = None
        for k in self._payload_poses(params):
            c = self._capacity(params, pv, corners[k], poses[k], batch)
            cap = c if cap is None else np.minimum(cap, c)
            c = self._capacity(params, pv, corners[k], poses[k], batch, payload_model="approx")
            approx = c if approx is None else np.minimum(approx, c)
        out["payload_capacity"] = cap
        out["payload_capacity_approx"] = approx
        return {k: np.broadcast_to(np.asarray(v, float), (batch,)).copy() for k, v in out.items()}

    def _capacity(self, params, pv, P, pose, batch, iters: int = 40, payload_model="exact"):
        """Root of ``|b'(m)|^2 / |b(0)|^2 = (1 - loss)^2`` in ``m`` (the ratio decreases with m).

        Bracketed from the eq. 20 estimate (widened until it brackets), then the
        Illinois variant of regula falsi, vectorised over the batch; it stops when every
        design's residual is below 1e-14 or its step below 1e-14 relative (superlinear:
        about ten evaluations).
        """
        from softctl.models.extensa import bending_constant, extensa_equations

        t = self.opts["payload_loss"]
        target = (1 - t) ** 2
        c1 = bending_constant(pv)
        m0 = 2 * c1 * pv.area * pv.radius * t / ((1 - t) * pv.gravity * pose["length"])
        m0 = np.broadcast_to(np.asarray(m0, float), (batch,)).copy()
        b0 = pose["bend"]
        free2 = b0[0] ** 2 + b0[1] ** 2
        # eq. 19 has one solution only below half a turn (see curl_margin); the
        # iteration's stopping test ignores the designs beyond it
        valid = np.broadcast_to(free2 < math.pi ** 2, (batch,))

        def f(m):
            b = extensa_equations(NUMPY, P, pv, payload=m, payload_model=payload_model)["bend"]
            return np.broadcast_to((b[0] ** 2 + b[1] ** 2) / free2 - target, (batch,))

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
    def symbolic(self, ints: dict[str, int], values: dict[str, Any], payload=None) -> dict[str, Any]:
        """CasADi expressions of the metrics and margins for symbolic ``values``.

        ``payload``: a symbol standing for the payload capacity; with it the result
        has ``payload_capacity = payload`` and ``payload_constraints``, a list of
        expressions that must be >= 0 (the loss threshold at each max-bend pose).
        """
        ops = CASADI
        out, (params, pv, _) = self._common(ops, ints, values)
        if payload is not None:
            corners = self._corner_pressures(params)
            target = (1 - self.opts["payload_loss"]) ** 2
            out["payload_capacity"] = payload
            out["payload_constraints"] = [self._loss_ratio2(ops, params, pv, corners[k], payload) - target
                                          for k in self._payload_poses(params)]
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
    (default 0.05/0.0488, Table 1). Metrics over the 8 corners of the pressure box
    ``[p_min, p_max]^3``, from :func:`softctl.models.foldable.foldable_equations`:

    * ``reach`` (m): largest distance of the arm tip from the base centroid (deployed arm);
    * ``lateral_reach`` (m): largest distance of the tip from the module axis (the size of
      the hexagonal workspace of section 3.3; its vertices are corners of the box);
    * ``max_bending`` (rad): largest top-plate tilt ``N theta``;
    * ``deployed_length`` / ``stowed_length`` (m): unpressurised module length with the arm
      inflated / evacuated, ``N T + L_full`` / ``N T + L_empty`` (``T`` = slice height);
      ``fold_ratio`` = stowed / deployed;
    * ``payload_capacity_approx`` (kg): the same with the paper's approximation eqs. 20-21
  (``payload_model="approx"``), reported beside the exact value so that the
  approximation's error is visible per design (eq. 20 ignores that the moment arm
  ``l (1 - cos a)/a^2`` shrinks below ``l/2`` at large bending, so it underestimates the
  capacity there); report-only, not for the NLP.
* ``axial_stiffness`` (N/m): the force ``3 S dP`` of a uniform pressure step over the
      tip's rise, from the model's straight poses at ``p_min`` and ``p_max`` (= 3 k / N);
    * ``bending_stiffness`` (N m/rad): the slice's bending moment ``W = R_2 L_2`` (the
      model's lateral force on bellows B times its length, eq. 12) over the top-plate tilt,
      at the one-bellows corner (= 1 / (1.5 N M), M of eq. 6);
    * ``mass`` (kg): ``3 N sigma_b pi d_out L0 + (N + 1) sigma_p (sqrt(3)/4)(a + d_out)^2
      + lambda_arm L_full``: bellows walls, triangular plates that clear the bellows, and
      the arm. The paper gives no masses; the default densities (1.0 kg/m^2, 2.0 kg/m^2,
      0.2 kg/m) are assumptions for relative comparisons;
    * ``workspace_volume`` (m^3): convex hull of the sampled workspace (Pareto designs only).

    Margins: ``validity_margin = min over the corners of (a^2 - D)`` (m^2, the paper's
    validity condition, the model's ``margin`` output); ``fit_margin = a - (d_out + gap)``
    (m): neighbouring bellows axes are ``a = 2 R sin(pi/3)`` apart, the same formula as the
    bellows arm's with ``n = 3``.
    """

    model = "foldable"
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
    metrics = {
        "reach": MetricSpec("reach", "m", "largest tip distance from the base centroid"),
        "lateral_reach": MetricSpec("lateral_reach", "m", "largest tip distance from the axis"),
        "max_bending": MetricSpec("max_bending", "rad", "largest top-plate tilt"),
        "deployed_length": MetricSpec("deployed_length", "m", "module length, arm inflated"),
        "stowed_length": MetricSpec("stowed_length", "m", "module length, arm folded"),
        "fold_ratio": MetricSpec("fold_ratio", "-", "stowed / deployed length"),
        "axial_stiffness": MetricSpec("axial_stiffness", "N/m", "axial force per tip rise"),
        "bending_stiffness": MetricSpec("bending_stiffness", "N m/rad", "moment per top-plate tilt"),
        "mass": MetricSpec("mass", "kg", "mass estimate: bellows, plates, arm"),
        "workspace_volume": MetricSpec("workspace_volume", "m^3",
                                       "convex-hull volume of the sampled tip workspace", nlp=False),
    }
    margins = {"validity_margin": "m^2", "fit_margin": "m"}
    settings = {
        "bellows_gap": (0.0, "m", "clearance between neighbouring bellows"),
        "outer_diameter_ratio": (0.05 / 0.0488, "-", "outer over inner bellows diameter"),
        "arm_fold_ratio": (0.2 / 0.442, "-", "folded over deployed straight-arm length"),
        "bellows_areal_density": (1.0, "kg/m^2", "mass per wall area of a bellows slice"),
        "plate_areal_density": (2.0, "kg/m^2", "mass per area of one constraint plate"),
        "arm_linear_density": (0.2, "kg/m", "mass per length of the straight arm"),
        "workspace_samples": (600, "-", "pressure samples of workspace_volume"),
    }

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

    def _common(self, ops, ints, values):
        from softctl.models.foldable import foldable_equations

        self.check_names(ints, values)
        params = self.arm_params(ints)
        pv = self._view(ops, params, values)
        lo, hi = params.p_min, params.p_max
        corners = [[hi if (c >> i) & 1 else lo for i in range(3)] for c in range(8)]
        eq_ops = _batch_ops() if ops.name == "numpy" else ops
        poses = [foldable_equations(eq_ops, P, pv) for P in corners]
        fmax, fmin = _reduce_max(ops), _reduce_min(ops)
        n = params.n_slices
        tips = [q["tip"] for q in poses]
        bent = poses[1:7]
        out = {
            "reach": ops.sqrt(fmax([t[0] ** 2 + t[1] ** 2 + t[2] ** 2 for t in tips])),
            "lateral_reach": ops.sqrt(fmax([q["tip"][0] ** 2 + q["tip"][1] ** 2 for q in bent])),
            "max_bending": ops.sqrt(fmax([q["bend"][0] ** 2 + q["bend"][1] ** 2 for q in bent])),
            "deployed_length": n * pv.slice_height + pv.arm_length_full,
            "stowed_length": n * pv.slice_height + pv.arm_length_empty,
        }
        out["fold_ratio"] = out["stowed_length"] / out["deployed_length"]
        s_area = math.pi * pv.d_in * pv.d_in / 4
        out["axial_stiffness"] = 3 * s_area * (hi - lo) / (poses[7]["tip"][2] - poses[0]["tip"][2])
        one = poses[1]    # bellows 1 alone at p_max
        moment = one["lateral_force"][1] * (pv.rest_length + one["elongations"][1])
        out["bending_stiffness"] = moment / ops.sqrt(one["bend"][0] ** 2 + one["bend"][1] ** 2)
        a = pv.side
        out["mass"] = (3 * n * self.opts["bellows_areal_density"] * math.pi * pv.d_out * pv.rest_length
                       + (n + 1) * self.opts["plate_areal_density"] * (math.sqrt(3) / 4) * (a + pv.d_out) ** 2
                       + self.opts["arm_linear_density"] * pv.arm_length_full)
        out["validity_margin"] = fmin([q["margin"] for q in poses])
        out["fit_margin"] = a - (pv.d_out + self.opts["bellows_gap"])
        return out, (params, pv, poses)

    def numeric(self, ints, values):
        """Metrics and margins of a batch of designs (arrays of shape (batch,)); designs
        outside the model's validity get NaN metrics and a negative ``validity_margin``."""
        vals = {k: np.asarray(v, float) for k, v in values.items()}
        batch = max([v.size for v in vals.values()] + [1])
        with np.errstate(invalid="ignore"):
            out, _ = self._common(NUMPY, ints, vals)
        return {k: np.broadcast_to(np.asarray(v, float), (batch,)).copy() for k, v in out.items()}

    def symbolic(self, ints, values, payload=None):
        """CasADi expressions of the metrics and margins (no payload metric here)."""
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
