"""Pure functional twin of :class:`~softctl.estimation.ekf.PayloadEKF` (filterpy style).

Each function takes the state and covariance and returns new ones; nothing is
stored. The EKF class has its own lean implementation of the same steps (for
speed); the tests run the class, these functions and filterpy's own
``ExtendedKalmanFilter.predict``/``update`` side by side and require equal results.

State layout: ``x = [P_1 .. P_N (Pa), m (kg), *offsets]``.
"""
from __future__ import annotations

import numpy as np


def lag_factor(dt: float, tau: float) -> float:
    """``a = exp(-dt / tau)``: exact zero-order-hold discretisation of the pressure lag."""
    return float(np.exp(-dt / tau))


def transition_matrix(n_state: int, n_pressures: int, a: float, driven: bool = True) -> np.ndarray:
    """Jacobian ``F = df/dx`` of :func:`transition` (diagonal: ``a`` on the pressures, 1 elsewhere).

    ``driven=False`` (no command known): the pressures are a random walk, ``F = I``.
    """
    f = np.ones(n_state)
    if driven:
        f[:n_pressures] = a
    return np.diag(f)


def transition(x, u, n_pressures: int, a: float) -> np.ndarray:
    """One step of the process model.

    Pressures follow the first-order lag toward the command, ``P+ = a P + (1 - a) u``
    (``u`` is None: pressures held); payload and offsets are random walks (unchanged
    in the mean).

    Parameters
    ----------
    x : (n,) state
    u : (N,) command in effect during the step, Pa, or None
    """
    x = np.array(x, dtype=float)
    if u is not None:
        x[:n_pressures] = a * x[:n_pressures] + (1.0 - a) * np.asarray(u, float)
    return x


def predict(x, P, u, Q, n_pressures: int, a: float):
    """EKF predict: ``x+ = f(x, u)``, ``P+ = F P F^T + Q``.

    Parameters
    ----------
    x : (n,) state; P : (n, n) covariance; u : (N,) Pa or None
    Q : (n, n) process noise covariance of one step

    Returns
    -------
    x, P : predicted state (n,) and covariance (n, n)
    """
    F = transition_matrix(len(x), n_pressures, a, driven=u is not None)
    return transition(x, u, n_pressures, a), F @ P @ F.T + Q


def update(x, P, z, hx, H, R):
    """EKF update, Joseph form (as filterpy).

    Parameters
    ----------
    x : (n,) prior state; P : (n, n) prior covariance
    z : (d,) measurement; hx : (d,) predicted measurement h(x)
    H : (d, n) Jacobian of h at x; R : (d, d) measurement noise covariance

    Returns
    -------
    x, P : posterior state (n,) and covariance (n, n)
    """
    x = np.asarray(x, float)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (np.asarray(z, float) - np.asarray(hx, float))
    I_KH = np.eye(len(x)) - K @ H
    return x, I_KH @ P @ I_KH.T + K @ R @ K.T


def nis(z, hx, H, P, R) -> float:
    """Normalised innovation squared ``y^T S^-1 y`` of a measurement (chi-square with d dof)."""
    y = np.asarray(z, float) - np.asarray(hx, float)
    S = H @ P @ H.T + R
    return float(y @ np.linalg.solve(S, y))


def deletion_nis(w, Si, rows) -> float:
    """Normalised innovation squared of the rows ``rows`` given all the other rows of the same
    update (the innovation gate of :class:`~softctl.estimation.ekf.PayloadEKF`).

    ``w_u^T ((S^-1)_uu)^-1 w_u`` with ``w = S^-1 y``: the NIS those rows would have in an
    update after one with the other rows alone (the sequential form of the same linear
    update), from the full inverse, which the update needs anyway.

    Parameters
    ----------
    w : (d,) ``S^-1 (z - h(x))``; Si : (d, d) ``S^-1``, ``S = H P H^T + R``
    rows : indices of the rows of one sensor
    """
    rows = np.asarray(rows, int)
    wu = np.asarray(w, float)[rows]
    L = np.asarray(Si, float)[np.ix_(rows, rows)]
    return float(wu @ np.linalg.solve(L, wu))


def project_nonnegative(x, P, index: int) -> np.ndarray:
    """Project the mean onto ``x[index] >= 0`` in the metric of ``P^-1`` (estimate projection).

    ``x' = x - P e (e^T x) / (e^T P e)`` when ``x[index] < 0``: the most probable state
    on the constraint boundary; states correlated with the payload move with it.
    The covariance is left unchanged (conservative).
    """
    x = np.array(x, dtype=float)
    if x[index] < 0:
        x = x - P[:, index] * (x[index] / P[index, index])
        x[index] = 0.0
    return x
