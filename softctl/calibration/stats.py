"""Standard errors that respect a log's time correlation, and the significance rule.

Samples of a logged run are not independent: a 50 Hz log of a slow motion read by a
1 mm encoder repeats the same quantisation error for seconds, and any model error of
a trajectory repeats with it. Least-squares standard errors that assume independent
residuals then understate the uncertainty by about the square root of the residuals'
correlation time in samples, and noise passes as a significant term (issue 18: a
length correction of 9 mm at 200 kPa fitted to quantisation noise).

So every standard error of the calibration is heteroscedasticity- and
autocorrelation-consistent (Newey and West 1987): for a least-squares problem with
(weighted) Jacobian ``J`` (rows = samples x outputs) and residuals ``r``, the score of
sample ``t`` is ``g_t = sum_outputs J_t^T r_t`` and

    cov = H^-1 S H^-1,   H = J^T J,   S = sum_{|l| <= L} (1 - |l|/(L+1)) sum_t g_t g_{t-l}^T

(Bartlett kernel; lags are taken only within runs of consecutive samples, so held-out
time blocks never pair with each other). The bandwidth ``L`` is Andrews' (1991) AR(1)
plug-in for the Bartlett kernel, ``L = 1.1447 (a n)^(1/3)`` with
``a = sum 4 rho^2 s^4 / ((1-rho)^6 (1+rho)^2) / sum s^4 / (1-rho)^4`` over the score
components (``rho`` their lag-1 autocorrelation, ``s^2`` the AR(1) innovation
variance), capped at the longest run. For independent residuals ``L`` is 0 and this is
White's heteroscedasticity-robust covariance, close to the textbook one.

Small samples (a log of 12 to 40 rows for 7 coefficients). The plain estimator is biased low
there, for two reasons, and both are corrected:

* leverage: least-squares residuals are smaller than the errors, most at the samples that pull
  the fit (``E r_t^2 = (1 - h_t) sigma^2``, ``h_t`` the leverage, on average ``p/n``: 0.58 for 7
  coefficients on 12 samples). The scores are formed from the HC3 residuals
  ``(I - P_t)^-1 r_t`` (``P_t = J_t H^-1 J_t^T``, for one output ``r_t / (1 - h_t)``) instead of
  scaling ``S`` by ``n/(n-p)`` (HC1), which corrects only the average: MacKinnon and White (1985),
  Long and Ervin (2000, HC3 for samples below 250); the leverage-adjusted residuals go into
  the kernel sum as they stand (for clusters the analogous adjustment is Bell and McCaffrey's 2002
  CR2, recommended for small samples by Imbens and Kolesar 2016, "Robust standard errors in
  small samples"). For a long log ``h_t`` is about ``p/n`` and this is the former ``n/(n-p)``
  to first order;
* the kernel's degrees of freedom: with ``L > 0`` the lag terms are estimated too, and the
  covariance rests on fewer equivalent degrees of freedom than its residuals, ``nu = (n - p) /
  sum_{|l| <= L} (1 - |l|/(L+1))^2`` (Bartlett kernel; the equivalent degrees of freedom of a
  lag-window estimate at frequency zero, Priestley 1981, Spectral Analysis and Time Series; Student's t
  on them as in Lazarus, Lewis, Stock and Watson 2018, "HAR inference: recommendations for
  practice"). On a short log of independent samples Andrews' plug-in still picks ``L = 1`` or 2
  from the noise of the estimated autocorrelation (``nu`` = 2/3 or 1/2 of ``n - p``), and the
  tail quantiles of the Bonferroni test are far out in Student's t, where those degrees of
  freedom matter. So :func:`linear_fit` scales each standard error such that ``b / se`` on
  ``n - p`` degrees of freedom has the tail probability that ``b / se_HAC`` has on ``nu``
  (the same decision at every level: the thresholds of :func:`critical_t` stay as they are), and
  the parameters' joint test (``fit.calibrate``) takes ``p F(p, nu)``.

Measured on logs of the nominal model itself (``tests/test_calib_review_short_log.py``'s logs,
100 seeds x 12, 16, 24, 40 rows, with and without held-out blocks: 800 calibrations at the 1 %
family-wise level), calibrations that kept a term: 35 (4.4 %) before, 8 (1.0 %) with both
corrections (22 with HC3 alone); each coefficient's 1 % test on pure noise with 12 to 24 samples
rejects 0.1-0.5 % (2.6-4.1 % before; HC3 is conservative at high leverage, which errs towards
the nominal model).

Significance, at a family-wise level of 1 % over all the tests of one calibration
(Bonferroni: each of ``q`` tests at ``0.01 / q``):

* correction terms, one test each: a term is kept when ``|estimate / standard error| >=
  t_crit``, the quantile ``1 - 0.01 / (2 q)`` of Student's t on the fit's residual degrees of
  freedom (samples less coefficients of one output; for a long log the normal quantile
  ``Phi^-1(1 - 0.01 / (2 q))``, 3.29 for 3 tests, 3.52 for 22: a short log's standard errors
  rest on few residuals, and the normal quantile would let its noise pass). Terms are dropped
  by backward elimination (refit, drop the least significant term below ``t_crit``,
  repeat). The terms are coordinates of orthogonal pressure patterns, so testing them
  one by one is sound;
* the model parameters, one joint test: their change from the start values ``d`` is
  kept when the Wald statistic ``d^T cov^-1 d`` reaches the chi-square quantile with
  ``p`` degrees of freedom at ``0.01 / q`` (in its small-sample form ``p F(p, residual
  degrees of freedom)``, as for the terms); otherwise every parameter keeps its start
  value. Jointly, because the physical parameters are coupled (A and k enter the
  unloaded pose only as A/k): dropping one of them alone moves the others to
  compensate and leaves them with standard errors that are conditional on a wrong
  value (a spring rate "1738 +- 1.5 N/m" for a true 1830 N/m), the tight-and-wrong
  result calibration must not produce.

Dropped, not shrunk: what is kept is an unbiased least-squares estimate, a dropped
term is exactly the nominal model (zero correction, start value), and no penalty
weight has to be tuned on autocorrelated data.
"""
from __future__ import annotations

import math

import numpy as np

#: family-wise level of the significance rule (module docstring)
LEVEL = 0.01


def critical_t(candidates: int, level: float = LEVEL, resid_dof: int | None = None) -> float:
    """Bonferroni two-sided quantile for ``candidates`` terms at family-wise ``level``: the
    normal one, or with ``resid_dof`` (samples less coefficients) Student's t on that many
    degrees of freedom.

    The normal quantile assumes the standard errors are known; they are estimated from the
    residuals, which a short log has few of (8 samples for 7 coefficients leave one: a 1 mm
    encoder then fits to micrometres, every term "significant" at t = 50 to 350). Student's t
    accounts for that and is the normal quantile for a long log (3.51 against 3.49 at 660
    degrees of freedom, 21 tests)."""
    from scipy.stats import norm, t

    q = max(int(candidates), 1)
    if resid_dof is None:
        return float(norm.ppf(1.0 - level / (2.0 * q)))
    return float(t.ppf(1.0 - level / (2.0 * q), _dof(resid_dof)))


def critical_chi2(dof: int, tests: int, level: float = LEVEL, resid_dof: int | None = None) -> float:
    """Chi-square quantile with ``dof`` degrees of freedom at ``level / tests`` (upper tail);
    with ``resid_dof`` the small-sample form of the same test, ``dof x F(dof, resid_dof)``
    (as :func:`critical_t`: the covariance is estimated from ``resid_dof`` residuals)."""
    from scipy.stats import chi2, f

    p, a = max(int(dof), 1), level / max(int(tests), 1)
    if resid_dof is None:
        return float(chi2.ppf(1.0 - a, p))
    return float(p * f.ppf(1.0 - a, p, _dof(resid_dof)))


def _dof(resid_dof) -> int:
    from ..errors import InputError

    if int(resid_dof) < 1:
        raise InputError(f"{resid_dof} residual degrees of freedom: the samples cannot determine the "
                         "coefficients and their standard errors")
    return int(resid_dof)


def wald(delta: np.ndarray, cov: np.ndarray) -> float:
    """``delta^T cov^-1 delta`` (cov scaled to its diagonal first, for conditioning)."""
    delta = np.asarray(delta, float)
    s = np.sqrt(np.clip(np.diag(cov), 0, None))
    if np.any(s == 0):
        return math.inf if np.any(delta[s == 0] != 0) else 0.0
    z = delta / s
    return float(z @ np.linalg.pinv(cov / np.outer(s, s)) @ z)


def _lag_sum(g: np.ndarray, groups: np.ndarray, lag: int) -> np.ndarray:
    """``sum_t g_t g_{t-lag}^T`` over pairs in the same group, (p, p)."""
    if lag == 0:
        return g.T @ g
    same = groups[lag:] == groups[:-lag]
    a, b = g[lag:][same], g[:-lag][same]
    return a.T @ b


def bandwidth(g: np.ndarray, groups: np.ndarray) -> int:
    """Andrews' AR(1) plug-in bandwidth for the Bartlett kernel (module docstring)."""
    n = g.shape[0]
    if n < 3:
        return 0
    same = groups[1:] == groups[:-1]
    num = den = 0.0
    for j in range(g.shape[1]):
        x, y = g[:-1, j][same], g[1:, j][same]
        xx = float(x @ x)
        if xx <= 0:
            continue
        rho = float(np.clip((x @ y) / xx, -0.97, 0.97))
        s2 = float(np.mean((y - rho * x) ** 2))
        num += 4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
        den += s2 ** 2 / (1 - rho) ** 4
    if den <= 0:
        return 0
    run = int(np.max(np.bincount(groups))) if groups.size else n
    L = 1.1447 * (num / den * n) ** (1.0 / 3.0)
    return int(min(max(math.floor(L), 0), max(run - 1, 0)))


def hac_covariance(J: np.ndarray, r: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, int]:
    """Newey-West covariance of least-squares estimates from HC3 (leverage-adjusted) residuals
    (module docstring: small samples).

    Parameters
    ----------
    J : (n, d, p) Jacobian of the weighted residuals, per sample and output
    r : (n, d) weighted residuals at the estimate
    groups : (n,) runs of consecutive samples (:meth:`RunLog.groups`)

    Returns
    -------
    cov : (p, p); bandwidth : the lag ``L`` used
    """
    n, d, p = J.shape
    # columns scaled to unit norm: parameters of very different units (m^2 and N/m) would
    # otherwise make J^T J look singular to the pseudo-inverse
    col = np.linalg.norm(J.reshape(n * d, p), axis=0)
    col = np.where(col > 0, col, 1.0)
    J = J / col
    Jf = J.reshape(n * d, p)
    Hinv = np.linalg.pinv(Jf.T @ Jf)
    r = leverage_adjusted(J, r, Hinv)
    g = np.einsum("tdp,td->tp", J, r)
    L = bandwidth(g, groups)
    S = _lag_sum(g, groups, 0)
    for lag in range(1, L + 1):
        G = _lag_sum(g, groups, lag)
        S = S + (1.0 - lag / (L + 1.0)) * (G + G.T)
    return (Hinv @ S @ Hinv) / np.outer(col, col), L


def leverage_adjusted(J: np.ndarray, r: np.ndarray, Hinv: np.ndarray) -> np.ndarray:
    """HC3 residuals ``(I - P_t)^-1 r_t`` with ``P_t = J_t H^-1 J_t^T`` the leverage block of
    sample ``t`` (for one output ``r_t / (1 - h_t)``), (n, d); module docstring.

    A sample that determines its own fit completely (``h_t = 1``: its residual is 0 whatever the
    noise) contributes nothing, as its residual says nothing about the noise (pseudo-inverse)."""
    P = np.einsum("tdp,pq,teq->tde", J, Hinv, J)
    I = np.eye(J.shape[1])
    return np.einsum("tde,te->td", np.linalg.pinv(I - P, rcond=1e-10, hermitian=True), r)


def correlation(cov: np.ndarray) -> np.ndarray:
    """Correlation matrix of a covariance (0 where a variance is 0)."""
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / np.outer(se, se)
    c[~np.isfinite(c)] = 0.0
    np.fill_diagonal(c, 1.0)
    return c


def linear_fit(X: np.ndarray, y: np.ndarray, groups: np.ndarray):
    """Least squares ``y ~ X b`` with HAC standard errors: ``(b, se, residual, bandwidth)``; ``se``
    referred to Student's t on ``n - p`` degrees of freedom (:func:`dof_scale`)."""
    b, *_ = np.linalg.lstsq(X, y, rcond=None)
    e = y - X @ b
    cov, L = hac_covariance(X[:, None, :], e[:, None], groups)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    return b, se * dof_scale(b, se, len(y) - X.shape[1], L), e, L


def kernel_dof(resid_dof: int, L: int) -> float:
    """Equivalent degrees of freedom of the Bartlett-weighted variance at bandwidth ``L``:
    ``resid_dof / sum_{|l| <= L} (1 - |l|/(L+1))^2`` (module docstring)."""
    w = 1.0 - np.arange(1, L + 1) / (L + 1.0)
    return float(resid_dof) / (1.0 + 2.0 * float(np.sum(w ** 2)))


def dof_scale(b: np.ndarray, se: np.ndarray, resid_dof: int, L: int) -> np.ndarray:
    """Factor on each standard error so that ``b / se`` is referred to Student's t on
    ``resid_dof`` as ``b / se_HAC`` is on :func:`kernel_dof` (same tail probability; 1 for
    ``L = 0``; module docstring)."""
    from scipy.stats import t as student

    out = np.ones(len(b))
    if L == 0 or resid_dof < 1:
        return out
    nu = kernel_dof(resid_dof, L)
    for j, (bj, sj) in enumerate(zip(b, se)):
        if not (sj > 0 and bj != 0):
            continue
        z = abs(bj) / sj
        tail = float(student.sf(z, nu))
        if tail > 1e-300:
            out[j] = z / float(student.isf(tail, resid_dof))
    return out


def backward_eliminate(X: np.ndarray, y: np.ndarray, groups: np.ndarray, t_crit: float,
                       always=()) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    """Columns of ``X`` kept by backward elimination at ``t_crit`` (module docstring).

    ``always``: columns never dropped. Returns ``(kept, b, se, t)`` with ``b``, ``se`` and
    ``t`` over all columns (0 / the last se seen / the last t seen for dropped ones).
    """
    q = X.shape[1]
    kept = list(range(q))
    b_all, se_all, t_all = np.zeros(q), np.full(q, np.inf), np.zeros(q)
    while kept:
        b, se, _, _ = linear_fit(X[:, kept], y, groups)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(se > 0, b / se, np.where(b != 0, np.inf, 0.0))
        b_all[:] = 0.0
        b_all[kept], se_all[kept], t_all[kept] = b, se, t
        free = [k for k, j in enumerate(kept) if j not in always]
        if not free:
            break
        k = min(free, key=lambda k: abs(t[k]))
        if abs(t[k]) >= t_crit:
            break
        kept.pop(k)
    return kept, b_all, se_all, t_all
