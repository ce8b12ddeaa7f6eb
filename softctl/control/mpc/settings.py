"""Settings of the MPC problem and of its QP solvers (one frozen dataclass, SI units)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from ...errors import ParameterError
from ..prediction import default_knots, discretise_lag

#: QP solvers of the RTI controller (``MPCSettings.qp_solver``)
QP_SOLVERS = ("auto", "daqp", "osqp")

#: ``qp_solver="auto"`` takes the dense active-set solver (DAQP) up to this many QP
#: variables (knot values + slacks) and OSQP above it. The dense solver's cost grows
#: with the cube of the size (a Cholesky factorisation of the condensed Hessian every
#: step), OSQP's with its sparse factorisation; ``benchmarks/bench_mpc_scaling.py`` and
#: ``benchmarks/bench_qp_solvers.py`` print both. Measured while writing this (instruction
#: counts, which a loaded machine does not change): the whole Python step with DAQP
#: took 1.0 M instructions against OSQP's 1.5 M at 42 variables (ExtenSA, 7 knots) and
#: 2.0 M against 3.6 M at 84 (12 bellows); 400 is the judgement beyond that.
DENSE_MAX_VARIABLES = 400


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
    innovation_max : largest plausible innovation of the offset-free correction, m: a
        measured tip (a tip tracker's, or the tip of the measured pose) farther than this
        from the model's tip at the estimated pressures is rejected for that step (counted
        in ``info["disturbance_rejects"]``), and the disturbance estimate is kept within
        this norm. None (default): the model's reach, the largest distance of its tip from
        the base over the pressure box (:attr:`MPCBase.reach
        <softctl.control.mpc.base.MPCBase.reach>`: ExtenSA 0.54 m). A mismatch the offset-free
        correction can remove (a payload, a calibration error) moves the tip by centimetres;
        one of the arm's whole reach is a glitching sensor, not the arm.
    payload_model : payload model of the prediction (extensa: "exact" or "approx")
    deadline_s : a solve slower than this is not used (fallback); None = no deadline
    w_prox : proximal (Levenberg-Marquardt) weight of the RTI step, relative to the mean
        Hessian diagonal; the smallest value the adaptive weight takes
    qp_solver : QP solver of the RTI controller: ``"daqp"`` (dense condensed QP, dual
        active set, warm-started with the previous active set), ``"osqp"`` (sparse
        ADMM, warm-started with the shifted plan and the previous duals) or ``"auto"``
        (default: DAQP when it is installed and the QP has at most
        :data:`DENSE_MAX_VARIABLES` variables, else OSQP). Both solve the same QP: the
        same hard bounds, rate bounds and soft limits.
    eps : OSQP absolute and relative tolerance (on scaled variables)
    qp_tol : DAQP primal feasibility tolerance (on scaled variables: pressures in units of
        the largest pressure bound, so 1e-6 is 0.2 Pa for ExtenSA)
    max_iter : QP iteration cap (OSQP's ADMM iterations, DAQP's active-set changes;
        beyond: fallback)
    check_termination : OSQP checks its termination every this many iterations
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
    innovation_max: float | None = None
    payload_model: str = "exact"
    deadline_s: float | None = None
    w_prox: float = 1e-4
    qp_solver: str = "auto"
    eps: float = 1e-5
    qp_tol: float = 1e-6
    max_iter: int = 400
    check_termination: int = 5
    compile: object = "auto"

    def __post_init__(self):
        for name in ("dt", "rate_max", "w_tip", "qp_tol", "eps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} = {v!r} must be a finite number > 0")
        for name in ("w_rate", "w_slack", "w_slack_l1", "dead_time", "w_prox"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} = {v!r} must be a finite number >= 0")
        if isinstance(self.horizon, bool) or int(self.horizon) != self.horizon or self.horizon < 2:
            raise ParameterError(f"horizon = {self.horizon!r} must be an integer >= 2")
        # the first command reaches the predicted pressures after the dead steps (as the prediction
        # counts them): at or beyond the horizon no command changes anything the controller predicts
        d = discretise_lag(1.0, float(self.dt), float(self.dead_time)).delay_steps
        if d >= self.horizon:
            raise ParameterError(f"dead_time = {self.dead_time:g} s is {d} steps of dt = {self.dt:g} s, not below "
                                 f"horizon = {self.horizon}: no command would change what the horizon predicts; "
                                 f"give a longer horizon or a dead time below horizon * dt = "
                                 f"{self.horizon * self.dt:g} s")
        if isinstance(self.max_iter, bool) or int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ParameterError(f"max_iter = {self.max_iter!r} must be an integer >= 1")
        if not 0 <= self.disturbance_gain <= 1:
            raise ParameterError(f"disturbance_gain = {self.disturbance_gain!r} must be in [0, 1]")
        v = self.innovation_max
        if v is not None and not (isinstance(v, (int, float)) and not isinstance(v, bool)
                                  and math.isfinite(v) and v > 0):
            raise ParameterError(f"innovation_max = {v!r} must be a finite number > 0 (m), or None for "
                                 f"the model's reach")
        if self.qp_solver not in QP_SOLVERS:
            raise ParameterError(f"qp_solver = {self.qp_solver!r}; allowed: {', '.join(QP_SOLVERS)}")

    def knot_list(self):
        if isinstance(self.knots, str):
            if self.knots != "default":
                raise ParameterError(f"knots = {self.knots!r}: give 'default', None or step indices")
            return default_knots(int(self.horizon))
        return None if self.knots is None else list(self.knots)
