"""Dense backend of the RTI controller: the condensed QP solved by DAQP (dual active set).

The QP is the one :class:`~softctl.control.mpc.osqp_qp.CondensedOSQP` solves, written
for a dense active-set solver:

* variables ``z = [U (nu scaled knot values), s (ns slacks)]`` (no slacks in the
  limit-free variant);
* simple bounds on every variable: the pressure bounds of each knot (equal bounds for a
  pinned channel), for knot 0 intersected with the rate bound around the last command
  (``|U_0 - u_{-1}| <= du_max`` is a bound on ``U_0`` alone, so it is written as one:
  the same feasible set as OSQP's separate row), and ``s >= 0``;
* general rows: the knot rates ``|U_j - U_{j-1}| <= du_max (t_j - t_{j-1})`` for
  ``j >= 1``, then the linearised soft limits ``lo <= a_r' U - sign_r s_r <= hi``.

Each solve starts from the previous step's active set (DAQP's ``dual_start``: the
constraints with a nonzero multiplier in the last solution used), the warm start that
makes an active-set method cheap in receding horizon, where the active set rarely
changes. The solve is DAQP's one-shot call rather than an updated ``daqp.Model``: the
one-shot set-up first tests the unconstrained minimiser and skips forming the dual
problem when it is feasible (the common step), which ``Model.update`` does not.
"""
from __future__ import annotations

import math

import numpy as np

#: DAQP exit flags accepted as a solution (optimal; optimal within rounding)
_OK_FLAGS = (1, 4)
_INF = 1e30


class DenseQP:
    """One DAQP problem of the RTI controller, set up once, updated in place.

    Parameters
    ----------
    nu, n, K : knot variables, channels, knots
    lo, hi : (n,) scaled pressure bounds
    rate_bound : (nu,) scaled rate bound per knot variable (knot 0: per step)
    n_stages, ns : soft stages and soft sides (0, 0 for the limit-free QP)
    side_sign : (ns,) -1 for a lower side, +1 for an upper side
    settings : the controller's :class:`~softctl.control.mpc.MPCSettings`
    P_slack_val : slack Hessian diagonal (before the per-step normalisation)
    q_slack : slack linear cost (before the per-step normalisation)
    H0 : (nu, nu) a representative Hessian for the set-up
    """

    kind = "daqp"
    #: smallest slack Hessian diagonal of the normalised QP (whose knot block has a mean
    #: diagonal of 2): an L1-only penalty (``w_slack = 0``) gets this small quadratic term,
    #: because DAQP factorises the Hessian and cycles on a (nearly) singular one
    SLACK_FLOOR = 1e-4

    def __init__(self, nu, n, K, lo, hi, rate_bound, n_stages, ns, side_sign, settings,
                 P_slack_val, q_slack, H0):
        import daqp

        self.nu, self.ns, self.n = nu, ns, n
        nz = nu + ns
        n_soft = n_stages * ns
        m_rate = nu - n
        mA = m_rate + n_soft
        self.nz, self.m = nz, nz + mA
        A = np.zeros((mA, nz))
        for r in range(m_rate):
            A[r, n + r] = 1.0                 # U_{j} - U_{j-1} for knot j >= 1
            A[r, r] = -1.0
        for r in range(n_soft):
            A[m_rate + r, nu + r % ns] = -side_sign[r % ns]
        self.A = A
        self.m_rate = m_rate
        self.rate_bound = np.asarray(rate_bound, float)
        self.bu = np.concatenate([np.tile(hi, K), np.full(ns, _INF), self.rate_bound[n:],
                                  np.full(n_soft, _INF)])
        self.bl = np.concatenate([np.tile(lo, K), np.zeros(ns), -self.rate_bound[n:],
                                  np.full(n_soft, -_INF)])
        self.set_knot_bounds(self.bl[:nu], self.bu[:nu])
        self.P_slack_val = float(P_slack_val)
        self.q_slack = float(q_slack)
        self.H = np.zeros((nz, nz))
        self.H[:nu, :nu] = H0
        self._slack_diag = (np.arange(nu, nz), np.arange(nu, nz))
        self.H[self._slack_diag] = max(self.P_slack_val, self.SLACK_FLOOR)
        self.f = np.zeros(nz)
        self._daqp = daqp
        self._opts = {"primal_tol": float(settings.qp_tol), "iter_limit": int(settings.max_iter),
                      "eq_reduction": daqp.EQ_REDUCTION_OFF}
        self._sense0 = np.zeros(self.m, dtype=np.intc)
        self.lam_warm = None
        self.x_warm = np.zeros(nz)
        self.lam = np.zeros(self.m)

    def set_knot_bounds(self, lb, ub) -> None:
        """Scaled bounds of the knot values (nu,) (pinned channels: equal bounds)."""
        self.knot_lo = np.array(lb, float)
        self.knot_hi = np.array(ub, float)
        # knots 1.. keep these bounds until the next call; knot 0 is intersected with the
        # rate bound around the last command at every solve
        n = self.n
        self.bu[n: self.nu] = self.knot_hi[n:]
        self.bl[n: self.nu] = self.knot_lo[n:]
        self._knot_hi0, self._knot_lo0 = self.knot_hi[:n], self.knot_lo[:n]
        self._bu0, self._bl0 = self.bu[:n], self.bl[:n]

    def solve(self, H, g, up, rate0, cs, soft=None):
        """Update in place and solve; returns (ok, z, status, iterations).

        Parameters
        ----------
        H : (nu, nu) normalised knot Hessian; g : (nu,) linear term
        up : (n,) scaled last command; rate0 : (n,) scaled rate bound of knot 0
        cs : the step's cost normalisation (the slack weights are divided by it)
        soft : None, or ``(Ac (S ns, nu), lo (S ns,), hi (S ns,))`` soft-limit rows
        """
        nu, n, ns = self.nu, self.n, self.ns
        if ns:
            Hf = self.H
            Hf[:nu, :nu] = H
            f = self.f
            f[:nu] = g
        else:                   # the limit-free QP is the knot block itself
            Hf, f = H, g
        bu, bl = self.bu, self.bl
        np.minimum(self._knot_hi0, up + rate0, out=self._bu0)
        np.maximum(self._knot_lo0, up - rate0, out=self._bl0)
        if ns:
            Hf[self._slack_diag] = max(self.P_slack_val / cs, self.SLACK_FLOOR)
            f[nu:] = self.q_slack / cs
        if soft is not None:
            Ac, lo, hi = soft
            r0 = self.nz + self.m_rate
            self.A[self.m_rate:, :nu] = Ac
            bl[r0:] = np.maximum(lo, -_INF)
            bu[r0:] = np.minimum(hi, _INF)
        # one-shot solve: DAQP first checks the unconstrained minimiser (the common
        # step, no constraint active) and forms the dual problem only when it is
        # infeasible; the previous step's multipliers give the starting working set
        x, _, exitflag, info = self._daqp.solve(Hf, f, self.A, bu, bl, self._sense0,
                                                dual_start=self.lam_warm, **self._opts)
        ok = exitflag in _OK_FLAGS and math.isfinite(x.sum())
        self.lam = info["lam"]
        status = "solved" if ok else f"daqp exit flag {exitflag}"
        return ok, x, status, int(info["iterations"])

    def accept(self) -> None:
        """The step's solution was used: its active set starts the next solve."""
        self.lam_warm = self.lam if self.lam.any() else None

    def reset(self) -> None:
        """The step's solution was not used: start the next solve from an empty working set."""
        self.lam_warm = None

    def next_mu(self, mu: float, ok: bool, iters: int, w_prox: float, mu_max: float) -> float:
        """Proximal weight of the next step: an active-set solve is exact, so the weight
        only rises (x10) after a failed solve and returns to ``w_prox`` after a good one."""
        return w_prox if ok else min(mu * 10.0, mu_max)
