"""Fit model parameters (and the output correction) to a logged run, and judge the result.

Residuals are weighted by ``length_std`` (m), ``angle_std`` (rad) and ``tip_std`` (m)
and minimised with ``scipy.optimize.least_squares`` (trust region reflective, bounds
> 0 for positive parameters), with the exact Jacobian w.r.t. the fitted parameters
from the CasADi model (``casadi_function(..., symbolic=[names])``). The angles are
compared as the bend vector ``alpha (cos beta, sin beta)`` (beta is undefined when
straight).

With the output correction (``correction=True``, :mod:`~.correction`) the parameters
and the correction are fitted jointly by variable projection: for every parameter
value the correction is the linear least-squares one (on its candidate terms), and the
parameters minimise what is left. Fitted jointly with the correction, the spring rate
from a length log is the bellows' mean spring rate (the payload pulls the length by
``m g cos(alpha) / sum k_i``); the bend's payload response weighs the bellows by
direction, so with IMU data it is a direction-averaged value instead (within the
offsets' spread). Parameters that only scale or shift the unloaded pose (A, l0, R for
ExtenSA) are absorbed by the correction and refused as not identifiable.

Significance (:mod:`~.stats`): standard errors are autocorrelation-consistent
(Newey-West); the parameters' change from their start values enters only when it is
significant jointly (Wald test at the Bonferroni-corrected 1 % level over all the
calibration's tests), else every parameter keeps its start value; correction terms
are chosen one by one (backward elimination). The result lists what was kept and
dropped, each parameter's t and the correlations.

Identifiability (ExtenSA): without a payload, area A and spring rate k enter the
unloaded model only as ``A/k`` (eq. 18), so they cannot both be fitted from an
unloaded run; a log with a known payload separates them through ``m g/(N k)``
(eq. 21). A parameter with no effect on the logged outputs (``gravity`` without a
payload), a rank-deficient fit, non-finite model outputs and a fit that does not
converge raise :class:`~softctl.errors.ParameterError` naming the cause; a log that
excites nothing raises :class:`NotExcited`.

Plausibility (issue 12): a result is *flagged* (and refused for ``--out`` without
``--force``) when a fitted parameter sits at its bound, lies outside a factor
``PLAUSIBLE_FACTOR`` = 2 of its start value (the start values are the datasheet or
nominal values a real arm is within), its standard error exceeds ``UNDETERMINED`` =
25 % of its value (the log does not determine it; the report names the parameter it
is most correlated with), or a correction reaches more than
``CORRECTION_LIMIT`` = 25 % of the nominal model's own span of that output over the
pressure limits. It is also refused when held-out validation fails (:mod:`~.validation`).

Chains (:class:`~softctl.models.chain.Chain`): the same fit over the chain's float
parameters, named as :meth:`ChainParams.float_fields` names them (``s2.stiffness``,
segment 2 counted from 1 at the base; ``s2.k`` etc. with the :data:`ALIASES`), on the
outputs its sensors measure (``s<k>.length``, ``s<k>.bend``, ``tip``: the log columns of
:mod:`~.log`), with the same weights per kind of output. There is no output correction for
a chain (refused), and the result is written into a copy of the chain file
(:meth:`CalibrationResult.toml` with ``source``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, ParameterError
from . import stats
from .correction import (CORRECTABLE, CalibratedBellowsArm, OutputCorrection, candidate_terms,
                         fit_correction, regressors)
from .excitation import ExcitationReport, excitation
from .validation import (ValidationReport, measured_outputs, output_dim, output_kind, output_rms,
                         split_blocks)
from .validation import validate as validate_models

#: short names accepted by ``--fit`` for parameter fields
ALIASES = {"A": "area", "k": "stiffness", "l0": "rest_length", "R": "radius", "g": "gravity"}
#: what a parameter needs in the log to be determined (ExtenSA names)
NEEDS = {
    "area": "the pressures of all bellows together (pattern mean) to vary, and a length or tip measurement",
    "rest_length": "a length or tip measurement",
    "stiffness": "a known payload in part of the log (--known-payload, a payload column or --payload)",
    "gravity": "a known payload in part of the log",
    "radius": "bending (patterns cos1/sin1) and a bend (alpha/beta) or tip measurement",
}
PLAUSIBLE_FACTOR = 2.0
UNDETERMINED = 0.25
CORRECTION_LIMIT = 0.25
_COLUMN_LABELS = {"length": ["length"], "bend": ["bx", "by"], "tip": ["tx", "ty", "tz"]}


class NotExcited(ParameterError):
    """The log does not excite what the calibration needs; the message names what is missing."""


class CalibrationRefused(InputError):
    """A calibration that failed validation or is implausible was not written (``force`` writes it)."""


def _segment_parts(name: str) -> tuple[str, str]:
    """``("s2.", "stiffness")`` for a chain's segment-qualified name, ``("", name)`` otherwise."""
    seg, dot, rest = name.partition(".")
    if dot and seg[:1] == "s" and seg[1:].isdigit():
        return seg + ".", rest
    return "", name


def _all_names(p) -> list[str]:
    """Every parameter name of ``p`` (real-valued or not): its fields, for a chain the
    segment-qualified rows of :meth:`describe`."""
    return list(dict.fromkeys([f.name for f in dataclasses.fields(p)] + [r["name"] for r in p.describe()]))


def resolve_names(model, names) -> list[str]:
    """Parameter names for ``names`` (names or :data:`ALIASES`; a chain's ``s<k>.<name>``,
    segment k 1-based, takes the aliases too: ``s2.k`` is ``s2.stiffness``); float parameters only."""
    p = model.params
    fields = set(_all_names(p))
    floats = set(p.float_fields())
    out = []
    for raw in names:
        n = raw.strip()
        if not n:
            continue
        pre, rest = _segment_parts(n)
        n = pre + ALIASES.get(rest, rest)
        if n not in fields and n not in floats:
            known = ", ".join(p.float_fields()) if hasattr(p, "segments") else ", ".join(sorted(fields))
            raise ParameterError(
                f"unknown parameter {raw.strip()!r} for {model.name}; known: {known} "
                f"(aliases: {', '.join(f'{a}={b}' for a, b in ALIASES.items())})")
        if n == "payload" and "payload" in getattr(model, "casadi_scalar_inputs", ()):
            raise ParameterError(f"payload is an input of {model.name} (the log's known payload), not a parameter "
                                 "to fit")
        if n not in floats:
            raise ParameterError(f"parameter {n!r} of {model.name} is not a real number and cannot be fitted")
        if n in out:
            raise ParameterError(f"parameter {n!r} is given twice in --fit")
        out.append(n)
    if not out:
        raise ParameterError("--fit names no parameter")
    return out


def param_value(params, name: str) -> float:
    """The value of float parameter ``name`` (a chain's segment-qualified names too)."""
    return float(params.value(name)) if hasattr(params, "value") else float(getattr(params, name))


def with_values(params, values: dict):
    """``params`` with the float parameters ``values`` (name -> SI value) replaced, validated."""
    if not values:
        return params
    if hasattr(params, "segments"):
        # a chain's names are segment-qualified; NAME=VALUE strings carry a float exactly (repr)
        return params.with_strings([f"{k}={float(v)!r}" for k, v in values.items()])
    return params.replace(**{k: float(v) for k, v in values.items()})


def _units(params, names) -> list[str]:
    units = {r["name"]: r["unit"] for r in params.describe()}
    return [units.get(n, "kg" if n.endswith("mass") else "") for n in names]


@dataclass
class CalibrationResult:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    model : model name; names : parameter names asked for
    initial, estimate, std_error : arrays (len(names),), SI units of each parameter;
        ``estimate`` is the start value for a dropped parameter
    units : unit of each parameter
    rms_before, rms_after : dict output -> RMS residual on every row of ``log`` (fitted and
        held out; ``length`` m, ``bend`` rad, ``tip`` m), start model and calibrated model
    samples : rows used (fitted + held out); params : the calibrated parameter dataclass
    pressure_source : "measured" or "commanded"
    correlation : (len(names), len(names)) of the last fit each parameter was in
    correction : the :class:`~.correction.OutputCorrection` (None without one)
    kept, dropped : parameter names kept / dropped as not significant
    t : (len(names),) change from the start value over its standard error
    wald, wald_crit : the joint test of the parameters' change from their start values
        (chi-square statistic and threshold, :func:`~.stats.wald`)
    t_crit : the correction terms' threshold; condition : condition number of the
        parameters' Jacobian (columns scaled by the parameter values)
    excitation : :class:`~.excitation.ExcitationReport` of the fitted rows
    validation : :class:`~.validation.ValidationReport` (None when not validated)
    flags : plausibility findings (module docstring), in words
    fit_samples : rows fitted; skipped : rows of the log left out (:attr:`RunLog.skipped`)
    """

    model: str
    names: list
    initial: np.ndarray
    estimate: np.ndarray
    std_error: np.ndarray
    units: list
    rms_before: dict
    rms_after: dict
    samples: int
    params: object
    pressure_source: str
    correlation: np.ndarray
    correction: "OutputCorrection | None" = None
    kept: list = field(default_factory=list)
    dropped: list = field(default_factory=list)
    t: np.ndarray | None = None
    t_crit: float = math.nan
    wald: float = math.nan
    wald_crit: float = math.nan
    condition: float = math.nan
    excitation: ExcitationReport | None = None
    validation: ValidationReport | None = None
    flags: list = field(default_factory=list)
    fit_samples: int = 0
    skipped: dict = field(default_factory=dict)

    @property
    def refusals(self) -> list[str]:
        """Why the calibration must not be written without ``force`` (empty: it may)."""
        out = list(self.flags)
        if self.validation is not None:
            out += self.validation.reasons()
        return out

    @property
    def accepted(self) -> bool:
        return not self.refusals

    def calibrated_model(self):
        """The calibrated model: the plain model with :attr:`params`, with the correction if any."""
        from ..models import get_model

        if self.correction is not None and not self.correction.empty:
            return CalibratedBellowsArm(self.params, self.correction)
        return get_model(self.model, self.params)

    def toml(self, wiring_text: str = "", source=None) -> str:
        """The parameter file (``--params FILE.toml``): parameters, the ``[correction]`` table
        (if any term was kept) and ``wiring_text`` (a ``[wiring]`` table carried over).

        A chain's is its chain file (``--chain FILE.toml``): the chain file ``source`` it was
        loaded from with the calibrated values written in
        (:func:`softctl.models.chain.chain_toml`), the report as comments on top.
        """
        from ..params import params_toml

        lines = [f"calibrated by softctl calibrate from {self.fit_samples} of {self.samples} samples "
                 f"({self.pressure_source} pressures)"]
        for n, e, s, u in zip(self.names, self.estimate, self.std_error, self.units):
            lines.append(f"{n} = {e:.6g} +- {s:.2g} {u}" + ("" if n in self.kept else
                                                              " (not significant: start value kept)"))
        c = self.correction
        if c is not None and c.empty:
            lines.append("output correction: no term kept (" + "; ".join(
                f"{o}: dropped {', '.join(c.dropped.get(o, [])) or 'nothing'}" for o in c.outputs)
                + (f"; not excited: {', '.join(c.not_excited)}" if c.not_excited else "") + ")")
        if self.validation is not None:
            lines += [ln.strip() for ln in self.validation.lines()]
        if self.refusals:
            lines.append("WRITTEN DESPITE: " + "; ".join(self.refusals))
        if hasattr(self.params, "segments"):
            from ..models.chain import chain_toml

            if source is None:
                raise InputError("a chain's calibration is written into its chain file: give the file it "
                                 "was loaded from (source)")
            return chain_toml(self.params, source, comment="\n".join(lines))
        text = params_toml(self.params, self.model, comment="\n".join(lines))
        if self.correction is not None and not self.correction.empty:
            text += "\n" + self.correction.toml()
        if wiring_text:
            text += "\n" + wiring_text.strip() + "\n"
        return text

    def save(self, path, force: bool = False, wiring_text: str = "", source=None) -> Path:
        """Write :meth:`toml` to ``path`` (whole or not at all); a calibration with
        :attr:`refusals` raises :class:`CalibrationRefused` unless ``force``; ``source``: a
        chain's chain file (:meth:`toml`)."""
        from ..io import write_text_atomic

        if self.refusals and not force:
            raise CalibrationRefused(f"calibration not written to {path}: {'; '.join(self.refusals)} "
                                     "(--force writes it anyway)")
        write_text_atomic(path, self.toml(wiring_text, source))
        return Path(path)

    def as_dict(self) -> dict:
        t = self.t if self.t is not None else np.full(len(self.names), np.nan)
        d = {"model": self.model, "samples": self.samples, "fit_samples": self.fit_samples,
             "pressure_source": self.pressure_source, "skipped_rows": self.skipped,
             "params": [{"name": n, "initial": float(i), "estimate": float(e), "std_error": float(s),
                         "t": _num(tt), "kept": n in self.kept, "unit": u}
                        for n, i, e, s, tt, u in zip(self.names, self.initial, self.estimate,
                                                     self.std_error, t, self.units)],
             "kept": self.kept, "dropped": self.dropped,
             "significance": {"method": "HAC (Newey-West) standard errors; parameters: joint Wald test; "
                                        "correction terms: backward elimination by t-test; Bonferroni 1 %",
                              "t_crit": _num(self.t_crit), "wald": _num(self.wald),
                              "wald_crit": _num(self.wald_crit)},
             "correlation": self.correlation.tolist(), "condition": _num(self.condition),
             "rms_before": self.rms_before, "rms_after": self.rms_after,
             "excitation": self.excitation.as_dict() if self.excitation is not None else None,
             "validation": self.validation.as_dict() if self.validation is not None else None,
             "flags": self.flags, "refusals": self.refusals, "accepted": self.accepted}
        if self.correction is not None:
            d["correction"] = self.correction.as_dict()
        return d

    def lines(self) -> list[str]:
        """Human-readable report (mm, deg)."""
        out = [f"{self.model}: {self.samples} samples ({self.fit_samples} fitted), {self.pressure_source} pressures"]
        if self.skipped.get("empty") or self.skipped.get("nan"):
            out.append(f"  rows skipped: {self.skipped.get('empty', 0)} with empty cells, "
                       f"{self.skipped.get('nan', 0)} with NaN")
        if self.excitation is not None:
            out += ["  " + ln for ln in self.excitation.lines()]
        if self.names:
            verdict = "kept" if self.kept else "not significant: start values kept"
            out.append(f"  parameters (HAC standard errors; joint change from the start: chi2 = {self.wald:.3g}, "
                       f"threshold {self.wald_crit:.3g}: {verdict}):")
        for n, i, e, s, tt, u in zip(self.names, self.initial, self.estimate, self.std_error,
                                     self.t if self.t is not None else [math.nan] * len(self.names), self.units):
            state = "" if n in self.kept else "(start value kept)"
            out.append(f"    {n:<12} = {e:.6g} +- {s:.2g} {u}   (start {i:.6g}, t = {tt:.3g}) {state}")
        if len(self.names) > 1:
            k = list(range(len(self.names)))
            pairs = [f"{self.names[a]}/{self.names[b]} {self.correlation[a, b]:+.3f}"
                     for ia, a in enumerate(k) for b in k[ia + 1:]]
            out.append(f"    correlations: {', '.join(pairs)}; condition number {self.condition:.3g}")
        c = self.correction
        if c is not None:
            out.append(f"  output correction (kept when |t| >= {c.t_crit:.3g}):")
            for o in c.outputs:
                out.append(f"    {o}: kept {', '.join(c.terms.get(o, [])) or 'nothing'}"
                           + (f"; dropped {', '.join(c.dropped[o])}" if c.dropped.get(o) else ""))
            if c.not_excited:
                out.append(f"    not excited (no term): {', '.join(c.not_excited)}")
        for k in self.rms_before:
            scale, unit = (180 / math.pi, "deg") if output_kind(k) == "bend" else (1e3, "mm")
            out.append(f"  residual RMS {k}: {self.rms_before[k] * scale:.4g} -> {self.rms_after[k] * scale:.4g} "
                       f"{unit} (all {self.samples} rows, start -> calibrated)")
        if self.validation is not None:
            out += ["  " + ln for ln in self.validation.lines()]
        else:
            out.append("  not validated on held-out data")
        for f in self.flags:
            out.append(f"  implausible: {f}")
        return out


def _num(v):
    return float(v) if v is not None and math.isfinite(v) else None


def _labels(output: str) -> list[str]:
    """Column labels of an output (a chain segment's prefixed by it: ``s2.bx``, ``s2.by``)."""
    pre, kind = _segment_parts(output)
    return [pre + c for c in _COLUMN_LABELS[kind]]


class _ParamFit:
    """Weighted nonlinear least squares of ``names`` with the correction projected out."""

    def __init__(self, model, log, names, outs, weights, payload_model):
        import casadi as ca

        self.model, self.log, self.names, self.outs = model, log, list(names), list(outs)
        f = model.casadi_function(outs, symbolic=self.names, **_eq_kwargs(model, payload_model))
        self.has_payload = "payload" in model.casadi_scalar_inputs
        n, N = log.pressures.shape
        self.n = n
        Pm = ca.SX.sym("p", N)
        th = ca.SX.sym("theta", len(self.names))
        args = [Pm] + ([ca.SX.sym("m")] if self.has_payload else []) + [th]
        y = ca.vertcat(*f(*args)) if len(outs) > 1 else f(*args)
        self.fmap = ca.Function("calib", args, [y, ca.jacobian(y, th)]).map(n)
        meas = measured_outputs(log)
        self.target = np.hstack([meas[o] for o in outs])                    # (n, d)
        self.labels = [c for o in outs for c in _labels(o)]
        self.w = np.concatenate([[weights[output_kind(o)]] * output_dim(o) for o in outs])
        self.inputs = [log.pressures.T] + ([log.payload[None, :]] if self.has_payload else [])
        self.Q: dict[int, np.ndarray] = {}
        self.groups = log.groups()

    def project_on(self, terms: dict | None, center=None) -> None:
        """Project the correctable columns' residuals off the span of their correction terms."""
        self.Q = {}
        if not terms:
            return
        for j, lab in enumerate(self.labels):
            if lab in CORRECTABLE and terms.get(lab):
                X = regressors(self.model, self.log, terms[lab], center)
                self.Q[j] = np.linalg.qr(X)[0]

    def evaluate(self, theta, projected=True):
        res = self.fmap(*self.inputs, np.tile(np.asarray(theta, float)[:, None], (1, self.n)))
        p = len(self.names)
        d = self.target.shape[1]
        ypred = np.asarray(res[0]).T                                        # (n, d)
        J = np.transpose(np.asarray(res[1]).reshape(d, self.n, p), (1, 0, 2))   # (n, d, p)
        e = ypred - self.target
        if projected and self.Q:
            J = J.copy()
            for j, Q in self.Q.items():
                e[:, j] = e[:, j] - Q @ (Q.T @ e[:, j])
                J[:, j, :] = J[:, j, :] - Q @ (Q.T @ J[:, j, :])
        return e * self.w, J * self.w[None, :, None]

    def solve(self, theta0):
        from scipy.optimize import least_squares

        e0, _ = self.evaluate(theta0)
        if not np.all(np.isfinite(e0)):
            k = int(np.argmax(~np.all(np.isfinite(e0), axis=1)))
            raise ParameterError(f"the model gives non-finite outputs at line {self.log.lines[k]} of the log "
                                 f"(pressures {np.round(self.log.pressures[k] / 1e3, 3).tolist()} kPa) with the "
                                 "start parameters: check the pressure unit and the parameters")
        lower = np.where(theta0 > 0, 0.0, -np.inf)
        try:
            sol = least_squares(lambda th: self.evaluate(th)[0].ravel(), theta0,
                                jac=lambda th: self.evaluate(th)[1].reshape(-1, len(theta0)),
                                bounds=(lower, np.inf), x_scale=np.abs(theta0) + 1e-12, method="trf",
                                xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
        except (ValueError, np.linalg.LinAlgError) as err:
            raise ParameterError(f"the fit of {', '.join(self.names)} failed: {err}") from None
        if not np.all(np.isfinite(sol.x)):
            raise ParameterError(f"the fit of {', '.join(self.names)} diverged (non-finite estimate)")
        return sol.x

    def check_identifiable(self, theta, correction: bool) -> None:
        _, J = self.evaluate(theta)
        scale = np.abs(theta) + 1e-300
        Js = J.reshape(-1, len(theta)) * scale
        norms = np.linalg.norm(Js, axis=0)
        if correction:
            _, Jr = self.evaluate(theta, projected=False)
            full = np.linalg.norm(Jr.reshape(-1, len(theta)) * scale, axis=0)
            absorbed = [nm for nm, a, b in zip(self.names, norms, full) if b > 0 and a < 1e-4 * b]
            if absorbed:
                raise ParameterError(
                    f"with the output correction, {', '.join(absorbed)} only shift or scale the unloaded pose "
                    "and are absorbed by it; fit them without --correction, or fit only parameters seen "
                    "through a known payload (stiffness), or none (--fit none)")
        dead = [nm for nm, v in zip(self.names, norms) if not (v > 1e-12 * max(norms.max(), 1e-300))]
        if dead or not np.any(norms > 0):
            nm = (dead or self.names)[0]
            raise NotExcited(f"parameter {nm} has no effect on the logged outputs: it needs "
                             f"{NEEDS.get(nm, 'a log in which it changes the measured outputs')}")
        sv = np.linalg.svd(Js, compute_uv=False)
        if sv[-1] < 1e-8 * sv[0]:
            _, _, vt = np.linalg.svd(Js)
            comb = [self.names[i] for i in np.argsort(-np.abs(vt[-1]))[:2]]
            scaled = {"area", "stiffness", "gravity"}
            if scaled <= set(self.names) and set(comb) <= scaled:
                # A p, k (l - l0) and m g all scale by the same factor: the equilibrium stays, payload or not
                hint = (" (area, stiffness and gravity scale every force of the balance together: fit at "
                        "most two of them)")
            elif {"area", "stiffness"} <= set(comb):
                hint = (" (without a payload, area and stiffness enter only as area/stiffness: fit one of them, "
                        "or log a run with a known payload)")
            else:
                hint = "; " + "; ".join(f"{c} needs {NEEDS[c]}" for c in comb if c in NEEDS)
            raise NotExcited(f"parameters {', '.join(comb)} are not separately identifiable from this "
                             f"log{hint}")

    def covariance(self, theta):
        """``(cov, condition)``: HAC covariance and the scaled Jacobian's condition number (the
        bandwidth used is kept as :attr:`bandwidth`)."""
        e, J = self.evaluate(theta)
        cov, self.bandwidth = stats.hac_covariance(J, e, self.groups)
        sv = np.linalg.svd(J.reshape(-1, len(theta)) * (np.abs(theta) + 1e-300), compute_uv=False)
        return cov, float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


def _split(log, validate):
    if validate is None:
        return log, None, ""
    if isinstance(validate, str):
        if validate != "blocks":
            raise InputError(f"validate = {validate!r}; allowed: 'blocks', a RunLog, or None")
        fit_rows, held_rows = split_blocks(log)
        if len(held_rows) == 0:
            raise InputError(f"the log has {len(log)} usable samples: too few to hold out time blocks for "
                             "validation; log a longer run or give a second log (--validate LOG2)")
        return log.subset(fit_rows), log.subset(held_rows), "time blocks"
    return log, validate, validate.path or "second log"


def calibrate(model, log, fit=("area", "stiffness", "rest_length"),
              length_std: float = 1e-3, angle_std: float = math.radians(1.0),
              tip_std: float = 2e-3, payload_model: str = "exact",
              correction: bool = False, validate=None, select: bool = True,
              baseline=None) -> CalibrationResult:
    """Fit the parameters ``fit`` of ``model`` to ``log`` (see the module docstring).

    Parameters
    ----------
    model : an arm model (its parameters are the starting point)
    log : :class:`~softctl.calibration.RunLog` from :func:`~softctl.calibration.read_log`
    fit : parameter names (field names or aliases A, k, l0, R); ``["none"]`` or empty with
        ``correction`` fits the correction only
    length_std, angle_std, tip_std : weights of the residuals (m, rad, m)
    correction : fit the affine :class:`~.correction.OutputCorrection` jointly with the
        parameters (variable projection; their standard errors account for the correction)
    validate : None (fit every row, no validation), ``"blocks"`` (hold out time blocks,
        :func:`~.validation.split_blocks`) or a second :class:`RunLog` to validate on
    select : drop parameters and correction terms that are not significant
    baseline : the model to validate against (default ``model``): the model the lab uses
        now, e.g. with the correction of its parameter file
    """
    for nm, v in (("length_std", length_std), ("angle_std", angle_std), ("tip_std", tip_std)):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"{nm} = {v!r} must be > 0")
    raw_fit = [x.strip() for x in fit]
    none = not raw_fit or raw_fit in (["none"], [""])
    if none and not correction:
        raise ParameterError("--fit none fits nothing: it needs --correction (correction only)")
    names = [] if none else resolve_names(model, fit)
    train, held, source = _split(log, validate)
    exc = excitation(model, train)
    if not exc.excited and len(exc.payloads) < 2:
        raise NotExcited(f"the log does not excite the model: {exc.missing[0]}")
    weights = {"length": 1 / length_std, "bend": 1 / angle_std, "tip": 1 / tip_std}
    measured = measured_outputs(train)
    outs = list(measured)
    if correction and any(_segment_parts(o)[0] for o in outs):
        raise ParameterError("the output correction is a single bellows arm's (its length and bend); a chain "
                             "has none: fit the chain's parameters without --correction")
    corr_outs = [c for o in outs for c in _labels(o) if c in CORRECTABLE]
    if correction and not corr_outs:
        raise InputError("the log measures none of length, alpha/beta: nothing to correct")
    cands, _ = candidate_terms(model, train) if correction else ([], [])
    # tests: the parameters jointly (one test), each correction term (one test each)
    n_tests = (1 if names else 0) + len(cands) * len(corr_outs)
    center = train.pressures.mean(axis=0)
    n, d = len(train), sum(output_dim(o) for o in outs)
    if n * d <= len(names) + (len(cands) if correction else 0):
        raise InputError(f"{n} samples x {d} measured values cannot determine {len(names)} parameters")
    # the standard errors rest on the residuals the coefficients leave: one output's correction
    # terms and the parameters are fitted to the same n samples (stats.critical_t)
    coefficients = len(names) + (len(cands) if correction else 0)
    if n <= coefficients:
        raise InputError(f"{n} fitted samples cannot determine {coefficients} coefficients per output "
                         f"({len(names)} parameters{f', {len(cands)} correction terms' if correction else ''}) "
                         "with standard errors: log a longer run (or give fewer --fit parameters)")
    resid_dof = n - coefficients
    t_crit = stats.critical_t(n_tests, resid_dof=resid_dof)
    wald_crit = stats.critical_chi2(len(names), n_tests, resid_dof=resid_dof) if names else math.nan

    theta0 = np.array([param_value(model.params, nm) for nm in names])
    est, se, tval = theta0.copy(), np.full(len(names), np.nan), np.full(len(names), np.nan)
    corr_mat = np.eye(len(names))
    condition, wald = math.nan, math.nan
    terms = {c: cands for c in corr_outs} if correction else None
    fitted = {}
    if names:
        pf = _ParamFit(model, train, names, outs, weights, payload_model)
        pf.project_on(terms, center)
        x = pf.solve(theta0)
        pf.check_identifiable(x, correction)
        cov, condition = pf.covariance(x)
        se = np.sqrt(np.clip(np.diag(cov), 0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            tval = np.where(se > 0, (x - theta0) / se, np.inf)
        corr_mat = stats.correlation(cov)
        wald = stats.wald(x - theta0, cov)
        if pf.bandwidth > 0:
            # a bandwidth above 0 leaves the covariance fewer equivalent degrees of freedom (stats)
            wald_crit = stats.critical_chi2(len(names), n_tests,
                                            resid_dof=max(int(stats.kernel_dof(resid_dof, pf.bandwidth)), 1))
        est = x
        fitted = dict(zip(names, x))
        if select and wald < wald_crit:
            est, fitted = theta0.copy(), {}
    active = list(fitted)
    params = with_values(model.params, fitted)
    corr_map = None
    if correction:
        base = type(model)(params)
        corr_map = fit_correction(base, train, payload_model, select=select, modes=cands[1:], t_crit=t_crit)
        kept_terms = dict(corr_map.terms)
        if active and select and any(kept_terms.get(c) != cands for c in corr_outs):
            # the projection used every candidate; refit the parameters on the kept terms only
            idx = [names.index(a) for a in active]
            pf = _ParamFit(model, train, active, outs, weights, payload_model)
            pf.project_on(kept_terms, center)
            x = pf.solve(est[idx])
            cov, condition = pf.covariance(x)
            est[idx] = x
            se[idx] = np.sqrt(np.clip(np.diag(cov), 0, None))
            params = with_values(model.params, dict(zip(active, x)))
            refit = fit_correction(type(model)(params), train, payload_model, modes=cands[1:], t_crit=t_crit,
                                   terms=kept_terms)
            corr_map = dataclasses.replace(refit, dropped=corr_map.dropped, stats=corr_map.stats)
    units = _units(model.params, names)
    res = CalibrationResult(model=model.name, names=names, initial=theta0, estimate=est, std_error=se,
                            units=units, rms_before={}, rms_after={}, samples=len(log), params=params,
                            pressure_source=log.pressure_source, correlation=corr_mat, correction=corr_map,
                            kept=list(active), dropped=[nm for nm in names if nm not in active], t=tval,
                            t_crit=t_crit, wald=wald, wald_crit=wald_crit, condition=condition, excitation=exc,
                            fit_samples=len(train), skipped=dict(log.skipped))
    calibrated = res.calibrated_model()
    res.rms_before = output_rms(model, log, payload_model)
    res.rms_after = output_rms(calibrated, log, payload_model)
    res.flags = plausibility(model, res)
    if held is not None:
        res.validation = validate_models(baseline if baseline is not None else model, calibrated, held,
                                         weights, payload_model, source)
    return res


def plausibility(model, res: CalibrationResult) -> list[str]:
    """Findings that make a calibration implausible or unidentifiable (module docstring)."""
    out = []
    for nm, e, s0 in zip(res.names, res.estimate, res.initial):
        if nm not in res.kept:
            continue
        unit = res.units[res.names.index(nm)]
        if s0 > 0 and e <= 1e-9 * s0:
            out.append(f"{nm} = {e:.3g} {unit} is at its bound 0")
        elif s0 != 0 and not (abs(s0) / PLAUSIBLE_FACTOR <= abs(e) <= abs(s0) * PLAUSIBLE_FACTOR and e * s0 > 0):
            out.append(f"{nm} = {e:.4g} {unit} is {e / s0:.3g} times its start value {s0:.4g} (plausible: "
                       f"within a factor {PLAUSIBLE_FACTOR:g})")
    for nm, e, s in zip(res.names, res.estimate, res.std_error):
        if nm in res.kept and e != 0 and s > UNDETERMINED * abs(e):
            k = res.names.index(nm)
            partner = max((j for j in range(len(res.names)) if j != k),
                          key=lambda j: abs(res.correlation[k, j]), default=None)
            why = (f" (correlated {res.correlation[k, partner]:+.3f} with {res.names[partner]})"
                   if partner is not None else "")
            out.append(f"{nm} is not determined by this log: its standard error is {s / abs(e):.0%} of its "
                       f"value{why}")
    c = res.correction
    if c is not None and not c.empty:
        out += _correction_size(model, c)
    return out


def _correction_size(model, c: OutputCorrection) -> list[str]:
    """A correction larger than ``CORRECTION_LIMIT`` of the nominal output span over the
    pressure limits (checked at the corners of the pressure box, where an affine map peaks)."""
    lo, hi = (np.broadcast_to(np.asarray(v, float), (model.n_inputs,)) for v in model.pressure_limits())
    n = model.n_inputs
    corners = np.array([[hi[i] if (k >> i) & 1 else lo[i] for i in range(n)] for k in range(2 ** n)]) \
        if n <= 10 else np.stack([lo, hi])
    raw = model.raw(corners)
    span = {"length": float(np.ptp(raw["length"])),
            "bx": float(np.max(np.abs(raw["bend"][:, 0]))), "by": float(np.max(np.abs(raw["bend"][:, 1])))}
    out = []
    size = c.apply(corners)
    for o, v in size.items():
        big = float(np.max(np.abs(v)))
        if span.get(o, 0) > 0 and big > CORRECTION_LIMIT * span[o]:
            f = (lambda x: f"{math.degrees(x):.3g} deg") if o != "length" else (lambda x: f"{x * 1e3:.3g} mm")
            out.append(f"the {o} correction reaches {f(big)} at the pressure limits, more than "
                       f"{CORRECTION_LIMIT:.0%} of the nominal model's {f(span[o])}")
    return out


def _eq_kwargs(model, payload_model):
    return {"payload_model": payload_model} if getattr(model, "supports_payload", False) else {}


def calibrate_file(model, path, fit=("area", "stiffness", "rest_length"), pressures="auto",
                   pressure_unit="Pa", payload=None, **kw) -> CalibrationResult:
    """:func:`~softctl.calibration.read_log` + :func:`calibrate`."""
    from .log import read_log

    return calibrate(model, read_log(Path(path), model, pressures, pressure_unit, payload), fit, **kw)
