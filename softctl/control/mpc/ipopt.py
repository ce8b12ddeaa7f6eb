"""Full nonlinear MPC solved by IPOPT (CasADi ``nlpsol``), the accurate reference."""
from __future__ import annotations

import math

import numpy as np

from .base import MPCBase
from .settings import MPCSettings


class IpoptController(MPCBase):
    """Full nonlinear MPC solved by IPOPT (CasADi ``nlpsol``), the accurate reference.

    Same problem as :class:`RTIController`, with every step free unless ``knots`` is
    set, the soft limits at every stage, and the nonlinear tip/pose map inside the
    NLP (exact Hessian). The predicted pressures are variables too, tied to the inputs
    by the lag's recursion as equality constraints (a lifted, multiple-shooting form):
    each stage's tip and soft outputs then depend on that stage's pressures only, so
    the Lagrangian's Hessian is block diagonal and IPOPT's sparse KKT solves are cheap
    (condensing the pressures into the inputs makes it dense). Warm-started with the
    shifted previous primal solution and the previous multipliers
    (``warm_start_init_point``, bound pushes 1e-9, adaptive barrier update): 2-3
    IPOPT iterations per step on the reference problem.
    ``info["qp_iterations"]`` holds IPOPT's iteration count.

    Second derivatives are CasADi's of the model expression. For a chain
    (:mod:`softctl.models.chain`) the default ``derivatives="implicit"`` gives exact first
    derivatives of the equilibrium and second derivatives without its curvature; IPOPT
    then converges to the same KKT point (its first-order conditions are exact) in the
    same iterations as with ``model_options={"derivatives": "unrolled"}`` (exact
    Hessians) on the two-module arm, at a sixth of the time per step; a limited-memory
    Hessian does not converge there.

    Parameters
    ----------
    model, settings, reference, u_init : as :class:`~softctl.control.mpc.base.MPCBase`
    ipopt_options : IPOPT options (``"ipopt."`` prefix optional)
    model_options : options of the model's ``casadi_function`` in the NLP (e.g.
        ``{"derivatives": "unrolled"}`` for a chain)
    """

    name = "ipopt"

    def __init__(self, model, settings: MPCSettings | None = None, reference=None, u_init=None,
                 ipopt_options: dict | None = None, model_options: dict | None = None, **overrides):
        self._ipopt_options = dict(ipopt_options or {})
        self._model_options = dict(model_options or {})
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
        nx = N * n
        # variables: scaled knots, scaled predicted pressures x_1..x_N (the lag is written
        # as equality constraints: the tip cost and soft limits of stage k depend on x_k
        # alone, so the Lagrangian's Hessian is block diagonal and IPOPT's sparse KKT
        # solves stay cheap), slack low/high per soft limit
        Z = ca.SX.sym("z", nu + nx + 2 * ns)
        x0p = ca.SX.sym("x0", n)
        hp = ca.SX.sym("hist", self.n_hist * n)     # u_{-d-1} .. u_{-1}, row-major
        Rp = ca.SX.sym("ref", N * 3)
        dp = ca.SX.sym("d", 3)
        mp = ca.SX.sym("m")
        up = ca.SX.sym("uprev", n)
        U = ca.reshape(Z[:nu], n, K)                # column j = knot j (scaled)
        Xs = ca.reshape(Z[nu: nu + nx], n, N)       # column k = x_{k+1} (scaled)
        Hm = ca.reshape(hp, n, self.n_hist)
        Rm = ca.reshape(Rp, 3, N)
        Uf = ca.mtimes(U, ca.DM(self.B.T)) * self.pscale           # (n, N) per-step inputs, Pa
        dsc = self.pred.disc
        a, be, bl, d = ca.DM(dsc.a), ca.DM(dsc.b_early), ca.DM(dsc.b_late), dsc.delay_steps

        def u_at(m):
            return Hm[:, m + d + 1] if m < 0 else Uf[:, m]

        dyn = []
        for k in range(N):          # x_{k+1} = a x_k + b_early u_{k-d-1} + b_late u_{k-d}
            prev = x0p if k == 0 else Xs[:, k - 1] * self.pscale
            xk = a * prev + be * u_at(k - d - 1) + bl * u_at(k - d)
            dyn.append(Xs[:, k] - xk / self.pscale)
        Xm = Xs * self.pscale
        outs_names = self.pred._outs
        f = self.model.casadi_function(outs_names, **({"payload_model": self._payload_model}
                                                      if "payload" in self.pred.scalar_inputs
                                                      else {}), **self._model_options)
        scal_names = self.pred.scalar_inputs
        fm = f.map(N, "serial")
        scal = [ca.repmat(mp, 1, N) if nm == "payload" else ca.DM.zeros(1, N) for nm in scal_names]
        outs = fm(Xm, *scal)
        outs = outs if isinstance(outs, (list, tuple)) else [outs]
        named = dict(zip(outs_names, outs))
        tips = named["tip"]
        e = tips + ca.repmat(dp, 1, N) - Rm
        J = s.w_tip * ca.sumsqr(e)
        dU = Uf - ca.horzcat(up, Uf[:, :-1])
        J = J + s.w_rate * ca.sumsqr(dU)
        g, lbg, ubg = [ca.vertcat(*dyn)], [0.0] * nx, [0.0] * nx
        # hard rate bounds per step
        g.append(ca.reshape(dU, -1, 1) / self.pscale)
        lbg += [-s.rate_max / self.pscale] * (n * N)
        ubg += [s.rate_max / self.pscale] * (n * N)
        for j, lim in enumerate(soft):
            sl_lo, sl_hi = Z[nu + nx + 2 * j], Z[nu + nx + 2 * j + 1]
            val = ca.reshape(named["limits"][j, :], -1, 1) / lim.scale
            if math.isfinite(lim.lo):
                g.append(val + sl_lo); lbg += [lim.lo / lim.scale] * N; ubg += [ca.inf] * N
            if math.isfinite(lim.hi):
                g.append(val - sl_hi); lbg += [-ca.inf] * N; ubg += [lim.hi / lim.scale] * N
            J = J + s.w_slack * (sl_lo ** 2 + sl_hi ** 2) + s.w_slack_l1 * (sl_lo + sl_hi)
        p = ca.vertcat(x0p, hp, Rp, dp, mp, up)
        nlp = {"x": Z, "p": p, "f": J, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-10, "ipopt.acceptable_tol": 1e-7, "ipopt.max_iter": 200,
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_strategy": "adaptive",
                "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9}
        if s.deadline_s is not None:
            opts["ipopt.max_wall_time"] = float(s.deadline_s)
        opts.update({k if k.startswith(("ipopt.", "print")) else f"ipopt.{k}": v
                     for k, v in self._ipopt_options.items()})
        #: the NLP as given to nlpsol (benchmarks solve the same NLP with other options)
        self.nlp = nlp
        solver = ca.nlpsol("softctl_nmpc", "ipopt", nlp, opts)
        self.lbx = np.concatenate([np.tile(self.lo / self.pscale, K), np.full(nx, -np.inf), np.zeros(2 * ns)])
        self.ubx = np.concatenate([np.tile(self.hi / self.pscale, K), np.full(nx, np.inf),
                                   np.full(2 * ns, np.inf)])
        self.lbg = np.array(lbg, float)
        self.ubg = np.array(ubg, float)
        if getattr(self, "zw", None) is None:
            self.zw = np.concatenate([np.tile(self.u_last / self.pscale, K),
                                      np.tile(self.u_last / self.pscale, N), np.zeros(2 * ns)])
        self.lam_g = None
        self.lam_x = None
        self._nu, self._nx = nu, nx
        return solver

    def _solve(self, x0, ref, payload):
        p = np.concatenate([self._x0, self.hist.reshape(-1), ref.reshape(-1), self.disturbance, [payload],
                            self.u_last])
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
        X = z[self._nu: self._nu + self._nx].reshape(self.N, self.n)
        Xsh = np.vstack([X[1:], X[-1:]])
        self.zw = np.concatenate([(self.B_shift @ Us).reshape(-1), Xsh.reshape(-1), z[self._nu + self._nx:]])
        self.lam_g, self.lam_x = lg, lx

    def _reject(self):
        self.lam_g = self.lam_x = None


