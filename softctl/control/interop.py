"""python-control interop: any softctl arm as a ``control.NonlinearIOSystem`` and a ``StateSpace``.

The arm models are static (pressures -> pose); what moves is the pressure in each
bellows or channel. The dynamics here are exactly those of the MPC's prediction
model (:mod:`softctl.control.prediction`): per channel a first-order lag with dead
time, ``tau dx/dt = -x + u(t - dead_time)``, and the model's equilibrium at the
pressures ``x`` as the output. So a python-control user gets the same plant the MPC
predicts with, and can close loops around it with python-control's own tools
(``interconnect``, ``input_output_response``, ``lqr``/``dlqr``,
``optimal.create_mpc_iosystem``).

Time bases
----------
* Continuous (``dt=None``): states ``x`` = channel pressures, ``dx/dt = (u - x)/tau``.
  A dead time has no finite-dimensional continuous form and is refused (use ``dt``).
* Discrete (``dt > 0``): the prediction model's exact zero-order-hold discretisation
  (:func:`~softctl.control.prediction.discretise_lag`, or the ``disc`` of an existing
  :class:`~softctl.control.prediction.PredictionModel` via :meth:`ArmIO.from_prediction`):
  ``x+ = a x + b_late u_{k-d} + b_early u_{k-d-1}``, the ``d`` (or ``d + 1`` with a
  fractional dead time) past commands carried as extra states.

Either way the dynamics are linear and the output map is the model, so the
linearisation at an operating point is ``A, B`` of the lag and ``C = dh/dx`` from the
model's CasADi Jacobian (exact; ``control.linearize``'s finite differences agree with it).

Signal names (python-control signal names cannot contain ``.``, so the manipulator's
``m1.ch1`` becomes ``m1_ch1``; labels stay 1-based as the papers number the channels):

* inputs: ``u_<channel>`` commanded pressure (Pa), e.g. ``u_P1`` .. ``u_P6``; with
  ``payload_input=True`` also ``payload`` (kg, models with a payload);
* states: ``p_<channel>`` channel pressure (Pa); discrete with dead time also
  ``u_<channel>_d<j>``, the command sent ``j`` steps before (Pa);
* outputs: the chosen model outputs, ``tip`` as ``tip_x, tip_y, tip_z`` (m) (also
  ``grasp_point``, ``normal``), a two-component ``bend`` as ``bx, by`` (rad), scalars by
  name (``length``, m), other vectors ``<name>_1 ..``; a chain's segment outputs after their
  segment (``s1.tip`` as ``s1_tip_x, s1_tip_y, s1_tip_z``, ``s1.bend`` as ``s1_bx, s1_by``,
  ``s1.length`` as ``s1_length``); the pseudo-output ``"state"``
  repeats the states under their own names (what a state-feedback controller such as
  ``create_mpc_iosystem`` reads).

Pressure unit: the pressure signals (commands, states) are in Pa by default. python-control's
optimisation-based tools (``optimal.solve_ocp``, ``create_mpc_iosystem``: scipy ``minimize``
with finite-difference gradients of absolute step ~1.5e-8) stall on variables of 1e5:
``unit="kPa"`` (or ``"bar"``) gives them numbers near one; the outputs stay SI and the
conversion happens here, at the edge to python-control.

The payload (kg) is a python-control parameter, ``params={"payload": m}`` (default: the
``payload`` given here, else the model's own: a chain's ``payload``, the tool it carries), unless
it is an input. No pressure-limit checks happen inside the system functions (python-control's
solvers probe freely); give the model's :meth:`pressure_limits` to a controller as input
constraints, and send commands to hardware through the safety layer. A state where the model is not defined (the foldable module's
``D > a^2``) gives a :class:`~softctl.errors.GeometryError` from the output function.
``alpha``/``beta`` are not differentiable at a straight arm: linearise ``bend`` there
(:meth:`ArmIO.linearize` refuses a Jacobian that is not finite with a
:class:`~softctl.errors.GeometryError` naming the outputs). A payload given as a parameter or to
:meth:`ArmIO.linearize` must be finite and >= 0 (:class:`~softctl.errors.InputError`).

``import control`` happens only in :meth:`ArmIO.nonlinear_system` and :meth:`ArmIO.linearize`.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError, InputError, ParameterError, ShapeError, UnknownNameError
from ..models.base import check_payload

_XYZ = ("tip", "grasp_point", "normal")


def _label(name: str) -> str:
    return re.sub(r"[^0-9A-Za-z_]", "_", name)


def _output_labels(output: str, size: int) -> list[str]:
    """Signal names of a model output of ``size`` components (module docstring). A chain's
    segment output ``s1.tip`` is named as the single module's ``tip``, after its segment:
    ``s1_tip_x``, ``s1_bx``, ``s1_length``."""
    seg, _, leaf = output.rpartition(".")
    pre = f"{_label(seg)}_" if seg else ""
    if size == 1:
        names = [leaf]
    elif leaf in _XYZ and size == 3:
        names = [f"{leaf}_x", f"{leaf}_y", f"{leaf}_z"]
    elif leaf == "bend" and size == 2:
        names = ["bx", "by"]
    else:
        names = [f"{leaf}_{i}" for i in range(1, size + 1)]
    return [pre + _label(n) for n in names]


@dataclass(frozen=True)
class OperatingPoint:
    """An equilibrium of the arm system: constant command ``u``, every pressure at it.

    Attributes
    ----------
    x : (n_states,) state in the system's pressure unit (Pa by default): channel pressures, then
        the delayed commands
    u : (n_inputs,) input: commands in that unit (and the payload, kg, if it is an input)
    y : (n_outputs,) outputs there (SI units)
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray


class ArmIO:
    """An arm model with the prediction model's pressure lag, as python-control sees it.

    Parameters
    ----------
    model : any :class:`~softctl.models.base.ArmModel` (``get_model("extensa")``, ...)
    tau : pressure time constant, s: scalar or (n,) per channel
    dt : None for continuous time, else the sampling period, s (the MPC's ``dt``)
    dead_time : valve dead time, s (discrete time only)
    outputs : model output names (see ``model.casadi_function().name_out()``) and/or ``"state"``
    payload : default payload, kg (models with a payload; else must be 0); None: the model's
        own (a chain's ``payload``, the tool it carries; 0 for a single module)
    payload_model : ``"exact"`` (eq. 19) or ``"approx"`` for models with a payload
    payload_input : make the payload an input (kg) instead of a parameter
    unit : pressure unit of the command and state signals (Pa, kPa, bar, mbar, MPa)
    disc : a :class:`~softctl.control.prediction.Discretisation` to use as it is (with ``dt``)

    Attributes
    ----------
    input_names, state_names, output_names : signal names (see the module docstring)
    A, B : the lag's state-space matrices (continuous or discrete), B over the commands only
    n : channels; n_delay : delayed-command blocks in the state (discrete time)
    scale : Pa per unit of the pressure signals
    """

    def __init__(self, model, tau=0.1, dt: float | None = None, dead_time: float = 0.0,
                 outputs=("tip",), payload: float | None = None, payload_model: str = "exact",
                 payload_input: bool = False, unit: str = "Pa", disc=None):
        from ..units import pressure_scale
        from .prediction import discretise_lag

        self.model = model
        self.unit, self.scale = unit, pressure_scale(unit)
        self.n = n = int(model.n_inputs)
        self.has_payload = "payload" in tuple(getattr(model, "casadi_scalar_inputs", ()))
        if payload is None:
            # the model's own: a chain's payload (its tool) is part of its parameters
            payload = getattr(getattr(model, "params", None), "payload", 0.0) if self.has_payload else 0.0
        self.payload = check_payload(payload, "payload")
        if (self.payload or payload_input) and not self.has_payload:
            raise ParameterError(f"model {model.name!r} has no payload term; payload must be 0 "
                                 "and payload_input False")
        self.payload_input = bool(payload_input)
        if dt is not None and not (math.isfinite(dt) and dt > 0):
            raise InputError(f"dt = {dt!r} s must be None (continuous time) or > 0")
        self.dt = None if dt is None else float(dt)
        tau_arr = np.broadcast_to(np.asarray(tau, float), (n,)).copy() if np.ndim(tau) == 0 \
            else np.asarray(tau, float)
        if tau_arr.shape != (n,) or not np.all(np.isfinite(tau_arr)) or np.any(tau_arr <= 0):
            raise InputError(f"tau = {np.asarray(tau).tolist()} s: one finite value > 0, or {n} of them")
        self.tau = tau_arr
        if self.dt is None:
            if dead_time:
                raise InputError(f"dead_time = {dead_time!r} s needs a discrete-time system (give dt): "
                                 "a dead time has no finite-dimensional continuous-time form")
            self.disc = None
        else:
            self.disc = disc if disc is not None else discretise_lag(tau_arr, self.dt, dead_time, n)
        self._build_signals(outputs)
        self._build_lag()
        self._build_functions(payload_model)

    @classmethod
    def from_prediction(cls, prediction, outputs=("tip",), payload: float | None = None,
                        payload_model: str = "exact", payload_input: bool = False,
                        unit: str = "Pa") -> "ArmIO":
        """The plant of a :class:`~softctl.control.prediction.PredictionModel`: its model, its
        ``dt`` and its discretised lag (``prediction.disc``), as a discrete-time system."""
        d = prediction.disc
        tau = -prediction.dt / np.log(np.asarray(d.a, float))
        return cls(prediction.model, tau=tau, dt=prediction.dt, outputs=outputs, payload=payload,
                   payload_model=payload_model, payload_input=payload_input, unit=unit, disc=d)

    # -- signals ---------------------------------------------------------------------------
    def _build_signals(self, outputs):
        labels = [_label(s) for s in self.model.input_names]
        self.channel_labels = labels
        self.input_names = [f"u_{c}" for c in labels] + (["payload"] if self.payload_input else [])
        if self.disc is None:
            self.n_delay = 0
        else:
            d = int(self.disc.delay_steps)
            self.n_delay = d + (1 if np.any(np.asarray(self.disc.b_early) != 0) else 0)
        self.state_names = [f"p_{c}" for c in labels] + [
            f"u_{c}_d{j}" for j in range(1, self.n_delay + 1) for c in labels]
        if isinstance(outputs, str):
            outputs = (outputs,)
        outputs = list(outputs)
        if not outputs:
            raise InputError("outputs must name at least one model output (or 'state')")
        probe = self.model.casadi_function(None, **self._model_opts("exact"))
        sizes = {probe.name_out(i): probe.size1_out(i) * probe.size2_out(i) for i in range(probe.n_out())}
        names, self._model_outputs, self._layout = [], [], []
        for o in outputs:
            if o == "state":
                self._layout.append(("state", len(self.state_names)))
                names += self.state_names
                continue
            if o not in sizes:
                raise UnknownNameError(f"unknown output {o!r} of {self.model.name}; available: "
                                       f"{', '.join(sizes)}, state")
            s = sizes[o]
            self._model_outputs.append(o)
            self._layout.append((o, s))
            names += _output_labels(o, s)
        if len(set(names)) != len(names):
            raise InputError(f"outputs {outputs} name a signal twice")
        self.output_names = names

    def _model_opts(self, payload_model):
        return {"payload_model": payload_model} if self.has_payload else {}

    # -- the lag -----------------------------------------------------------------------------
    def _build_lag(self):
        n, L = self.n, self.n_delay
        ns = n * (1 + L)
        A, B = np.zeros((ns, ns)), np.zeros((ns, n))
        eye = np.eye(n)
        if self.disc is None:
            A[:n, :n] = np.diag(-1.0 / self.tau)
            B[:n, :] = np.diag(1.0 / self.tau)
        else:
            dsc = self.disc
            d = int(dsc.delay_steps)
            A[:n, :n] = np.diag(np.asarray(dsc.a, float))

            def feed(lag, gain):
                # u_{k-lag}: the input itself for lag 0, else delayed-command block lag - 1
                g = np.diag(np.asarray(gain, float))
                if lag == 0:
                    B[:n, :] += g
                else:
                    A[:n, n * lag:n * (lag + 1)] += g

            feed(d, dsc.b_late)
            if L > d:
                feed(d + 1, dsc.b_early)
            if L:
                B[n:2 * n, :] = eye                                     # u_{k-1}+ = u_k
                for j in range(1, L):
                    A[n * (j + 1):n * (j + 2), n * j:n * (j + 1)] = eye  # u_{k-j-1}+ = u_{k-j}
        self.A, self.B = A, B

    # -- the output map ------------------------------------------------------------------------
    def _build_functions(self, payload_model):
        import casadi as ca

        self._payload_model = payload_model
        n = self.n
        P = ca.SX.sym("p", n)
        m = ca.SX.sym("payload")
        if self._model_outputs:
            f = self.model.casadi_function(self._model_outputs, **self._model_opts(payload_model))
            res = f(P, m) if self.has_payload else f(P)
            res = list(res) if isinstance(res, (list, tuple)) else [res]
            y = ca.vertcat(*[ca.reshape(r, -1, 1) for r in res])
        else:
            y = ca.SX(0, 1)
        self._h = ca.Function("arm_h", [P, m], [y, ca.jacobian(y, P), ca.jacobian(y, m)])

    def _payload_of(self, u, params):
        if self.payload_input:
            return float(u[self.n])    # an input: python-control's solvers probe it freely
        if params and "payload" in params:
            if not self.has_payload and params["payload"]:
                raise ParameterError(f"model {self.model.name!r} has no payload term")
            return check_payload(params["payload"], "params['payload']")
        return self.payload

    def _model_part(self, p, payload):
        """Model outputs, their Jacobian per pressure unit, per kg, at ``p`` (pressure unit)."""
        h, hp, hm = (np.asarray(v, float) for v in self._h(p * self.scale, payload))
        return h.reshape(-1), hp.reshape(h.size, self.n) * self.scale, hm.reshape(-1)

    # -- python-control's (t, x, u, params) functions ----------------------------------------
    def update(self, t, x, u, params=None) -> np.ndarray:
        """State derivative (continuous) or next state (discrete): ``A x + B u`` (unit/s or unit)."""
        x = np.asarray(x, float).reshape(-1)
        u = np.asarray(u, float).reshape(-1)
        return self.A @ x + self.B @ u[:self.n]

    def output(self, t, x, u, params=None) -> np.ndarray:
        """Outputs at state ``x`` (the model at the channel pressures ``x[:n]``)."""
        x = np.asarray(x, float).reshape(-1)
        u = np.asarray(u, float).reshape(-1)
        h = None
        if self._model_outputs:
            h = self._model_part(x[:self.n], self._payload_of(u, params))[0]
            if not np.all(np.isfinite(h)):
                raise GeometryError(f"{self.model.name}: the model is not defined at pressures "
                                    f"{(x[:self.n] * self.scale).tolist()} Pa (outputs not finite)")
        parts, k = [], 0
        for name, size in self._layout:
            if name == "state":
                parts.append(x)
            else:
                parts.append(h[k:k + size])
                k += size
        return np.concatenate(parts)

    def jacobians(self, x, u, params=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact ``(A, B, C, D)`` at state ``x`` and input ``u`` (C, D from the CasADi Jacobian);
        ``params``: ``{"payload": kg}`` as for :meth:`output`."""
        x = np.asarray(x, float).reshape(-1)
        u = np.asarray(u, float).reshape(-1)
        m = self._payload_of(u, params)
        _, hp, hm = self._model_part(x[:self.n], m)
        ns, ni = len(self.state_names), len(self.input_names)
        C, D = np.zeros((len(self.output_names), ns)), np.zeros((len(self.output_names), ni))
        row, k = 0, 0
        for name, size in self._layout:
            if name == "state":
                C[row:row + size] = np.eye(ns)
            else:
                C[row:row + size, :self.n] = hp[k:k + size]
                if self.payload_input:
                    D[row:row + size, self.n] = hm[k:k + size]
                k += size
            row += size
        B = np.zeros((ns, ni))
        B[:, :self.n] = self.B
        return self.A.copy(), B, C, D

    def operating_point(self, pressures, payload: float | None = None) -> OperatingPoint:
        """The equilibrium with every channel at ``pressures`` (Pa, (n,), whatever ``unit``) and that
        command held; ``x`` and ``u`` are in the system's pressure unit."""
        p = np.asarray(pressures, float)
        if p.shape != (self.n,):
            raise ShapeError(f"pressures must have shape ({self.n},) (Pa, {', '.join(self.model.input_names)}); "
                             f"got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise InputError(f"pressures {p.tolist()} must be finite (Pa)")
        p = p / self.scale
        x = np.tile(p, 1 + self.n_delay)
        m = self.payload if payload is None else check_payload(payload, "payload")
        if m and not self.has_payload:
            raise ParameterError(f"model {self.model.name!r} has no payload term; payload = {payload!r} kg "
                                 "must be 0")
        u = np.r_[p, m] if self.payload_input else p.copy()
        return OperatingPoint(x=x, u=u, y=self.output(0.0, x, u, {"payload": m} if self.has_payload else None))

    # -- python-control objects ----------------------------------------------------------------------
    def nonlinear_system(self, name: str = "arm"):
        """The ``control.NonlinearIOSystem`` (continuous if ``dt`` is None, else discrete)."""
        import control

        params = {"payload": self.payload} if self.has_payload and not self.payload_input else {}
        return control.NonlinearIOSystem(
            self.update, self.output, inputs=list(self.input_names), outputs=list(self.output_names),
            states=list(self.state_names), dt=0 if self.dt is None else self.dt, name=name,
            params=params)

    #: scalar outputs that are a bending angle or the angle of its plane: not differentiable
    #: where the segment they belong to is straight (its ``bend`` is zero)
    _BEND_ANGLES = ("alpha", "beta", "theta", "phi", "kappa", "tilt", "bend_direction")

    def _straight_angles(self, op, params) -> list[str]:
        """Signal names of the chosen bending-angle outputs whose segment is straight at ``op``
        (``|bend| <= 1e-12`` rad): their Jacobian rows there may be finite (a guarded ``atan2``
        gives 0) but mean nothing, so :meth:`linearize` refuses them as it refuses a NaN row."""
        angles = [(o, s) for o, s in self._layout if s == 1 and o.rpartition(".")[2] in self._BEND_ANGLES]
        if not angles:
            return []
        bends = sorted({o.rpartition(".")[0] + "." * bool(o.rpartition(".")[0]) + "bend" for o, _ in angles})
        try:
            f = self.model.casadi_function(bends, **self._model_opts(self._payload_model))
        except (KeyError, ValueError, RuntimeError, UnknownNameError):
            return []                             # a model without a bend output: the NaN check alone
        m = self._payload_of(op.u, params)
        res = f(op.x[:self.n] * self.scale, m) if self.has_payload else f(op.x[:self.n] * self.scale)
        res = list(res) if isinstance(res, (list, tuple)) else [res]
        straight = {b for b, r in zip(bends, res) if float(np.linalg.norm(np.asarray(r, float))) <= 1e-12}
        out, row = [], 0
        for o, s in self._layout:
            prefix = o.rpartition(".")[0]
            if (o, s) in angles and (prefix + "." * bool(prefix) + "bend") in straight:
                out.append(self.output_names[row])
            row += s
        return out

    def linearize(self, pressures, payload: float | None = None, name: str = "arm_lin"):
        """``control.StateSpace`` of the linearisation at :meth:`operating_point` (same signal names);
        ``pressures`` in Pa, the system's signals in its ``unit``.

        A and B are the lag's; C (and D for a payload input) the model's CasADi Jacobian there.
        """
        import control

        op = self.operating_point(pressures, payload)
        params = {"payload": float(payload)} if payload is not None and self.has_payload else None
        A, B, C, D = self.jacobians(op.x, op.u, params)
        bad = [self.output_names[i] for i in range(C.shape[0])
               if not (np.all(np.isfinite(C[i])) and np.all(np.isfinite(D[i])))]
        bad += [o for o in self._straight_angles(op, params) if o not in bad]
        if bad:
            raise GeometryError(f"{self.model.name}: the outputs {', '.join(bad)} have no finite derivative "
                                f"at pressures {np.asarray(pressures, float).tolist()} Pa (bending angles and "
                                "their plane, e.g. alpha, beta, theta, phi, kappa, are not differentiable at a "
                                "straight arm: linearise 'bend' there)")
        return control.ss(A, B, C, D, dt=0 if self.dt is None else self.dt, inputs=list(self.input_names),
                          outputs=list(self.output_names), states=list(self.state_names), name=name)


def nonlinear_system(model, name: str = "arm", **options):
    """``ArmIO(model, **options).nonlinear_system(name)``: see :class:`ArmIO` for the options."""
    return ArmIO(model, **options).nonlinear_system(name)


def linearize(model, pressures, payload: float | None = None, name: str = "arm_lin", **options):
    """``ArmIO(model, **options).linearize(pressures, payload)``: a ``control.StateSpace``."""
    return ArmIO(model, **options).linearize(pressures, payload, name)
