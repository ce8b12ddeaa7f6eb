"""Hardware commands: ``softctl hw list``, ``softctl hw check`` and ``softctl hw identify``."""
from __future__ import annotations

import math
from typing import List, Optional

import numpy as np
import typer

from ..models import MODELS
from ..units import PRESSURE_UNITS
from .common import (FILE_TOML, FORCE_HELP, KEY_VALUE, MODEL_HELP, UNIT_HELP,
                     check_outputs, choice, emit_json, examples, no_duplicates, no_effect, number, option_files,
                     json_option, param_option, params_option, parse_kv)

hw_app = typer.Typer(name="hw", no_args_is_help=True, rich_markup_mode=None,
                     help="Pressure controllers and sensors: list, check, identify wiring.",
                     epilog=examples("softctl hw list", "softctl hw check --controller sim --json"))
Unit = choice(PRESSURE_UNITS)


#: help of the options the commands that drive hardware share (hw check, hw identify, track, calibrate run)
CONTROLLER_HELP = "pressure-controller plug-in (softctl hw list; sim: the simulated rig)"
OPT_HELP = "controller option KEY=VALUE, repeatable (keys of the --controller plug-in, e.g. port=/dev/ttyUSB0)"
SENSOR_HELP = "sensor plug-in, repeatable (softctl hw list; default: none)"
SENSOR_OPT_METAVAR = "[NAME.]KEY=VALUE"
SENSOR_OPT_HELP = ("sensor option KEY=VALUE (every --sensor that takes it) or NAME.KEY=VALUE (that sensor "
                   "only), repeatable")


def register(app: typer.Typer) -> None:
    app.add_typer(hw_app, name="hw")


@hw_app.command("list", epilog=examples("softctl hw list", "softctl hw list --kind sensor --json"))
def list_cmd(
    kind: Optional[choice(("controller", "sensor"))] = typer.Option(None, "--kind",
                                                                   help="list only this kind (default: both)"),
    json: bool = json_option("one object per plug-in, one a line"),
):
    """List the installed pressure controllers and sensors.

    The plug-ins are entry points; the built-in ones are listed too.
    """
    from ..hardware.plugins import list_plugins

    items = list_plugins(kind)
    if json:
        for p in items:
            emit_json(p.as_dict())
        return
    if not items:
        typer.echo("no plug-ins installed")
        return
    wn = max(len(p.name) for p in items)
    wd = max(len(p.distribution) for p in items)
    for p in items:
        note = f"LOAD ERROR: {p.error}" if p.error else p.summary
        typer.echo(f"{p.kind:<10} {p.name:<{wn}}  {p.distribution:<{wd}}  {note}")
        typer.echo(f"{'':<10} {'':<{wn}}  {p.target}")


def sensor_options(names: list[str], items: list[str] | None) -> list[tuple[str, dict]]:
    """``--sensor`` names with their ``--sensor-opt`` items: ``NAME.KEY=VALUE`` goes to
    sensor NAME only; ``KEY=VALUE`` to every listed sensor that accepts KEY (an
    error if none does, so a misspelt key is not silently dropped). The named form wins
    over the plain one for its sensor, whatever their order on the command line."""
    import inspect

    from ..errors import ParameterError
    from ..hardware.plugins import load_plugin

    opts: dict[str, dict] = {n: {} for n in names}
    accepts = {}
    for n in names:
        try:
            params = inspect.signature(load_plugin("sensor", n)).parameters
            accepts[n] = (set(params), any(p.kind == p.VAR_KEYWORD for p in params.values()))
        except (TypeError, ValueError):
            accepts[n] = (set(), True)
    named: dict[str, dict] = {n: {} for n in names}
    for key, value in parse_kv(items, "--sensor-opt").items():
        name, _, sub = key.rpartition(".")
        if name:
            if name not in opts:
                raise ParameterError(f"--sensor-opt {key}: no --sensor {name!r} given")
            named[name][sub] = value
            continue
        takers = [n for n in names if key in accepts[n][0] or accepts[n][1]]
        if not takers:
            raise ParameterError(f"--sensor-opt {key}: no sensor given accepts it "
                                 f"({', '.join(names) if names else 'no --sensor'})")
        for n in takers:
            opts[n][key] = value
    return [(n, {**opts[n], **named[n]}) for n in names]


SAFETY_HELP = ("safety option KEY=VALUE, repeatable: slew_rate (Pa/s, 1e3..1e8), slew_window (s, 0.001..1: "
               "the longest pause a command's slew allowance counts), watchdog (s, 0.01..10), "
               "p_min, p_max (Pa, may only narrow the driver's limits); default: the safety layer's defaults")


def safety_from_cli(safety: list[str] | None):
    """The :class:`~softctl.hardware.safety.SafetyConfig` of ``--safety KEY=VALUE`` items; a
    ``p_min``/``p_max`` outside the driver's own limits is refused when the plant is built
    (``only_narrow``: it could only narrow them)."""
    import dataclasses

    from ..hardware.safety import SafetyConfig

    return dataclasses.replace(SafetyConfig.from_options(parse_kv(safety, "--safety")), only_narrow=True)


def plant_from_cli(controller: str, opt: list[str] | None, sensor: list[str] | None,
                   sensor_opt: list[str] | None, safety: list[str] | None, rate: float,
                   realtime: bool | None = None, channel_map=None, n_inputs: int | None = None,
                   sensor_health: list[str] | None = None, options: dict | None = None):
    """A HardwarePlant from the command-line options shared by the commands that drive
    hardware (``hw check`` here; ``track`` uses the same): ``--controller``, ``--opt``
    (``channel_map=...`` included), ``--sensor``, ``--sensor-opt``, ``--safety``,
    ``--sensor-health``, the rate and ``--realtime``; ``channel_map``: a ``[wiring]`` table
    (:func:`wiring_from_cli`); ``options``: the controller's options as a dict, in place of
    ``opt`` (e.g. :func:`softctl.hardware.sim.sim_options` of a chain)."""
    from ..hardware.plant import SensorHealth, build_plant

    cfg = safety_from_cli(safety)
    health = SensorHealth.from_options(parse_kv(sensor_health, "--sensor-health"))
    if sensor_health and not sensor:
        no_effect("--sensor-health", "no --sensor is given")
    controller_options = parse_kv(opt) if options is None else options
    return build_plant(controller, controller_options, sensor_options(no_duplicates("--sensor", sensor), sensor_opt),
                       rate=rate, realtime=realtime, safety=cfg, channel_map=channel_map, n_inputs=n_inputs,
                       health=health)


SENSOR_HEALTH_HELP = ("sensor fault detection KEY=VALUE, repeatable: silent_time (s without a finite value, "
                      "default 0.5), stuck_time (s unchanged while the pressures move, default 2), stuck_motion "
                      "(Pa, default 20e3)")


def controller_option(default="sim"):
    """``--controller NAME`` (``...``: required), as every command that drives hardware has it."""
    return typer.Option(default, "--controller", metavar="NAME", help=CONTROLLER_HELP)


def sensor_option(help_text: str = SENSOR_HELP):
    """``--sensor NAME``, repeatable."""
    return typer.Option(None, "--sensor", metavar="NAME", help=help_text)


def sensor_opt_option():
    """``--sensor-opt [NAME.]KEY=VALUE``, repeatable."""
    return typer.Option(None, "--sensor-opt", metavar=SENSOR_OPT_METAVAR, help=SENSOR_OPT_HELP)


def safety_option():
    """``--safety KEY=VALUE``, repeatable: the safety layer's limits."""
    return typer.Option(None, "--safety", metavar=KEY_VALUE, help=SAFETY_HELP)


def stopped_report(report: dict, e: BaseException) -> dict:
    """``report`` of a hardware command that ended early: ``ok`` false, ``stopped`` the reason,
    ``vent_failure`` when venting failed (the CLI's one stderr line says the same)."""
    from ..errors import VentError
    from ..stopping import signal_name, signum_of

    report["ok"] = False
    report["stopped"] = f"{type(e).__name__}: {e}"
    report["stop_signal"] = signal_name(signum_of(e)).split(" ")[0] if isinstance(e, KeyboardInterrupt) else None
    report["vent_failure"] = str(e) if isinstance(e, VentError) else None
    return report


def write_after_work(option: str, path, write, ran: str):
    """Write an output file once the work is done: ``(write(), None)``, or ``(None, message)``
    when writing fails now (a full disk, a folder that became unwritable after the check).

    The command prints its report (or ``--json``) first and then raises
    :class:`~softctl.errors.InputError` with ``message`` (one line naming the option and the
    file, exit 2), so the work is never lost to the file. The writes go through
    :func:`softctl.io.write_text_atomic`: a failed one leaves no half-written file, and a file
    it was to replace (``--force``) as it was."""
    try:
        return write(), None
    except OSError as e:
        return None, f"{option} {path}: could not be written ({e.strerror or e}); {ran}"


def wiring_from_cli(params_file: str | None):
    """The ``[wiring]`` table of ``--params FILE`` (None without a file or a table)."""
    if not params_file:
        return None
    from ..hardware.wiring import load_wiring

    return load_wiring(params_file)


def echo_channel_map(plant, err: bool = False) -> None:
    """One line naming the plant's channel map, when it is not one to one."""
    if not plant.channel_map.is_identity:
        typer.echo(f"  channel map: {plant.channel_map.describe()}", err=err)


def channel_map_json(plant):
    """The plant's channel map for ``--json`` (None when one to one)."""
    return None if plant.channel_map.is_identity else plant.channel_map.as_dict()


def _default_target(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A small safe pressure per channel: 10 % of the upper limit, at most 10 kPa
    (a vacuum-only channel: 10 % of the lower limit, at most -10 kPa)."""
    pos = np.minimum(0.1 * hi, 10e3)
    neg = np.maximum(0.1 * lo, -10e3)
    t = np.where(hi > 0, pos, np.where(lo < 0, neg, 0.0))
    return np.clip(t, lo, hi)


@hw_app.command("check", epilog=examples(
    "softctl hw check", "softctl hw check --controller sim --pressure 20 --unit kPa --settle 1 --json"))
def check_cmd(
    controller: str = controller_option(),
    opt: Optional[List[str]] = typer.Option(None, "--opt", metavar=KEY_VALUE,
                                            help=f"{OPT_HELP}; channel_map=3,4,1,2,6,5 maps the bellows to "
                                                 "driver channels"),
    sensor: Optional[List[str]] = sensor_option(),
    sensor_opt: Optional[List[str]] = sensor_opt_option(),
    safety: Optional[List[str]] = safety_option(),
    pressure: Optional[float] = typer.Option(None, "--pressure", metavar="P",
                                             help="test pressure on every channel, in --unit, within the "
                                                  "channels' limits (default: 10 % of the upper limit, at most "
                                                  "10 kPa)"),
    unit: Unit = typer.Option("kPa", "--unit", help=f"{UNIT_HELP} --pressure, --tolerance and the printout"),
    settle: float = typer.Option(0.5, "--settle", metavar="S",
                                 help="time to hold the test pressure and the vent, s (above 0, at most 60)"),
    rate: float = typer.Option(50.0, "--rate", metavar="HZ", help="command rate while holding, Hz (50-1000)"),
    tolerance: Optional[float] = typer.Option(None, "--tolerance", metavar="P",
                                              help="allowed read-back error, in --unit, >= 0 and below the test "
                                                   "pressure (default: 25 % of the test pressure, at least 2 kPa)"),
    json: bool = json_option("the report as one object"),
    params: Optional[str] = params_option(help="model parameter file (TOML); only its [wiring] table is used: "
                                               "the channel map (default: none, or --opt channel_map)"),
    sensor_health: Optional[List[str]] = typer.Option(None, "--sensor-health", metavar=KEY_VALUE,
                                                      help=SENSOR_HEALTH_HELP),
):
    """Check a device: write a small safe pressure and read it back.

    Opens, reads, writes, reads back, vents and closes; prints what was seen. With a channel
    map (--opt channel_map=... or --params FILE with a [wiring] table) the test pressure
    goes to the mapped channels (bellows order) and the unused ones stay vented. Exit status
    0 when the read-back and the vented pressures are within the tolerance, 1 when not, 2 on
    errors (device not found, bad options, faults), 3 when venting failed, 128 + the signal
    when stopped by SIGINT/SIGTERM/SIGHUP (the device is vented first, and --json still
    prints the report of what ran, with "stopped").
    """
    from ..errors import LimitError
    from ..hardware.plant import check_rate
    from ..progress import Progress
    from ..units import pressure_scale

    scale = pressure_scale(unit)
    settle = number("--settle", settle, lo=0.0, hi=60.0, lo_open=True, unit="s")
    rate = check_rate(rate)
    if pressure is not None:
        pressure = number("--pressure", pressure, unit=unit)
    if tolerance is not None:
        tolerance = number("--tolerance", tolerance, lo=0.0, unit=unit)
    plant = plant_from_cli(controller, opt, sensor, sensor_opt, safety, rate,
                           channel_map=wiring_from_cli(params), sensor_health=sensor_health)
    lo, hi = plant.limits
    n = plant.n_channels
    if pressure is None:
        target = _default_target(lo, hi)
    else:
        target = np.full(n, pressure * scale)
        bad = np.flatnonzero((target < lo) | (target > hi))
        if bad.size:
            c = int(bad[0])
            raise LimitError(f"--pressure {pressure:g} {unit} is outside the limits of channel {c + 1}: "
                             f"[{lo[c] / scale:g}, {hi[c] / scale:g}] {unit}")
    tol_pa = (max(0.25 * float(np.max(np.abs(target))), 2e3) if tolerance is None
              else float(tolerance) * scale)
    if tolerance is not None and tol_pa >= float(np.max(np.abs(target))):
        raise LimitError(f"--tolerance {tolerance:g} {unit} is not below the test pressure "
                         f"{float(np.max(np.abs(target))) / scale:g} {unit}: a channel that reads 0 would pass; give "
                         "a smaller tolerance")
    steps = max(1, int(math.ceil(settle * plant.rate)))
    report = {"controller": controller, "n_channels": n, "limits_pa": {"min": lo, "max": hi},
              "simulated_time": plant.simulated, "target_pa": target, "tolerance_pa": tol_pa,
              "settle_s": settle, "driver_channels": plant.driver_channels,
              "channel_map": channel_map_json(plant)}
    try:
        with Progress(f"hw check {controller}", 2 * steps, "steps") as bar:
            yv = _check_run(plant, target, steps, report, bar)
    except BaseException as e:
        if json and report.get("opened"):          # the device was driven: report what ran
            stopped_report(report, e)
            report["safety"] = plant.safe.stats()
            emit_json(report)
        raise
    report["closed"] = True
    err = np.asarray(report["readback_pa"]) - target
    report["error_pa"] = err
    report["ok"] = bool(np.all(np.abs(err) <= tol_pa) and np.all(np.abs(yv.pressures) <= tol_pa))
    if json:
        emit_json(report)
    else:
        def f(a):
            a = np.atleast_1d(np.asarray(a, float)) / scale + 0.0      # + 0.0: no "-0.000"
            if a.size > 1 and np.all(a == a[0]):
                return f"{a[0]:.3f} {unit} on all {a.size}"
            return "[" + ", ".join(f"{v:.3f}" for v in a) + f"] {unit}"

        typer.echo(f"controller {controller}: {n} channels, limits {f(lo)} .. {f(hi)}"
                   + ("  (simulated time)" if plant.simulated else ""))
        echo_channel_map(plant)
        typer.echo(f"  opened; initial read   {f(report['initial_pa'])}")
        if report["initial_sensors"]:
            typer.echo(f"  initial sensors        {report['initial_sensors']}")
        typer.echo(f"  {'wrote for ' + format(settle, 'g') + ' s':<22} {f(target)}")
        typer.echo(f"  read back              {f(report['readback_pa'])}")
        if report["readback_sensors"]:
            typer.echo(f"  sensors                {report['readback_sensors']}")
        typer.echo(f"  error                  {f(err)} (tolerance {tol_pa / scale:g} {unit})")
        typer.echo(f"  vented; read           {f(report['vented_pa'])}")
        typer.echo(f"  closed; safety: {report['safety']}")
        typer.echo("  check " + ("passed" if report["ok"] else "FAILED"))
    if not report["ok"]:
        raise typer.Exit(1)


def _check_run(plant, target, steps: int, report: dict, progress=None):
    """The device part of ``hw check``, filling ``report``; returns the vented measurement."""
    with plant:
        report["opened"] = True
        y0 = plant.measure()
        report["initial_pa"] = y0.pressures
        report["initial_sensors"] = dict(y0.sensors)
        y = y0
        for k in range(steps):
            y = plant.make_step(target)
            if progress is not None:
                progress(k + 1)
        report["sent_pa"] = plant.last_command
        report["driver_sent_pa"] = plant.safe.last_command
        report["readback_pa"] = y.pressures
        report["readback_sensors"] = dict(y.sensors)
        plant.safe.vent()
        for k in range(steps):
            plant.tick()
            if progress is not None:
                progress(steps + k + 1)
        yv = plant.measure()
        report["vented_pa"] = yv.pressures
        report["driver_vented_pa"] = plant.driver_pressures
        report["safety"] = plant.safe.stats()
    return yv


@hw_app.command("identify", epilog=examples(
    "softctl hw identify extensa --sensor sim-imu",
    "softctl hw identify extensa --opt channels=8 --sensor sim-imu --out bench.toml"))
def identify_cmd(
    model: choice(m for m in MODELS if m != "chain") = typer.Argument("extensa", help=MODEL_HELP),
    controller: str = controller_option(),
    opt: Optional[List[str]] = typer.Option(None, "--opt", metavar=KEY_VALUE,
                                            help=f"{OPT_HELP}; channel_map=... is the map believed so far (not "
                                                 "applied)"),
    sensor: Optional[List[str]] = sensor_option(f"{SENSOR_HELP}: an IMU or tip tracker tells the bellows apart"),
    sensor_opt: Optional[List[str]] = sensor_opt_option(),
    safety: Optional[List[str]] = safety_option(),
    param: Optional[List[str]] = param_option(),
    params: Optional[str] = params_option("; its [wiring] table is the map believed so far"),
    pressure: Optional[float] = typer.Option(None, "--pressure", metavar="P",
                                             help="test pressure, in --unit, within the channels' limits "
                                                  "(default: 10 % of each channel's upper limit, at most 10 kPa)"),
    unit: Unit = typer.Option("kPa", "--unit", help=f"{UNIT_HELP} --pressure and the printout"),
    settle: float = typer.Option(1.0, "--settle", metavar="S", help="hold time of the baseline and the test "
                                 "pressure, s (above 0, at most 60)"),
    rate: float = typer.Option(50.0, "--rate", metavar="HZ", help="command rate, Hz (50-1000)"),
    out: Optional[str] = typer.Option(None, "--out", metavar=FILE_TOML,
                                      help="write the channel map as a [wiring] table to this parameter file, "
                                           "only when the map is complete (default: none)"),
    force: bool = typer.Option(False, "--force", help=f"{FORCE_HELP} (--out: only its [wiring] table is "
                               "replaced, its other tables are kept); without it an existing file is an error"),
    json: bool = json_option("the report as one object"),
    sensor_health: Optional[List[str]] = typer.Option(None, "--sensor-health", metavar=KEY_VALUE,
                                                      help=SENSOR_HEALTH_HELP),
):
    """Find which bellows each driver channel drives (the wiring).

    Pressurises each driver channel in turn. Prints one line per driver channel (ok,
    leaking, dead, unconnected, ...; the bellows it drives and its azimuth from the bend
    direction; the pressure sensor's sign and scale) and the channel map. Exit status 0 when
    every bellows has exactly one channel, 1 when not (nothing is written), 2 on errors, 3
    when venting failed, 128 + the signal when stopped by SIGINT/SIGTERM/SIGHUP (vented
    first; --json prints "stopped" and the channels done).
    """
    from ..errors import InputError
    from ..hardware.identify import identify
    from ..hardware.plant import check_rate
    from ..hardware.wiring import TABLE, resolve_map, split_options
    from ..progress import Progress
    from ..units import pressure_scale
    from .common import load_model

    scale = pressure_scale(unit)
    settle = number("--settle", settle, lo=0.0, hi=60.0, lo_open=True, unit="s")
    rate = check_rate(rate)
    if pressure is not None:
        pressure = number("--pressure", pressure, unit=unit)
    out_path = check_outputs([("--out", out, (".toml",))], [params, *option_files(opt, sensor_opt)], force,
                             exists_hint=f"use --force to replace its [{TABLE}] table")["--out"]
    m = load_model(model, param, params, with_correction=False)
    options, believed = split_options(parse_kv(opt))
    table = wiring_from_cli(params)
    plant = plant_from_cli(controller, [f"{k}={v}" for k, v in options.items()], sensor, sensor_opt,
                           safety, rate, sensor_health=sensor_health)
    current = None
    if believed is not None or table is not None:
        current = resolve_map(plant.driver_channels, believed, table, m.n_inputs, f"controller {controller!r}")
    done = {"channels_started": 0}
    bar = Progress(f"hw identify {controller}", plant.driver_channels, "channels")

    def progress(c, n):
        done["channels_started"] = c + 1
        bar(c, n)

    try:
        with bar:
            res = identify(plant, m, None if pressure is None else pressure * scale, settle=settle,
                           current=current, progress=progress)
    except BaseException as e:
        if json and done["channels_started"]:     # the device was driven: report what ran
            emit_json(stopped_report({"controller": controller, **done}, e))
        raise
    report = res.as_dict()
    report["controller"] = controller
    if current is not None:
        report["current_map"] = current.as_dict()
    wrote = failed = None
    if out_path is not None and res.complete:
        wrote, failed = write_after_work("--out", out_path, lambda: _write_wiring(out_path, res, controller, m.name),
                                         "the channels were identified and the report is above")
    report["written"] = str(wrote) if wrote else None
    report["write_error"] = failed
    if json:
        emit_json(report)
    else:
        typer.echo(f"controller {controller}: {res.n_driver} driver channels; model {m.name} "
                   f"({m.n_inputs} inputs); sensors {', '.join(res.sensors) or 'none'}; hold {settle:g} s")
        typer.echo(res.table(unit, scale))
        if wrote:
            typer.echo(f"[wiring] written to {wrote}")
    if failed:
        raise InputError(failed)
    if out_path is not None and not res.complete:
        typer.echo(f"softctl: error: no complete channel map; {out_path} not written", err=True)
    if not res.complete:
        raise typer.Exit(1)


def _write_wiring(path, res, controller: str, model: str):
    """Write ``res.channel_map`` into ``path``: a new file, or (``--force``) the [wiring] table of
    an existing parameter file replaced."""
    import datetime

    from ..errors import InputError
    from ..hardware.wiring import replace_wiring_table, wiring_file_text
    from ..io import read_toml, write_text_atomic

    cmap = res.channel_map
    if path.exists():
        try:
            read_toml(path)
        except Exception as e:  # noqa: BLE001 - report as one line
            raise InputError(f"--out {path} exists and is not a parameter file ({e}); choose another file") from None
        write_text_atomic(path, replace_wiring_table(path.read_text(), cmap))
        return path
    notes = [f"written by softctl hw identify, {datetime.date.today().isoformat()}: controller {controller}, "
             f"model {model}"]
    for status in ("dead", "unconnected", "leaking"):
        chans = res.channels_with(status)
        if chans:
            notes.append(f"{status} driver channels: {', '.join(str(c + 1) for c in chans)}")
    write_text_atomic(path, wiring_file_text(cmap, "\n".join(notes), model))
    return path
