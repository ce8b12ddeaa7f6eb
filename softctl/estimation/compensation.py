"""Load compensation by the model inverse: pressures that give a pose under a payload.

:func:`loaded_static_inverse` is the static inverse of :mod:`softctl.control.inverse`
(:class:`~softctl.control.inverse.StaticInverse`: exact minimum-norm pressures through the
model's linear features ``(Phi_c, Phi_s, Phi_p)``, the exact eq. 19 payload of the one
model definition, hard pressure bounds) with the payload given per call, so the
compensating controller can follow an estimate that changes every step without
rebuilding anything. A pose that needs pressures outside the limits raises
:class:`~softctl.errors.UnreachableError` naming the distance. This is the open-loop
baseline of the papers.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

_INVERSES: dict = {}


def _inverse(params, correction):
    """One StaticInverse per (parameters, correction), built on first use."""
    key = (params, id(correction))
    hit = _INVERSES.get(key)
    if hit is None or hit[1] is not correction:
        from ..control.inverse import StaticInverse

        if correction is None:
            from ..models.extensa import BellowsArm

            model = BellowsArm(params)
        else:
            from ..calibration import CalibratedBellowsArm

            model = CalibratedBellowsArm(params, correction)
        if len(_INVERSES) > 32:
            _INVERSES.clear()
        hit = _INVERSES[key] = (StaticInverse(model), correction)
    return hit[0]


def loaded_static_inverse(params, alpha: float, beta: float, length: float,
                          payload: float = 0.0, correction=None) -> np.ndarray:
    """Pressures (Pa, (N,)) that put the arm at ``(alpha, beta, length)`` under ``payload``.

    Parameters
    ----------
    params : :class:`~softctl.models.extensa.BellowsArmParams`
    alpha, beta : target bending and bending-plane angle, rad
    length : target centreline length, m
    payload : payload assumed at the end plate, kg (the EKF estimate, or 0)
    correction : optional :class:`~softctl.calibration.OutputCorrection`: the inverse of
        the :class:`~softctl.calibration.CalibratedBellowsArm` instead of the plain model
    """
    for name, v in (("alpha", alpha), ("beta", beta), ("length", length), ("payload", payload)):
        if not math.isfinite(v):
            raise InputError(f"{name} = {v!r} must be finite")
    if payload < 0 or alpha < 0 or length <= 0:
        raise InputError(f"need payload >= 0 kg, alpha >= 0 rad, length > 0 m; got "
                         f"payload={payload}, alpha={alpha}, length={length}")
    inv = _inverse(params, correction)
    inv.payload = payload
    return inv.solve_pose(alpha, beta, length, exact=True).pressures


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
