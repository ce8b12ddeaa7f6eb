"""Closed-loop tracking on the run loop: the logic behind ``softctl track``.

:func:`run_tracking` builds the MPC for a model, the plant (the simulated rig by
default, or any installed pressure-controller plug-in by name, with sensors), checks
the trajectory against the workspace before the run, runs :func:`softctl.loop.run_loop`
with the trajectory as the reference preview, and returns a :class:`TrackingResult`.
An estimator (e.g. the payload EKF) can be passed in; without one the pressures are
measured and the payload is the assumed ``payload``.

Metrics (on the simulated rig, from its hidden truth; on hardware, from a tip
tracker's ``x, y, z`` if one is attached, else not available): the tip error at step
``k`` is ``|tip(t_k) - r(t_k)|``. ``constraint_violations`` counts steps at which the
controller's command broke a pressure bound or the MPC's rate bound (by more than
1 Pa), or the true pose broke the length or bending limits of the model: a single ExtenSA
arm's true length and bend, any other model's own limits (``model.limits()``: a chain's
per-segment rows, the foldable margin) at the rig's true pressures and payload
(:class:`_ViolationCounter`). (What the safety layer then sends may differ: its own slew
limit and clamps are counted in the loop's log.)

Sensors and their consumers: the MPC's offset-free correction reads ``length``,
``alpha``, ``beta``; the payload EKF (an estimator with ``measurement_keys``) the
same; the metrics a tip tracker's ``x``, ``y``, ``z``. Once the plant is open and its
sensors' keys are known (declared, or learned from a first reading), an estimator
that cannot work with them is refused before anything is pressurised (its
``check_sensor_keys(keys)`` raises), and a key nothing consumes is named once
through ``notify`` (the CLI prints it on stderr; it stays in the log as
``sens_<key>``). A payload estimate that sits at its bound (0 kg) for the run is
flagged (:attr:`TrackingResult.payload_at_bound`) and named through ``notify``.

What the estimator rejected: an estimator that counts its rejected readings (the payload
EKF's ``rejected``, per ``"<sensor>:<reason>"``: ``nan``, ``range``, ``gate``) has them in
:attr:`TrackingResult.estimator_rejects`, and the summary then carries ``ekf_rejects`` (their
total) and ``ekf_rejects_by_reason``, apart from ``sensor_rejects`` (the non-finite values the
plant left out before any estimator saw them).

Memory: the run keeps no rows. The loop streams every row to the log and records, per
step, only the float columns the result needs (:data:`RECORDED`, preallocated before the
run: about 70 bytes a step for six bellows); constraint violations are counted as the
rows go by.

A run that ends early (a fault, a stop request, a failed vent) still gives its result: the
exception raised carries the :class:`TrackingResult` of the steps that ran as
``tracking_result`` (and the loop's :class:`~softctl.loop.RunResult` as ``run_result``), so
the CLI still writes the summary, ``--json`` and ``--plot`` of what ran.
"""
from __future__ import annotations

import inspect
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, ParameterError
from ..loop import as_float as _f
from .mpc import MPCSettings, make_controller


@dataclass
class TrackingResult:
    """Outcome of a tracking run.

    Attributes
    ----------
    t : (T,) s; ref, tip : (T, 3) m (tip nan where unknown); commands : (T, n) Pa sent;
    solve_time : (T,) s per controller step; fallbacks : count; steps : count
    constraint_violations : count (module docstring)
    disturbance_rejects : measured tips the controller's offset-free correction rejected as
        implausible (``MPCSettings.innovation_max``: a glitching tip tracker or pose sensor)
    estimator_rejects : the estimator's rejected readings per ``"<sensor>:<reason>"`` (the
        payload EKF's ``rejected``); None for an estimator that does not count them
    lo, hi : (n,) pressure bounds, Pa
    workspace : the pre-run :class:`~softctl.control.workspace_check.WorkspaceReport`
    run : the loop's :class:`~softctl.loop.RunResult`
    """

    t: np.ndarray
    ref: np.ndarray
    tip: np.ndarray
    commands: np.ndarray
    solve_time: np.ndarray
    fallbacks: int
    steps: int
    constraint_violations: int
    lo: np.ndarray
    hi: np.ndarray
    workspace: object = None
    run: object = None
    label: str = ""
    payload_est: np.ndarray | None = None
    payload_std: np.ndarray | None = None
    channel_map: object = None
    input_names: list = field(default_factory=list)
    unused_measurements: list = field(default_factory=list)
    notices: list = field(default_factory=list)
    wall: np.ndarray | None = None          #: (T,) s, wall-clock time at the start of each step
    fault: str | None = None
    disturbance_rejects: int = 0
    estimator_rejects: dict | None = None

    #: fraction of the steps after the first second at which the estimate must be at its
    #: bound for :attr:`payload_at_bound`
    AT_BOUND_FRACTION = 0.9
    #: an estimate within this fraction of its standard deviation of 0 kg is at its bound
    AT_BOUND_STD = 0.05

    @property
    def payload_at_bound(self) -> bool:
        """True when the payload estimate sat at its lower bound (0 kg, or within 0.05 of its
        standard deviation of it) for at least 90 % of the steps after the first second: the measurements gave no evidence of a payload, or the
        model is off (calibrate) -- an estimate that tells nothing.

        The claim qualifies the estimate the run ends with (the summary's
        ``payload_estimate_kg``, the last step's): a run whose last step has no estimate (it
        stopped early, before the estimator ran) makes no claim (False)."""
        m = self.payload_est
        if m is None or self.payload_std is None or not np.any(np.isfinite(self.payload_std)):
            return False
        if not (m.size and math.isfinite(float(m[-1]))):
            return False
        t = np.asarray(self.t)
        sel = np.isfinite(m) & (t >= t[0] + 1.0) if t.size else np.isfinite(m)
        if not sel.any():
            sel = np.isfinite(m)
        if not sel.any():
            return False
        # at the bound: within a twentieth of its std of 0 kg (the innovation gate may drop the
        # encoder's readings that would project it onto exactly 0, while the pressure readings,
        # correlated with it, still nudge it by grams)
        s = np.asarray(self.payload_std, float)
        near = m[sel] <= np.maximum(self.AT_BOUND_STD * np.nan_to_num(s[sel], nan=0.0), 1e-9)
        return bool(np.mean(near) >= self.AT_BOUND_FRACTION)

    @property
    def tip_error(self) -> np.ndarray:
        return np.linalg.norm(self.tip - self.ref, axis=1)

    def settled_error(self, after: float = 1.0) -> tuple[float, float]:
        """``(rms, max)`` tip error (m) from ``after`` s on: the run starts with the arm at
        rest, usually away from the reference, and that transient dominates the totals."""
        e = self.tip_error[np.asarray(self.t) >= self.t[0] + after]
        e = e[np.isfinite(e)]
        return (float(np.sqrt(np.mean(e ** 2))), float(np.max(e))) if e.size else (math.nan, math.nan)

    def summary(self) -> dict:
        """The ``softctl track --json`` object."""
        e = self.tip_error
        e = e[np.isfinite(e)]
        st = np.asarray(self.solve_time, float) * 1e3
        st = st[np.isfinite(st)]
        pct = (lambda q: float(np.percentile(st, q))) if st.size else (lambda q: math.nan)
        return {
            "rms_tip_error_m": float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan,
            "max_tip_error_m": float(np.max(e)) if e.size else math.nan,
            "solve_ms": {"median": pct(50), "p95": pct(95), "p99": pct(99),
                         "max": float(np.max(st)) if st.size else math.nan},
            "constraint_violations": int(self.constraint_violations),
            "fallbacks": int(self.fallbacks),
            "disturbance_rejects": int(self.disturbance_rejects),
            "steps": int(self.steps),
            "channel_map": self.channel_map.as_dict() if self.channel_map is not None else None,
            "unused_measurements": list(self.unused_measurements),
            "fault": self.fault,
            **(self.run.timing_summary() if self.run is not None else {}),
            **(self.run.stop_summary() if self.run is not None else {}),
            **self._estimator_summary(),
        }

    def _estimator_summary(self) -> dict:
        """``ekf_rejects`` (total) and ``ekf_rejects_by_reason`` (``{"<sensor>:<reason>": n}``,
        sorted) when the estimator counts its rejections; else nothing."""
        if self.estimator_rejects is None:
            return {}
        by = {k: int(v) for k, v in sorted(self.estimator_rejects.items()) if v}
        return {"ekf_rejects": sum(by.values()), "ekf_rejects_by_reason": by}

    def plot(self, path):
        """Write :meth:`figure` to ``path`` (PNG, PDF or SVG by the extension)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig = self.figure()
        from ..io import save_figure

        save_figure(fig, path)
        plt.close(fig)
        return path

    def path_plane(self) -> tuple[int, int]:
        """Indices ``(i, j)``, ``i < j``, of the two tip axes along which the reference spreads
        most (the tip's where no reference sample is finite): the plane the plot shows the path
        in, x-z for a path in the x-z plane. (Not the tip's spread: a start away from the
        reference would pick the plane of that transient.)"""
        for pts in (np.asarray(self.ref, float), np.asarray(self.tip, float)):
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            if pts.size:
                break
        spread = np.ptp(pts, axis=0) if pts.size else np.zeros(3)
        i, j = sorted(int(k) for k in np.argsort(-spread, kind="stable")[:2])
        return i, j

    def figure(self):
        """Reference vs actual tip in the plane of the path and against time with the tip error,
        the commands with their bounds, the solve times with the payload estimate; a
        matplotlib ``Figure`` (not saved). Every legend sits outside the data."""
        import matplotlib.pyplot as plt
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        from ..hardware.identify import input_label
        from ..loop import _channel_styles, _fit_suptitle, _legend_above

        fig, axes = plt.subplots(2, 2, figsize=(12, 8), layout="constrained")
        i, j = self.path_plane()
        a, b = "xyz"[i], "xyz"[j]
        ax = axes[0, 0]
        ax.plot(self.ref[:, i] * 1e3, self.ref[:, j] * 1e3, "k--", lw=1, label="reference")
        ax.plot(self.tip[:, i] * 1e3, self.tip[:, j] * 1e3, lw=1.2, label="tip")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{a} [mm]"); ax.set_ylabel(f"{b} [mm]")
        ax.set_title(f"tip path, {a}-{b} plane")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)

        ax = axes[0, 1]
        for k, c in enumerate("xyz"):
            line, = ax.plot(self.t, self.tip[:, k] * 1e3, lw=1, label=c)
            ax.plot(self.t, self.ref[:, k] * 1e3, "--", lw=0.8, color=line.get_color())
        ax2 = ax.twinx()
        err, = ax2.plot(self.t, self.tip_error * 1e3, color="0.4", lw=0.8)
        ax2.set_ylabel("tip error [mm]", color="0.4")
        ax.set_xlabel("t [s]"); ax.set_ylabel("tip [mm]")
        handles, labels = ax.get_legend_handles_labels()
        handles += [Line2D([], [], color="0.2", ls="--", lw=0.8), err]
        labels += ["reference (dashed)", "tip error (right axis)"]
        _legend_above(ax2, handles, labels)

        ax = axes[1, 0]
        n = self.commands.shape[1]
        for k, (color, ls) in zip(range(n), _channel_styles(n)):
            name = self.input_names[k] if k < len(self.input_names) else f"P{k + 1}"
            ax.plot(self.t, self.commands[:, k] / 1e3, lw=0.9, color=color, ls=ls, label=input_label(name))
        for bound in np.unique(np.concatenate([self.lo, self.hi])):
            ax.axhline(bound / 1e3, color="r", ls=":", lw=1)
        handles, labels = ax.get_legend_handles_labels()
        handles.append(Line2D([], [], color="r", ls=":", lw=1))
        labels.append("pressure bounds")
        ax.set_xlabel("t [s]"); ax.set_ylabel("command [kPa]")
        _legend_above(ax, handles, labels, fontsize=7)

        ax = axes[1, 1]
        ax.plot(self.t, self.solve_time * 1e3, lw=0.8, label="solve time")
        if self.t.size > 1:
            ax.axhline((self.t[1] - self.t[0]) * 1e3, color="k", ls=":", label="dt")
        ax.set_yscale("log")
        ax.set_xlabel("t [s]"); ax.set_ylabel("controller time per step [ms]")
        handles, labels = ax.get_legend_handles_labels()
        top = ax
        if self.payload_std is not None and np.any(np.isfinite(self.payload_std)):
            top = ax.twinx()
            m, s = np.asarray(self.payload_est, float), np.asarray(self.payload_std, float)
            handles += top.plot(self.t, m, color="g", lw=1)
            # the estimate is held at >= 0 kg: so is its band
            top.fill_between(self.t, np.maximum(m - 2 * s, 0.0), m + 2 * s, color="g", alpha=0.2, lw=0)
            top.set_ylim(bottom=0.0)
            top.set_ylabel("payload [kg]", color="g")
            handles.append(Patch(color="g", alpha=0.2))
            labels += ["payload estimate (right axis)", "2-sigma band"]
        _legend_above(top, handles, labels)

        s = self.summary()
        _fit_suptitle(fig, [f"{self.label}: RMS tip error {s['rms_tip_error_m'] * 1e3:.3f} mm, "
                            f"max {s['max_tip_error_m'] * 1e3:.3f} mm, solve median "
                            f"{s['solve_ms']['median']:.3f} ms, {s['fallbacks']} fallbacks"]
                      + ([f"stopped early: {self.fault}"] if self.fault else []))
        return fig


class OpenLoopInverse:
    """Open-loop baseline controller: the static-inverse pressures of the reference.

    ``make_step`` commands the static inverse of ``r(t + dt)`` (computed for every
    sample before the run), limited to ``rate_max`` per step; no feedback, like the
    papers' open-loop experiments.
    """

    name = "static-inverse"

    def __init__(self, model, trajectory, dt: float, payload: float = 0.0,
                 rate_max: float = math.inf):
        from .inverse import StaticInverse

        self.traj = trajectory.resample(dt)
        inv = StaticInverse(model, payload=payload, tol=1e-6)
        self.P = np.array([r.pressures for r in inv.solve_many(self.traj.tip, "tip")])
        self.dt = dt
        self.rate_max = rate_max
        lo, hi = model.pressure_limits()
        self.u = np.clip(np.zeros(model.n_inputs), lo, hi)
        self.info: dict = {}

    def make_step(self, x) -> np.ndarray:
        t = float(x.t) + self.dt
        i = int(np.clip(round((t - self.traj.t[0]) / self.dt), 0, self.P.shape[0] - 1))
        target = self.P[i]
        self.u = np.clip(target, self.u - self.rate_max, self.u + self.rate_max)
        self.info = {"status": "open loop", "solve_time": 0.0, "fallback": False}
        return self.u.copy()


#: bytes a tracking run keeps per step beyond the loop's recorded columns: the result's
#: arrays (t, wall, ref, tip, commands, solve time, payload and its std: 10 + n float64), the
#: trajectory's samples at the loop rate (t, tip, pose: 7 float64) and the workspace check's
#: copy of them (7 more)
TRACKING_BYTES_PER_STEP = 8 * (10 + 7 + 7)


def check_request(model, rate: float, duration: float, settings: MPCSettings | None = None,
                  what: str = "a tracking run") -> int:
    """The steps of a tracking run of ``duration`` s at ``rate`` Hz, checked before anything is
    built: the rate (50-1000 Hz), the MPC's horizon, the memory of the run loop's and the
    result's arrays, of the trajectory's samples and of the MPC's set-up, and the work
    (steps x horizon model evaluations) against :mod:`softctl.budget`'s limits.

    Returns the number of steps; raises :class:`~softctl.errors.InputError` /
    :class:`~softctl.errors.LimitError` naming the figure and the limit.
    """
    from ..budget import check_count, check_horizon, check_mpc, loop_bytes_per_step
    from ..hardware.plant import check_rate

    rate = check_rate(rate)
    d = float(duration)
    if not (math.isfinite(d) and d > 0):
        raise InputError(f"duration = {duration!r} s must be finite and > 0")
    n = model.n_inputs
    if settings is None:
        settings = MPCSettings(dt=1.0 / rate)
    horizon = check_horizon(settings.horizon)
    # the violation counter's true pressures and payload: 8 (n + 1) + 1 bytes a step
    per_step = loop_bytes_per_step(recorded_columns(n)) + TRACKING_BYTES_PER_STEP + 8 * n + 8 * (n + 1) + 1
    count = d * rate
    steps = check_count(f"{what} of {d:g} s at {rate:g} Hz", round(count) if math.isfinite(count) else count,
                        "steps", bytes_each=per_step, work_each=horizon)
    if steps < 1:
        raise InputError(f"duration = {d:g} s is shorter than one step ({1.0 / rate:g} s at {rate:g} Hz)")
    knots = settings.knot_list()
    delay = int(math.ceil(settings.dead_time * rate)) + 1
    check_mpc(n, horizon, horizon if knots is None else len(knots), delay, steps)
    return steps


def run_tracking(model, trajectory, *, solver: str = "rti", settings: MPCSettings | None = None,
                 controller: str | object = "sim", options: dict | None = None, sensors=(),
                 rate: float = 50.0, duration: float | None = None, payload: float = 0.0,
                 estimator=None, log=None, realtime: bool | None = None, safety=None,
                 check_workspace: bool = True, mpc=None, label: str = "", channel_map=None,
                 notify=None, health=None, overwrite: bool = True, progress=None,
                 wait: str = "auto") -> TrackingResult:
    """Track ``trajectory`` with the MPC on a plant through the run loop.

    Parameters
    ----------
    model : arm model of the controller
    trajectory : :class:`~softctl.control.trajectory.Trajectory` (tip, m)
    solver : "rti" or "ipopt"
    settings : :class:`MPCSettings`; default: ``dt = 1/rate``, horizon 20, tau 0.1 s,
        dead time 0.01 s (the simulated rig's nominal valve), rate bound 1 MPa/s
    controller : pressure-controller plug-in name (default "sim") or a driver object
    options : its options (the sim rig gets ``model=<model name>`` unless given)
    sensors : sensor names or ``(name, options)`` pairs (e.g. "sim-length", "sim-imu")
    rate : loop rate, Hz; duration : s (default: the trajectory's)
    payload : payload the controller assumes, kg (the rig's true payload is a rig option)
    estimator : object with ``make_step(Measurement) -> Estimate``, or a factory
        ``estimator(plant)`` returning one (the payload EKF needs the plant) (default: measured
        pressures with ``payload``)
    log : log file path; realtime : against the wall clock (default: simulated for sim)
    mpc : a ready controller to use instead of building one (e.g. :class:`OpenLoopInverse`)
    channel_map : a parameter file's ``[wiring]`` table
        (:func:`softctl.hardware.wiring.load_wiring`) or a
        :class:`~softctl.hardware.wiring.ChannelMap`; the ``channel_map`` option works too.
        A driver with more channels than the model needs one.
    notify : called with each notice (an unused measurement, an estimate at its bound);
        default: :func:`warnings.warn`
    health : :class:`~softctl.hardware.plant.SensorHealth` of the plant (default: its defaults)
    overwrite : replace an existing ``log`` file (False: refuse it)
    progress : ``progress(steps done, steps)`` after every step (e.g. a
        :class:`softctl.progress.Progress`)
    wait : how a wall-clock step waits for its tick: ``"auto"``, ``"sleep"`` or ``"spin"``
        (:class:`~softctl.hardware.plant.HardwarePlant`)

    Raises
    ------
    BaseException
        whatever ended the run early, with ``tracking_result`` (this function's result for the
        steps that ran) and ``run_result`` attached (module docstring)
    """
    from ..hardware.plant import build_plant
    from ..interfaces import PassThrough
    from ..loop import run_loop
    from .workspace_check import check_trajectory

    from ..hardware.plant import check_rate

    dt = 1.0 / check_rate(rate)
    if settings is None:
        settings = MPCSettings(dt=dt, tau=0.1, dead_time=0.01, rate_max=1e6 * dt)
    elif abs(settings.dt - dt) > 1e-12:
        raise ParameterError(f"MPC dt = {settings.dt} s does not match the loop rate {rate} Hz "
                             f"(dt = {dt} s)")
    dur = float(duration) if duration is not None else max(trajectory.duration, dt)
    steps = check_request(model, rate, dur, settings if mpc is None else
                          getattr(mpc, "settings", settings))
    report = check_trajectory(model, trajectory, payload=payload) if check_workspace else None
    opts = dict(options or {})
    if controller == "sim":
        opts.setdefault("model", model.name)
    plant = build_plant(controller, opts, list(sensors), rate=rate, realtime=realtime,
                        safety=safety, channel_map=channel_map, n_inputs=model.n_inputs, health=health,
                        wait=wait)
    if plant.n_channels != model.n_inputs:
        raise InputError(f"controller {controller!r} has {plant.n_channels} channels; model "
                         f"{model.name} has {model.n_inputs}")
    if notify is None:
        notify = lambda msg: warnings.warn(msg, RuntimeWarning, stacklevel=3)   # noqa: E731
    notices: list[str] = []

    def say(msg):
        notices.append(msg)
        notify(msg)

    lo, hi = (np.asarray(v, float) for v in model.pressure_limits())
    if mpc is None:
        mpc = make_controller(model, solver, settings)
    est = estimator if estimator is not None else PassThrough(payload)
    if not hasattr(est, "make_step") and callable(est):
        est = est(plant)
    n = model.n_inputs
    violations = _ViolationCounter(model, lo, hi, getattr(getattr(mpc, "settings", None), "rate_max", math.inf), n,
                                   steps)
    named: set[str] = set()

    def check_sensors(p):
        keys = p.sensor_keys()
        check = getattr(est, "check_sensor_keys", None)
        if callable(check):
            check(keys)
        name_unused(p)

    def name_unused(p):
        report = p.sensor_report()
        used = _consumed_keys(mpc, est, {k for keys in report.values() for k in keys})
        for sname, keys in report.items():
            unused = [k for k in keys if k not in used and k not in named]
            if unused:
                named.update(unused)
                say(f"sensor {sname} reports {', '.join(unused)}, which neither the controller, the "
                    f"estimator nor the tracking metrics use (logged as "
                    f"{', '.join('sens_' + k for k in unused)})")

    def result(res, fault=None) -> TrackingResult:
        r = res.recorded
        t = np.asarray(r["t"], float)
        tip = np.stack([r["true_x"], r["true_y"], r["true_z"]], axis=1).astype(float)
        if np.all(np.isnan(tip)):
            tip = np.stack([r["sens_x"], r["sens_y"], r["sens_z"]], axis=1).astype(float)
        sent = np.stack([r[f"sent_{i + 1}"] for i in range(n)], axis=1).astype(float)
        return TrackingResult(
            t=t, ref=trajectory.at(t) if t.size else np.zeros((0, 3)), tip=tip, commands=sent,
            solve_time=np.asarray(r["ctrl_solve_time"], float), fallbacks=int(res.fallbacks),
            steps=int(res.steps), constraint_violations=violations.count, lo=lo, hi=hi, workspace=report,
            run=res, label=label or f"{model.name} {getattr(mpc, 'name', '')}",
            payload_est=np.asarray(r["est_payload"], float), payload_std=np.asarray(r["est_payload_std"], float),
            channel_map=None if plant.channel_map.is_identity else plant.channel_map,
            input_names=list(getattr(model, "input_names", [])), unused_measurements=sorted(named),
            notices=notices, fault=fault, wall=np.asarray(r["wall"], float),
            disturbance_rejects=int(getattr(mpc, "disturbance_rejects", 0)),
            estimator_rejects=_rejects_of(est))

    reference = (lambda times: trajectory.at(times))
    try:
        res = run_loop(plant, mpc, est, steps=steps, reference=reference, log=log, observer=violations,
                       on_fault="raise", before_start=check_sensors, overwrite=overwrite,
                       record=recorded_columns(n), progress=progress)
    except BaseException as e:
        res = getattr(e, "run_result", None)
        if res is not None:
            try:
                e.tracking_result = result(res, res.fault)
            except AttributeError:
                pass
        raise
    name_unused(plant)                 # keys first reported during the run
    out = result(res)
    if out.payload_at_bound:
        say(f"the payload estimate sat at its lower bound 0 kg for the run: the sensors "
            f"({', '.join(plant.sensor_keys()) or 'pressures only'}) showed no payload, or the model is "
            "off (calibrate it); the estimate says nothing about the payload")
    return out


def _rejects_of(estimator) -> dict | None:
    """A copy of the estimator's rejection counts (``rejected``: a mapping
    ``"<sensor>:<reason>" -> count``, the payload EKF's), or None when it keeps none."""
    rej = getattr(estimator, "rejected", None)
    if rej is None or not hasattr(rej, "items"):
        return None
    return {str(k): int(v) for k, v in rej.items()}


def recorded_columns(n: int) -> list[str]:
    """The log columns a tracking run keeps per step (:attr:`softctl.loop.RunResult.recorded`)."""
    return (["t", "wall", "true_x", "true_y", "true_z", "sens_x", "sens_y", "sens_z", "ctrl_solve_time",
             "est_payload", "est_payload_std"] + [f"sent_{i + 1}" for i in range(n)])


class _ViolationCounter:
    """Counts constraint violations row by row (module docstring), keeping only the last command.

    Pose limits: a model whose parameters carry ``length_min``/``length_max``/``alpha_max``
    (a single ExtenSA-type arm) is checked on the rig's true ``length`` and ``alpha`` as
    the rows go by. Any other model with model-provided limits (:meth:`limits`: a chain's
    per-segment lengths, bends and foldable margins, the foldable module's margin) is
    checked on its own ``limits`` output at the rig's true pressures and payload
    (``true_p_<i>``, ``true_payload``), which are kept per step (``8 (n + 1)`` bytes) and
    evaluated as one batch when the count is read. A step without true pressures (hardware)
    or whose pose has no equilibrium (NaN) counts only its command. A limit is broken by
    more than ``1e-9`` of its own unit.
    """

    def __init__(self, model, lo, hi, rate_max, n, steps: int = 0):
        self.lo, self.hi, self.rmax = lo, hi, rate_max
        self._lo = np.broadcast_to(np.asarray(lo, float), (n,)).tolist()
        self._hi = np.broadcast_to(np.asarray(hi, float), (n,)).tolist()
        self.cmd_keys = [f"cmd_{i + 1}" for i in range(n)]
        p = model.params
        self.lmin, self.lmax = getattr(p, "length_min", None), getattr(p, "length_max", None)
        self.amax = getattr(p, "alpha_max", None)
        self.prev = None
        self._count = 0
        self.model = model
        self.rows = (limit_rows(model) if self.lmin is None and self.amax is None else [])
        self.p_keys = [f"true_p_{i + 1}" for i in range(n)]
        self.truth = np.full((int(steps), n + 1), math.nan) if self.rows else None
        self.flags = np.zeros(int(steps), bool) if self.rows else None
        self.k = 0
        self._cache = None

    def __call__(self, row) -> None:
        # on floats, not arrays: this runs inside every step of a 1 kHz loop
        if row.get("step") is None:
            return
        u = [_f(row.get(k)) for k in self.cmd_keys]
        bad = any(v < lo - 1.0 or v > hi + 1.0 for v, lo, hi in zip(u, self._lo, self._hi))
        finite = all(math.isfinite(v) for v in u)
        if self.prev is not None and finite and any(abs(v - w) > self.rmax + 1.0 for v, w in zip(u, self.prev)):
            bad = True
        length, alpha = _f(row.get("true_length")), _f(row.get("true_alpha"))
        if self.lmin is not None and math.isfinite(length):
            bad |= bool(length < self.lmin or length > self.lmax)
        if self.amax is not None and math.isfinite(alpha):
            bad |= bool(alpha > self.amax)
        if finite:
            self.prev = u
        if self.truth is not None and self.k < self.truth.shape[0]:
            self.truth[self.k, :-1] = [_f(row.get(k)) for k in self.p_keys]
            self.truth[self.k, -1] = _f(row.get("true_payload"))
            self.flags[self.k] = bad
            self.k += 1
            self._cache = None
        else:
            self._count += bad

    @property
    def count(self) -> int:
        """Steps with a violation so far."""
        if self.truth is None or self.k == 0:
            return self._count
        if self._cache is None:
            self._cache = int(np.count_nonzero(self.flags[:self.k] | self._pose_bad(self.truth[:self.k])))
        return self._count + self._cache

    def _pose_bad(self, truth) -> np.ndarray:
        """Per step: the model's limits broken at the true pressures and payload."""
        bad = np.zeros(truth.shape[0], bool)
        P, load = truth[:, :-1], truth[:, -1]
        known = np.all(np.isfinite(P), axis=1)
        lo = np.array([r[1] for r in self.rows], float)
        hi = np.array([r[2] for r in self.rows], float)
        opts = {}
        if "unconverged" in inspect.signature(self.model.equations).parameters:
            opts["unconverged"] = "nan"       # a pose without an equilibrium: not a limit broken
        payloads = getattr(self.model, "supports_payload", False)
        for m in np.unique(np.where(np.isfinite(load), load, -1.0)):
            sel = known & (np.where(np.isfinite(load), load, -1.0) == m)
            if not np.any(sel):
                continue
            kw = dict(opts, payload=float(m)) if payloads and m >= 0 else opts
            with np.errstate(invalid="ignore"):
                v = np.asarray(self.model.raw(P[sel], **kw)["limits"], float).reshape(int(sel.sum()), -1)
                out = np.any((v < lo - 1e-9) | (v > hi + 1e-9), axis=1)
            bad[np.flatnonzero(sel)] = out
        return bad


def limit_rows(model) -> list:
    """The model-provided limits ``(name, lo, hi)`` (:meth:`ArmModel.limits`; empty: none)."""
    fn = getattr(model, "limits", None)
    return list(fn() or []) if callable(fn) else []


#: sensor keys the tracking metrics read (a tip tracker)
METRIC_KEYS = ("x", "y", "z")


def _consumed_keys(controller, estimator, reported=None) -> set[str]:
    """Sensor keys something in the loop reads: the controller's ``measurement_keys`` (without
    them ``length``, ``alpha``, ``beta`` unless it says ``uses_pose_sensors = False``), the estimator's
    ``measurement_keys`` (an estimator without them passes all sensors to the controller),
    and the metrics' tip tracker.

    ``reported``: the keys the sensors report (None: not known). A controller with
    ``keys_read(reported)`` (the MPC's :meth:`~softctl.control.mpc.base.MPCBase.keys_read`: a
    chain's pose keys only as a complete set) says which of its ``measurement_keys`` it reads
    then; one without it reads them all (an IMU-only chain's ``s<i>.alpha``, ``s<i>.beta`` are
    unused by the MPC, unless the estimator reads them)."""
    used = set(METRIC_KEYS)
    keys = getattr(controller, "measurement_keys", None)       # the MPC's: what it reads, per model
    if keys is not None:
        read = getattr(controller, "keys_read", None)
        used.update(read(reported) if callable(read) and reported is not None else keys)
    elif getattr(controller, "uses_pose_sensors", True):
        used.update(("length", "alpha", "beta"))
    keys = getattr(estimator, "measurement_keys", None)
    if keys is not None:
        used.update(keys)
    return used

