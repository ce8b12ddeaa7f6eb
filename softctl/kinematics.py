"""Constant-curvature kinematics and rigid transforms, smooth through zero bending.

All functions take a math namespace ``ops`` (see :mod:`softctl.backend`) and
scalar-likes, so they serve numpy (floats and batches) and CasADi alike.

A bend is represented by its *bend vector* ``(bx, by) = theta * (cos phi, sin phi)``
(angle times unit direction in the base x-y plane). Unlike ``(theta, phi)`` it is
smooth through the straight pose, where ``phi`` is undefined; every formula below
depends on ``theta`` only through ``theta**2 = bx**2 + by**2`` and even functions of
it, evaluated by series near zero. This is why the MPC and the EKF can
differentiate at a straight arm, the most common state.
"""
from __future__ import annotations

import math

#: Below this value of theta**2 the series are used (their truncation error there
#: is below 1e-18, far under double precision).
SERIES_THRESHOLD = 1e-3


def _safe(ops, y):
    small = y < SERIES_THRESHOLD
    return small, ops.if_else(small, 1.0, y)


def sinc_sq(ops, y):
    """``sin(x)/x`` as a function of ``y = x**2`` (smooth at 0)."""
    small, ys = _safe(ops, y)
    r = ops.sqrt(ys)
    series = 1 - y / 6 + y**2 / 120 - y**3 / 5040 + y**4 / 362880
    return ops.if_else(small, series, ops.sin(r) / r)


def cosc_sq(ops, y):
    """``(1 - cos x)/x**2`` as a function of ``y = x**2`` (smooth at 0, value 1/2)."""
    small, ys = _safe(ops, y)
    series = 0.5 - y / 24 + y**2 / 720 - y**3 / 40320 + y**4 / 3628800
    half = ops.sin(0.5 * ops.sqrt(ys))
    return ops.if_else(small, series, 2 * half * half / ys)   # 2 sin^2(x/2): no cancellation


def dcosc_sq(ops, y):
    """Derivative of :func:`cosc_sq` with respect to ``y``."""
    small, ys = _safe(ops, y)
    series = -1 / 24 + y / 360 - y**2 / 13440 + y**3 / 907200
    exact = (0.5 * sinc_sq(ops, ys) - cosc_sq(ops, ys)) / ys
    return ops.if_else(small, series, exact)


def cos_sq(ops, y):
    """``cos(x)`` as a function of ``y = x**2`` (``1 - y cosc``: smooth, no sqrt at 0)."""
    return 1 - y * cosc_sq(ops, y)


def wrap_angle(ops, a):
    """Wrap an angle from ``atan2`` (in [-pi, pi]) to [0, 2 pi).

    ``-1e-17 + 2 pi`` rounds to ``2 pi``, hence the second fold.
    """
    two_pi = 2 * math.pi
    a = ops.if_else(a < 0, a + two_pi, a)
    return ops.if_else(a >= two_pi, a - two_pi, a)


def bend_angles(ops, bx, by):
    """``(theta, phi)`` of a bend vector; phi in [0, 2 pi), 0 for a straight segment.

    ``theta = |b|`` is a cone at zero (not differentiable there): optimise on the bend
    vector, report these. Below ``theta = 1e-12`` rad (rounding noise of sums such as
    ``sum cos(2 pi i / N)``) phi is reported as 0.
    """
    y = bx * bx + by * by
    phi = wrap_angle(ops, ops.atan2(by, bx))
    return ops.sqrt(y), ops.if_else(y > 1e-24, phi, 0.0)


def cc_tip(ops, length, bx, by):
    """Tip of a constant-curvature segment, MODELS.md formula.

    ``p = (l/theta) [(1-cos theta) cos phi, (1-cos theta) sin phi, sin theta]``
    written as ``l [bx c, by c, s]`` with ``c = (1-cos theta)/theta**2``,
    ``s = sin(theta)/theta``; the limit at theta -> 0 is ``[0, 0, l]``.
    """
    y = bx * bx + by * by
    c = cosc_sq(ops, y)
    return [length * bx * c, length * by * c, length * sinc_sq(ops, y)]


def bend_rotation(ops, bx, by):
    """Rotation that tilts the z axis by ``theta`` toward ``phi`` (Rodrigues).

    Axis ``n = (-sin phi, cos phi, 0)``, rotation vector ``w = (-by, bx, 0)``;
    ``R = I + s [w]x + c [w]x^2``. Then ``R e_z = (sin t cos phi, sin t sin phi, cos t)``.
    This is the rotation of the Webster-Jones constant-curvature transform (001 eq. 15)
    and of the foldable slice (000 eq. 15, ``M3(-alpha) M2(theta) M3(alpha)``).
    """
    y = bx * bx + by * by
    s = sinc_sq(ops, y)
    c = cosc_sq(ops, y)
    wx, wy = -by, bx
    # [w]x for w = (wx, wy, 0); [w]x^2 = w w^T - |w|^2 I
    return [
        [1 + c * (wx * wx - y), c * wx * wy, s * wy],
        [c * wx * wy, 1 + c * (wy * wy - y), -s * wx],
        [-s * wy, s * wx, 1 - c * y],
    ]


def matmul(a, b):
    """Product of two 3x3 matrices given as nested lists."""
    return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)]
            for i in range(3)]


def matvec(a, v):
    """Product of a 3x3 matrix (nested lists) and a 3-vector (list)."""
    return [a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] for i in range(3)]


def vadd(u, v):
    return [u[0] + v[0], u[1] + v[1], u[2] + v[2]]


def compose(t1, t2):
    """Compose rigid transforms ``(R, p)``: the result maps x to ``R1 (R2 x + p2) + p1``."""
    r1, p1 = t1
    r2, p2 = t2
    return matmul(r1, r2), vadd(matvec(r1, p2), p1)


def cc_transform(ops, length, bx, by):
    """Rigid transform ``(R, p)`` from the base to the tip frame of a CC segment."""
    return bend_rotation(ops, bx, by), cc_tip(ops, length, bx, by)


def identity():
    return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], [0.0, 0.0, 0.0]
