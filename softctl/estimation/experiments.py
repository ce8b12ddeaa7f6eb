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

Two runners:

* :func:`run_on_sim_rig`: the simulated rig of :mod:`softctl.hardware.sim` (valve lag
  and dead time, pressure noise and quantisation, hidden per-bellows offsets, 1 mm
  length encoder) through the run loop :func:`softctl.loop.run_loop`; weights are added
  by the rig's ``payload_steps``; the scores come from the loop's ``true_*`` columns.
  :func:`calibrate_on_sim_rig` first identifies the rig (unloaded run, random pressure
  steps, logged and fitted by :mod:`softctl.calibration` with the output correction).
* :func:`run_loaded_experiment`: any plant with ``make_step(u) -> Measurement``, a
  writable ``payload`` (kg) and ``true_pose() -> dict`` (``alpha``, ``beta``, ``length``,
  ``tip``), stepped directly.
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


def _run_from_rows(name, compensate, rows, phase, settle) -> ExperimentRun:
    """From the run loop's rows (list of dicts) or its log's columns (dict of arrays)."""
    if isinstance(rows, dict):
        col = lambda k: np.asarray(rows[k], float)          # noqa: E731
    else:
        col = lambda k: np.array([r[k] for r in rows], float)   # noqa: E731
    t = col("t")
    tgt = np.array([reference(name, x) for x in t])
    act = np.stack([col("true_alpha"), col("true_beta"), col("true_length")], axis=1)
    tip = np.stack([col("true_x"), col("true_y"), col("true_z")], axis=1)
    return ExperimentRun(
        name=name, compensate=compensate, t=t, target=tgt, actual=act,
        tip_target=np.array([target_tip(*g) for g in tgt]), tip_actual=tip,
        payload=col("true_payload"), payload_estimate=col("est_payload"),
        payload_std=col("est_payload_std"), phase=phase, settle=settle)


def sim_rig_ekf_config(rate: float = 50.0, encoder_noise: float = 0.0, rig=None):
    """EKF configuration matching the simulated rig's documented sensors and valves.

    Pressure sensors: noise std 50 Pa and 100 Pa quantisation (variance ``50^2 + 100^2/12``);
    valves: tau 0.1 s, dead time 0.01 s; encoder: 1 mm steps, ``encoder_noise`` m.
    """
    from .ekf import EKFConfig

    pn, pq, tau, dead = 50.0, 100.0, 0.1, 0.01
    if rig is not None:
        pn, pq = rig.pressure_noise, rig.pressure_resolution
        tau, dead = float(np.mean(rig.tau)), float(np.mean(rig.dead_time))
    return EKFConfig(dt=1.0 / rate, tau=tau, dead_time=dead, pressure_noise=math.sqrt(pn ** 2 + pq ** 2 / 12),
                     length_noise=encoder_noise, sensors=("pressures", "length"))


def calibrate_on_sim_rig(seed: int = 1, duration: float = 100.0, rate: float = 50.0, imu: bool = True,
                         encoder_noise: float = 0.0, log_path=None, fit=None, known_payload: float = 0.9):
    """Identify the simulated rig: random pressure steps (0.5 s each, -60..160 kPa), the
    first half unloaded and the second half with a known weight ``known_payload`` (kg; 0:
    unloaded throughout), logged by the run loop (the rig's ``true_payload`` column is
    the known weight), then :func:`softctl.calibration.calibrate` with the output
    correction, jointly with the spring rate when a weight was hung (``fit=["k"]``;
    unloaded the correction absorbs A, l0 and R and only it is fitted). With ``imu`` an
    IMU is on the end plate for this run only (a lab calibration), so the bend is
    calibrated too; the experiments run without it.

    Returns the :class:`~softctl.calibration.CalibrationResult`.
    """
    import tempfile
    from pathlib import Path

    from ..calibration import calibrate_file
    from ..hardware.plant import HardwarePlant
    from ..hardware.safety import SafetyConfig
    from ..hardware.sim import SimIMU, SimLengthEncoder, SimRig
    from ..loop import run_loop
    from ..models.extensa import BellowsArm

    rig = SimRig(seed=seed, payload_steps=f"{duration / 2:g}:{known_payload:g}" if known_payload else "")
    sensors = [("sim-length", SimLengthEncoder(rig, noise=encoder_noise))]
    if imu:
        sensors.append(("sim-imu", SimIMU(rig)))
    plant = HardwarePlant(rig, sensors, rate=rate, safety=SafetyConfig(thread=False))
    levels = np.random.default_rng([seed, 7]).uniform(-60e3, 160e3, (int(duration / 0.5) + 1, rig.n_channels))

    class _Steps:
        def make_step(self, x):
            return levels[min(int(x.t / 0.5), len(levels) - 1)]

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(log_path) if log_path is not None else Path(tmp) / "identification.csv"
        run_loop(plant, _Steps(), None, duration=duration, log=path)
        return calibrate_file(BellowsArm(), path, fit or (["k"] if known_payload else ["none"]),
                              correction=True)


def run_on_sim_rig(name: str, compensate: bool, model, correction=None, seed: int = 1,
                   encoder_noise: float = 0.0, dither: float = 0.0, rate: float = 50.0,
                   phase: float = 20.0, settle: float = 5.0, controller=None) -> ExperimentRun:
    """Experiment ``name`` on the simulated rig through the run loop (see the module docstring).

    Parameters
    ----------
    compensate : the controller uses the EKF's payload (else it assumes 0 kg)
    model : :class:`~softctl.models.extensa.BellowsArm` with the (calibrated) parameters
        the EKF and the controller believe
    correction : :class:`~softctl.calibration.OutputCorrection` from the calibration
    seed : the rig's seed (its hidden offsets and noise)
    encoder_noise : std of the length encoder's noise before its 1 mm quantisation, m
    dither : length dither amplitude of the model-inverse controller, m
    controller : ``None`` (model inverse) or a callable ``(plant, ekf) -> controller``
    """
    from ..hardware.plant import HardwarePlant
    from ..hardware.safety import SafetyConfig
    from ..hardware.sim import SimLengthEncoder, SimRig
    from ..loop import run_loop
    from .compensation import ModelInverseController
    from .ekf import PayloadEKF

    steps = ",".join(f"{(i + 1) * phase:g}:{m:g}" for i, m in enumerate(PAYLOADS[1:]))
    rig = SimRig(seed=seed, payload_steps=steps)
    plant = HardwarePlant(rig, [("sim-length", SimLengthEncoder(rig, noise=encoder_noise))], rate=rate,
                          safety=SafetyConfig(thread=False))
    cfg = sim_rig_ekf_config(rate, encoder_noise, rig)
    ekf = PayloadEKF(model, cfg, command_source=lambda: plant.safe.last_command, correction=correction)
    if controller is None:
        ctrl = ModelInverseController(model.params, lambda t: reference(name, t), compensate=compensate,
                                      dt=1.0 / rate, tau=cfg.tau, dead_time=cfg.dead_time,
                                      correction=correction, dither=dither)
    else:
        ctrl = controller(plant, ekf)
    rows = []
    run_loop(plant, ctrl, ekf, duration=len(PAYLOADS) * phase, observer=rows.append)
    return _run_from_rows(name, compensate, rows, phase, settle)


def run_mpc_on_sim_rig(name: str, compensate: bool, model, correction=None, seed: int = 1,
                       encoder_noise: float = 0.0, dither: float = 1e-3, rate: float = 50.0,
                       phase: float = 20.0, settle: float = 5.0, offsets: bool = True,
                       horizon: int = 20) -> ExperimentRun:
    """Experiment ``name`` tracked by the MPC (:func:`softctl.control.tracking.run_tracking`,
    RTI solver) on the simulated rig, with the length encoder as its feedback sensor.

    Without compensation the estimator is the loop's default (measured pressures, payload
    assumed 0 kg); with it, :meth:`PayloadEKF.for_plant` feeds the MPC its payload. The
    MPC tracks the tip of the reference pose, with the length dither ``dither`` (m) in
    the reference. ``correction``: the calibration's output correction, built into the
    model of both the MPC and the EKF (:class:`~softctl.calibration.CalibratedBellowsArm`).
    ``offsets=False`` switches the rig's hidden per-bellows offsets off.
    """
    import tempfile
    from pathlib import Path

    from ..control.mpc import MPCSettings
    from ..control.tracking import run_tracking
    from ..control.trajectory import Trajectory
    from ..interfaces import PassThrough
    from ..loop import read_log
    from .ekf import PayloadEKF

    dt = 1.0 / rate
    duration = len(PAYLOADS) * phase
    times = np.arange(0.0, duration + (horizon + 2) * dt, dt)

    def pose(x):
        a, b, length = reference(name, x)
        return a, b, length + dither * math.sin(2 * math.pi * 2.0 * x)

    traj = Trajectory(times, np.array([target_tip(*pose(x)) for x in times]), f"loaded {name}")
    opts = {"seed": seed, "payload_steps": ",".join(f"{(i + 1) * phase:g}:{m:g}"
                                                     for i, m in enumerate(PAYLOADS[1:]))}
    if not offsets:
        opts.update(offset_scale=0.0, rest_length_offset=0.0)
    ctrl_model = model
    if correction is not None:
        from ..calibration import CalibratedBellowsArm

        ctrl_model = CalibratedBellowsArm(model.params, correction)
    est = (lambda plant: PayloadEKF.for_plant(ctrl_model, plant)) if compensate else PassThrough(0.0)
    settings = MPCSettings(dt=dt, horizon=horizon, tau=0.1, dead_time=0.01, rate_max=1e6 * dt)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.csv"
        run_tracking(ctrl_model, traj, settings=settings, options=opts,
                     sensors=[("sim-length", {"noise": encoder_noise})], rate=rate, duration=duration,
                     estimator=est, log=path, check_workspace=False)
        cols = read_log(path)
    return _run_from_rows(name, compensate, cols, phase, settle)


def plot_runs(runs: list[ExperimentRun], path, title: str = "") -> None:
    """One column per experiment: bending-angle error, tip error, payload estimate (2-sigma band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r.name for r in runs}, key=EXPERIMENTS.index)
    fig, axes = plt.subplots(3, len(names), figsize=(6.5 * len(names), 9), squeeze=False, sharex="col")
    for j, name in enumerate(names):
        ax_a, ax_t, ax_m = axes[:, j]
        rs = [r for r in runs if r.name == name]
        for r in rs:
            lab = "with compensation" if r.compensate else "without compensation"
            c = "tab:green" if r.compensate else "tab:red"
            ax_a.plot(r.t, np.degrees(r.actual[:, 0] - r.target[:, 0]), color=c, lw=0.8, label=lab)
            ax_t.plot(r.t, 1e3 * np.linalg.norm(r.tip_actual - r.tip_target, axis=1), color=c, lw=0.8,
                      label=lab)
            if r.compensate:
                ax_m.fill_between(r.t, np.maximum(r.payload_estimate - 2 * r.payload_std, 0),
                                  r.payload_estimate + 2 * r.payload_std, color=c, alpha=0.25,
                                  label="EKF estimate +- 2 sigma")
                ax_m.plot(r.t, r.payload_estimate, color=c, lw=0.8, label="EKF estimate")
        r0 = rs[0]
        ax_m.plot(r0.t, r0.payload, "k", lw=1.5, label="true payload")
        for ax in (ax_a, ax_t, ax_m):
            for i in range(1, len(PAYLOADS)):
                ax.axvline(i * r0.phase, color="0.6", ls=":", lw=1)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left")
        ax_a.set_ylim(-1.2, 0.6)
        ax_t.set_ylim(0, 4.6)
        ax_a.set_ylabel("bending-angle error alpha - target (deg)")
        ax_t.set_ylabel("tip error (mm)")
        ax_m.set_ylabel("payload (kg)")
        ax_m.set_xlabel("time (s)")
        head = ("sinusoidal bending 30 +- 15 deg, l = 350 mm, beta = pi" if name == "bending"
                else "l = 325 mm, alpha = pi/6, beta = pi")
        ax_a.set_title(f"{head}\n0.51 kg added at {r0.phase:g} s, 0.9 kg at {2 * r0.phase:g} s")
        for r in rs:
            for p in r.phases[1:]:
                ax_t.text(0.99, 0.97 - 0.07 * (2 * (p.payload > 0.6) + r.compensate),
                          f"{p.payload:g} kg {'with' if r.compensate else 'without'}: "
                          f"{p.rms_alpha_deg:.2f} deg, {p.rms_tip_mm:.2f} mm rms",
                          transform=ax_t.transAxes, ha="right", va="top", fontsize=7,
                          color="tab:green" if r.compensate else "tab:red")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
