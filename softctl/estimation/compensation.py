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
``P_i = Phi_p/N + (2/N)(Phi_c cos theta_i + Phi_s sin theta_i)``; if it breaks the
pressure limits, the nearest pressures inside them (bounded least squares on
``(Phi_c, Phi_s, Phi_p)``) are used and, when they miss the target, an
:class:`~softctl.errors.UnreachableError` names the distance. This is the open-loop
baseline of the papers; the tests check it against the forward model.
"""
from __future__ import annotations

import math

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import InputError, UnreachableError
from ..models.extensa import bellows_angles


def loaded_static_inverse(params, alpha: float, beta: float, length: float,
                          payload: float = 0.0, tol: float = 1e-6) -> np.ndarray:
    """Pressures (Pa, (N,)) that put the arm at ``(alpha, beta, length)`` under ``payload``.

    Parameters
    ----------
    params : :class:`~softctl.models.extensa.BellowsArmParams`
    alpha, beta : target bending and bending-plane angle, rad
    length : target centreline length, m
    payload : payload assumed at the end plate, kg (the EKF estimate, or 0)
    tol : accepted relative mismatch of ``(Phi_c, Phi_s, Phi_p)`` when clipped to the limits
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
    target = np.array([-c1 * bx, -c1 * by, n * p.stiffness * (l_free - p.rest_length) / p.area])
    th = bellows_angles(n)
    G = np.stack([np.cos(th), np.sin(th), np.ones(n)])               # (3, N): Phi = G P
    P = G.T @ np.linalg.solve(G @ G.T, target)                       # minimum norm
    lo, hi = p.p_min, p.p_max
    if np.all(P >= lo - 1e-9) and np.all(P <= hi + 1e-9):
        return np.clip(P, lo, hi)
    from scipy.optimize import lsq_linear

    scal = np.array([c1, c1, n * p.stiffness / p.area])               # Phi in bend/length units
    res = lsq_linear(G / scal[:, None], target / scal, bounds=(lo, hi), method="bvls")
    miss = G @ res.x - target
    if np.max(np.abs(miss / scal)) > tol * max(1.0, float(np.max(np.abs(target / scal)))):
        raise UnreachableError(
            f"pose alpha={math.degrees(alpha):.4g} deg, beta={math.degrees(beta):.4g} deg, "
            f"length={length:.4g} m with payload {payload:.4g} kg needs pressures outside "
            f"[{lo:.4g}, {hi:.4g}] Pa: nearest reachable misses the bend by "
            f"{math.degrees(math.hypot(miss[0], miss[1]) / c1):.3g} deg and the length by "
            f"{abs(miss[2]) * p.area / (n * p.stiffness) * 1e3:.3g} mm")
    return res.x
