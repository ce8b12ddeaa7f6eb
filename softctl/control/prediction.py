"""Prediction model of the MPC: pressure dynamics (linear) and the arm's static pose map.

The valves and hoses of a pneumatic arm behave, per channel, like a first-order lag
with a dead time: a commanded pressure ``u`` reaches the bellows as

    tau dx/dt = -x + u(t - dead_time)

discretised exactly (zero-order hold) at the controller period ``dt``. The arm itself is quasi-static on that time scale: its pose is the model's
equilibrium at the bellows pressures ``x`` and the payload. So the prediction is
linear in the commands, and only the output map (tip, length, bend) is nonlinear,
which is what lets the RTI controller condense the dynamics exactly.

Dead time ``theta = d dt + delta`` (integer ``d`` steps plus a fraction ``delta``):
during step ``j`` the bellows see ``u_{j-d-1}`` for ``delta`` and ``u_{j-d}`` for the
rest of the step, so

    x_{j+1} = a x_j + b_early u_{j-d-1} + b_late u_{j-d},
    b_late = 1 - exp(-(dt - delta)/tau),   b_early = exp(-(dt - delta)/tau) (1 - exp(-delta/tau)).

``a``, ``b_late`` and ``b_early`` are the exact zero-order-hold discretisation of the lag
over ``dt``, ``dt - delta`` and ``delta`` (for ``tau x' = -x + u`` over ``h``:
``a = exp(-h/tau)``, ``b = 1 - a``, written with ``expm1`` so that ``b`` keeps its
digits for ``h << tau``). The closed form is used rather than :func:`control.c2d` so
that commands that control an arm do not import python-control (~0.8 s); the tests
check it against ``control.c2d``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ParameterError
from .._codegen import FastFunction


@dataclass(frozen=True)
class Discretisation:
    """Per-channel discrete lag (arrays of shape (n,)).

    Attributes
    ----------
    a : state factor exp(-dt/tau)
    b_late, b_early : input factors of ``u_{j-d}`` and ``u_{j-d-1}`` (see module docstring)
    delay_steps : whole steps ``d`` of dead time
    """

    a: np.ndarray
    b_late: np.ndarray
    b_early: np.ndarray
    delay_steps: int


def _c2d_scalar_lags(tau: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) of ``tau x' = -x + u`` for each channel, exact ZOH over ``h`` s (closed form).

    Parameters
    ----------
    tau : (n,) time constants, s
    h : hold interval, s (>= 0)
    """
    if h <= 0:
        return np.ones_like(tau), np.zeros_like(tau)
    r = -h / tau
    return np.exp(r), -np.expm1(r)


def discretise_lag(tau, dt: float, dead_time: float = 0.0, n: int = 1) -> Discretisation:
    """Discretise the per-channel first-order lag with dead time (see module docstring).

    Parameters
    ----------
    tau : float or (n,) time constants, s (> 0)
    dt : controller period, s (> 0)
    dead_time : s (>= 0), same for every channel
    n : number of channels (when ``tau`` is a scalar)
    """
    tau = np.broadcast_to(np.asarray(tau, float), (n,)).copy() if np.ndim(tau) == 0 \
        else np.asarray(tau, float)
    if tau.shape != (n,):
        raise InputError(f"tau has shape {tau.shape}; expected a scalar or ({n},)")
    if not np.all(np.isfinite(tau)) or np.any(tau <= 0):
        raise InputError(f"tau = {tau.tolist()} s: every time constant must be finite and > 0")
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt = {dt!r} s must be finite and > 0")
    if not (math.isfinite(dead_time) and dead_time >= 0):
        raise InputError(f"dead_time = {dead_time!r} s must be finite and >= 0")
    d = int(math.floor(dead_time / dt + 1e-9))
    delta = dead_time - d * dt
    if delta < 1e-12 * dt:
        delta = 0.0
    a, _ = _c2d_scalar_lags(tau, dt)
    a_late, b_late = _c2d_scalar_lags(tau, dt - delta)
    _, b_delta = _c2d_scalar_lags(tau, delta)
    b_early = a_late * b_delta
    return Discretisation(a=a, b_late=b_late, b_early=b_early, delay_steps=d)


def knot_matrix(n_steps: int, knots) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear input parametrisation over the horizon.

    ``u_k = sum_j B[k, j] U_j`` with knot values ``U_j`` at steps ``knots[j]``
    (``knots[0] = 0``, ``knots[-1] = n_steps - 1``), linear in between. Returns
    ``(B, knots)``; ``knots=None`` gives one knot per step (B = identity).
    """
    if knots is None:
        k = np.arange(n_steps)
    else:
        k = np.asarray([int(v) for v in knots], int)
        if k.size > 1 and np.any(np.diff(k) <= 0):            # taken as given: never sorted
            j = int(np.flatnonzero(np.diff(k) <= 0)[0]) + 1
            raise InputError(f"knots {list(knots)} must be strictly increasing step indices; {k[j]} follows "
                             f"{k[j - 1]}")
        if k.size < 1 or k[0] != 0 or k[-1] != n_steps - 1:
            raise InputError(f"knots {list(knots)} must start at 0 and end at horizon - 1 = {n_steps - 1}")
    B = np.zeros((n_steps, k.size))
    for j in range(k.size - 1):
        t0, t1 = k[j], k[j + 1]
        s = np.arange(t0, t1 + 1)
        w = (s - t0) / (t1 - t0)
        B[s, j] = 1 - w
        B[s, j + 1] = w
    if k.size == 1:
        B[:, 0] = 1.0
    return B, k


def default_knots(n_steps: int) -> list[int]:
    """Knots dense at the start of the horizon, sparse later, Fibonacci-spaced:
    0, 1, 2, 4, 7, 12, 20, ... (the last one moved to ``n_steps - 1``).

    The first input (the one applied) and its neighbours are free; later inputs only
    shape the preview, where a piecewise-linear input loses little (the tracking RMS
    against the full-freedom IPOPT solution is reported by the benchmark: 0.6 % on the
    reference problem with horizon 20, 7 knots).
    """
    out, k, a, b = [0], 0, 1, 1
    while k + a < n_steps - 1:
        k += a
        out.append(k)
        a, b = b, a + b
    out.append(n_steps - 1)
    return sorted(set(out))


@dataclass(frozen=True)
class SoftLimit:
    """A soft output limit ``lo <= g(x) <= hi`` (``-inf``/``inf`` for one-sided), the slack
    measured in units of ``scale``."""

    name: str
    lo: float
    hi: float
    scale: float


def soft_limits_of(model) -> list[SoftLimit]:
    """The model's pose limits (:meth:`~softctl.models.base.ArmModel.limits`, rows of its
    ``limits`` output) as soft limits.

    Scale of a row: its span ``hi - lo`` when both sides are finite; else the magnitude of its
    finite bound; for a bound at 0 (a validity margin), the row's value at the middle of the
    pressure box (1 if that is 0 too). ExtenSA: length span 0.4 m and ``alpha_max^2``; foldable:
    the margin at mid pressures.
    """
    rows = list(model.limits())
    if not rows:
        return []
    mid = None
    out = []
    for j, (name, lo, hi) in enumerate(rows):
        lo, hi = float(lo), float(hi)
        if math.isfinite(lo) and math.isfinite(hi):
            scale = hi - lo
        else:
            scale = abs(lo if math.isfinite(lo) else hi)
            if scale == 0.0:
                if mid is None:
                    p_lo, p_hi = (np.asarray(v, float) for v in model.pressure_limits())
                    mid = np.asarray(model.raw(0.5 * (p_lo + p_hi))["limits"], float).reshape(-1)
                scale = abs(float(mid[j])) or 1.0
        out.append(SoftLimit(name, lo, hi, scale))
    return out


class PredictionModel:
    """Prediction of tip and pose over a horizon for one arm model.

    Parameters
    ----------
    model : an :class:`~softctl.models.base.ArmModel` (``casadi_function``, ``pressure_limits``)
    dt : controller period, s
    horizon : number of predicted steps N
    tau : pressure time constant(s), s (scalar or (n,))
    dead_time : s
    payload_model : passed to models that take a payload (``exact`` by default)
    compile : compile the stage function to C ("auto", False)

    Attributes
    ----------
    n : channels; ``lo``, ``hi`` : (n,) pressure limits, Pa
    disc : :class:`Discretisation`
    soft_limits : list of :class:`SoftLimit`: the model's pose limits
        (:func:`soft_limits_of`; ExtenSA: length and ``|bend|**2``, smooth at a straight arm;
        foldable: the validity margin; a chain: every segment's)
    has_pose : the model has ``length`` and ``bend`` outputs (a single bending segment)
    """

    def __init__(self, model, dt: float, horizon: int, tau=0.1, dead_time: float = 0.0,
                 payload_model: str = "exact", compile="auto"):
        if int(horizon) != horizon or horizon < 1:
            raise InputError(f"horizon = {horizon!r} must be a positive integer")
        self.model = model
        self.n = int(model.n_inputs)
        self.N = int(horizon)
        self.dt = float(dt)
        self.disc = discretise_lag(tau, dt, dead_time, self.n)
        lo, hi = model.pressure_limits()
        self.lo, self.hi = np.asarray(lo, float).copy(), np.asarray(hi, float).copy()
        self.scalar_inputs = tuple(getattr(model, "casadi_scalar_inputs", ()))
        opts = {}
        if "payload" in self.scalar_inputs:
            opts["payload_model"] = payload_model
        probe = model.casadi_function(None, **opts)
        names = [probe.name_out(i) for i in range(probe.n_out())]
        outs = ["tip"]
        self.has_pose = "length" in names and "bend" in names
        if self.has_pose:
            outs += ["bend", "length"]
        self.soft_limits = soft_limits_of(model)
        if self.soft_limits:
            outs.append("limits")
        self._outs = outs
        self.n_soft = len(self.soft_limits)
        self._payload_model = payload_model
        self._compile = compile
        self.stage, self.stage_sx = self._build_stage(opts)
        # zero payload: the model's "none" payload model gives the identical result
        # without the exact payload solve (an order of magnitude fewer operations)
        if "payload" in self.scalar_inputs and payload_model != "none":
            self.stage_zero, self.stage_zero_sx = self._build_stage({"payload_model": "none"})
        else:
            self.stage_zero, self.stage_zero_sx = self.stage, self.stage_sx
        self._pose_funs = {}
        self._pose_opts = opts
        self.compiled = self.stage.compiled
        # the stage functions write into fixed buffers: their (N, ...) views, made once,
        # per ``payload == 0``
        self._stage_views = {True: self._views(self.stage_zero), False: self._views(self.stage)}

    def _views(self, fun):
        tip, jt, cons, jct = fun.outputs
        N, n = self.N, self.n
        return tip, jt.reshape(N, n, 3), cons, jct.reshape(N, n, self.n_soft)

    def _build_stage(self, opts):
        import casadi as ca

        f = self.model.casadi_function(self._outs, **opts)
        P = ca.SX.sym("p", self.n)
        m = ca.SX.sym("payload")
        scal = [m if s == "payload" else 0.0 for s in self.scalar_inputs]
        res = f(P, *scal)
        res = res if isinstance(res, (list, tuple)) else [res]
        tip = res[0]
        named = dict(zip(self._outs, res))
        cons = named["limits"] if self.soft_limits else ca.SX(0, 1)
        # Jacobians (3, n) per stage: the mapped (3, n N) output sits in the buffer as
        # (N n, 3), i.e. (N, n, 3) = the transposed Jacobian of each stage
        dense = [ca.densify(e) for e in (tip, ca.jacobian(tip, P), cons, ca.jacobian(cons, P))]
        stage = ca.Function("softctl_stage", [P, m], dense, ["p", "payload"],
                            ["tip", "J", "cons", "Jc"])
        return FastFunction(stage.map(self.N, "serial"), compile=self._compile), stage

    def pose_sx(self, zero: bool):
        """CasADi SX function ``(p (n,) Pa, payload kg) -> (tip (3,) m, bend (2,) rad,
        length m)`` of the model (``zero``: the model's zero-payload form); models with a
        pose only."""
        return self._outputs_sx(["tip", "bend", "length"], zero, "softctl_pose")

    def tip_sx(self, zero: bool):
        """CasADi SX function ``(p (n,) Pa, payload kg) -> tip (3,) m`` of the model
        (``zero``: the model's zero-payload form)."""
        return self._outputs_sx(["tip"], zero, "softctl_tip")

    def _outputs_sx(self, outputs, zero, name):
        import casadi as ca

        opts = {"payload_model": "none"} if zero and "payload" in self.scalar_inputs \
            else self._pose_opts
        f = self.model.casadi_function(outputs, **opts)
        P = ca.SX.sym("p", self.n)
        m = ca.SX.sym("payload")
        scal = [m if s == "payload" else 0.0 for s in self.scalar_inputs]
        res = f(P, *scal)
        res = [ca.densify(e) for e in (res if isinstance(res, (list, tuple)) else [res])]
        return ca.Function(name, [P, m], res, ["p", "payload"], list(outputs))

    def _pose_function(self, zero: bool):
        import casadi as ca

        key = bool(zero)
        if key not in self._pose_funs:
            opts = {"payload_model": "none"} if zero and "payload" in self.scalar_inputs \
                else self._pose_opts
            f = self.model.casadi_function(self._outs, **opts)
            P = ca.SX.sym("p", self.n)
            m = ca.SX.sym("payload")
            scal = [m if s == "payload" else 0.0 for s in self.scalar_inputs]
            res = f(P, *scal)
            res = list(res) if isinstance(res, (list, tuple)) else [res]
            res = [ca.densify(e) for e in res]
            self._pose_funs[key] = FastFunction(ca.Function("softctl_pose", [P, m], res),
                                                compile=False)
        return self._pose_funs[key]

    # -- evaluation ------------------------------------------------------------------
    def evaluate_stages(self, X: np.ndarray, payload: float):
        """Tip, its Jacobian and the soft-limit outputs at N pressure vectors.

        Parameters
        ----------
        X : (N, n) pressures, Pa
        payload : kg

        Returns
        -------
        tip (N, 3) m; Jt (N, n, 3) = d tip/d x transposed, m/Pa; cons (N, n_soft);
        Jct (N, n, n_soft). Views into reused buffers: copy to keep.
        (:attr:`stage_sx` / :attr:`stage_zero_sx` are the one-stage SX functions.)
        """
        fun = self.stage_zero if payload == 0 else self.stage
        ins = fun.inputs
        if X is not ins[0]:
            ins[0][...] = X
        ins[1][...] = payload
        fun()
        return self._stage_views[payload == 0]

    def stage_input(self, payload: float) -> np.ndarray:
        """The (N, n) pressure buffer (Pa) that :meth:`evaluate_stages` feeds the stage
        function for ``payload``: pressures written into it need no copy."""
        return (self.stage_zero if payload == 0 else self.stage).inputs[0]

    def pose_at(self, x: np.ndarray, payload: float) -> dict:
        """Tip (3,), and bend (2,) / length for models with a pose, at pressures x (Pa)."""
        fun = self._pose_function(payload == 0)
        fun.inputs[0][...] = np.asarray(x, float).reshape(1, -1)
        fun.inputs[1][...] = payload
        out = fun()
        d = {"tip": out[0][0].copy()}
        if self.has_pose:
            d["bend"] = out[1][0].copy()
            d["length"] = float(out[2][0, 0])
        return d

    # -- linear pressure response ------------------------------------------------------
    def response_matrices(self):
        """Impulse responses of the lag over the horizon.

        Returns
        -------
        apow : (N, n) ``a**k`` for k = 1..N
        G : (n, N, M) with ``M = d + 1 + N``: ``x_k[c] = apow[k-1, c] x0[c] +
            sum_m G[c, k-1, m] w_m[c]`` where ``w = [u_{-d-1}, ..., u_{-1}, u_0, ..., u_{N-1}]``.
        """
        dsc, N, n = self.disc, self.N, self.n
        d = dsc.delay_steps
        M = d + 1 + N
        G = np.zeros((n, N, M))
        apow = np.zeros((N, n))
        for c in range(n):
            a, bl, be = dsc.a[c], dsc.b_late[c], dsc.b_early[c]
            x = np.zeros(M)
            ax = 1.0
            for k in range(N):          # x_{k+1} = a x_k + be u_{k-d-1} + bl u_{k-d}
                x = a * x
                x[k - d - 1 + d + 1] += be      # index of u_{k-d-1} in w
                x[k - d + d + 1] += bl          # index of u_{k-d}
                ax *= a
                G[c, k] = x
                apow[k, c] = ax
        return apow, G


def require_positive_int(name: str, v) -> int:
    if isinstance(v, bool) or int(v) != v or v < 1:
        raise ParameterError(f"{name} = {v!r} must be a positive integer")
    return int(v)
