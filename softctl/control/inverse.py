"""Static inverse: a target tip position or pose -> bellows pressures, with OSQP.

The open-loop baseline of the papers: the pressures whose static equilibrium puts the
tip (or the pose) on the target, for a given payload.

Targets
-------
* ``kind="tip"``: tip position (x, y, z), m, base frame;
* ``kind="pose"`` (models with ``bend`` and ``length`` outputs, e.g. ExtenSA; not a chain,
  whose segments have one each): the bend vector and length ``(bx, by, l)`` (rad, rad, m),
  smooth at a straight arm;
  :meth:`StaticInverse.solve_pose` takes ``(alpha, beta, length)``.

Which solution
--------------
Pressure bounds are hard. Among the pressures that reach the target exactly, the one
of least Euclidean norm (the lowest pressures) is returned. A target that cannot be
reached (outside the pressure box or the length/bending/validity limits) returns the
nearest reachable point and its distance, with ``reachable=False``; with
``exact=True`` it raises :class:`~softctl.errors.UnreachableError` instead. Never a
silent wrong answer: ``distance`` is always measured by the forward model.

Distances: for tip targets the tip distance (m); for pose targets
``|(l (bx - bx*), l (by - by*), l - l*)|`` (m: bend error as the arc displacement it
causes, plus the length error) -- that is also the metric of "nearest".

Methods
-------
*Linear-feature path* (models with a ``phi`` output that is linear in the pressures,
ExtenSA's ``(Phi_c, Phi_s, Phi_p)``): the pose depends on the pressures only through
``phi = Phi p``. The target ``phi*`` is found by Newton's method on the 3-D map
``phi -> output`` (one step for the unloaded arm, whose pose is affine in ``phi``), then
one QP gives the exact min-norm pressures: ``min |p|^2  s.t.  Phi p = phi*, bounds``.
The QP's matrices never change, so OSQP solves it without refactoring.

*General path* (foldable, manipulator, chains, and unreachable targets): a
Levenberg-Marquardt SQP on ``|W (y(p) - y*)|^2`` with the pressure bounds and the
linearised limits (the model's ``limits`` rows,
:meth:`~softctl.models.base.ArmModel.limits`: a chain's are every segment's) as hard
QP constraints gives the nearest point; if its distance is below ``tol`` the target is
reachable and an SQP on ``min |p|^2  s.t.  y(p) = y*`` (linearised, bounds) moves to the
min-norm solution.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._codegen import FastFunction
from ..errors import InputError, UnreachableError, UnknownNameError
from ..models.base import check_payload


def _show(name: str, v: float) -> str:
    """A limit row's value in words (rows of :meth:`~softctl.models.base.ArmModel.limits`):
    bending is carried as ``|bend|^2`` (rad^2, ``bend_sq``) and shown in degrees."""
    if name.endswith("bend_sq"):
        return f"{math.degrees(math.sqrt(max(v, 0.0))):.4g} deg"
    if name.endswith("length"):
        return f"{v:.4g} m"
    if name.endswith("margin"):
        return f"{v:.4g} m^2"
    return f"{v:.4g}"


def _limit_word(name: str) -> str:
    """``s2.bend_sq`` -> ``segment 2 bending`` (a limit row's name as people read it)."""
    words = {"bend_sq": "bending", "length": "length", "margin": "validity margin"}
    seg, _, field = name.rpartition(".")
    word = words.get(field, field)
    if seg.startswith("s") and seg[1:].isdigit():
        return f"segment {seg[1:]} {word}"
    return word if not seg else f"{seg} {word}"


def default_payload(model) -> float:
    """The payload (kg) a model assumes when none is given: its parameters' ``payload`` (a
    chain file's), else 0."""
    return float(getattr(model.params, "payload", 0.0)) if getattr(model, "supports_payload", False) else 0.0


@dataclass(frozen=True)
class InverseResult:
    """Result of a static inverse.

    Attributes
    ----------
    pressures : (n,) Pa, within the pressure bounds
    reachable : the target is reached (to ``tol``) inside all limits
    distance : distance from the target to what ``pressures`` achieve, m (see module doc)
    target : (3,) the target (tip in m, or bend vector rad and length m)
    achieved : (3,) what the pressures achieve, same kind as the target
    tip : (3,) achieved tip, m
    kind : "tip" or "pose"
    iterations : solver iterations used
    method : "linear-feature QP" or "SQP"
    message : what limited the solution when not reachable
    """

    pressures: np.ndarray
    reachable: bool
    distance: float
    target: np.ndarray
    achieved: np.ndarray
    tip: np.ndarray
    kind: str
    iterations: int
    method: str
    message: str = ""

    def as_dict(self) -> dict:
        return {"pressures": self.pressures.tolist(), "reachable": bool(self.reachable),
                "distance_m": float(self.distance), "target": self.target.tolist(),
                "achieved": self.achieved.tolist(), "tip": self.tip.tolist(),
                "kind": self.kind, "iterations": int(self.iterations), "method": self.method,
                "message": self.message}


class StaticInverse:
    """Static inverse of one model (see the module docstring).

    Parameters
    ----------
    model : arm model (``ArmModel`` interface)
    payload : kg (models that take a payload); None: the model's own default (a chain
        file's ``payload``, else 0). The attribute :attr:`payload` may be changed between
        solves (a payload estimate that changes every step): it is an input of the compiled
        functions, so nothing is rebuilt
    payload_model : "exact" or "approx" (ExtenSA)
    tol : distance below which a target counts as reached, m
    """

    def __init__(self, model, payload: float | None = None, payload_model: str = "exact",
                 tol: float = 1e-8):
        import casadi as ca

        self.model = model
        self.payload = default_payload(model) if payload is None else payload
        self.tol = float(tol)
        self.n = int(model.n_inputs)
        lo, hi = model.pressure_limits()
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        scal = tuple(getattr(model, "casadi_scalar_inputs", ()))
        opts = {"payload_model": payload_model} if "payload" in scal else {}
        f_all = model.casadi_function(None, **opts)
        names = [f_all.name_out(i) for i in range(f_all.n_out())]
        self.has_pose = "bend" in names and "length" in names
        P = ca.SX.sym("p", self.n)
        m = ca.SX.sym("m")
        sc = [m if s == "payload" else 0.0 for s in scal]
        res = f_all(P, *sc)
        res = dict(zip(names, res if isinstance(res, (list, tuple)) else [res]))
        tip = res["tip"]
        funs = {"tip": tip}
        if self.has_pose:
            funs["pose"] = ca.vertcat(res["bend"], res["length"])
        rows = list(model.limits())
        self.lim_names = [name for name, _, _ in rows]
        self.lim_lo = np.array([lo for _, lo, _ in rows], float)
        self.lim_hi = np.array([hi for _, _, hi in rows], float)
        g = res["limits"] if rows else ca.SX(0, 1)
        # called on preallocated buffers (FastFunction, the SX function as it is: nothing to
        # compile): a solve evaluates it a few times per Newton or SQP iteration, and CasADi's
        # conversion of arguments and results cost more than the evaluation
        self._f = {k: FastFunction(ca.Function(f"inv_{k}", [P, m], [
            ca.densify(x) for x in (e, ca.jacobian(e, P), tip, g, ca.jacobian(g, P))]), compile=False)
            for k, e in funs.items()}
        self.Phi = None
        if "phi" in names:
            Jphi = ca.Function("jphi", [P, m], [ca.jacobian(res["phi"], P)])
            rng = np.random.default_rng(0)
            J1 = np.asarray(Jphi(self.lo + (self.hi - self.lo) * rng.random(self.n), 0.0))
            J2 = np.asarray(Jphi(self.lo + (self.hi - self.lo) * rng.random(self.n), 1.0))
            if np.allclose(J1, J2, rtol=0, atol=1e-12 * max(1.0, np.abs(J1).max())) \
                    and np.linalg.matrix_rank(J1) == J1.shape[0]:
                self.Phi = J1
                self._Phi_pinv = np.linalg.pinv(J1)
                self._setup_feature_qp()

    @property
    def payload(self) -> float:
        """Payload assumed by the next solve, kg."""
        return self._payload

    @payload.setter
    def payload(self, value) -> None:
        self._payload = check_payload(value)

    # -- evaluation ---------------------------------------------------------------------
    def _eval(self, kind, p):
        f = self._f[kind]
        ins = f.inputs
        ins[0][...] = np.asarray(p, float).reshape(ins[0].shape)
        ins[1][...] = self._payload
        y, J, tip, g, Jg = f()
        # buffers are column-major (columns, rows): a (3, n) Jacobian sits there as (n, 3)
        return y.ravel().copy(), J.T.copy(), tip.ravel().copy(), g.ravel().copy(), Jg.T.copy()

    def _weights(self, kind, y):
        if kind == "tip":
            return np.ones(3)
        length = max(abs(float(y[2])), 1e-3)
        return np.array([length, length, 1.0])

    def _limit_violation(self, g) -> str:
        msgs = []
        for name, v, lo, hi in zip(self.lim_names, g, self.lim_lo, self.lim_hi):
            if v < lo - 1e-9 * max(1, abs(lo)):
                msgs.append(f"{_limit_word(name)} {_show(name, v)} below its limit {_show(name, lo)}")
            if v > hi + 1e-9 * max(1, abs(hi)):
                msgs.append(f"{_limit_word(name)} {_show(name, v)} above its limit {_show(name, hi)}")
        return "; ".join(msgs)

    # -- public ------------------------------------------------------------------------------
    def solve_tip(self, tip, p0=None, exact: bool = False) -> InverseResult:
        """Pressures for a tip position (3,), m."""
        return self.solve(tip, "tip", p0=p0, exact=exact)

    def solve_pose(self, alpha: float, beta: float, length: float, p0=None,
                   exact: bool = False) -> InverseResult:
        """Pressures for bending angle alpha (rad), bending-plane angle beta (rad), length (m)."""
        return self.solve([alpha * math.cos(beta), alpha * math.sin(beta), length], "pose",
                          p0=p0, exact=exact)

    def solve(self, target, kind: str = "tip", p0=None, exact: bool = False,
              min_norm: bool = True) -> InverseResult:
        """Pressures for ``target`` of ``kind`` "tip" (x, y, z) m or "pose" (bx, by, l).

        ``p0``: start (n,) Pa of the general path and of the linear-feature path's Newton
        iteration, which falls back to its own start when it does not converge from there
        (default: middle of the bounds).
        ``exact=True``: raise :class:`UnreachableError` instead of returning the nearest.
        ``min_norm=False``: on the general path, stop at the first exact solution found
        (reachability and distance only, e.g. for a workspace check).
        """
        if kind not in self._f:
            avail = ", ".join(self._f)
            raise UnknownNameError(f"target kind {kind!r} is not available for {self.model.name}; "
                                   f"available: {avail}")
        y_star = np.asarray(target, float).reshape(-1)
        if y_star.shape != (3,) or not np.all(np.isfinite(y_star)):
            raise InputError(f"target must be 3 finite numbers; got {target!r}")
        res = None
        if self.Phi is not None:
            res = self._solve_feature(kind, y_star, p0)
        if res is None or not res.reachable:
            start = res.pressures if res is not None else p0
            res2 = self._solve_general(kind, y_star, start, min_norm)
            if res is None or res2.distance < res.distance or res2.reachable:
                res = res2
        if exact and not res.reachable:
            raise UnreachableError(
                f"{kind} target {np.round(y_star, 6).tolist()} is unreachable for {self.model.name}: "
                f"nearest reachable is {res.distance * 1e3:.4g} mm away"
                + (f" ({res.message})" if res.message else ""))
        return res

    # -- linear-feature path --------------------------------------------------------------
    def _setup_feature_qp(self):
        import osqp
        import scipy.sparse as sp

        n, Phi = self.n, self.Phi
        self._fscale = float(max(np.max(np.abs(self.lo)), np.max(np.abs(self.hi)), 1.0))
        # rows scaled to unit norm: Phi p = phi* is solved to eps relative to |phi|
        self._rowscale = np.linalg.norm(Phi, axis=1)
        A = sp.csc_matrix(np.vstack([Phi / self._rowscale[:, None], np.eye(n)]))
        l = np.concatenate([np.zeros(Phi.shape[0]), self.lo / self._fscale])
        u = np.concatenate([np.zeros(Phi.shape[0]), self.hi / self._fscale])
        self._fqp = osqp.OSQP()
        self._fqp.setup(sp.csc_matrix(np.eye(n)), np.zeros(n), A, l, u, verbose=False,
                        eps_abs=1e-12, eps_rel=1e-12, polishing=False, max_iter=20000,
                        warm_starting=True, eps_prim_inf=1e-9)
        self._fl, self._fu = l, u

    def _solve_feature(self, kind, y_star, p0=None):
        """Newton on phi -> y, then the min-norm QP; None when Newton does not converge.

        Newton starts from the features of ``p0`` when given (:meth:`solve_many` passes the
        previous row's solution: neighbouring targets of a trajectory need a few iterations
        less), and from the middle start when it does not converge from there."""
        if p0 is not None:
            start = np.clip(np.asarray(p0, float).reshape(self.n), self.lo, self.hi)
            if np.all(np.isfinite(start)):
                res = self._feature_from(kind, y_star, start)
                if res is not None:
                    return res
        return self._feature_from(kind, y_star, np.clip(np.zeros(self.n), self.lo, self.hi))

    def _feature_from(self, kind, y_star, p_start):
        phi = self.Phi @ p_start
        W = self._weights(kind, y_star)
        it = 0
        ok = False
        for it in range(1, 30):
            p = self._Phi_pinv @ phi
            y, J, _, _, _ = self._eval(kind, p)
            r = y - y_star
            if np.linalg.norm(W * r) < 1e-3 * self.tol:
                ok = True
                break
            Jf = J @ self._Phi_pinv             # d y / d phi
            try:
                step = np.linalg.solve(Jf, r)
            except np.linalg.LinAlgError:
                return None
            phi = phi - step
        if not ok:
            return None
        m = self.Phi.shape[0]
        self._fl[:m] = phi / self._rowscale / self._fscale
        self._fu[:m] = phi / self._rowscale / self._fscale
        self._fqp.update(l=self._fl, u=self._fu)
        sol = self._fqp.solve(raise_error=False)
        if sol.info.status not in ("solved", "solved inaccurate") or not np.all(np.isfinite(sol.x)):
            return None
        p = np.clip(sol.x * self._fscale, self.lo, self.hi)
        return self._result(kind, y_star, p, it + sol.info.iter, "linear-feature QP")

    def _result(self, kind, y_star, p, iters, method, note=""):
        y, _, tip, g, _ = self._eval(kind, p)
        W = self._weights(kind, y_star)
        dist = float(np.linalg.norm(W * (y - y_star)))
        lim = self._limit_violation(g)
        reachable = dist <= self.tol and not lim
        msg = lim or note
        if not reachable and not msg:
            msg = self._active(p, g)
        return InverseResult(pressures=p, reachable=reachable, distance=dist, target=y_star.copy(),
                             achieved=y, tip=tip, kind=kind, iterations=int(iters), method=method,
                             message="" if reachable else msg)

    # -- general path ----------------------------------------------------------------------------
    def _qp(self, Hd, g, A_extra, l_extra, u_extra, lo, hi, eq=None):
        """Solve min 0.5 x'Hx + g'x over the box [lo, hi] and dense rows (small QP).

        One OSQP object per row layout is set up on first use and then updated in place
        (dense upper-triangular P; A = [I; limit rows; equality rows] with a fixed
        pattern), so an SQP iteration costs an update and a solve, not a setup.
        """
        import osqp
        import scipy.sparse as sp

        n = self.n
        blocks = [b for b in (A_extra if A_extra is not None and A_extra.size else None,
                              eq[0] if eq is not None else None) if b is not None]
        D = np.vstack(blocks) if blocks else np.zeros((0, n))
        m = n + D.shape[0]
        l = np.concatenate([lo] + ([l_extra] if A_extra is not None and A_extra.size else [])
                           + ([eq[1]] if eq is not None else []))
        u = np.concatenate([hi] + ([u_extra] if A_extra is not None and A_extra.size else [])
                           + ([eq[1]] if eq is not None else []))
        l = np.maximum(l, -1e30)
        u = np.minimum(u, 1e30)
        key = (D.shape[0], eq is not None)
        cache = self.__dict__.setdefault("_qp_cache", {})
        ju, iu = np.triu_indices(n)              # CSC order of the upper triangle: column-major
        order = np.lexsort((ju, iu))
        rows_p, cols_p = ju[order], iu[order]
        Px = Hd[rows_p, cols_p]
        Ax = np.vstack([np.ones((1, n)), D]).T.ravel()
        if key not in cache:
            indptr_p = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
            P = sp.csc_matrix((Px, rows_p, indptr_p), shape=(n, n))
            indices = np.concatenate([np.r_[j, n + np.arange(D.shape[0])] for j in range(n)])
            indptr = np.arange(n + 1) * (1 + D.shape[0])
            A = sp.csc_matrix((Ax, indices, indptr), shape=(m, n))
            qp = osqp.OSQP()
            qp.setup(P, g, A, l, u, verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=False,
                     max_iter=20000)
            cache[key] = qp
        else:
            qp = cache[key]
            qp.update(Px=Px, Ax=Ax, q=g, l=l, u=u)
        r = qp.solve(raise_error=False)
        ok = r.info.status in ("solved", "solved inaccurate") and np.all(np.isfinite(r.x))
        return ok, np.array(r.x), r.info.status

    def _solve_general(self, kind, y_star, p0, min_norm=True):
        s = float(max(np.max(np.abs(self.lo)), np.max(np.abs(self.hi)), 1.0))
        lo, hi = self.lo / s, self.hi / s
        x = (np.clip(np.asarray(p0, float), self.lo, self.hi) / s if p0 is not None
             else 0.5 * (lo + hi))
        lam = 1e-6
        iters = 0

        def merit(xv):
            y, J, _, g, Jg = self._eval(kind, xv * s)
            W = self._weights(kind, y_star)
            return float(np.sum((W * (y - y_star)) ** 2)), y, J, g, Jg, W

        f, y, J, gv, Jg, W = merit(x)
        for iters in range(1, 101):
            Jw = (W[:, None] * J) * s                       # scaled
            r = W * (y - y_star)
            scale = max(np.trace(Jw.T @ Jw) / self.n, 1e-30)
            H = Jw.T @ Jw + lam * scale * np.eye(self.n)
            grad = Jw.T @ r
            # linearised limits: lo <= g + Jg s dx <= hi, dx = x_new - x
            Al = Jg * s if Jg.size else None
            ok, xn, _ = self._qp(H, grad - H @ x, Al,
                                 (self.lim_lo - gv + (Al @ x if Al is not None else 0)),
                                 (self.lim_hi - gv + (Al @ x if Al is not None else 0)), lo, hi)
            if not ok:
                lam *= 10
                if lam > 1e6:
                    break
                continue
            fn, yn, Jn, gn, Jgn, Wn = merit(xn)
            viol_n = self._viol(gn)
            if fn <= f or (viol_n < self._viol(gv) - 1e-12):
                step = np.linalg.norm(xn - x)
                x, f, y, J, gv, Jg, W = xn, fn, yn, Jn, gn, Jgn, Wn
                lam = max(lam / 10, 1e-12)
                if step < 1e-13 or math.sqrt(f) < 1e-2 * self.tol:
                    break
            else:
                lam *= 10
                if lam > 1e6:
                    break
        res = self._result(kind, y_star, np.clip(x * s, self.lo, self.hi), iters, "SQP")
        if min_norm and res.distance <= self.tol and not self._limit_violation(gv):
            res = self._min_norm(kind, y_star, x, s, lo, hi, iters) or res
        return res

    def _active(self, p, g) -> str:
        """The bounds and limits the (nearest) solution sits on, as words."""
        span = self.hi - self.lo
        at_lo = np.nonzero(p <= self.lo + 1e-6 * span)[0]
        at_hi = np.nonzero(p >= self.hi - 1e-6 * span)[0]
        names = list(getattr(self.model, "input_names", None) or [str(i + 1) for i in range(self.n)])
        parts = []
        if at_hi.size:
            parts.append("channels " + ", ".join(names[i] for i in at_hi) + " at p_max")
        if at_lo.size:
            parts.append("channels " + ", ".join(names[i] for i in at_lo) + " at p_min")
        for name, v, lo, hi in zip(self.lim_names, g, self.lim_lo, self.lim_hi):
            for b in (lo, hi):
                # "at" the limit to 1e-4 of it: the SQP's last steps approach an active limit slowly
                if math.isfinite(b) and abs(v - b) <= 1e-4 * max(1.0, abs(b)):
                    parts.append(f"{_limit_word(name)} at its limit {_show(name, b)}")
        return "; ".join(parts) if parts else "no exact solution inside the bounds"

    def _viol(self, g) -> float:
        if not g.size:
            return 0.0
        return float(np.sum(np.maximum(0, self.lim_lo - g) + np.maximum(0, g - self.lim_hi)))

    def _min_norm(self, kind, y_star, x, s, lo, hi, iters):
        """SQP towards the least-norm exact solution, from an exact one (scaled x)."""
        best = None
        for k in range(30):
            y, J, _, g, Jg = self._eval(kind, x * s)
            Js = J * s
            Al = Jg * s if Jg.size else None
            ok, xn, _ = self._qp(np.eye(self.n), np.zeros(self.n), Al,
                                 (self.lim_lo - g + (Al @ x if Al is not None else 0)),
                                 (self.lim_hi - g + (Al @ x if Al is not None else 0)),
                                 lo, hi, eq=(Js, Js @ x - (y - y_star)))
            if not ok:
                break
            res = self._result(kind, y_star, np.clip(xn * s, self.lo, self.hi), iters + k + 1, "SQP")
            if res.reachable and (best is None or np.linalg.norm(res.pressures)
                                  <= np.linalg.norm(best.pressures) + 1e-9):
                best = res
            done = np.linalg.norm(xn - x) < 1e-12
            x = xn
            if done:
                break
        return best

    def solve_many(self, targets, kind: str = "tip", min_norm: bool = True) -> list[InverseResult]:
        """Static inverse of each row of ``targets`` (T, 3), warm-started along the rows."""
        out, p = [], None
        for t in np.asarray(targets, float):
            r = self.solve(t, kind, p0=p, min_norm=min_norm)
            p = r.pressures
            out.append(r)
        return out
