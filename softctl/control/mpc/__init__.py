"""Model predictive control of bellows pressures: RTI (DAQP or OSQP, or generated C), and full NMPC with IPOPT.

Both controllers solve the same problem and share one step interface,
``u = mpc.make_step(estimate)`` (see :mod:`softctl.interfaces`), with an ``info``
dict after each step for the run loop's log.

Problem (horizon N, period dt, stages k = 1..N)::

    min  sum_k  w_tip |tip(x_k; m) + d - r_k|^2  +  w_rate sum_k |u_k - u_{k-1}|^2
         + sum_soft (w_slack s^2 + w_slack_l1 s)
    s.t. x_{k+1} = a x_k + b_early u_{k-d-1} + b_late u_{k-d}     (per-channel lag, exact ZOH)
         p_min <= u_k <= p_max,  |u_k - u_{k-1}| <= du_max          (hard)
         lo_j - s_j <= limits_j(x_k) <= hi_j + s_j                  (soft, every row j)

``m`` is the payload of the estimate (the EKF's, or the assumed one), ``d`` the
output-disturbance estimate (offset-free correction, from a tip tracker or pose
sensors), ``r_k`` the reference preview at ``t + k dt``, ``u_{-1}`` the last command
sent. The soft limits are the model's (:meth:`~softctl.models.base.ArmModel.limits`,
rows of its ``limits`` output): ExtenSA ``length_min <= length <= length_max`` and
``|bend|^2 <= alpha_max^2``, the foldable module's validity margin, a chain every
segment's.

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
(``K n`` knot values + one slack per soft limit), solved by QP objects set up once
(one without the soft-limit rows, one with them, see :class:`RTIController`). The QP
solver is a setting (``MPCSettings.qp_solver``): DAQP, a dense dual active-set solver
warm-started with the previous active set (:mod:`.dense_qp`, the default for the QP
sizes of these arms), or OSQP, whose ``Px``, ``q``, ``l``, ``u`` (and ``Ax``) are
updated in place on the fixed sparsity pattern, warm-started with the shifted plan
(:mod:`.osqp_qp`). ``RTIController(..., backend="c")`` runs the whole step in the C
library of :func:`softctl.export.export_c` (:mod:`.c_backend`).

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

from ...errors import UnknownNameError
from .base import MPCBase
from .ipopt import IpoptController
from .rti import BACKENDS, RTIController, choose_qp_solver
from .settings import DENSE_MAX_VARIABLES, QP_SOLVERS, MPCSettings

CONTROLLERS = {"rti": RTIController, "ipopt": IpoptController}

__all__ = ["BACKENDS", "CONTROLLERS", "DENSE_MAX_VARIABLES", "IpoptController", "MPCBase",
           "MPCSettings", "QP_SOLVERS", "RTIController", "choose_qp_solver", "make_controller"]


def make_controller(model, solver: str = "rti", settings: MPCSettings | None = None, **kw):
    """An MPC for ``model`` by solver name: ``rti`` (DAQP/OSQP/C) or ``ipopt``."""
    try:
        cls = CONTROLLERS[solver]
    except KeyError:
        raise UnknownNameError(f"unknown MPC solver {solver!r}; available: {', '.join(CONTROLLERS)}") \
            from None
    return cls(model, settings, **kw)
