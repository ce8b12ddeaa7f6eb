"""The affine output correction for per-bellows differences, and the model that carries it.

The rig's bellows are not identical (per-bellows area, spring rate, rest length),
which a model with one value of each cannot represent. Without a payload the full
force balance (eqs. 1-2 per bellows) is still *affine* in the pressures:
``sum_i F_i = 0`` and the two moment rows form a 3x3 linear system in
``(l_m, bx, by)`` whose right-hand side is affine in ``P``. So the residual of each
measured output (``length``, ``bx``, ``by``) is fitted as ``c0 + c . P``: exact for an
unloaded arm with any per-bellows offsets; what is left under a payload are
second-order terms (offsets times payload).

Terms enter only when the data supports them (issue 18). The gains are fitted in the
coordinates of the pressure patterns (:func:`~.excitation.pressure_modes`: ``mean``,
``cos1``, ``sin1``, ``cos2``, ...) around the log's mean pressure, one term per output
and pattern plus an offset. Candidates are the offset and the *excited* patterns
(:mod:`~.excitation`); a pattern the log does not move gets no term (its gain would be
fitted to pressure-sensor noise). Candidates are then kept by backward elimination at
the Bonferroni-corrected 1 % level with autocorrelation-consistent standard errors
(:mod:`~.stats`): dropped terms are zero, i.e. the nominal model. The file stores the
resulting offset and per-bellows gains (``[correction]`` table); :class:`OutputCorrection`
also records which terms were kept, dropped and not excited.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import FileFormatError, InputError, ParameterError
from ..models.extensa import BellowsArm as _BellowsArm
from . import stats
from .excitation import excitation, pressure_modes

#: outputs an :class:`OutputCorrection` can hold, with their units
CORRECTABLE = {"length": "m", "bx": "rad", "by": "rad"}
#: pressures of the correction's regressors are in bar, for conditioning
_BAR = 1e5


@dataclass(frozen=True)
class OutputCorrection:
    """Affine residual map ``y_true = y_model(P, m) + offset + gain @ P`` (see the module docstring).

    Attributes
    ----------
    outputs : names among ``length`` (m), ``bx``, ``by`` (rad, bend vector)
    offset : (d,) in the outputs' units
    gain : (d, N) per Pa
    rms_before, rms_after : residual RMS of each output without / with the correction
        (on the data it was fitted to)
    terms : per output, the terms kept (``offset`` and pattern names); empty when unknown
        (a correction read from a file)
    dropped : per output, the candidate terms dropped as not significant
    not_excited : patterns the data did not excite (no term for them)
    stats : per output and term, ``{"estimate", "std_error", "t"}`` (estimate in the
        output's unit per bar of the pattern, or the unit for ``offset``, at the data's
        mean pressure)
    t_crit : the significance threshold used (|t| to keep a term)
    """

    outputs: tuple
    offset: np.ndarray
    gain: np.ndarray
    rms_before: dict = field(default_factory=dict)
    rms_after: dict = field(default_factory=dict)
    terms: dict = field(default_factory=dict)
    dropped: dict = field(default_factory=dict)
    not_excited: tuple = ()
    stats: dict = field(default_factory=dict)
    t_crit: float = math.nan

    def row(self, name: str):
        """``(offset, gain (N,))`` of output ``name``, or None if not corrected."""
        if name not in self.outputs:
            return None
        i = self.outputs.index(name)
        return float(self.offset[i]), np.asarray(self.gain[i], float)

    @property
    def empty(self) -> bool:
        """True when every term is zero (the nominal model)."""
        return not (np.any(self.offset) or np.any(self.gain))

    def apply(self, pressures) -> dict:
        """The correction of each output for pressures (n, N) Pa: ``{output: (n,)}``."""
        P = np.atleast_2d(np.asarray(pressures, float))
        return {o: self.offset[i] + P @ self.gain[i] for i, o in enumerate(self.outputs)}

    def toml(self) -> str:
        lines = ["[correction]", "# output = [offset, gain_1 .. gain_N]: SI unit, SI unit per Pa"]
        for o, kept in self.terms.items():
            lines.append(f"# {o}: kept {', '.join(kept) or 'no term'}"
                         + (f"; dropped (not significant) {', '.join(self.dropped.get(o, []))}"
                            if self.dropped.get(o) else ""))
        if self.not_excited:
            lines.append(f"# not excited by the data (no term): {', '.join(self.not_excited)}")
        for i, name in enumerate(self.outputs):
            vals = [self.offset[i], *self.gain[i]]
            lines.append(f"{name} = [{', '.join(repr(float(v)) for v in vals)}]  # {CORRECTABLE[name]}")
        return "\n".join(lines) + "\n"

    def as_dict(self) -> dict:
        return {o: {"offset": float(self.offset[i]), "gain": self.gain[i].tolist(),
                    "rms_before": self.rms_before.get(o), "rms_after": self.rms_after.get(o),
                    "kept": list(self.terms.get(o, [])), "dropped": list(self.dropped.get(o, [])),
                    "terms": self.stats.get(o, {})}
                for i, o in enumerate(self.outputs)} | {"not_excited": list(self.not_excited),
                                                         "t_crit": self.t_crit}


class CalibratedBellowsArm(_BellowsArm):
    """ExtenSA model whose unloaded pose carries an affine :class:`OutputCorrection`.

    The correction of the unloaded pose, ``(l, bx, by) += c0 + C P``, is written as
    corrected force sums, ``Phi_c' = Phi_c - C1 (c0_bx + C_bx P)``,
    ``Phi_s' = Phi_s - C1 (c0_by + C_by P)``, ``Phi_p' = Phi_p + (N k/A) C_l P`` and
    ``l0' = l0 + c0_l``, and fed through the one model definition (as the pressures with
    these sums of least norm), so the payload (eq. 19), the tip, and the CasADi
    derivatives all follow from :func:`~softctl.models.extensa.extensa_equations`. The
    ``phi`` output is the linear part ``Phi' P`` (the constant bend offset is inside the
    pose map), so the pose depends on the pressures only through it, as for the plain
    model. Unloaded, the output is exactly the plain model plus the correction.
    Every consumer of a model (the MPC, the static inverse, the EKF) takes it as it is.
    """

    def __init__(self, params=None, correction=None):
        super().__init__(params)
        if correction is not None:
            for name in correction.outputs:
                row = correction.row(name)
                if row[1].shape != (self.n_inputs,):
                    raise ParameterError(f"correction of {name} has {row[1].size} gains; the model has "
                                         f"{self.n_inputs} channels")
        self.correction = correction

    def equations(self, ops, pressures, p, payload=0.0, payload_model="exact"):
        from types import SimpleNamespace

        from ..models.extensa import _phi, bellows_angles, bending_constant, extensa_equations

        c = self.correction
        if c is None:
            return extensa_equations(ops, pressures, p, payload=payload, payload_model=payload_model)
        n = p.n_bellows
        th = bellows_angles(p)
        c1 = bending_constant(p)

        def lin(name):
            row = c.row(name)
            if row is None:
                return 0.0, 0.0
            return row[0], sum(float(g) * P for g, P in zip(row[1], pressures))

        l0c, ll = lin("length")
        x0, xl = lin("bx")
        y0, yl = lin("by")
        dc_lin, ds_lin, dp_lin = -c1 * xl, -c1 * yl, n * p.stiffness / p.area * ll
        dc, ds = dc_lin - c1 * x0, ds_lin - c1 * y0
        virtual = [P + dp_lin / n + (2.0 / n) * (dc * float(math.cos(t)) + ds * float(math.sin(t)))
                   for P, t in zip(pressures, th)]
        pv = SimpleNamespace(**vars(p))
        pv.rest_length = p.rest_length + l0c
        out = extensa_equations(ops, virtual, pv, payload=payload, payload_model=payload_model)
        phi_c, phi_s, phi_p = _phi(pressures, p)
        out["phi"] = [phi_c + dc_lin, phi_s + ds_lin, phi_p + dp_lin]
        return out


def load_correction(path, n_inputs: int) -> "OutputCorrection | None":
    """The ``[correction]`` table of a parameter file (None if it has none)."""
    from ..io import read_toml

    table = read_toml(path).get("correction")
    if table is None:
        return None
    if not isinstance(table, dict):
        raise FileFormatError(f"{path}: [correction] must be a table")
    outs, off, gain = [], [], []
    for k, v in table.items():
        if k not in CORRECTABLE:
            raise FileFormatError(f"{path}: unknown output [correction].{k}; known: {', '.join(CORRECTABLE)}")
        if not (isinstance(v, list) and len(v) == n_inputs + 1
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise FileFormatError(f"{path}: [correction].{k} must be a list of {n_inputs + 1} numbers "
                                  f"(offset and one gain per channel)")
        outs.append(k)
        off.append(float(v[0]))
        gain.append([float(x) for x in v[1:]])
    return OutputCorrection(tuple(outs), np.array(off), np.array(gain).reshape(len(outs), n_inputs))


def correction_residuals(model, log, payload_model: str = "exact") -> dict:
    """Measured minus modelled ``length``, ``bx``, ``by`` of ``log`` (those it measures), (n,) each."""
    raw = model.raw(log.pressures, payload=log.payload, payload_model=payload_model) \
        if getattr(model, "supports_payload", False) else model.raw(log.pressures)
    resid = {}
    if "length" in log.measured:
        resid["length"] = log.measured["length"] - raw["length"]
    if "alpha" in log.measured:
        a, b = log.measured["alpha"], log.measured["beta"]
        resid["bx"] = a * np.cos(b) - raw["bend"][:, 0]
        resid["by"] = a * np.sin(b) - raw["bend"][:, 1]
    return resid


def candidate_terms(model, log, modes=None) -> tuple[list[str], list[str]]:
    """``(candidates, not_excited)``: ``offset`` plus the excited patterns of ``log``
    (or the pattern names ``modes``), and the patterns left out."""
    names, _ = pressure_modes(model)
    ex = excitation(model, log).excited if modes is None else list(modes)
    bad = [m for m in ex if m not in names]
    if bad:
        raise ParameterError(f"unknown pressure pattern {bad[0]!r}; known: {', '.join(names)}")
    return ["offset"] + [m for m in names if m in ex], [m for m in names if m not in ex]


def regressors(model, log, terms, center) -> np.ndarray:
    """(n, len(terms)) regressors: 1 for ``offset``, else the pattern's pressure in bar
    about ``center`` (N,) Pa."""
    names, B = pressure_modes(model)
    z = (np.asarray(log.pressures, float) - center) @ B / _BAR
    cols = [np.ones(len(log)) if t == "offset" else z[:, names.index(t)] for t in terms]
    return np.stack(cols, axis=1) if cols else np.zeros((len(log), 0))


def fit_correction(model, log, payload_model: str = "exact", select: bool = True,
                   modes=None, t_crit: float | None = None, terms: dict | None = None) -> OutputCorrection:
    """Affine correction of the measured outputs of ``log`` for ``model`` (module docstring).

    Parameters
    ----------
    model : the arm model the correction is added to (its parameters already fitted)
    log : :class:`~softctl.calibration.RunLog`
    select : drop terms that are not significant (backward elimination); False keeps
        every candidate
    modes : pattern names to offer as candidates (default: those the log excites)
    t_crit : significance threshold (default: Bonferroni 1 % over the candidates)
    terms : per output, exactly these terms (no selection): refit of a chosen set
    """
    resid = correction_residuals(model, log, payload_model)
    if not resid:
        raise InputError("the log measures none of length, alpha/beta: nothing to correct")
    names, B = pressure_modes(model)
    cands, unexcited = candidate_terms(model, log, modes)
    n, N = log.pressures.shape
    if n <= len(cands):
        raise InputError(f"{n} samples cannot determine an affine correction with {len(cands)} terms")
    if t_crit is None:
        t_crit = stats.critical_t(len(cands) * len(resid))
    center = log.pressures.mean(axis=0)
    groups = log.groups()
    outs = tuple(resid)
    off, gain, before, after, kept, dropped, st = [], [], {}, {}, {}, {}, {}
    for o in outs:
        use = list(terms[o]) if terms is not None and o in terms else cands
        X = regressors(model, log, use, center)
        y = resid[o]
        if terms is not None or not select:
            idx = list(range(len(use)))
            b, se, _, _ = stats.linear_fit(X, y, groups) if use else (np.zeros(0), np.zeros(0), y, 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(se > 0, b / se, np.inf)
        else:
            idx, b, se, t = stats.backward_eliminate(X, y, groups, t_crit)
        coef = np.zeros(len(use))
        coef[idx] = b[idx]
        g = np.zeros(N)
        c0 = 0.0
        for term, c in zip(use, coef):
            if term == "offset":
                c0 = c
            else:
                g = g + c * B[:, names.index(term)] / _BAR
        off.append(c0 - center @ g)
        gain.append(g)
        before[o] = float(np.sqrt(np.mean(y ** 2)))
        after[o] = float(np.sqrt(np.mean((y - X @ coef) ** 2))) if use else before[o]
        kept[o] = [use[j] for j in idx]
        dropped[o] = [u for j, u in enumerate(use) if j not in idx]
        st[o] = {u: {"estimate": float(b[j]), "std_error": float(se[j]), "t": float(t[j])}
                 for j, u in enumerate(use)}
    return OutputCorrection(outs, np.array(off), np.array(gain).reshape(len(outs), N), before, after,
                            terms=kept, dropped=dropped, not_excited=tuple(unexcited), stats=st,
                            t_crit=float(t_crit))
