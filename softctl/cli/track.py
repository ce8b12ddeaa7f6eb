"""``softctl track``: closed-loop tracking with the MPC on the run loop (sim rig by default)."""
from __future__ import annotations

import math
from typing import List, Optional

import typer

from ..errors import InputError
from ..io import PLOT_SUFFIXES

#: valve dead time of the tracking controller's prediction, s
DEAD_TIME = 0.01
from .common import (FORCE_HELP, KEY_VALUE, MODEL_HELP, PLOT_HELP,
                     chain_option, check_outputs, choice, emit_json, examples, load_arm, no_duplicates, no_effect,
                     number, option_files, json_option, param_option, params_option, parse_kv, warn)
from .hw import OPT_HELP, SENSOR_HEALTH_HELP, controller_option, safety_option, sensor_opt_option, sensor_option

#: models ``track`` drives (every model with a tip; a chain with --chain)
TRACK_MODELS = ("extensa", "foldable", "manipulator", "module", "chain")
#: ``softctl.control.mpc.CONTROLLERS``, ``softctl.control.mpc.rti.BACKENDS`` and
#: ``softctl.hardware.plant.WAITS`` (not imported here: the CLI starts light;
#: tests/test_realtime_wait.py checks they agree)
SOLVERS = ("rti", "ipopt")
BACKENDS = ("python", "c")
WAITS = ("auto", "sleep", "spin")
#: extensions of ``--log`` (``softctl.loop.LOG_SUFFIXES``)
LOG_SUFFIXES = (".csv", ".parquet", ".pq", ".mcap")
#: samples of the trajectory the workspace check solves at most (a coarser grid on long runs)
WORKSPACE_CHECK_SAMPLES = 20_000
#: help of ``--ekf-opt``
EKF_OPT_HELP = ("payload EKF option NAME=VALUE, repeatable (with --estimate-payload): a float field of "
                "softctl.estimation.EKFConfig in SI units, e.g. length_noise=0.002 (m), length_resolution (m), "
                "pressure_noise (Pa), alpha_noise (rad), tip_noise (m), payload_process_noise (kg/sqrt(s)), "
                "gate_probability (0: no innovation gate); it wins over what the sensors declare; an unknown "
                "name lists them all (default: the sensors' figures, else EKFConfig's defaults)")
#: EKFConfig float fields --ekf-opt may not set, and what sets them
EKF_OPT_ELSEWHERE = {"dt": "--rate (the EKF steps with the loop)", "payload_init": "--payload"}


def register(app: typer.Typer) -> None:
    app.command("track", epilog=examples(
        "softctl track extensa --duration 5 --plot track.png",
        "softctl track extensa --trajectory examples/data/path.csv --rate 100 --json"))(track_cmd)


def track_cmd(
    model: choice(TRACK_MODELS) = typer.Argument(..., help=f"{MODEL_HELP}; chain needs --chain"),
    trajectory: str = typer.Option("figure8", "--trajectory", metavar="figure8|circle|step|FILE.csv",
                                   help="figure8, circle, step (each from the rest pose, a smooth approach "
                                        "first), or a CSV file t,x,y,z (s, m) / t,alpha,beta,length (s, rad, m)"),
    duration: Optional[float] = typer.Option(None, "--duration", metavar="S",
                                             help="run time, s, > 0 (default: 10 s, or the file's)"),
    rate: float = typer.Option(50.0, "--rate", metavar="HZ", help="loop and MPC rate, Hz (50-1000)"),
    horizon: int = typer.Option(20, "--horizon", metavar="N", help="MPC horizon, steps (2-2000; more than the "
                                "10 ms valve dead time in steps)"),
    solver: choice(SOLVERS) = typer.Option("rti", "--solver",
                                           help="rti (one QP per step: DAQP or OSQP) or ipopt (full NMPC)"),
    controller: str = controller_option(),
    opt: Optional[List[str]] = typer.Option(None, "--opt", metavar=KEY_VALUE, help=OPT_HELP),
    sensor: Optional[List[str]] = sensor_option(),
    sensor_opt: Optional[List[str]] = sensor_opt_option(),
    safety: Optional[List[str]] = safety_option(),
    payload: Optional[float] = typer.Option(None, "--payload", metavar="KG",
                                            help="payload the controller assumes, kg, >= 0 (extensa, chain; "
                                                 "default: 0, a chain's the file's payload)"),
    estimate_payload: bool = typer.Option(False, "--estimate-payload",
                                          help="estimate the payload with the EKF (pressures + the --sensor "
                                               "values) and give it to the MPC; --payload is its start value"),
    ekf_opt: Optional[List[str]] = typer.Option(None, "--ekf-opt", metavar=KEY_VALUE, help=EKF_OPT_HELP),
    log: Optional[str] = typer.Option(None, "--log", metavar="FILE",
                                      help="write the run's log to FILE (.csv, .parquet or .mcap; default: none)"),
    plot: Optional[str] = typer.Option(None, "--plot", metavar="FILE",
                                       help=f"{PLOT_HELP}: reference vs actual tip, pressures with bounds, solve "
                                            "times (default: none)"),
    force: bool = typer.Option(False, "--force", help=f"{FORCE_HELP} (--log, --plot); without it an existing "
                               "file is an error"),
    sensor_health: Optional[List[str]] = typer.Option(None, "--sensor-health", metavar=KEY_VALUE,
                                                      help=SENSOR_HEALTH_HELP),
    realtime: bool = typer.Option(False, "--realtime", help="run the simulated rig at wall-clock time (default: "
                                  "simulated time; hardware always runs at wall-clock time)"),
    wait: Optional[choice(WAITS)] = typer.Option(
        None, "--wait", help="how a wall-clock step waits for its tick: auto (the default: spin at 500 Hz and "
                             "up, else sleep), sleep, or spin (a busy core, the tick on time)"),
    param: Optional[List[str]] = param_option(),
    params: Optional[str] = params_option("; its [wiring] table is the channel map"),
    chain: Optional[str] = chain_option(),
    json: bool = json_option("the summary as one object"),
    backend: choice(BACKENDS) = typer.Option(
        "python", "--backend", help="RTI step in python (QP: DAQP or OSQP) or c (the generated C library; "
                                    "needs a C compiler)"),
):
    """Track a tip trajectory with the MPC.

    Runs on the simulated rig unless --controller names another; prints the RMS and maximum
    tip error and the solve times.

    A driver with more channels than the model has inputs needs a channel map:
    --opt channel_map=3,4,1,2,6,5 (1-based driver channel of bellows 1, 2, ...) or a
    [wiring] table in --params (softctl hw identify --out writes one).

    Every input is checked before anything runs; a run is refused when it needs more
    memory or work than the limits allow (README, section "Limits and bad input"). In simulated time a
    slow controller step never ends the run: late steps are counted and the summary says
    when the controller could not keep up with real time (against the wall clock, with
    --realtime or on hardware, a step later than the watchdog period is a fault).

    A run stopped early (a fault, SIGINT/SIGTERM/SIGHUP, a failed vent) still writes its
    summary, --json and --plot for the steps that ran, then exits with one line on
    stderr (2 on a fault, 128 + the signal, 3 when venting failed).
    """
    from ..budget import check_horizon
    from ..control.mpc import MPCSettings
    from ..control.trajectory import BUILTINS, load
    from ..control.tracking import check_request, run_tracking
    from ..control.workspace_check import check_trajectory
    from ..hardware.plant import check_rate
    from ..loop import log_format
    from ..progress import Progress
    from .hw import safety_from_cli, sensor_options, wiring_from_cli

    rate = check_rate(rate)
    horizon = check_horizon(horizon, "--horizon")
    if duration is not None:
        duration = number("--duration", duration, lo=0.0, lo_open=True, unit="s")
    payload_given = payload is not None
    payload = number("--payload", payload if payload_given else 0.0, lo=0.0, unit="kg")
    safety_cfg = safety_from_cli(safety)
    outputs = check_outputs([("--log", log, LOG_SUFFIXES), ("--plot", plot, PLOT_SUFFIXES)],
                            [trajectory, params, chain, *option_files(opt, sensor_opt)], force)
    if outputs["--log"] is not None:
        log_format(outputs["--log"])              # pyarrow / mcap installed?
    health = _health(sensor_health)
    sensors = sensor_options(no_duplicates("--sensor", sensor), sensor_opt)
    if backend != "python" and solver != "rti":
        raise InputError(f"--backend {backend} is a backend of the RTI controller; --solver {solver} has "
                         "none (give --solver rti, or leave --backend out)")
    m = load_arm(model, param, params, chain)        # with a [correction] table: the calibrated model
    payload = chain_payload(m, model, payload, payload_given)
    supports_payload = getattr(m, "supports_payload", False)
    if payload > 0 and not supports_payload:
        raise InputError(f"--payload {payload:g} kg: {model} has no payload term (only extensa and chains)")
    if estimate_payload and not supports_payload:
        raise InputError(f"--estimate-payload needs a model with a payload (extensa, chain), not {model}")
    if realtime and controller != "sim":
        no_effect("--realtime", f"controller {controller!r} runs against the wall clock anyway")
    if wait is not None and controller == "sim" and not realtime:
        no_effect("--wait", "the simulated rig runs in simulated time without --realtime")
    if sensor_health and not sensor:
        no_effect("--sensor-health", "no --sensor is given")
    ekf_overrides = ekf_options(ekf_opt)
    if ekf_opt and not estimate_payload:
        no_effect("--ekf-opt", "no --estimate-payload is given")
    dt = 1.0 / rate
    from ..control.prediction import discretise_lag

    dead_steps = discretise_lag(1.0, dt, DEAD_TIME).delay_steps          # as the prediction counts them
    if dead_steps >= horizon:
        raise InputError(f"--horizon {horizon} at --rate {rate:g} Hz does not reach past the valves' dead time "
                         f"({DEAD_TIME * 1e3:g} ms = {dead_steps} steps): no command would change what it "
                         f"predicts; give --horizon {dead_steps + 1} or more")
    settings = MPCSettings(dt=dt, horizon=horizon, tau=0.1, dead_time=DEAD_TIME, rate_max=1e6 * dt)
    if trajectory in BUILTINS:                       # before its samples are built
        check_request(m, rate, duration if duration is not None else 10.0, settings)
    traj = load(trajectory, m, duration=duration, dt=dt)
    if trajectory not in BUILTINS and duration is None and traj.duration <= 0:
        raise InputError(f"--trajectory {trajectory}: one sample (t = {traj.t[0]:g} s) spans no time, so the run "
                         "would be a single step; give --duration S to hold that point for S seconds")
    if trajectory not in BUILTINS and duration is not None and duration > traj.t[-1] + dt:
        warn(f"--duration {duration:g} s runs past the end of {trajectory} (t = {traj.t[-1]:g} s): its last point "
             f"is held for the last {duration - traj.t[-1]:g} s")
    steps = check_request(m, rate, duration if duration is not None else max(traj.duration, dt), settings)
    check_dt = max(dt, traj.duration / WORKSPACE_CHECK_SAMPLES)
    report = check_trajectory(m, traj, payload=payload, dt=check_dt)
    if not report.inside:
        warn(report.message())
    estimator = None
    if estimate_payload:
        from ..estimation.ekf import PayloadEKF

        estimator = lambda plant: PayloadEKF.for_plant(m, plant, payload=payload, **ekf_overrides)   # noqa: E731
    mpc = None
    if backend != "python":
        from ..control.mpc import make_controller

        mpc = make_controller(m, solver, settings, backend=backend)
    args = (report, outputs, estimate_payload, json, model, trajectory, rate, solver, realtime, backend)
    bar = Progress(f"tracking {trajectory}", steps, "steps")
    try:
        with bar:
            res = run_tracking(m, traj, solver=solver, settings=settings, controller=controller, mpc=mpc,
                               options=plant_options(m, model, controller, opt), sensors=sensors, rate=rate, duration=duration,
                               payload=payload, log=outputs["--log"], realtime=True if realtime else None,
                               check_workspace=False, label=plot_label(model, solver, trajectory),
                               estimator=estimator, channel_map=wiring_from_cli(params), notify=warn,
                               health=health, overwrite=force, safety=safety_cfg, progress=bar,
                               wait=wait or "auto")
    except BaseException as e:
        partial = getattr(e, "tracking_result", None)
        if partial is not None:             # the run started: report what ran, then stop
            try:
                _report(partial, *args)
            except Exception:  # noqa: BLE001 - what ended the run is what the exit says
                pass
        raise
    _report(res, *args)


#: characters of a trajectory file's name the plot's title shows at most (its line must fit the figure)
LABEL_NAME_CHARS = 40


def plot_label(model: str, solver: str, trajectory: str) -> str:
    """The run's name in the ``--plot`` title: a trajectory file by its name, not its path (a
    long path would run off both sides of the figure), a long name shortened in the middle."""
    from pathlib import Path

    from ..control.trajectory import BUILTINS

    name = trajectory if trajectory in BUILTINS else Path(trajectory).name
    if len(name) > LABEL_NAME_CHARS:
        half = (LABEL_NAME_CHARS - 3) // 2
        name = f"{name[:half]}...{name[-half:]}"
    return f"{model} {solver} {name}"


def chain_payload(m, model: str, payload: float, given: bool) -> float:
    """The payload the controller assumes: ``--payload`` if given, else a chain file's
    ``payload`` (the simulated rig carries it too), else 0 kg."""
    if model == "chain" and not given:
        return float(m.params.payload)
    return payload


def plant_options(m, model: str, controller: str, opt) -> dict:
    """``--opt`` items as the plant's options; the simulated rig of a chain is built on the
    chain of ``--chain`` (:func:`softctl.hardware.sim.sim_options`; its hidden offsets on top), or
    on the chain file ``--opt params=FILE`` (the rig's truth differing from the model's)."""
    options = parse_kv(opt)
    if model == "chain" and controller == "sim":
        if "params" in options:             # a second chain file as the rig's truth
            return {"model": "chain", **options}
        from ..hardware.sim import sim_options

        return sim_options(m, **options)
    return options


def ekf_options(items) -> dict:
    """``--ekf-opt NAME=VALUE`` items as :class:`~softctl.estimation.ekf.EKFConfig` overrides
    (floats, SI). An unknown name, a value that is not a finite number, or one the config
    refuses is a :class:`~softctl.errors.ParameterError` naming the item (and, for a name, the
    allowed ones)."""
    from ..errors import ParameterError

    raw = parse_kv(items, "--ekf-opt")
    if not raw:
        return {}
    import dataclasses

    from ..estimation.ekf import EKFConfig

    names = [f.name for f in dataclasses.fields(EKFConfig)
             if f.type in ("float", "float | None") and f.name not in EKF_OPT_ELSEWHERE]
    out = {}
    for name, text in raw.items():
        if name in EKF_OPT_ELSEWHERE:
            raise ParameterError(f"--ekf-opt {name}: set by {EKF_OPT_ELSEWHERE[name]}, not here; allowed: "
                                 f"{', '.join(names)}")
        if name not in names:
            raise ParameterError(f"--ekf-opt {name}: unknown EKF option; allowed: {', '.join(names)}")
        value = number(f"--ekf-opt {name}", text)
        try:
            EKFConfig(**{name: value})
        except ParameterError as e:
            raise ParameterError(f"--ekf-opt {name}={text}: {e}") from None
        out[name] = value
    return out


def _health(items):
    from ..hardware.plant import SensorHealth

    return SensorHealth.from_options(parse_kv(items, "--sensor-health"))


def _report(res, report, outputs, estimate_payload, json, model, trajectory, rate, solver,
            realtime: bool = False, backend: str = "python") -> None:
    """Summary, ``--json`` and ``--plot`` of a run (complete or stopped early).

    A plot that cannot be written (a full disk, a file size limit) does not cost the run its
    summary: the summary (or ``--json``) is printed first, then the failure is one error line
    naming ``--plot`` (exit 2)."""
    object.__setattr__(res, "workspace", report)
    plot, log = outputs["--plot"], outputs["--log"]
    plot_error = None
    if plot and res.t.size:
        try:
            res.plot(plot)
        except OSError as e:
            plot_error = InputError(f"--plot {plot}: could not be written ({e.strerror or e}); the run "
                                    f"is complete{' and its log ' + str(log) + ' written' if log else ''}")
    s = res.summary()
    if estimate_payload:
        last = res.payload_est[-1] if res.payload_est.size else math.nan
        std = res.payload_std[-1] if res.payload_std.size else math.nan
        s["payload_estimate_kg"] = float(last)
        s["payload_std_kg"] = float(std)
        s["payload_at_bound"] = res.payload_at_bound
    if realtime:
        s["realtime"] = _realtime_summary(res, 1.0 / rate)
    if json:
        emit_json(_nan_to_null(s))
        if plot_error is not None:
            raise plot_error
        return
    typer.echo(f"{model}: {trajectory}, {s['steps']} steps at {rate:g} Hz, solver {solver}"
               + (" (stopped early)" if res.fault else ""))
    if res.channel_map is not None:
        typer.echo(f"  channel map: {res.channel_map.describe()}")
    typer.echo(f"  {report.message()}")
    if math.isfinite(s["rms_tip_error_m"]):
        typer.echo(f"  tip error: RMS {s['rms_tip_error_m'] * 1e3:.3f} mm, max {s['max_tip_error_m'] * 1e3:.3f} mm")
    else:
        typer.echo("  tip error: unknown (no tip sensor: add a tip tracker, e.g. --sensor sim-tip on the rig)")
    from ..control.trajectory import BUILTINS

    rms1, max1 = res.settled_error(1.0) if res.t.size else (math.nan, math.nan)
    if trajectory not in BUILTINS and math.isfinite(rms1):
        typer.echo(f"  after the first second (the arm starts at rest, the file may start elsewhere): "
                   f"RMS {rms1 * 1e3:.3f} mm, max {max1 * 1e3:.3f} mm")
    sm = s["solve_ms"]
    typer.echo(f"  solve time: median {sm['median']:.3f} ms, p95 {sm['p95']:.3f}, p99 {sm['p99']:.3f}, "
               f"max {sm['max']:.3f} ms")
    typer.echo(f"  fallbacks {s['fallbacks']}, constraint violations {s['constraint_violations']}")
    if s["disturbance_rejects"]:
        typer.echo(f"  measured tips rejected by the offset-free correction: {s['disturbance_rejects']} "
                   "(innovation above innovation_max, by default the arm's reach: a glitching tip or pose sensor)")
    note = res.run.real_time_note() if res.run is not None else None
    if note and not realtime:
        typer.echo(f"  {note}")
    if realtime:
        r = s["realtime"]
        typer.echo(f"  real time at {rate:g} Hz ({backend} backend, waits: {r['wait']}): deadline misses "
                   f"{r['deadline_misses']} ({100 * r['miss_rate']:.2f} %), period p50 {r['period_ms']['p50']:.3f} ms, "
                   f"p99 {r['period_ms']['p99']:.3f} ms, max {r['period_ms']['max']:.3f} ms")
    if estimate_payload and math.isfinite(s["payload_estimate_kg"]):
        typer.echo(f"  payload estimate at the end: {s['payload_estimate_kg']:.3f} kg "
                   f"(2 sigma {2 * s['payload_std_kg']:.3f} kg)")
    if s.get("ekf_rejects"):
        typer.echo(f"  readings the payload EKF left out: {s['ekf_rejects']} "
                   f"({', '.join(f'{k} {v}' for k, v in s['ekf_rejects_by_reason'].items())}; gate: an "
                   "outlier past the innovation gate)")
    if s.get("sensor_rejects"):
        typer.echo(f"  sensor values rejected (not finite): {s['sensor_rejects']} "
                   f"({', '.join(f'{k} {v}' for k, v in s['sensor_rejects_by_key'].items())})")
    if log:
        typer.echo(f"  log written to {log}")
    if plot_error is not None:
        raise plot_error
    if plot and res.t.size:
        typer.echo(f"  plot written to {plot}")


def _realtime_summary(res, dt: float) -> dict:
    """Deadline misses and the measured loop period (between step starts) of a real-time run."""
    import numpy as np

    w = np.asarray(res.wall, float) if res.wall is not None else np.zeros(0)
    per = np.diff(w[np.isfinite(w)]) * 1e3
    pct = (lambda q: float(np.percentile(per, q))) if per.size else (lambda q: math.nan)
    misses = int(res.run.deadline_misses) if res.run is not None else 0
    rows = int(res.run.rows) if res.run is not None else 0
    wait = res.run.wait if res.run is not None else None
    return {"deadline_misses": misses, "miss_rate": misses / rows if rows else 0.0, "dt_ms": dt * 1e3,
            "wait": wait,
            "period_ms": {"p50": pct(50), "p99": pct(99), "max": float(per.max()) if per.size else math.nan}}


def _nan_to_null(obj):
    """JSON has no NaN: unknown values (no tip measurement on hardware) become null."""
    import math

    if isinstance(obj, dict):
        return {k: _nan_to_null(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
