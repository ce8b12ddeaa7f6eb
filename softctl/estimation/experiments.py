"""The loaded experiments of paper 003 (section IV-E), run on a simulated plant.

1. ``"bending"``: bending angle commanded as a sine, length and bending-plane angle
   constant (here ``alpha = 30 deg + 15 deg sin(2 pi t / 5 s)``, ``beta = pi``,
   ``l = 0.35 m``; the paper gives no numbers for this one); weights of 0.51 kg and
   0.9 kg are added one after the other.
2. ``"length"``: length held at 325 mm with ``alpha = pi/6``, ``beta = pi`` while the
   weights are added (the paper's numbers).

Each phase (unloaded, 0.51 kg, 0.9 kg) lasts ``phase`` seconds. The controller is the
open-loop model inverse (:func:`~.compensation.loaded_static_inverse`) with the
payload it assumes: 0 without compensation, the EKF's estimate with compensation,
followed by the inverse of the pressure lag, ``u_k = (T_k - a T_(k-1))/(1 - a)`` with
``T`` the inverse's pressures for the reference at steps k and k-1 (both under the
current payload estimate), so that the lag does not hide the payload's effect.
The EKF sees pressures and the length encoder only (no IMU); the plant's payload is
unknown to it. Errors are evaluated from the plant's true pose after ``settle``
seconds into each phase (the estimate's convergence time).

The plant must offer ``make_step(u) -> Measurement``, a writable ``payload`` (kg) and
``true_pose() -> dict`` with ``alpha``, ``beta``, ``length`` and ``tip`` (the
simulated rig's ground truth, used only for scoring).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import UnknownNameError
from .compensation import loaded_static_inverse

EXPERIMENTS = ("bending", "length")
PAYLOADS = (0.0, 0.51, 0.9)


def reference(name: str, t: float) -> tuple[float, float, float]:
    """Target ``(alpha, beta, length)`` (rad, rad, m) of experiment ``name`` at time ``t`` (s)."""
    if name == "bending":
        return math.radians(30.0) + math.radians(15.0) * math.sin(2 * math.pi * t / 5.0), math.pi, 0.35
    if name == "length":
        return math.pi / 6, math.pi, 0.325
    raise UnknownNameError(f"unknown experiment {name!r}; available: {', '.join(EXPERIMENTS)}")


def target_tip(alpha, beta, length) -> np.ndarray:
    """Tip (m, (3,)) of the constant-curvature pose ``(alpha, beta, length)``."""
    return np.array(kin.cc_tip(NUMPY, length, alpha * math.cos(beta), alpha * math.sin(beta)),
                    dtype=float)


@dataclass
class PhaseErrors:
    """Errors over one payload phase (after the settling time).

    Attributes: payload (kg); rms/max bending-angle error (deg); rms/max tip error (mm);
    rms length error (mm); mean payload estimate and its mean std (kg).
    """

    payload: float
    rms_alpha_deg: float
    max_alpha_deg: float
    rms_tip_mm: float
    max_tip_mm: float
    rms_length_mm: float
    payload_estimate: float
    payload_std: float


@dataclass
class ExperimentRun:
    """Time series of one run; arrays over steps. Angles rad, lengths m, payload kg."""

    name: str
    compensate: bool
    t: np.ndarray
    target: np.ndarray            #: (steps, 3) alpha, beta, length
    actual: np.ndarray            #: (steps, 3) true alpha, beta, length
    tip_target: np.ndarray        #: (steps, 3)
    tip_actual: np.ndarray        #: (steps, 3)
    payload: np.ndarray           #: true payload
    payload_estimate: np.ndarray
    payload_std: np.ndarray
    phase: float
    settle: float
    phases: list = field(default_factory=list)

    def __post_init__(self):
        if not self.phases:
            self.phases = self._phase_errors()

    def _phase_errors(self) -> list[PhaseErrors]:
        out = []
        for i, m in enumerate(PAYLOADS):
            sel = (self.t >= i * self.phase + self.settle) & (self.t < (i + 1) * self.phase)
            da = np.degrees(np.abs(self.actual[sel, 0] - self.target[sel, 0]))
            dt = 1e3 * np.linalg.norm(self.tip_actual[sel] - self.tip_target[sel], axis=1)
            dl = 1e3 * (self.actual[sel, 2] - self.target[sel, 2])
            out.append(PhaseErrors(
                payload=m, rms_alpha_deg=float(np.sqrt(np.mean(da ** 2))), max_alpha_deg=float(da.max()),
                rms_tip_mm=float(np.sqrt(np.mean(dt ** 2))), max_tip_mm=float(dt.max()),
                rms_length_mm=float(np.sqrt(np.mean(dl ** 2))),
                payload_estimate=float(np.mean(self.payload_estimate[sel])),
                payload_std=float(np.mean(self.payload_std[sel]))))
        return out

    def phase_for(self, payload: float) -> PhaseErrors:
        return min(self.phases, key=lambda p: abs(p.payload - payload))


def run_loaded_experiment(name: str, plant, model, compensate: bool, config=None,
                          phase: float = 20.0, settle: float = 5.0) -> ExperimentRun:
    """Run experiment ``name`` on ``plant`` (see the module docstring).

    Parameters
    ----------
    plant : simulated rig (``make_step``, ``payload``, ``true_pose``)
    model : :class:`~softctl.models.extensa.BellowsArm` the controller and EKF believe
    compensate : use the EKF's payload estimate in the model inverse (else assume 0 kg)
    config : :class:`~.ekf.EKFConfig` (sensors are forced to pressures + length)
    phase, settle : s
    """
    from .ekf import EKFConfig, PayloadEKF

    cfg = (config or EKFConfig()).replace(sensors=("pressures", "length"))
    ekf = PayloadEKF(model, cfg)
    steps = int(round(len(PAYLOADS) * phase / cfg.dt))
    rows = {k: [] for k in ("t", "target", "actual", "tt", "ta", "m", "me", "ms")}
    m_hat = 0.0
    lag = math.exp(-cfg.dt / cfg.tau)
    lo, hi = model.pressure_limits()
    for k in range(steps):
        t = (k + 1) * cfg.dt
        plant.payload = PAYLOADS[min(int((t - 1e-9) // phase), len(PAYLOADS) - 1)]
        a, b, l = reference(name, t)
        m_assumed = m_hat if compensate else 0.0
        now = loaded_static_inverse(model.params, a, b, l, m_assumed)
        before = loaded_static_inverse(model.params, *reference(name, t - cfg.dt), m_assumed)
        u = np.clip((now - lag * before) / (1.0 - lag), lo, hi)
        y = plant.make_step(u)
        est = ekf.make_step(y, u)
        m_hat = est.payload
        truth = plant.true_pose()
        rows["t"].append(t)
        rows["target"].append((a, b, l))
        rows["actual"].append((truth["alpha"], truth["beta"], truth["length"]))
        rows["tt"].append(target_tip(a, b, l))
        rows["ta"].append(np.asarray(truth["tip"], float))
        rows["m"].append(plant.payload)
        rows["me"].append(est.payload)
        rows["ms"].append(est.payload_std)
    A = {k: np.asarray(v, float) for k, v in rows.items()}
    return ExperimentRun(name=name, compensate=compensate, t=A["t"], target=A["target"],
                         actual=A["actual"], tip_target=A["tt"], tip_actual=A["ta"],
                         payload=A["m"], payload_estimate=A["me"], payload_std=A["ms"],
                         phase=phase, settle=settle)


def plot_runs(runs: list[ExperimentRun], path) -> None:
    """One column per experiment: bending angle, length, payload estimate with 2-sigma band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r.name for r in runs}, key=EXPERIMENTS.index)
    fig, axes = plt.subplots(3, len(names), figsize=(6.5 * len(names), 9), squeeze=False,
                             sharex="col")
    for j, name in enumerate(names):
        ax_a, ax_l, ax_m = axes[:, j]
        rs = [r for r in runs if r.name == name]
        t = rs[0].t
        ax_a.plot(t, np.degrees(rs[0].target[:, 0]), "k--", lw=1, label="target")
        ax_l.plot(t, 1e3 * rs[0].target[:, 2], "k--", lw=1, label="target")
        for r in rs:
            lab = "with compensation" if r.compensate else "without compensation"
            c = "tab:green" if r.compensate else "tab:red"
            ax_a.plot(r.t, np.degrees(r.actual[:, 0]), color=c, lw=1, label=lab)
            ax_l.plot(r.t, 1e3 * r.actual[:, 2], color=c, lw=1, label=lab)
            if r.compensate:
                ax_m.fill_between(r.t, np.maximum(r.payload_estimate - 2 * r.payload_std, 0),
                                  r.payload_estimate + 2 * r.payload_std, color=c, alpha=0.25,
                                  label="estimate +- 2 sigma")
                ax_m.plot(r.t, r.payload_estimate, color=c, lw=1, label="EKF estimate")
        ax_m.plot(t, rs[0].payload, "k", lw=1.5, label="true payload")
        ax_a.set_ylabel("bending angle alpha (deg)")
        ax_l.set_ylabel("length (mm)")
        ax_m.set_ylabel("payload (kg)")
        ax_m.set_xlabel("time (s)")
        title = ("sinusoidal bending, l = 350 mm, beta = pi" if name == "bending"
                 else "l = 325 mm, alpha = pi/6, beta = pi")
        ax_a.set_title(f"{title}\nweights 0 / 0.51 / 0.9 kg added at t = 0, {rs[0].phase:g}, "
                       f"{2 * rs[0].phase:g} s")
        for ax in (ax_a, ax_l, ax_m):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
