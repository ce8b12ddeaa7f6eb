"""How small a payload the length encoder can see: Fisher information of the payload.

Without an IMU the payload shows only in the length (eq. 21 / exact eq. 19):
``dl/dm = g cos(alpha') / (N k)`` to first order, 0.86 mm/kg for the ExtenSA
defaults at the straight pose (0.74 mm/kg at alpha = pi/6). The bend reacts to the
payload too, but nothing measures it. Measurements per sample (rate ``1/dt``):

* length: quantisation step ``q`` (1 mm) plus noise ``sigma_n`` before quantising;
  with ``sigma_n`` >~ q/2 the quantiser is dithered and its error is close to
  uniform white noise of variance ``q^2/12``, so ``sigma_l^2 = q^2/12 + sigma_n^2``;
* pressures: std ``sigma_p`` each; they enter the length as ``A/(N k)`` per Pa, so the
  pressure noise adds to the length noise unless the pressures are averaged too.

For a static pose held ``T`` seconds the Fisher information of ``(P_1..P_N, m)`` from
``n = T/dt`` samples is ``n H^T R^-1 H`` (H: the measurement Jacobian, from the
CasADi model); the Cramer-Rao bound on the payload std is
``sigma_m(T) = sqrt([(H^T R^-1 H)^-1]_mm / n)``. With the defaults (sigma_l = 0.58
mm, sigma_p = 0.5 kPa, 50 Hz) one sample gives ``sigma_1 = 0.76 kg`` at the straight
arm, so ``sigma_m(T) = 0.76 kg / sqrt(50 T)``: 0.11 kg after 1 s, 0.034 kg after 10 s
(0.87 kg, 0.12 kg and 0.039 kg at alpha = pi/6).

The EKF models the payload as a random walk (so that it can follow added weights)
and therefore does not average forever: its steady-state std is the scalar Riccati
solution ``P+ = P- R1/(P- + R1)``, ``P- = (Qd + sqrt(Qd^2 + 4 Qd R1))/2`` with
``R1 = sigma_1^2`` and ``Qd = q_m^2 dt``: 0.073 kg at the straight pose (0.078 kg at
alpha = pi/6) with the default ``q_m = 0.05 kg/sqrt(s)``; it is reached after a few
``sqrt(R1/Qd)`` steps (~2 s).

Resolution: if the encoder noise is too small to dither the quantiser, the
quantisation error does not average out; its worst-case bias is ``q/2`` (0.5 mm =
0.58 kg at the defaults) for ``sigma_n = 0``, and falls as ``(q/pi) exp(-2 pi^2
sigma_n^2/q^2)`` (2e-3 mm at ``sigma_n = 0.5 mm``). A payload one encoder count
heavy, ``q / (dl/dm) = 1.16 kg``, always changes the reading; a lighter one may not.

Decision: the *smallest observable payload* is the payload whose length effect
exceeds the worst-case quantisation bias plus ``z`` standard deviations of the EKF's
steady-state estimate (``z = 2``):

``m_min = (b_q + z sqrt(P+_length)) / (dl/dm)``, i.e. ``m_min = b_q/(dl/dm) + z sigma_ss``.

With the defaults this is **0.15 kg at the straight arm and 0.16 kg at alpha = pi/6,
beta = pi, l = 325 mm** (the paper's second loaded experiment): the paper's 0.51 kg
and 0.9 kg are 3-6 times above it. With a noise-free (undithered) encoder it would
be 0.70 kg at the straight arm and 0.80 kg at the second experiment's pose, above
the 0.51 kg tool: there an encoder with some noise is better than a perfect one. Model error is not in this
figure: a length bias ``b`` shows up as a payload error ``b/(dl/dm)`` (1 mm of
rest-length error = 1.16 kg), which is why the arm should be calibrated unloaded
(:mod:`softctl.calibration`) before the payload is estimated.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .ekf import EKFConfig


@dataclass(frozen=True)
class PayloadObservability:
    """Payload observability at one pose (see the module docstring).

    Attributes
    ----------
    sensitivity : dl/dm, m/kg
    length_std : sqrt(q^2/12 + sigma_n^2), m
    quantisation_bias : worst-case bias of the mean quantised reading, m
    std_per_sample : Cramer-Rao payload std from one sample of all sensors, kg
    std_after : Cramer-Rao payload std after ``duration`` s of a constant payload, kg
    steady_state_std : std of the EKF's random-walk payload in steady state, kg
    one_count_payload : payload that moves the length by one count, kg
    smallest_payload : ``quantisation_bias/sensitivity + z * steady_state_std``, kg
    duration : s; confidence : z
    """

    sensitivity: float
    length_std: float
    quantisation_bias: float
    std_per_sample: float
    std_after: float
    steady_state_std: float
    one_count_payload: float
    smallest_payload: float
    duration: float
    confidence: float

    def std_at(self, seconds: float, dt: float) -> float:
        """Cramer-Rao payload std (kg) after ``seconds`` of samples every ``dt`` s."""
        return self.std_per_sample / math.sqrt(max(seconds / dt, 1.0))


def quantisation_bias(resolution: float, noise: float, grid: int = 400) -> float:
    """Worst case over the true value of ``|E[q round((l + n)/q)] - l|``, ``n ~ N(0, noise^2)`` (m).

    ``noise = 0`` gives ``resolution / 2``.
    """
    q = float(resolution)
    if noise <= 0:
        return q / 2
    from scipy.special import ndtr

    offsets = np.linspace(0.0, q, grid, endpoint=False)           # true value within a count
    k = np.arange(-int(8 * noise / q) - 2, int(8 * noise / q) + 3)   # counts that can occur
    hi = ndtr(((k[None, :] + 0.5) * q - offsets[:, None]) / noise)
    lo = ndtr(((k[None, :] - 0.5) * q - offsets[:, None]) / noise)
    mean = ((hi - lo) * k[None, :] * q).sum(axis=1)
    return float(np.max(np.abs(mean - offsets)))


def payload_observability(model, pressures, payload: float = 0.0,
                          config: EKFConfig | None = None, duration: float = 10.0,
                          confidence: float = 2.0) -> PayloadObservability:
    """Observability of the payload at the pose given by ``pressures`` (Pa, (N,)).

    Uses the sensors of ``config`` (pressures and length; an IMU in the configuration
    is ignored here, the figure is for the sensorless case) and the model's CasADi
    Jacobian at ``payload`` (kg).
    """
    import casadi as ca

    cfg = config if config is not None else EKFConfig()
    N = model.n_inputs
    p = np.asarray(pressures, dtype=float)
    if p.shape != (N,) or not np.all(np.isfinite(p)):
        raise InputError(f"pressures must be {N} finite values (Pa); got {p.tolist()}")
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"duration = {duration!r} s must be > 0")
    f = model.casadi_function(["length"], payload_model=cfg.payload_model)
    P = ca.SX.sym("p", N)
    m = ca.SX.sym("m")
    jac = ca.Function("dl", [P, m], [ca.jacobian(f(P, m), ca.vertcat(P, m))])
    row = np.asarray(jac(p, payload)).reshape(-1)                  # dl/d(P, m)
    sens = float(row[N])
    chans = list(range(N)) if cfg.pressure_channels is None else list(cfg.pressure_channels)
    if "pressures" not in cfg.sensors:
        chans = []
    H = np.zeros((len(chans) + 1, N + 1))
    H[np.arange(len(chans)), chans] = 1.0
    H[-1] = row
    r = np.r_[np.full(len(chans), cfg.pressure_noise ** 2), cfg.length_variance]
    fisher = H.T @ (H / r[:, None])
    if len(chans) < N:
        # unmeasured pressures: known from the command through the lag model only; treat them
        # as known to the pressure process noise level over one time constant
        prior = np.zeros(N + 1)
        missing = [i for i in range(N) if i not in chans]
        prior[missing] = 1.0 / (cfg.pressure_process_noise ** 2 * cfg.tau)
        fisher = fisher + np.diag(prior)
    r1 = float(np.linalg.inv(fisher)[N, N])
    std1 = math.sqrt(r1)
    n = max(duration / cfg.dt, 1.0)
    qd = cfg.payload_process_noise ** 2 * cfg.dt
    if qd > 0:
        pm = 0.5 * (qd + math.sqrt(qd * qd + 4 * qd * r1))
        ss = math.sqrt(pm * r1 / (pm + r1))
    else:
        ss = std1 / math.sqrt(n)
    bias = quantisation_bias(cfg.length_resolution, cfg.length_noise)
    return PayloadObservability(
        sensitivity=sens, length_std=math.sqrt(cfg.length_variance), quantisation_bias=bias,
        std_per_sample=std1, std_after=std1 / math.sqrt(n), steady_state_std=ss,
        one_count_payload=cfg.length_resolution / sens,
        smallest_payload=bias / sens + confidence * ss, duration=float(duration),
        confidence=float(confidence))
