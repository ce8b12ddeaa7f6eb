"""Load compensation by the model inverse: pressures that give a pose under a payload.

The ExtenSA model is linear in the pressures through ``(Phi_c, Phi_s, Phi_p)``, and
eq. 19 can be inverted in closed form for a *given loaded pose* (no root find):
with the target bend vector ``b'`` (``alpha' = |b'|``) and length ``l'``,

* moment balance (eq. 19): ``C1 alpha = C1 alpha' + (m g / (A R)) l' (1 - cos alpha')/alpha'``,
  so the unloaded bend is ``b = b' (1 + (m g l' / (A R C1)) (1 - cos alpha')/alpha'^2)``
  (same direction: the hanging payload pulls the arm back toward straight);
* pull (eq. 21 exact at the loaded angle): ``l = l' - m g cos(alpha') / (N k)``;
* eq. 18 inverted: ``(Phi_c, Phi_s) = -C1 b``, ``Phi_p = N k (l - l0) / A``.

Among the pressures with these sums the minimum-norm one is taken,
``P_i = Phi_p/N + (2/N)(Phi_c cos theta_i + Phi_s sin theta_i)`` (written as the
minimum-norm solution of the affine unloaded pose map, so that a calibrated output
correction slots in); if it breaks the pressure limits, the nearest pressures inside
them (bounded least squares on the unloaded pose, m and rad) are used and, when they
miss the target, an :class:`~softctl.errors.UnreachableError` names the distance. This is the open-loop
baseline of the papers; the tests check it against the forward model and against
:class:`softctl.control.inverse.StaticInverse` (same min-norm pressures). It exists beside that
general inverse because the compensating controller needs a new payload every step (the
estimate), while ``StaticInverse`` builds its CasADi functions and QP for one payload.
"""
from __future__ import annotations

import math

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import InputError, UnreachableError
from ..models.extensa import bellows_angles


def loaded_static_inverse(params, alpha: float, beta: float, length: float,
                          payload: float = 0.0, tol: float = 1e-6, correction=None) -> np.ndarray:
    """Pressures (Pa, (N,)) that put the arm at ``(alpha, beta, length)`` under ``payload``.

    Parameters
    ----------
    params : :class:`~softctl.models.extensa.BellowsArmParams`
    alpha, beta : target bending and bending-plane angle, rad
    length : target centreline length, m
    payload : payload assumed at the end plate, kg (the EKF estimate, or 0)
    tol : accepted relative mismatch of the unloaded pose when clipped to the limits
    correction : optional :class:`~softctl.calibration.OutputCorrection`; the unloaded
        pose map ``u(P) = u0 + M P`` (affine, eq. 18) becomes ``u0 + c0 + (M + C) P``
    """
    for name, v in (("alpha", alpha), ("beta", beta), ("length", length), ("payload", payload)):
        if not math.isfinite(v):
            raise InputError(f"{name} = {v!r} must be finite")
    if payload < 0 or alpha < 0 or length <= 0:
        raise InputError(f"need payload >= 0 kg, alpha >= 0 rad, length > 0 m; got "
                         f"payload={payload}, alpha={alpha}, length={length}")
    p = params
    n = p.n_bellows
    c1 = n * p.stiffness * p.radius / (2 * p.area)
    w = payload * p.gravity
    y = alpha * alpha
    scale = 1.0 + w * length * kin.cosc_sq(NUMPY, y) / (p.area * p.radius * c1)
    bx, by = alpha * math.cos(beta) * scale, alpha * math.sin(beta) * scale
    l_free = length - w * float(kin.cos_sq(NUMPY, y)) / (n * p.stiffness)
    th = bellows_angles(n)
    # unloaded pose (l, bx, by) = u0 + M P  (eq. 18)
    M = np.stack([np.full(n, p.area / (n * p.stiffness)), -np.cos(th) / c1, -np.sin(th) / c1])
    u0 = np.array([p.rest_length, 0.0, 0.0])
    if correction is not None:
        for i, name in enumerate(("length", "bx", "by")):
            row = correction.row(name)
            if row is not None:
                u0[i] += row[0]
                M[i] += row[1]
    rhs = np.array([l_free, bx, by]) - u0
    P = M.T @ np.linalg.solve(M @ M.T, rhs)                          # minimum norm
    lo, hi = p.p_min, p.p_max
    if np.all(P >= lo - 1e-9) and np.all(P <= hi + 1e-9):
        return np.clip(P, lo, hi)
    from scipy.optimize import lsq_linear

    res = lsq_linear(M, rhs, bounds=(lo, hi), method="bvls")
    miss = M @ res.x - rhs
    if np.max(np.abs(miss)) > tol * max(1.0, float(np.max(np.abs(rhs)))):
        raise UnreachableError(
            f"pose alpha={math.degrees(alpha):.4g} deg, beta={math.degrees(beta):.4g} deg, "
            f"length={length:.4g} m with payload {payload:.4g} kg needs pressures outside "
            f"[{lo:.4g}, {hi:.4g}] Pa: nearest reachable misses the bend by "
            f"{math.degrees(math.hypot(miss[1], miss[2])):.3g} deg and the length by "
            f"{abs(miss[0]) * 1e3:.3g} mm")
    return res.x


class ModelInverseController:
    """Open-loop controller: the loaded model inverse for a pose reference, with the
    payload of the estimate (compensation) or a fixed assumed payload.

    ``make_step(x)`` returns ``u = (T(t+dt) - a T(t)) / (1 - a)``, clipped to the pressure
    limits, where ``T(s)`` are the :func:`loaded_static_inverse` pressures for the
    reference at time ``s`` (shifted by the valves' dead time) under the payload
    ``x.payload`` (``compensate=True``) or ``payload`` (else), and ``a = exp(-dt/tau)``:
    the inverse of the first-order pressure lag, so that the lag does not hide the
    payload's effect. The step interface of :mod:`softctl.interfaces`.

    Parameters
    ----------
    params : :class:`~softctl.models.extensa.BellowsArmParams` the controller believes
    reference : callable ``t (s) -> (alpha, beta, length)`` (rad, rad, m)
    compensate : use the estimated payload (else ``payload``)
    payload : payload assumed without compensation, kg
    dt, tau, dead_time : loop period, pressure time constant, valve dead time (s)
    correction : optional :class:`~softctl.calibration.OutputCorrection` for the inverse
    dither : amplitude (m) of a sine added to the length reference, ``dither_freq`` Hz.
        A noise-free encoder quantises a static length to the same count whatever a
        light payload does (:mod:`.observability`: 0.5 mm worst-case bias = 0.58 kg);
        sweeping the length over about one count makes the quantisation error average
        out, at the price of that much length ripple. 0 (default): off.

    Attributes
    ----------
    info : ``{"payload_assumed": kg}`` (the run loop logs it as ``ctrl_payload_assumed``)
    """

    def __init__(self, params, reference, compensate: bool = True, payload: float = 0.0,
                 dt: float = 0.02, tau: float = 0.1, dead_time: float = 0.0, correction=None,
                 dither: float = 0.0, dither_freq: float = 2.0):
        for name, v in (("dt", dt), ("tau", tau)):
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{name} = {v!r} s must be > 0")
        self.params, self.reference, self.compensate = params, reference, bool(compensate)
        self.payload, self.dt, self.dead_time = float(payload), float(dt), float(dead_time)
        self.a = math.exp(-dt / tau)
        self.correction = correction
        if not (math.isfinite(dither) and dither >= 0 and math.isfinite(dither_freq) and dither_freq > 0):
            raise InputError(f"dither = {dither!r} m must be >= 0 and dither_freq = {dither_freq!r} Hz > 0")
        self.dither, self.dither_freq = float(dither), float(dither_freq)
        self.limits = (np.full(params.n_bellows, params.p_min), np.full(params.n_bellows, params.p_max))
        self.info = {"payload_assumed": self.payload}

    def make_step(self, x) -> np.ndarray:
        m = float(x.payload) if self.compensate else self.payload
        if not math.isfinite(m) or m < 0:
            m = 0.0
        t = float(x.t) + self.dead_time
        now = loaded_static_inverse(self.params, *self._target(t), m, correction=self.correction)
        nxt = loaded_static_inverse(self.params, *self._target(t + self.dt), m,
                                    correction=self.correction)
        self.info = {"payload_assumed": m}
        return np.clip((nxt - self.a * now) / (1.0 - self.a), *self.limits)

    def _target(self, t):
        a, b, length = self.reference(t)
        if self.dither:
            length = length + self.dither * math.sin(2 * math.pi * self.dither_freq * t)
        return a, b, length
