"""Shared machinery of the arm models: parameter dataclasses, input checks, backends.

Each model writes its equations once, in ``equations(ops, pressures, params, **kw)``,
against a math namespace (:mod:`softctl.backend`). :class:`ArmModel` turns that one
definition into

* numbers: :meth:`ArmModel.evaluate` on one pressure vector or a batch, vectorised
  with numpy (parameters may be batched arrays too, for design sweeps);
* CasADi: :meth:`ArmModel.casadi_function`, a compiled ``casadi.Function`` with
  exact derivatives, with any float parameter turned into a symbolic input.
"""
from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace
from typing import Any, ClassVar, Sequence

import numpy as np

from ..backend import CASADI, NUMPY
from ..errors import (GeometryError, InputError, LimitError, ParameterError, ShapeError,
                      UnknownNameError)


def param(default, unit: str, doc: str, structural: bool = False):
    """A parameter field with its SI unit and a one-line description.

    ``structural``: the value shapes the equations (a layout angle, a count) and must be
    a plain number; it is never offered as a symbolic (CasADi) or fitted parameter.
    """
    return dataclasses.field(default=default, metadata={"unit": unit, "doc": doc, "structural": structural})


class Params:
    """Mixin for frozen parameter dataclasses (SI units, unit in each field's metadata)."""

    def replace(self, **changes):
        """A copy with ``changes`` applied (validated); unknown names raise :class:`ParameterError`."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(changes) - names)
        if bad:
            raise ParameterError(
                f"unknown parameter {bad[0]!r} for {type(self).__name__}; "
                f"known: {', '.join(sorted(names))}")
        return dataclasses.replace(self, **changes)

    def with_strings(self, assignments: Sequence[str]):
        """Apply ``NAME=VALUE`` strings (CLI ``--param``), converting to each field's type."""
        changes = {}
        types = {f.name: type(f.default) for f in dataclasses.fields(self)}
        for item in assignments:
            if "=" not in item:
                raise ParameterError(f"parameter {item!r} is not of the form NAME=VALUE")
            name, value = (s.strip() for s in item.split("=", 1))
            if name not in types:
                raise ParameterError(
                    f"unknown parameter {name!r} for {type(self).__name__}; "
                    f"known: {', '.join(sorted(types))}")
            try:
                if types[name] is int:
                    v = float(value)
                    if not v.is_integer():
                        raise ValueError
                    changes[name] = int(v)
                elif types[name] is tuple:
                    changes[name] = tuple(float(x) for x in value.split(","))
                else:
                    changes[name] = float(value)
            except ValueError:
                raise ParameterError(
                    f"parameter {name}={value!r} is not a valid {types[name].__name__}") from None
        return self.replace(**changes)

    def describe(self) -> list[dict[str, Any]]:
        """Rows ``{name, value, unit, doc}`` for every field (used by ``softctl models``)."""
        rows = []
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            rows.append({"name": f.name, "value": list(v) if isinstance(v, tuple) else v,
                         "unit": f.metadata.get("unit", ""), "doc": f.metadata.get("doc", "")})
        return rows

    def view(self, **overrides) -> SimpleNamespace:
        """Attribute view of the parameters with some replaced, unvalidated.

        Used to substitute CasADi symbols or batched numpy arrays for float fields.
        """
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        bad = sorted(set(overrides) - set(d))
        if bad:
            raise ParameterError(f"unknown parameter {bad[0]!r} for {type(self).__name__}")
        d.update(overrides)
        return SimpleNamespace(**d)

    def value(self, name: str) -> float:
        """The value of the float parameter ``name`` (one of :meth:`float_fields`)."""
        if name not in self.float_fields():
            raise ParameterError(f"{name!r} is not a float parameter of {type(self).__name__}; "
                                 f"known: {', '.join(self.float_fields())}")
        return float(getattr(self, name))

    def float_fields(self) -> list[str]:
        """Float parameters that may be made symbolic, batched or fitted (not structural ones)."""
        return [f.name for f in dataclasses.fields(self)
                if isinstance(getattr(self, f.name), float) and not f.metadata.get("structural")]


# --- validation helpers -------------------------------------------------------------

def require_finite(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value)):
        raise GeometryError(f"{name} = {value!r} must be a finite number")


def require_positive(name: str, value: float, unit: str = "") -> None:
    require_finite(name, value)
    if value <= 0:
        raise GeometryError(f"{name} = {value!r} {unit} must be > 0".replace("  ", " "))


def require_order(lo_name: str, lo: float, hi_name: str, hi: float) -> None:
    require_finite(lo_name, lo)
    require_finite(hi_name, hi)
    if not lo < hi:
        raise GeometryError(f"{lo_name} = {lo!r} must be smaller than {hi_name} = {hi!r}")


def as_batch(values, n: int, what: str = "pressures") -> tuple[np.ndarray, bool]:
    """Validate an input of shape ``(n,)`` or ``(batch, n)``; return ``(2-D array, was_1d)``.

    Raises :class:`ShapeError` for a wrong shape and :class:`InputError` for NaN/inf,
    naming the first offending entry.
    """
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be numbers, got {values!r}") from None
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != n:
        raise ShapeError(f"{what} must have shape ({n},) or (batch, {n}); got shape {np.shape(values)}")
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        where = f"[{c}]" if single else f"[{r}, {c}]"
        raise InputError(f"{what}{where} = {arr[r, c]} is not finite")
    return arr, single


def check_payload(payload, what: str = "payload") -> float:
    """A payload in kg as a float; :class:`InputError` (naming it ``what``) unless finite and >= 0."""
    try:
        m = float(payload)
    except (TypeError, ValueError):
        raise InputError(f"{what} = {payload!r} must be a number (kg)") from None
    if not math.isfinite(m) or m < 0:
        raise InputError(f"{what} = {payload!r} kg must be finite and >= 0")
    return m


def check_pressure_limits(p: np.ndarray, lo, hi, what="pressure") -> None:
    """Raise :class:`LimitError` naming the first pressure outside ``[lo, hi]`` (Pa)."""
    lo = np.broadcast_to(np.asarray(lo, float), p.shape[-1:])
    hi = np.broadcast_to(np.asarray(hi, float), p.shape[-1:])
    bad = (p < lo - 1e-9) | (p > hi + 1e-9)
    if bad.any():
        r, c = np.argwhere(np.atleast_2d(bad))[0]
        v = np.atleast_2d(p)[r, c]
        # digits enough to tell the value from the limit it broke (200000.1 is not 200000)
        shown = f"{v:.6g}"
        if float(shown) in (lo[c], hi[c]):
            shown = repr(float(v))
        raise LimitError(
            f"{what} of channel {c + 1} = {shown} Pa is outside the limits "
            f"[{lo[c]:.6g}, {hi[c]:.6g}] Pa")


def stack_out(value, batch: int) -> np.ndarray:
    """Turn an equation output (scalar-like or list of them) into a (batch, ...) array."""
    if isinstance(value, (list, tuple)):
        cols = [stack_out(v, batch) for v in value]
        return np.stack(cols, axis=1)
    return np.broadcast_to(np.asarray(value, dtype=float), (batch,)).copy()


class ArmModel:
    """Base class: one equation definition, numeric and CasADi evaluation.

    Subclasses set :attr:`name`, define ``n_inputs``, ``input_names``,
    ``pressure_limits()`` and ``equations(ops, pressures, p, **options)`` which
    returns a dict of named outputs (scalar-likes or lists of them).
    """

    name: ClassVar[str] = ""
    #: options of ``equations`` that become scalar inputs of the CasADi function
    casadi_scalar_inputs: ClassVar[tuple[str, ...]] = ()

    def __init__(self, params=None):
        self.params = params if params is not None else self.default_params()

    @classmethod
    def default_params(cls):  # pragma: no cover - overridden
        raise TypeError(f"{cls.__name__} must define default_params()")

    # -- subclasses provide -------------------------------------------------------
    @property
    def n_inputs(self) -> int:  # pragma: no cover - overridden
        raise TypeError("n_inputs not defined")

    def equations(self, ops, pressures, p, **options) -> dict:  # pragma: no cover
        raise TypeError("equations not defined")

    def pressure_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)`` arrays of shape (n_inputs,), Pa: by default every channel gets the
        parameters' ``p_min`` and ``p_max``; models with per-channel limits override this."""
        n = self.n_inputs
        return np.full(n, float(self.params.p_min)), np.full(n, float(self.params.p_max))

    # -- numeric ---------------------------------------------------------------------
    def raw(self, pressures, params_view=None, **options) -> dict[str, np.ndarray]:
        """Evaluate the equations with numpy; every output gets a leading batch axis.

        ``pressures``: (n,) or (batch, n) Pa. ``params_view`` may hold batched arrays
        (shape (batch,)) in place of float fields. No limit checks.
        """
        arr, _ = as_batch(pressures, self.n_inputs)
        batch = arr.shape[0]
        pv = params_view if params_view is not None else self.params.view()
        for v in vars(pv).values():
            if isinstance(v, np.ndarray) and v.ndim == 1 and v.shape[0] != 1:
                if batch == 1:
                    batch = v.shape[0]
                elif v.shape[0] != batch:
                    raise ShapeError(f"batched parameter of length {v.shape[0]} does not match "
                                     f"{batch} pressure rows")
        cols = [arr[:, i] for i in range(self.n_inputs)]
        out = self.equations(NUMPY, cols, pv, **options)
        return {k: stack_out(v, batch) for k, v in out.items()}

    # -- CasADi ------------------------------------------------------------------------
    def casadi_function(self, outputs: Sequence[str] | None = None, symbolic: Sequence[str] = (),
                        name: str | None = None, **options):
        """Compiled ``casadi.Function`` of the model.

        Inputs, in order: ``p`` (n_inputs pressures, Pa), then one scalar per name in
        :attr:`casadi_scalar_inputs` (e.g. ``payload``, kg), then ``theta``: the
        parameters named in ``symbolic`` (a vector in that order), if any.
        Outputs: the named equation outputs (default: all), each a column vector.
        ``options`` are fixed options of :meth:`equations` (e.g. ``payload_model``).
        """
        import casadi as ca

        symbolic = list(symbolic)
        known = self.params.float_fields()
        for s in symbolic:
            if s not in known:
                raise ParameterError(
                    f"parameter {s!r} cannot be symbolic for {self.name}; "
                    f"float parameters: {', '.join(known)}")
        P = ca.SX.sym("p", self.n_inputs)
        scal = {k: ca.SX.sym(k) for k in self.casadi_scalar_inputs}
        theta = ca.SX.sym("theta", len(symbolic))
        pv = self.params.view(**{s: theta[i] for i, s in enumerate(symbolic)})
        res = self.equations(CASADI, [P[i] for i in range(self.n_inputs)], pv, **scal, **options)
        outputs = list(res) if outputs is None else list(outputs)
        for o in outputs:
            if o not in res:
                raise UnknownNameError(f"unknown model output {o!r}; available: {', '.join(res)}")
        exprs = [_to_sx(res[o]) for o in outputs]
        ins = [P, *scal.values()] + ([theta] if symbolic else [])
        names = ["p", *scal.keys()] + (["theta"] if symbolic else [])
        return ca.Function(name or f"{self.name}_model", ins, exprs, names, outputs)


def _to_sx(v):
    import casadi as ca

    if isinstance(v, (list, tuple)):
        flat = []
        for x in v:
            flat.extend(x if isinstance(x, (list, tuple)) else [x])
        return ca.vertcat(*[ca.SX(x) if not isinstance(x, ca.SX) else x for x in flat])
    return ca.SX(v) if not isinstance(v, ca.SX) else v


# --- methods every model shares, attached here to keep ArmModel's core short --------

def _tip(self, pressures, **options) -> np.ndarray:
    """Tip position(s), m: shape (3,) for one pressure vector, (batch, 3) for a batch."""
    arr, single = as_batch(pressures, self.n_inputs)
    t = self.raw(arr, **options)["tip"]
    return t[0] if single else t


def _workspace_limits(self):
    """Pressure box sampled by :meth:`sample_workspace` (default: the pressure limits)."""
    return self.pressure_limits()


def _sample_workspace(self, samples: int = 2000, seed: int = 0, include_corners: bool = True):
    """Tip workspace sampled uniformly over :meth:`workspace_limits` (seeded).

    With ``include_corners`` the 2**n corners of the pressure box are evaluated too
    (for n <= 10), since the workspace boundary is reached there.
    """
    from ..workspace import Workspace

    from ..budget import WORKSPACE_CHUNK, check_workspace

    if int(samples) != samples or samples < 1:
        raise InputError(f"samples = {samples!r} must be a positive integer")
    check_workspace(self.n_inputs, samples)
    lo, hi = (np.asarray(x, float) for x in self.workspace_limits())
    rng = np.random.default_rng(seed)
    P = lo + (hi - lo) * rng.random((int(samples), self.n_inputs))
    if include_corners and self.n_inputs <= 10:
        n = self.n_inputs
        bits = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1
        P = np.vstack([lo + (hi - lo) * bits, P])
    # in chunks: the model's working memory (a chain's Newton iterates) stays bounded
    tips = np.concatenate([np.asarray(self.raw(P[i:i + WORKSPACE_CHUNK])["tip"], float).reshape(-1, 3)
                           for i in range(0, P.shape[0], WORKSPACE_CHUNK)])
    return Workspace(model=self.name, pressures=P, tips=tips)


def _pose_records(self, pressures, payload: float = 0.0) -> list[dict]:  # pragma: no cover
    raise TypeError(f"{type(self).__name__} must define pose_records()")


@dataclasses.dataclass(frozen=True)
class SensorOutput:
    """How a pose sensor's readings follow from a model output (:meth:`ArmModel.sensor_outputs`).

    Attributes
    ----------
    kind : ``"length"`` (one key, m: a length encoder), ``"imu"`` (two keys, bending angle
        alpha and bending-plane angle beta, rad, read against the output's bend vector
        ``alpha (cos beta, sin beta)``), or ``"tip"`` (three keys, m: a tip tracker in the
        base frame)
    keys : the keys of :attr:`~softctl.interfaces.Measurement.sensors` (e.g. ``("length",)``,
        ``("s2.alpha", "s2.beta")``, ``("x", "y", "z")``)
    output : the model output that predicts them (scalar, 2-vector, 3-vector by ``kind``)
    """

    kind: str
    keys: tuple
    output: str

    #: number of keys (and output entries) of each kind
    SIZES: ClassVar[dict] = {"length": 1, "imu": 2, "tip": 3}

    def __post_init__(self):
        if self.kind not in self.SIZES or len(self.keys) != self.SIZES[self.kind]:
            raise ParameterError(f"sensor output {self.keys!r} of kind {self.kind!r}: kinds are "
                                 + ", ".join(f"{k} ({n} keys)" for k, n in self.SIZES.items()))


def _limits(self) -> list[tuple[str, float, float]]:
    """``(name, lo, hi)`` of every row of the model's ``limits`` output, in order (empty: none).

    Smooth expressions of the model's pose limits, for the soft constraints of an optimiser
    (MPC, static inverse, design): ``lo <= limits[i] <= hi`` (``-inf``/``inf`` one-sided), SI
    units of the row. The model has a ``limits`` output exactly when this is not empty.
    """
    return []


def _sensor_outputs(self) -> list[SensorOutput]:
    """The pose sensors the model predicts, as :class:`SensorOutput` rows (the EKF's
    measurement model, the simulated rig's sensors). Default: a tip tracker (``x, y, z``)."""
    return [SensorOutput("tip", ("x", "y", "z"), "tip")]


def _measured_tip_keys(self) -> tuple:
    """Sensor keys from which :meth:`measured_tip` reconstructs the tip (empty: it cannot)."""
    return ()


def _measured_tip(self, sensors):
    """The tip (3,) m that a complete set of pose-sensor readings (:meth:`measured_tip_keys`)
    implies by the model's kinematics alone, or None (readings missing or not finite, or the
    model cannot reconstruct it). Default: None."""
    return None


def _uncertain_parameters(self) -> list[str]:
    """Float parameters a simulated rig perturbs by default as hidden offsets (names of
    :meth:`Params.float_fields`); default none."""
    return []


@classmethod
def _params_from_file(cls, path):
    """The model's parameters from a file: a parameter file (``[params]`` table,
    :func:`softctl.params.load_params`) applied to the defaults; models with their own file
    format (a chain file) override this."""
    from ..params import load_params

    return load_params(path, cls.default_params(), cls.name)


ArmModel.tip = _tip
ArmModel.workspace_limits = _workspace_limits
ArmModel.sample_workspace = _sample_workspace
ArmModel.pose_records = _pose_records
ArmModel.limits = _limits
ArmModel.sensor_outputs = _sensor_outputs
ArmModel.uncertain_parameters = _uncertain_parameters
ArmModel.measured_tip_keys = _measured_tip_keys
ArmModel.measured_tip = _measured_tip
ArmModel.params_from_file = _params_from_file
ArmModel.supports_payload = False
