"""Model predictive control of bellows pressures: RTI with OSQP, and full NMPC with IPOPT.

Both controllers solve the same problem and share one step interface,
``u = mpc.make_step(estimate)`` (see :mod:`softctl.interfaces`), with an ``info``
dict after each step for the run loop's log.

Problem (horizon N, period dt, stages k = 1..N)::

    min  sum_k  w_tip |tip(x_k; m) + d - r_k|^2  +  w_rate sum_k |u_k - u_{k-1}|^2
         + sum_soft (w_slack s^2 + w_slack_l1 s)
    s.t. x_{k+1} = a x_k + b_early u_{k-d-1} + b_late u_{k-d}     (per-channel lag, exact ZOH)
         p_min <= u_k <= p_max,  |u_k - u_{k-1}| <= du_max          (hard)
         length_min - s <= length(x_k) <= length_max + s,  |bend(x_k)|^2 <= alpha_max^2 + s  (soft)

``m`` is the payload of the estimate (the EKF's, or the assumed one), ``d`` the
output-disturbance estimate (offset-free correction, from pose sensors), ``r_k`` the
reference preview at ``t + k dt``, ``u_{-1}`` the last command sent.

The inputs are parametrised piecewise-linearly over *knots* (default
:func:`~softctl.control.prediction.default_knots`: every one of the first steps
free, then coarser). Linear interpolation keeps both hard constraints exact at every
step: pressure bounds hold at the knots, hence everywhere, and a rate bound of
``du_max (t_{j+1} - t_j)`` between knots is the per-step bound. ``knots=None`` frees
every step.

:class:`RTIController` (real-time iteration): the pressure dynamics are linear, so
the predicted pressures are an affine function of the knot values, exactly; the only
linearisation is the tip/pose map, evaluated at the shifted previous plan in one
batched (compiled) CasADi call. One Gauss-Newton QP per step, condensed and small
(``K n`` knot values + one slack per soft limit), solved by OSQP objects set up once
(one without the soft-limit rows, one with them, see :class:`RTIController`): each
step updates ``Px``, ``q``, ``l``, ``u`` (and ``Ax``, soft-limit rows only) in place on
the fixed sparsity pattern, warm-started with the shifted plan.

:class:`IpoptController`: the nonlinear problem solved to convergence by IPOPT
(CasADi ``nlpsol``, exact Hessian), every step a knot by default, soft limits at
every stage; the accurate reference.

Failure handling (both): a solve that does not succeed (solver status, NaN, a
deadline ``deadline_s`` passed) is not used. The controller sends the next input of
the last feasible plan (it satisfies the bounds and the rate bound with respect to
the command before, by construction) and sets ``info["fallback"] = True``; when no
plan is left it holds the last command. Every command is finally clipped to the
pressure bounds and to the rate bound around the previous command, so no value
outside them can leave the controller.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import InputError, ParameterError, ShapeError
from ..interfaces import Estimate
from ..models.base import check_payload
from .prediction import PredictionModel, default_knots, knot_matrix


@dataclass(frozen=True)
class MPCSettings:
    """Settings of the MPC problem (SI units).

    Attributes
    ----------
    dt : controller period, s
    horizon : predicted steps N
    tau : pressure time constant, s (scalar or per channel)
    dead_time : pressure dead time, s
    rate_max : largest change of a command per step, Pa (hard)
    w_tip : tip tracking weight, 1/m^2
    w_rate : input-rate weight, 1/Pa^2
    w_slack : quadratic weight on a scaled soft-limit violation (1 = one limit span)
    w_slack_l1 : linear (exact-penalty) weight on a scaled violation
    knots : input parametrisation (list of step indices), "default", or None (every step)
    disturbance_gain : first-order filter gain (0..1) of the output-disturbance estimate
    payload_model : payload model of the prediction (extensa: "exact" or "approx")
    deadline_s : a solve slower than this is not used (fallback); None = no deadline
    eps : OSQP absolute and relative tolerance (on scaled variables)
    max_iter : OSQP iteration cap (beyond: fallback)
    compile : compile the model's stage function to C ("auto" or False)
    """

    dt: float = 0.02
    horizon: int = 20
    tau: float | tuple = 0.1
    dead_time: float = 0.0
    rate_max: float = 20e3
    w_tip: float = 1e4
    w_rate: float = 1e-10
    w_slack: float = 1e3
    w_slack_l1: float = 1e2
    knots: object = "default"
    disturbance_gain: float = 0.2
    payload_model: str = "exact"
    deadline_s: float | None = None
    w_prox: float = 1e-4
    eps: float = 1e-5
    max_iter: int = 400
    check_termination: int = 5
    compile: object = "auto"

    def __post_init__(self):
        for name in ("dt", "rate_max", "w_tip"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} = {v!r} must be a finite number > 0")
        for name in ("w_rate", "w_slack", "w_slack_l1", "dead_time"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} = {v!r} must be a finite number >= 0")
        if isinstance(self.horizon, bool) or int(self.horizon) != self.horizon or self.horizon < 2:
            raise ParameterError(f"horizon = {self.horizon!r} must be an integer >= 2")
        if not 0 <= self.disturbance_gain <= 1:
            raise ParameterError(f"disturbance_gain = {self.disturbance_gain!r} must be in [0, 1]")

    def knot_list(self):
        if isinstance(self.knots, str):
            if self.knots != "default":
                raise ParameterError(f"knots = {self.knots!r}: give 'default', None or step indices")
            return default_knots(int(self.horizon))
        return None if self.knots is None else list(self.knots)


class _Reference:
    """Constant tip target (m) as a preview source."""

    def __init__(self, tip):
        self.tip = np.asarray(tip, float).reshape(3)

    def preview(self, t, dt, n):
        return np.broadcast_to(self.tip, (n, 3))


class _GridReference:
    """Reference given on a time grid (the run loop's preview): used as it is when the
    controller asks for exactly that grid, interpolated (held at the ends) otherwise."""

    def __init__(self, times, values):
        self.t, self.v = times, values

    def preview(self, t, dt, n):
        tt = self.t
        if (tt.size >= n + 1 and abs(tt[0] - t) <= 1e-9 * max(1.0, abs(t))
                and abs((tt[1] - tt[0]) - dt) <= 1e-12 * max(1.0, dt)):
            return self.v[1: n + 1]
        times = t + dt * np.arange(1, n + 1)
        return np.stack([np.interp(times, tt, self.v[:, i]) for i in range(3)], axis=1)


class MPCBase:
    """Shared part of the two controllers: reference, history, disturbance, fallback.

    Parameters
    ----------
    model : arm model (``ArmModel`` interface)
    settings : :class:`MPCSettings` (or keyword overrides of the defaults)
    reference : object with ``preview(t, dt, n) -> (n, 3)`` tip positions (m), e.g. a
        :class:`~softctl.control.trajectory.Trajectory`; or set later with
        :meth:`set_reference` / :meth:`set_target`
    u_init : (n,) the command in force before the first step, Pa (default: zeros
        clipped to the bounds)
    """

    name = "mpc"

    def __init__(self, model, settings: MPCSettings | None = None, reference=None, u_init=None,
                 **overrides):
        s = settings if settings is not None else MPCSettings()
        if overrides:
            s = replace(s, **overrides)
        self.settings = s
        self.model = model
        knots = s.knot_list() if self._uses_knots() else None
        self.pred = PredictionModel(model, s.dt, s.horizon, s.tau, s.dead_time,
                                    payload_model=s.payload_model, compile=s.compile)
        self.n, self.N = self.pred.n, self.pred.N
        self.lo, self.hi = self.pred.lo, self.pred.hi
        self.B, self.knots = knot_matrix(self.N, knots)
        self.K = self.knots.size
        d = self.pred.disc.delay_steps
        self.n_hist = d + 1
        u0 = np.zeros(self.n) if u_init is None else _vector(u_init, self.n, "u_init")
        u0 = np.clip(u0, self.lo, self.hi)
        self.hist = np.tile(u0, (self.n_hist, 1))        # u_{-d-1} .. u_{-1}
        self.u_last = u0.copy()
        self.plan = None                                   # (N, n) per-step plan of the last good solve
        self.plan_index = 0
        self.disturbance = np.zeros(3)
        self.reference = reference
        self.pins: dict[int, float] = {}
        self.info: dict = {}
        self.steps = 0
        apow, G = self.pred.response_matrices()
        self.apow = apow
        self.G_hist = G[:, :, : self.n_hist]                # (n, N, d+1)
        self.Gh = np.ascontiguousarray(self.G_hist.transpose(1, 2, 0))   # (N, d+1, n)
        Gf = G[:, :, self.n_hist:]                          # (n, N, N)
        self.T = np.einsum("ckm,mj->kjc", Gf, self.B)      # (N, K, n): x_k[c] += T[k,j,c] U_j[c]
        # shift of the knots by one step: U'_j = u_plan(t_j + 1), held after the horizon
        Bext = np.vstack([self.B, self.B[-1:] * 0])
        Bext[-1, -1] = 1.0
        self.B_shift = Bext[np.minimum(self.knots + 1, self.N)]
        self._tip_ok = self._check_pose_tip()

    def _uses_knots(self) -> bool:
        return True

    @property
    def horizon(self) -> int:
        """Predicted steps N (the run loop sizes its reference preview with it)."""
        return self.N

    # -- reference -----------------------------------------------------------------------
    def set_reference(self, reference, values=None) -> None:
        """Reference preview source.

        Either an object with ``preview(t, dt, n) -> (n, 3)`` tip positions (m), e.g. a
        :class:`~softctl.control.trajectory.Trajectory`, or, as the run loop calls it,
        ``set_reference(times (m,), values (m, 3))``: tip positions at those times,
        interpolated for the preview.
        """
        if values is None:
            self.reference = reference
            return
        t = np.asarray(reference, float).ravel()
        v = np.asarray(values, float)
        if v.ndim != 2 or v.shape != (t.size, 3):
            raise ShapeError(f"reference values must have shape ({t.size}, 3); got {v.shape}")
        self.reference = _GridReference(t, v)

    def set_target(self, tip) -> None:
        """Track a constant tip position (3,), m."""
        self.reference = _Reference(tip)

    def pin_channel(self, channel: int, value: float | None) -> None:
        """Command ``channel`` to ``value`` (Pa) instead of optimising it; None releases it.

        For channels the tip does not depend on, such as the manipulator's gripper: the
        channel ramps to ``value`` at the rate bound and stays there, while the other
        channels track the reference. ``value`` must lie within the channel's bounds.
        """
        c = int(channel)
        if not 0 <= c < self.n:
            raise InputError(f"channel {channel!r} does not exist; the model has {self.n} (0..{self.n - 1})")
        if value is None:
            self.pins.pop(c, None)
            return
        v = float(value)
        if not (math.isfinite(v) and self.lo[c] <= v <= self.hi[c]):
            raise InputError(f"pin value {value!r} Pa of channel {c} is outside "
                             f"[{self.lo[c]:.6g}, {self.hi[c]:.6g}] Pa")
        self.pins[c] = v

    def _pinned_bounds(self):
        """Per-knot equal bounds (K, n) for the pinned channels: the value, reachable at the
        rate bound from the last command (NaN where not pinned)."""
        out = np.full((self.K, self.n), np.nan)
        r = self.settings.rate_max * (self.knots + 1.0)
        for c, v in self.pins.items():
            out[:, c] = np.clip(v, self.u_last[c] - r, self.u_last[c] + r)
        return out

    # -- the step ----------------------------------------------------------------------------
    def make_step(self, x: Estimate) -> np.ndarray:
        """Next pressure command (n,), Pa, for the estimate ``x``; details in :attr:`info`."""
        t0 = time.perf_counter()
        if self.reference is None:
            raise InputError("no reference: call set_reference() or set_target() first")
        x0 = _vector(x.pressures, self.n, "estimate pressures")
        payload = check_payload(x.payload)
        ref = np.asarray(self.reference.preview(float(x.t), self.settings.dt, self.N), float)
        if ref.shape != (self.N, 3) or not math.isfinite(float(ref.sum())):
            raise ShapeError(f"reference preview must be a finite ({self.N}, 3) array; "
                             f"got shape {ref.shape}")
        self._update_disturbance(x0, payload, x.sensors)
        F = self.apow * x0 + (self.Gh * self.hist).sum(axis=1)           # (N, n) free response
        ok, U, status, iters = self._solve(F, ref, payload)
        elapsed = time.perf_counter() - t0
        deadline = self.settings.deadline_s
        late = deadline is not None and elapsed > deadline
        if ok and not late and np.all(np.isfinite(U)):
            plan = self.B @ U.reshape(self.K, self.n)
            self.plan, self.plan_index = plan, 0
            self._accept(U)
            u = plan[0]
            fallback = False
        else:
            fallback = True
            if late and ok:
                status = f"late ({elapsed * 1e3:.3f} ms > {deadline * 1e3:.3f} ms)"
            if self.plan is not None and self.plan_index + 1 < self.N:
                self.plan_index += 1
                u = self.plan[self.plan_index]
            else:
                u = self.u_last
            self._reject()
        rmax = self.settings.rate_max
        u_sent = np.minimum(np.maximum(u, self.u_last - rmax), self.u_last + rmax)
        np.minimum(np.maximum(u_sent, self.lo, out=u_sent), self.hi, out=u_sent)
        if self.n_hist > 1:
            self.hist[:-1] = self.hist[1:]
        self.hist[-1] = u_sent
        self.u_last = u_sent
        self.steps += 1
        spent = time.perf_counter() - t0
        self.info = {"status": status, "solve_time_s": spent, "solve_time": spent,
                     "fallback": fallback, "qp_iterations": iters, "solver": self.name,
                     "disturbance": self.disturbance.copy()}
        return u_sent.copy()

    # -- offset-free correction ------------------------------------------------------------
    def _check_pose_tip(self) -> bool:
        """Whether the model's tip is the CC tip of its ``length`` and ``bend`` outputs.

        Then a measured pose (length, alpha, beta) gives a measured tip; otherwise pose
        sensors are not used for the disturbance estimate (the decision is recorded in
        :attr:`uses_pose_sensors`).
        """
        if not self.pred.has_pose:
            self.uses_pose_sensors = False
            return False
        rng = np.random.default_rng(0)
        ok = True
        for _ in range(3):
            p = self.lo + (self.hi - self.lo) * rng.random(self.n)
            pose = self.pred.pose_at(p, 0.0)
            tip = np.array(kin.cc_tip(NUMPY, pose["length"], *pose["bend"]), float)
            ok &= bool(np.allclose(tip, pose["tip"], atol=1e-9))
        self.uses_pose_sensors = ok
        return ok

    def _update_disturbance(self, x0, payload, sensors) -> None:
        if not sensors or not self._tip_ok:
            return
        keys = [k for k in ("length", "alpha", "beta") if k in sensors]
        if not keys:
            return
        pose = self.pred.pose_at(x0, payload)
        length = float(sensors.get("length", pose["length"]))
        bx, by = pose["bend"]
        th = math.hypot(bx, by)
        if "alpha" in sensors and "beta" in sensors:
            a, b = float(sensors["alpha"]), float(sensors["beta"])
            bx, by = a * math.cos(b), a * math.sin(b)
        elif "alpha" in sensors and th > 1e-9:
            bx, by = bx * float(sensors["alpha"]) / th, by * float(sensors["alpha"]) / th
        elif "beta" in sensors:
            b = float(sensors["beta"])
            bx, by = th * math.cos(b), th * math.sin(b)
        vals = (length, bx, by)
        if not all(math.isfinite(v) for v in vals):
            return
        tip_meas = np.array(kin.cc_tip(NUMPY, length, bx, by), float)
        g = self.settings.disturbance_gain
        self.disturbance = self.disturbance + g * (tip_meas - pose["tip"] - self.disturbance)

    # -- subclass hooks ----------------------------------------------------------------------
    def _solve(self, F, ref, payload):  # pragma: no cover - overridden
        raise TypeError("_solve not defined")

    def _accept(self, U) -> None:
        pass

    def _reject(self) -> None:
        pass


def _vector(v, n, what) -> np.ndarray:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be numbers, got {v!r}") from None
    if a.shape != (n,):
        raise ShapeError(f"{what} must have shape ({n},); got {np.shape(v)}")
    # a finite sum means every entry is finite; only an inf/NaN sum needs the full check
    if not math.isfinite(float(a.sum())) and not np.all(np.isfinite(a)):
        raise InputError(f"{what} = {a.tolist()} contains NaN or inf")
    return a


class _CondensedQP:
    """One OSQP problem of the RTI controller, set up once, updated in place.

    Variables: ``nu`` scaled knot values, then one slack per soft-limit side (none for
    the limit-free variant). Rows: knot bounds (``nu``), knot rates (``nu``), soft-limit
    rows (``S`` stages x ``ns`` sides, dense in the knots), slack bounds (``ns``).
    ``Px`` is the full upper triangle of the dense knot block plus the slack diagonal;
    the positions of every entry in OSQP's CSC arrays are computed once (by labelling
    the entries before conversion), so an update writes values, never a pattern.
    """

    def __init__(self, nu, n, K, lo, hi, rate_bound, n_stages, ns, side_sign, settings,
                 P_slack_val, q_slack, H0):
        import osqp
        import scipy.sparse as sp

        self.nu, self.ns = nu, ns
        nz = nu + ns
        n_soft = n_stages * ns
        rows, cols, vals = [], [], []
        for v in range(nu):
            rows.append(v); cols.append(v); vals.append(1.0)
        for j in range(K):
            for c in range(n):
                rows.append(nu + j * n + c); cols.append(j * n + c); vals.append(1.0)
                if j > 0:
                    rows.append(nu + j * n + c); cols.append((j - 1) * n + c); vals.append(-1.0)
        first = len(rows)
        for r in range(n_soft):
            si = r % ns
            for v in range(nu):
                rows.append(2 * nu + r); cols.append(v); vals.append(1.0)
            rows.append(2 * nu + r); cols.append(nu + si); vals.append(-side_sign[si])
        n_soft_vals = len(rows) - first
        for si in range(ns):
            rows.append(2 * nu + n_soft + si); cols.append(nu + si); vals.append(1.0)
        m = 2 * nu + n_soft + ns
        A = sp.csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(m, nz))
        A.sort_indices()
        pos = np.empty(len(rows), int)
        pos[A.data.astype(int) - 1] = np.arange(len(rows))
        A.data[pos] = vals
        self.Ax = A.data.copy()
        self.soft_pos = pos[first: first + n_soft_vals]
        self.soft_vals = np.array(vals[first: first + n_soft_vals]).reshape(n_soft, nu + 1)
        iu, ju = np.triu_indices(nu)
        prow = np.concatenate([iu, np.arange(nu, nz)])
        pcol = np.concatenate([ju, np.arange(nu, nz)])
        Pm = sp.csc_matrix((np.arange(1, prow.size + 1, dtype=float), (prow, pcol)), shape=(nz, nz))
        Pm.sort_indices()
        order = Pm.data.astype(int) - 1
        r_o, c_o = prow[order], pcol[order]
        self.P_slack = r_o >= nu
        self.P_flat = np.where(self.P_slack, 0, r_o * nu + c_o)
        self.P_slack_val = P_slack_val
        Pm.data[:] = self.assemble_P(H0)
        self.l = np.concatenate([np.tile(lo, K), -rate_bound, np.full(n_soft, -np.inf), np.zeros(ns)])
        self.u = np.concatenate([np.tile(hi, K), rate_bound, np.full(n_soft, np.inf),
                                 np.full(ns, np.inf)])
        self.q = np.concatenate([np.zeros(nu), np.full(ns, q_slack)])
        self.m, self.nz = m, nz
        self.q_slack = q_slack
        self.cs_last = 1.0
        self.qp = osqp.OSQP()
        s = settings
        self.qp.setup(Pm, self.q, A, self.l, self.u, verbose=False, warm_starting=True,
                      polishing=False, eps_abs=s.eps, eps_rel=s.eps, max_iter=int(s.max_iter),
                      check_termination=int(s.check_termination), adaptive_rho=True,
                      adaptive_rho_interval=25, scaling=0,
                      time_limit=1e10 if s.deadline_s is None else float(s.deadline_s))
        self.P_nnz, self.A_nnz = Pm.nnz, A.nnz
        sv = getattr(self.qp, "_solver", None)
        self._solver = sv
        #: use the solver object directly (osqp 1.x); False: the public update/solve
        self.fast = all(hasattr(sv, a) for a in ("update_data_vec", "update_data_mat",
                                                 "warm_start", "solve", "info", "solution"))
        self.x_warm = np.zeros(nz)
        self.y_warm = np.zeros(m)
        self.y_last = self.y_warm

    def assemble_P(self, H, cs: float = 1.0):
        """Px in CSC order from the dense knot Hessian H (nu, nu); slack diagonal / cs."""
        out = H.ravel()[self.P_flat]
        out[self.P_slack] = self.P_slack_val / cs
        return out

    def solve(self, H, g, up, rate0, cs, soft=None):
        """Update in place and solve; returns (ok, z, status, iterations).

        ``cs``: the step's cost normalisation (slack weights are divided by it, and the
        dual warm start is rescaled from the previous normalisation).
        """
        nu, n = self.nu, up.size
        self.q[:nu] = g
        self.q[nu:] = self.q_slack / cs
        if self.cs_last != cs:
            self.y_warm *= self.cs_last / cs
            self.cs_last = cs
        l, u = self.l, self.u
        l[nu: nu + n] = up - rate0
        u[nu: nu + n] = up + rate0
        if soft is not None:
            Ac, lo, hi = soft
            self.soft_vals[:, :nu] = Ac
            self.Ax[self.soft_pos] = self.soft_vals.ravel()
            r0 = 2 * nu
            l[r0: r0 + lo.size] = lo
            u[r0: r0 + hi.size] = hi
        Px = self.assemble_P(H, cs)
        Ax = self.Ax if soft is not None else None
        if self.fast:
            # the osqp 1.x solver object directly: the same C calls as OSQP.update/solve
            # without their per-call Python bookkeeping (~25 us); see __init__ for the check
            sv = self._solver
            sv.update_data_vec(q=self.q, l=np.maximum(l, -1e30), u=np.minimum(u, 1e30))
            sv.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            sv.warm_start(self.x_warm, self.y_warm)
            sv.solve()
            info, sol = sv.info, sv.solution
            status, iters, x, y = info.status, info.iter, np.array(sol.x), np.array(sol.y)
        else:
            if Ax is not None:
                self.qp.update(Px=Px, Ax=Ax, q=self.q, l=l, u=u)
            else:
                self.qp.update(Px=Px, q=self.q, l=l, u=u)
            self.qp.warm_start(x=self.x_warm, y=self.y_warm)
            res = self.qp.solve(raise_error=False)
            status, iters, x, y = res.info.status, res.info.iter, res.x, res.y
        ok = status in ("solved", "solved inaccurate") and bool(np.all(np.isfinite(x)))
        self.y_last = y
        return ok, x, status, int(iters)


class RTIController(MPCBase):
    """Real-time iteration MPC: one condensed Gauss-Newton QP per step, OSQP, in place.

    See the module docstring. Two OSQP problems are set up once: one without the soft
    limits, one with them. Each step first solves the limit-free QP; if its solution
    keeps every linearised soft limit at the soft stages, it is also the solution of the
    QP with limits (the slacks are zero there and the constraints inactive), so it is
    used; otherwise the QP with the limits is solved. The limit-free QP is 3x cheaper
    to refactor, and the arm is usually far from its length and bending limits.

    ``info``: ``status`` (OSQP's), ``solve_time_s`` (the whole step: linearisation, QP
    updates and solves), ``fallback``, ``qp_iterations``, ``soft_qp`` (the QP with
    limits was needed).

    Attributes
    ----------
    qp : the limit-free ``osqp.OSQP`` object; ``qp_soft``: the one with soft limits
        (None for a model without soft limits)
    """

    name = "rti"

    def __init__(self, model, settings: MPCSettings | None = None, reference=None, u_init=None,
                 **overrides):
        super().__init__(model, settings, reference, u_init, **overrides)
        self._setup()

    def _setup(self):
        s = self.settings
        n, K, N = self.n, self.K, self.N
        nu = K * n
        # decision variables in units of pscale Pa, cost divided by cscale: both O(1)
        self.pscale = float(max(np.max(np.abs(self.lo)), np.max(np.abs(self.hi)), 1.0))
        lims = self.pred.soft_limits
        sides = [(j, -1) for j, lim in enumerate(lims) if math.isfinite(lim.lo)] + \
                [(j, +1) for j, lim in enumerate(lims) if math.isfinite(lim.hi)]
        ns = len(sides)                      # one slack per finite side, shared over stages
        self.side_lim = np.array([j for j, _ in sides], int)
        self.side_sign = np.array([sg for _, sg in sides], float)
        self.side_lo = np.array([lims[j].lo for j, _ in sides], float)
        self.side_hi = np.array([lims[j].hi for j, _ in sides], float)
        self.side_scale = np.array([lims[j].scale for j, _ in sides], float)
        self.soft_stages = np.unique(np.clip(self.knots + 1, 0, N - 1)) if ns else np.zeros(0, int)
        self.Ts = self.T * self.pscale                           # (N, K, n)
        self.Ts_soft = self.Ts[self.soft_stages]
        DB = self.B - np.vstack([np.zeros((1, K)), self.B[:-1]])  # step differences of knots
        self.DB0 = DB[0].copy()
        R = np.kron(DB.T @ DB, np.eye(n)) * (s.w_rate * self.pscale ** 2)
        Xn = np.tile(np.clip(np.zeros(n), self.lo, self.hi), (N, 1))
        _, jt, _, _ = self.pred.evaluate_stages(Xn, 0.0)
        Ln = (jt.transpose(0, 2, 1)[:, :, None, :] * self.Ts[:, None, :, :]).reshape(3 * N, nu)
        Hn = s.w_tip * Ln.T @ Ln + R
        self.cscale = float(np.mean(np.diag(Hn))) or 1.0
        self.R = R / self.cscale
        self.r_rate = s.w_rate * self.pscale ** 2 / self.cscale
        self.wsq = math.sqrt(s.w_tip / self.cscale)
        self.Tsw = (self.Ts * self.wsq)[:, None, :, :]          # weighted, for the tip rows
        self.mu_max = max(0.1, s.w_prox)
        self.mu = max(1e-2, s.w_prox)  # cold start: the first steps are the hardest
        gaps = np.diff(self.knots)
        self.rate_bound = np.concatenate([np.full(n, s.rate_max),
                                          np.repeat(gaps, n) * s.rate_max]) / self.pscale
        lo, hi = self.lo / self.pscale, self.hi / self.pscale
        H0 = 2 * Hn / self.cscale
        self.qp_free = _CondensedQP(nu, n, K, lo, hi, self.rate_bound, 0, 0, self.side_sign, s,
                                    0.0, 0.0, H0)
        self.qp = self.qp_free.qp
        self.qp_soft = None
        if ns:
            self.qp_soft = _CondensedQP(nu, n, K, lo, hi, self.rate_bound, self.soft_stages.size,
                                        ns, self.side_sign, s, 2 * s.w_slack / self.cscale,
                                        s.w_slack_l1 / self.cscale, H0)
        self.Ubar = np.tile(self.u_last / self.pscale, (K, 1))        # scaled knots (K, n)
        self._H = np.zeros((nu, nu))
        self._pinned_last = False

    def _solve(self, F, ref, payload):
        N, nu = self.N, self.K * self.n
        Ubar = self.Ubar
        Ts = self.Ts
        Xbar = F + (Ts * Ubar).sum(axis=1)                              # (N, n) Pa
        tip, jt, cons, jct = self.pred.evaluate_stages(Xbar, payload)
        L = (jt.transpose(0, 2, 1)[:, :, None, :] * self.Tsw).reshape(3 * N, nu)
        ub = Ubar.reshape(nu)
        c0 = (tip + self.disturbance - ref).reshape(3 * N) * self.wsq
        H = np.dot(L.T, L, out=self._H)
        H += self.R
        # per-step normalisation: the QP OSQP sees has a mean Hessian diagonal of 1, however
        # strongly the pressure law's slope varies over the operating range
        cs = float(np.trace(H)) / nu or 1.0
        H.flat[:: nu + 1] += self.mu * cs
        up = self.u_last / self.pscale
        # the QP is in absolute knots U: residual c0 + L (U - Ubar); proximal mu |U - Ubar|^2
        g = L.T @ (c0 - L @ ub) - (self.mu * cs) * ub
        g[: self.n] -= self.r_rate * up                 # u_0 - u_{-1}: knot 0 is step 0
        f = 2.0 / cs
        H *= f
        g *= f
        self._cs = cs
        mu_used = self.mu
        qps = [q for q in (self.qp_free, self.qp_soft) if q is not None]
        if self.pins or self._pinned_last:
            pb = self._pinned_bounds().reshape(nu) / self.pscale
            base_l = np.tile(self.lo / self.pscale, self.K)
            base_u = np.tile(self.hi / self.pscale, self.K)
            m = np.isfinite(pb)
            for q in qps:
                q.l[:nu] = np.where(m, pb, base_l)
                q.u[:nu] = np.where(m, pb, base_u)
            self._pinned_last = bool(self.pins)
        qf = self.qp_free
        qf.x_warm[:nu] = ub
        ok, z, status, iters = qf.solve(H, g, up, self.rate_bound[: self.n], cs)
        self._used = qf
        self.soft_used = False
        if self.qp_soft is not None and ok:
            ks = self.soft_stages
            # linearised soft outputs at the solution: cons + Jc Ts (U - Ubar), soft stages
            dX = np.einsum("kjc,jc->kc", self.Ts_soft, (z[:nu] - ub).reshape(self.K, self.n))
            glin = (cons[ks] + np.einsum("kcj,kc->kj", jct[ks], dX))[:, self.side_lim]
            if np.maximum(self.side_lo - glin, glin - self.side_hi).max() > 1e-12:
                Ac = jct[ks].transpose(0, 2, 1)[:, self.side_lim, None, :] * Ts[ks][:, None, :, :]
                Ac = Ac.reshape(ks.size, self.side_lim.size, nu) / self.side_scale[None, :, None]
                gbar = cons[ks][:, self.side_lim] / self.side_scale - Ac @ ub       # (S, ns)
                sl, sh = self.side_lo / self.side_scale, self.side_hi / self.side_scale
                lo = np.where(self.side_sign < 0, sl - gbar, -np.inf).ravel()
                hi = np.where(self.side_sign > 0, sh - gbar, np.inf).ravel()
                qs = self.qp_soft
                qs.x_warm[:nu] = ub
                it0 = iters
                ok, z, status, iters = qs.solve(H, g, up, self.rate_bound[: self.n], cs,
                                                (Ac.reshape(-1, nu), lo, hi))
                iters += it0
                self._used = qs
                self.soft_used = True
        # adaptive proximal weight (Levenberg-Marquardt style): a hard QP (many ADMM
        # iterations, typical of rate-limited transients) raises it for the next step,
        # an easy one lowers it back towards w_prox, where it barely biases the plan
        if not ok or iters > self.settings.max_iter // 4:
            self.mu = min(mu_used * 10.0, self.mu_max)
        elif iters <= 50:
            self.mu = max(mu_used / 3.0, self.settings.w_prox)
        return ok, z[:nu] * self.pscale, status, iters

    def make_step(self, x: Estimate) -> np.ndarray:
        u = super().make_step(x)
        self.info["soft_qp"] = bool(getattr(self, "soft_used", False))
        return u

    def _accept(self, U):
        self.Ubar = self.B_shift @ (U.reshape(self.K, self.n) / self.pscale)
        self._used.y_warm = self._used.y_last.copy()

    def _reject(self):
        # linearise next time around what will be sent instead: the rest of the plan
        if self.plan is not None:
            rem = self.plan[min(self.plan_index, self.N - 1):]
            full = np.vstack([rem, np.repeat(rem[-1:], self.N - rem.shape[0], axis=0)])
            self.Ubar = full[self.knots] / self.pscale
        for q in (self.qp_free, self.qp_soft):
            if q is not None:
                q.y_warm = np.zeros(q.m)


class IpoptController(MPCBase):
    """Full nonlinear MPC solved by IPOPT (CasADi ``nlpsol``), the accurate reference.

    Same problem as :class:`RTIController`, with every step free unless ``knots`` is
    set, the soft limits at every stage, and the nonlinear tip/pose map inside the
    NLP (exact Hessian). Warm-started with the shifted previous solution.
    ``info["qp_iterations"]`` holds IPOPT's iteration count.
    """

    name = "ipopt"

    def __init__(self, model, settings: MPCSettings | None = None, reference=None, u_init=None,
                 ipopt_options: dict | None = None, **overrides):
        self._ipopt_options = dict(ipopt_options or {})
        if settings is None:
            settings = MPCSettings()
        if "knots" not in overrides and settings.knots == "default":
            overrides["knots"] = None
        super().__init__(model, settings, reference, u_init, **overrides)
        self._solvers = {}
        self._solver(zero=True)

    def _solver(self, zero: bool):
        """The NLP solver for zero payload (the model's cheaper "none" payload model,
        identical there) or for a general payload; built on first use."""
        key = bool(zero) and "payload" in self.pred.scalar_inputs
        if key not in self._solvers:
            self._payload_model = "none" if key else self.settings.payload_model
            self._solvers[key] = self._build()
        return self._solvers[key]

    def _build(self):
        import casadi as ca

        s = self.settings
        n, K, N = self.n, self.K, self.N
        nu = K * n
        soft = self.pred.soft_limits
        ns = len(soft)
        self.pscale = float(max(np.max(np.abs(self.lo)), np.max(np.abs(self.hi)), 1.0))
        Z = ca.SX.sym("z", nu + 2 * ns)             # scaled knots, slack low/high per limit
        Fp = ca.SX.sym("F", N * n)                  # free response (row-major (N, n))
        Rp = ca.SX.sym("ref", N * 3)
        dp = ca.SX.sym("d", 3)
        mp = ca.SX.sym("m")
        up = ca.SX.sym("uprev", n)
        U = ca.reshape(Z[:nu], n, K)                # column j = knot j (scaled)
        Fm = ca.reshape(Fp, n, N)
        Rm = ca.reshape(Rp, 3, N)
        # x_k = F_k + sum_j T[k, j, :] * U_j * pscale
        Tm = self.T * self.pscale
        X = []
        for k in range(N):
            xk = Fm[:, k]
            for j in range(K):
                coef = Tm[k, j]
                if np.any(coef != 0):
                    xk = xk + ca.DM(coef) * U[:, j]
            X.append(xk)
        Xm = ca.horzcat(*X)
        outs_names = self.pred._outs
        f = self.model.casadi_function(outs_names, **({"payload_model": self._payload_model}
                                                      if "payload" in self.pred.scalar_inputs
                                                      else {}))
        scal_names = self.pred.scalar_inputs
        fm = f.map(N, "serial")
        scal = [ca.repmat(mp, 1, N) if nm == "payload" else ca.DM.zeros(1, N) for nm in scal_names]
        outs = fm(Xm, *scal)
        outs = outs if isinstance(outs, (list, tuple)) else [outs]
        named = dict(zip(outs_names, outs))
        tips = named["tip"]
        e = tips + ca.repmat(dp, 1, N) - Rm
        J = s.w_tip * ca.sumsqr(e)
        Uf = ca.mtimes(U, ca.DM(self.B.T)) * self.pscale           # (n, N) per-step inputs
        dU = Uf - ca.horzcat(up, Uf[:, :-1])
        J = J + s.w_rate * ca.sumsqr(dU)
        g, lbg, ubg = [], [], []
        # hard rate bounds per step
        g.append(ca.reshape(dU, -1, 1) / self.pscale)
        lbg += [-s.rate_max / self.pscale] * (n * N)
        ubg += [s.rate_max / self.pscale] * (n * N)
        for j, lim in enumerate(soft):
            sl_lo, sl_hi = Z[nu + 2 * j], Z[nu + 2 * j + 1]
            val = (ca.sum1(named["bend"] ** 2) if lim.name == "bend_sq" else named[lim.name])
            val = ca.reshape(val, -1, 1) / lim.scale
            if math.isfinite(lim.lo):
                g.append(val + sl_lo); lbg += [lim.lo / lim.scale] * N; ubg += [ca.inf] * N
            if math.isfinite(lim.hi):
                g.append(val - sl_hi); lbg += [-ca.inf] * N; ubg += [lim.hi / lim.scale] * N
            J = J + s.w_slack * (sl_lo ** 2 + sl_hi ** 2) + s.w_slack_l1 * (sl_lo + sl_hi)
        p = ca.vertcat(Fp, Rp, dp, mp, up)
        nlp = {"x": Z, "p": p, "f": J, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-10, "ipopt.acceptable_tol": 1e-7, "ipopt.max_iter": 200,
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_strategy": "adaptive",
                "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9}
        if s.deadline_s is not None:
            opts["ipopt.max_wall_time"] = float(s.deadline_s)
        opts.update({k if k.startswith(("ipopt.", "print")) else f"ipopt.{k}": v
                     for k, v in self._ipopt_options.items()})
        solver = ca.nlpsol("softctl_nmpc", "ipopt", nlp, opts)
        self.lbx = np.concatenate([np.tile(self.lo / self.pscale, K), np.zeros(2 * ns)])
        self.ubx = np.concatenate([np.tile(self.hi / self.pscale, K), np.full(2 * ns, np.inf)])
        self.lbg = np.array(lbg, float)
        self.ubg = np.array(ubg, float)
        if getattr(self, "zw", None) is None:
            self.zw = np.concatenate([np.tile(self.u_last / self.pscale, K), np.zeros(2 * ns)])
        self.lam_g = None
        self.lam_x = None
        self._nu = nu
        return solver

    def _solve(self, F, ref, payload):
        p = np.concatenate([F.reshape(-1), ref.reshape(-1), self.disturbance, [payload], self.u_last])
        lbx, ubx = self.lbx, self.ubx
        if self.pins:
            pb = self._pinned_bounds().reshape(-1) / self.pscale
            m = np.isfinite(pb)
            lbx, ubx = lbx.copy(), ubx.copy()
            lbx[: self._nu][m] = pb[m]
            ubx[: self._nu][m] = pb[m]
        args = dict(x0=np.clip(self.zw, lbx, ubx), p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        if self.lam_g is not None:
            args["lam_g0"] = self.lam_g
            args["lam_x0"] = self.lam_x
        solver = self._solver(payload == 0)
        r = solver(**args)
        st = solver.stats()
        status = st.get("return_status", "unknown")
        ok = bool(st.get("success", False)) or status == "Solved_To_Acceptable_Level"
        z = np.asarray(r["x"]).reshape(-1)
        self._last = (z, np.asarray(r["lam_g"]).reshape(-1), np.asarray(r["lam_x"]).reshape(-1))
        return ok, z[: self._nu] * self.pscale, status, int(st.get("iter_count", -1))

    def _accept(self, U):
        z, lg, lx = self._last
        Us = U.reshape(self.K, self.n) / self.pscale
        self.zw = np.concatenate([(self.B_shift @ Us).reshape(-1), z[self._nu:]])
        self.lam_g, self.lam_x = lg, lx

    def _reject(self):
        self.lam_g = self.lam_x = None


CONTROLLERS = {"rti": RTIController, "ipopt": IpoptController}


def make_controller(model, solver: str = "rti", settings: MPCSettings | None = None, **kw):
    """An MPC for ``model`` by solver name: ``rti`` (OSQP) or ``ipopt``."""
    from ..errors import UnknownNameError

    try:
        cls = CONTROLLERS[solver]
    except KeyError:
        raise UnknownNameError(f"unknown MPC solver {solver!r}; available: {', '.join(CONTROLLERS)}") \
            from None
    return cls(model, settings, **kw)
