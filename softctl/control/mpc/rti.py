"""Real-time iteration MPC: one condensed Gauss-Newton QP per step (DAQP or OSQP), or the
whole step as generated C (``backend="c"``)."""
from __future__ import annotations

import math

import numpy as np

from ...errors import ParameterError
from .base import MPCBase
from .settings import DENSE_MAX_VARIABLES, MPCSettings

#: backends of :class:`RTIController`
BACKENDS = ("python", "c")


def daqp_available() -> bool:
    """Whether the dense QP solver (the ``daqp`` package) can be imported."""
    try:
        import daqp  # noqa: F401
    except ImportError:
        return False
    return True


def choose_qp_solver(setting: str, n_variables: int) -> str:
    """The QP solver ``qp_solver=setting`` means for a QP of ``n_variables`` variables.

    ``"auto"``: DAQP if installed and ``n_variables <= DENSE_MAX_VARIABLES``, else OSQP.
    An explicit ``"daqp"`` without the package raises :class:`ParameterError`.
    """
    if setting == "osqp":
        return "osqp"
    if setting == "daqp":
        if not daqp_available():
            raise ParameterError("qp_solver = 'daqp' needs the daqp package (pip install daqp)")
        return "daqp"
    return "daqp" if n_variables <= DENSE_MAX_VARIABLES and daqp_available() else "osqp"


class RTIController(MPCBase):
    """Real-time iteration MPC: one condensed Gauss-Newton QP per step, updated in place.

    See the package docstring. Two QPs are set up once: one without the soft limits,
    one with them. Each step first solves the limit-free QP; if its solution keeps every
    linearised soft limit at the soft stages, it is also the solution of the QP with
    limits (the slacks are zero there and the constraints inactive), so it is used;
    otherwise the QP with the limits is solved. The arm is usually far from its length
    and bending limits, and the limit-free QP is the cheaper one.

    Parameters
    ----------
    model, settings, reference, u_init : as :class:`~softctl.control.mpc.base.MPCBase`
    backend : ``"python"`` (default: condensing in numpy, the QP solver of
        ``settings.qp_solver``) or ``"c"``: the whole step (rollout, model and
        Jacobians, condensing, DAQP, soft limits, fallback, offset-free correction) in
        the C library :func:`softctl.export.export_c` writes, compiled with the system C
        compiler and called through ctypes (:class:`~softctl.control.mpc.c_backend.CStep`).
        Same commands as the Python dense path to within the QP tolerance.
    c_options : options of the C build (``precision="double"|"single"``, ``cflags``)

    ``info``: ``status`` (the QP solver's), ``solve_time_s`` (the whole step:
    linearisation, QP updates and solves), ``fallback``, ``qp_iterations``, ``soft_qp``
    (the QP with limits was needed), ``qp_solver``, ``disturbance`` (3,) m, and the
    offset-free correction's plausibility test
    (:meth:`~softctl.control.mpc.base.MPCBase._update_disturbance`):
    ``disturbance_rejects`` (measured tips rejected so far), ``disturbance_rejected`` (this
    step's was), ``disturbance_innovation_m`` (``|measured - model tip|`` of this step's
    measurement, m; None without one). The scalars go into the run loop's log
    (``ctrl_disturbance_rejects``, ...).

    Attributes
    ----------
    qp_solver : ``"daqp"`` or ``"osqp"``, the solver in use
    qp_free, qp_soft : the QP objects (:class:`~.dense_qp.DenseQP` or
        :class:`~.osqp_qp.CondensedOSQP`); ``qp_soft`` is None for a model without
        soft limits
    qp : for OSQP the limit-free ``osqp.OSQP`` object; for DAQP ``qp_free``
    """

    name = "rti"

    def __init__(self, model, settings: MPCSettings | None = None, reference=None, u_init=None,
                 backend: str = "python", c_options: dict | None = None, **overrides):
        if backend not in BACKENDS:
            raise ParameterError(f"backend = {backend!r}; allowed: {', '.join(BACKENDS)}")
        super().__init__(model, settings, reference, u_init, **overrides)
        self.backend = backend
        nz = self.K * self.n + len(self.pred.soft_limits) * 2
        if backend == "c":
            if self.settings.qp_solver == "osqp":
                raise ParameterError("backend = 'c' solves the dense QP with DAQP (vendored in the "
                                     "generated C); qp_solver = 'osqp' is Python only")
            self.qp_solver = "daqp"
        else:
            self.qp_solver = choose_qp_solver(self.settings.qp_solver, nz)
        self._setup()
        self._c = None
        if backend == "c":
            from .c_backend import CStep

            self._c = CStep(self, **(c_options or {}))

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
        # the same response as matrices, X.ravel() = F.ravel() + Tm @ U.ravel() (block diagonal
        # per channel): one matmul per step where a broadcast product and a sum allocate (N, K, n)
        self.Tm = np.einsum("kjc,cd->kcjd", self.Ts, np.eye(n)).reshape(N * n, nu)
        self.Tm_soft = np.einsum("kjc,cd->kcjd", self.Ts_soft, np.eye(n)).reshape(-1, nu)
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
        if self.qp_solver == "osqp":
            self.mu = max(1e-2, s.w_prox)  # cold start: the first steps are the hardest for ADMM
        else:
            self.mu = s.w_prox
        gaps = np.diff(self.knots)
        self.rate_bound = np.concatenate([np.full(n, s.rate_max),
                                          np.repeat(gaps, n) * s.rate_max]) / self.pscale
        lo, hi = self.lo / self.pscale, self.hi / self.pscale
        H0 = 2 * Hn / self.cscale
        if self.qp_solver == "daqp":
            from .dense_qp import DenseQP as QP
        else:
            from .osqp_qp import CondensedOSQP as QP
        self.P_slack = 2 * s.w_slack / self.cscale
        self.q_slack = s.w_slack_l1 / self.cscale
        self.qp_free = QP(nu, n, K, lo, hi, self.rate_bound, 0, 0, self.side_sign, s, 0.0, 0.0, H0)
        self.qp = self.qp_free if self.qp_solver == "daqp" else self.qp_free.qp
        self.qp_soft = None
        if ns:
            self.qp_soft = QP(nu, n, K, lo, hi, self.rate_bound, self.soft_stages.size, ns,
                              self.side_sign, s, self.P_slack, self.q_slack, H0)
        # the predicted pressures X.ravel() = Afree @ [x0, hist.ravel(), U.ravel()]: the
        # free response (lag from the estimate and the commands sent) and the knots'
        # response in one matmul; w holds that vector, its tail the scaled knots Ubar
        nh = self.n_hist
        eye = np.eye(n)
        A_x0 = np.einsum("kc,cd->kcd", self.apow, eye).reshape(N * n, n)
        A_hist = np.einsum("kmc,cd->kcmd", self.Gh, eye).reshape(N * n, nh * n)
        self._Afree = np.hstack([A_x0, A_hist, self.Tm])
        self._w = np.zeros((1 + nh) * n + nu)
        self._w_x0 = self._w[:n]
        self._w[n: (1 + nh) * n] = self.hist.reshape(-1)
        self.hist = self._w[n: (1 + nh) * n].reshape(nh, n)      # updated in place by make_step
        self._ub = self._w[(1 + nh) * n:]
        self.Ubar = self._ub.reshape(K, n)                           # scaled knots (K, n), a view of w
        self.Ubar[...] = self.u_last / self.pscale
        # the plan (Pa) and the next step's shifted knots (scaled) from the knots U (Pa), one matmul
        self._B_plan_shift = np.vstack([self.B, self.B_shift / self.pscale])
        self._Ubar_next = None
        self._stage_in = {}                          # payload == 0 -> the stage input (N, n) and flat
        self._rate0 = self.rate_bound[:n].copy()
        self._g_rate = self.r_rate / self.pscale                   # u_0 - u_{-1} term per Pa of u_{-1}
        # per-step buffers: numpy's fixed cost per call (~1 us) dominates arrays this small,
        # so the step writes into these with out= and keeps the views it needs
        self._H = np.zeros((nu, nu))
        self._Hdiag = self._H.reshape(-1)[:: nu + 1]               # a writable view of the diagonal
        # the tip rows per stage: L_k (3, nu) = Jt_k' (3, n) @ Tw_k (n, nu), one batched
        # matmul (Tw_k is the weighted response of stage k, block diagonal per channel)
        self._Tw = np.ascontiguousarray((self.Tm * self.wsq).reshape(N, n, nu))
        self._L3 = np.zeros((N, 3, nu))
        self._L = self._L3.reshape(3 * N, nu)
        self._C0 = np.zeros((N, 3))
        self._c0 = self._C0.reshape(3 * N)
        self._Lub = np.zeros(3 * N)
        self._g = np.zeros(nu)
        self._g0 = self._g[:n]
        self._gtmp = np.zeros(nu)
        self._gtmp0 = self._gtmp[:n]
        if ns:
            # the soft-limit check at the solution reads the soft stages' outputs and
            # Jacobians straight from the stage function's buffers: flat indices of
            # cons[k, lim] in (N, n_soft) and of jct[k, c, lim] in (N, n, n_soft)
            S, nsoft = self.soft_stages.size, len(lims)
            ks, lim = self.soft_stages[:, None], self.side_lim[None, :]
            self._cons_idx = (ks * nsoft + lim)[:, None, :]                      # (S, 1, ns)
            self._jct_idx = (ks[:, :, None] * n + np.arange(n)[None, :, None]) * nsoft \
                + self.side_lim[None, None, :]                                  # (S, n, ns)
            # sign * g > sign * bound + tol: the lower side of a limit (sign -1) or its upper
            self._side_tol = (np.where(self.side_sign < 0, self.side_lo, self.side_hi)
                              * self.side_sign + 1e-12)
            self._dz = np.zeros(nu)
            self._dXs = np.zeros(S * n)
            self._dXs3 = self._dXs.reshape(S, 1, n)
            self._gl = np.zeros((S, 1, ns))
        self._pinned_last = False
        self._used = self.qp_free
        self.soft_used = False

    def condense(self, x0, ref, payload):
        """The step's QP data around the shifted plan.

        Parameters
        ----------
        x0 : (n,) estimated pressures, Pa; ref : (N, 3) reference, m; payload : kg
        (the commands already sent are :attr:`hist`, the shifted plan :attr:`Ubar`)

        Returns
        -------
        H (nu, nu), g (nu,): the normalised QP cost ``0.5 U' H U + g' U`` over the scaled
        knots; cs: the normalisation; (cons (N, n_soft), jct (N, n, n_soft)): the soft
        outputs and their Jacobians at the linearisation point. All are views of buffers
        the next step overwrites: copy to keep.
        """
        nu, n = self.K * self.n, self.n
        ub = self._ub
        self._w_x0[...] = x0
        key = payload == 0
        if key not in self._stage_in:
            X = self.pred.stage_input(payload)
            self._stage_in[key] = (X, X.reshape(-1))
        Xbar, xbar = self._stage_in[key]                                 # (N, n) Pa
        np.matmul(self._Afree, self._w, out=xbar)
        tip, jt, cons, jct = self.pred.evaluate_stages(Xbar, payload)
        L = self._L
        np.matmul(jt.transpose(0, 2, 1), self._Tw, out=self._L3)
        c0 = self._c0
        np.add(tip, self.disturbance, out=self._C0)
        self._C0 -= ref
        c0 *= self.wsq
        H = np.dot(L.T, L, out=self._H)
        H += self.R
        # per-step normalisation: the QP the solver sees has a mean Hessian diagonal of 1,
        # however strongly the pressure law's slope varies over the operating range
        cs = self._Hdiag.sum() / nu or 1.0
        mc = self.mu * cs
        self._Hdiag += mc
        # the QP is in absolute knots U: residual c0 + L (U - Ubar); proximal mu |U - Ubar|^2
        c0 -= np.dot(L, ub, out=self._Lub)
        g = np.dot(L.T, c0, out=self._g)
        g -= np.multiply(ub, mc, out=self._gtmp)
        self._g0 -= np.multiply(self.u_last, self._g_rate, out=self._gtmp0)  # u_0 - u_{-1}: knot 0 is step 0
        f = 2.0 / cs
        H *= f
        g *= f
        return H, g, cs, (cons, jct)

    def _soft_violated(self, z, ub, cons, jct) -> bool:
        """Whether the limit-free solution ``z`` breaks a linearised soft limit at a soft
        stage: ``cons + Jc' Ts (U - Ubar)`` outside ``[lo, hi]`` by more than 1e-12."""
        np.subtract(z[: ub.size], ub, out=self._dz)
        np.matmul(self.Tm_soft, self._dz, out=self._dXs)                  # (S n,) Pa
        # ndarray.take rather than np.take: the function form's dispatch costs more than the gather
        gl = np.matmul(self._dXs3, jct.take(self._jct_idx), out=self._gl)   # (S, 1, ns)
        gl += cons.take(self._cons_idx)
        gl *= self.side_sign
        return bool((gl > self._side_tol).any())

    def _solve(self, x0, ref, payload):
        nu = self.K * self.n
        H, g, cs, (cons, jct) = self.condense(x0, ref, payload)
        ub = self._ub
        up = self.u_last / self.pscale
        self._cs = cs
        mu_used = self.mu
        if self.pins or self._pinned_last:
            qps = [q for q in (self.qp_free, self.qp_soft) if q is not None]
            pb = self._pinned_bounds().reshape(nu) / self.pscale
            base_l = np.tile(self.lo / self.pscale, self.K)
            base_u = np.tile(self.hi / self.pscale, self.K)
            m = np.isfinite(pb)
            for q in qps:
                q.set_knot_bounds(np.where(m, pb, base_l), np.where(m, pb, base_u))
            self._pinned_last = bool(self.pins)
        qf = self.qp_free
        if self.qp_solver == "osqp":         # ADMM starts from the shifted plan; DAQP from its active set
            qf.x_warm[:nu] = ub
        ok, z, status, iters = qf.solve(H, g, up, self._rate0, cs)
        self._used = qf
        self.soft_used = False
        if self.qp_soft is not None and ok and self._soft_violated(z, ub, cons, jct):
            ks = self.soft_stages
            Ts = self.Ts
            Ac = jct[ks].transpose(0, 2, 1)[:, self.side_lim, None, :] * Ts[ks][:, None, :, :]
            Ac = Ac.reshape(ks.size, self.side_lim.size, nu) / self.side_scale[None, :, None]
            gbar = cons[ks][:, self.side_lim] / self.side_scale - Ac @ ub       # (S, ns)
            sl, sh = self.side_lo / self.side_scale, self.side_hi / self.side_scale
            lo = np.where(self.side_sign < 0, sl - gbar, -np.inf).ravel()
            hi = np.where(self.side_sign > 0, sh - gbar, np.inf).ravel()
            qs = self.qp_soft
            if self.qp_solver == "osqp":
                qs.x_warm[:nu] = ub
            it0 = iters
            ok, z, status, iters = qs.solve(H, g, up, self._rate0, cs, (Ac.reshape(-1, nu), lo, hi))
            iters += it0
            self._used = qs
            self.soft_used = True
        self.mu = qf.next_mu(mu_used, ok, iters, self.settings.w_prox, self.mu_max)
        return ok, z[:nu] * self.pscale, status, iters

    def make_step(self, x):
        if self._c is not None:
            return self._c.make_step(x)
        u = super().make_step(x)
        self.info["soft_qp"] = bool(self.soft_used)
        self.info["qp_solver"] = self.qp_solver
        return u

    def qp_routes(self) -> dict:
        """How the C step (``backend="c"``) solved its QPs since it was made, by route
        (``softctl_mpc_routes``; :meth:`~softctl.control.mpc.c_backend.CStep.routes`):
        ``minimiser``, ``least_distance``, ``daqp`` for the limit-free QP and
        ``soft_least_distance``, ``soft_daqp`` for the QP with the soft limits.
        :class:`ParameterError` on the Python backend, where DAQP's own set-up solves every QP."""
        if self._c is None:
            raise ParameterError(f"qp_routes() counts the C step's QP routes; this controller's "
                                 f"backend is {self.backend!r} (use backend='c')")
        return self._c.routes()

    def pin_channel(self, channel: int, value: float | None) -> None:
        before = dict(self.pins)
        super().pin_channel(channel, value)
        if self._c is not None:
            try:
                self._c.set_pins(self.pins)
            except Exception:
                self.pins = before          # the C struct keeps these too (CStep.set_pins)
                raise

    def _plan(self, U):
        W = np.matmul(self._B_plan_shift, U.reshape(self.K, self.n))
        self._Ubar_next = W[self.N:]
        return W[: self.N]

    def _accept(self, U):
        self.Ubar[...] = self._Ubar_next
        self._used.accept()

    def _reject(self):
        # linearise next time around what will be sent instead: the rest of the plan
        if self.plan is not None:
            rem = self.plan[min(self.plan_index, self.N - 1):]
            full = np.vstack([rem, np.repeat(rem[-1:], self.N - rem.shape[0], axis=0)])
            self.Ubar[...] = full[self.knots] / self.pscale
        for q in (self.qp_free, self.qp_soft):
            if q is not None:
                q.reset()
