"""``softctl calibrate``: fit a logged run, write an excitation plan, or run the guided calibration.

* ``softctl calibrate MODEL LOG... [--validate LOG2] [--out FILE.toml]`` (also spelled
  ``softctl calibrate fit ...``): fit, validate on held-out time blocks, write only
  what passes;
* ``softctl calibrate plan MODEL --out plan.csv [--known-payload KG]``: an excitation plan;
* ``softctl calibrate run MODEL --controller NAME ... [--known-payload KG] --out FILE.toml``:
  drive the rig through a plan, log, fit, validate, write only what passes.

MODEL is a choice (``softctl models``); ``chain`` with ``--chain FILE.toml``: segment-qualified
``--fit`` names (``s2.stiffness``), no output correction, ``--out`` the chain file with the
fitted values written in.

Exit status: 0 done (the file written when ``--out`` was given); 1 the calibration
was refused for ``--out`` (failed validation, implausible or unidentifiable: the
report says why, nothing is written; ``--force`` writes it anyway); 2 errors.
"""
from __future__ import annotations

import sys
from typing import List, Optional

import typer
from typer.core import TyperGroup

from ..errors import InputError
from ..models import model_names
from ..units import PRESSURE_UNITS
from .common import (CHAIN_HELP, FILE_TOML, FORCE_HELP, KEY_VALUE, MODEL_HELP, NAME_VALUE,
                     PARAM_HELP, SEED_HELP, UNIT_HELP, chain_option, check_outputs, choice, emit_json, examples,
                     json_option, load_arm, load_model, no_duplicates, no_effect, param_option, params_option,
                     parse_kv, warn)
from .hw import OPT_HELP, controller_option, safety_option, sensor_opt_option, sensor_option

#: models ``calibrate`` takes (a chain with --chain)
CALIBRATE_MODELS = tuple(model_names())
#: extensions of a calibrated parameter file and of a plan
PARAMS_SUFFIXES = (".toml",)
PLAN_SUFFIXES = (".csv",)
#: extensions of the logs ``calibrate run`` writes (the run loop's formats)
LOG_SUFFIXES = (".csv", ".parquet", ".pq", ".mcap")


class _CalibrateGroup(TyperGroup):
    """``calibrate MODEL LOG ...`` is ``calibrate fit MODEL LOG ...``: a first argument that
    is not a subcommand goes to ``fit``."""

    def resolve_command(self, ctx, args):
        if args and args[0] not in self.commands and not args[0].startswith("-"):
            return "fit", self.commands["fit"], args
        return super().resolve_command(ctx, args)


calibrate_app = typer.Typer(
    name="calibrate", cls=_CalibrateGroup, no_args_is_help=True,
    help="Calibrate a model from logged runs or a guided rig run.\n\n"
         "`softctl calibrate MODEL LOG...` fits logged runs (same as `calibrate fit`), "
         "`calibrate plan` writes an excitation plan, `calibrate run` drives the rig through one, fits and "
         "writes the parameter file only if held-out validation passes. Exit status 1: refused for --out "
         "(the report says why; --force writes it anyway).",
    epilog=examples("softctl calibrate extensa calibration-1.csv --validate calibration-2.csv --json",
                    "softctl calibrate plan extensa --known-payload 2 --out plan.csv"))


def register(app: typer.Typer) -> None:
    app.add_typer(calibrate_app, name="calibrate")


# options that fit and run share (typer reads each default's OptionInfo; one object serves both)
_LENGTH_STD = typer.Option(1e-3, "--length-std", metavar="M",
                           help="weight of the length residuals: the length measurement's std, m, above 0")
_ANGLE_STD = typer.Option(0.0174533, "--angle-std", metavar="RAD",
                          help="weight of the bend residuals: the angle measurement's std, rad, above 0 "
                               "(default 1 deg)")
_PARAM = typer.Option(None, "--param", metavar=NAME_VALUE, help=f"{PARAM_HELP}: the fit's start values")
_JSON = json_option("the result as one object")
_OUT = typer.Option(None, "--out", metavar=FILE_TOML,
                    help="write the calibrated parameter file (TOML), only if it passes validation and is "
                         "plausible (default: none, the report only)")
_FORCE_HELP = (f"{FORCE_HELP} (%s), and write even a refused calibration (the file says so); without it an "
               "existing file is an error")

_CHAIN = typer.Option(None, "--chain", metavar=FILE_TOML,
                      help=f"{CHAIN_HELP}; --out writes the same file with the fitted values in its "
                           "[segment.params] (mass, [base] gravity) tables")
_MODEL = typer.Argument(..., help=f"{MODEL_HELP}; chain needs --chain")

_FIT_HELP = ("comma-separated parameters to fit: field names (area,stiffness,rest_length,radius) or aliases "
             "A,k,l0,R; 'none' with --correction. Default: A,k,l0 if the log carries a payload, else A,l0 "
             "(unloaded, A and k enter only as A/k); with --correction: k if loaded, else none. A chain's "
             "are segment-qualified, segment k counted from 1 at the base: s2.stiffness (or s2.k), s1.area, "
             "s2.mass, s1.rigid.mass, gravity (`softctl models` lists them); a chain needs --fit")


@calibrate_app.command("fit", epilog=examples(
    "softctl calibrate extensa calibration-1.csv --validate calibration-2.csv --json",
    "softctl calibrate fit extensa calibration-1.csv calibration-2.csv --correction --fit k --out arm-offline.toml"))
def fit_cmd(
    model: choice(CALIBRATE_MODELS) = _MODEL,
    logs: List[str] = typer.Argument(..., help="logs to fit: CSV with a header, or Parquet/MCAP from the run "
                                               "loop; several are joined, each its own segment"),
    fit: Optional[str] = typer.Option(None, "--fit", metavar="NAME,..", help=_FIT_HELP),
    pressures: choice(("auto", "measured", "commanded")) = typer.Option(
        "auto", "--pressures", help="pressure columns: measured if the log has them all (auto), measured or "
                                    "commanded"),
    unit: choice(PRESSURE_UNITS) = typer.Option("Pa", "--unit", help=f"{UNIT_HELP} the logs' pressure columns"),
    payload: Optional[float] = typer.Option(None, "--payload", metavar="KG",
                                            help="known payload during the run, kg, >= 0, for logs without a "
                                                 "payload column (default: 0, a chain's its tool)"),
    length_std: float = _LENGTH_STD,
    angle_std: float = _ANGLE_STD,
    correction: bool = typer.Option(False, "--correction",
                                    help="also fit the affine output correction for per-bellows differences "
                                         "(terms kept only where significant; stored in the file's "
                                         "correction table, used by every command given the file)"),
    validate: Optional[str] = typer.Option(None, "--validate", metavar="LOG",
                                           help="second log to validate on, not one of the fitted logs (default: "
                                                "hold out time blocks 2 and 5 of 6 of every segment)"),
    out: Optional[str] = _OUT,
    force: bool = typer.Option(False, "--force", help=_FORCE_HELP % "--out"),
    param: Optional[List[str]] = _PARAM,
    params: Optional[str] = params_option(": the fit's start values; its [wiring] table is "
                                          "carried over to --out"),
    chain: Optional[str] = _CHAIN,
    json: bool = _JSON,
):
    """Fit logged runs and validate the fit on held-out data.

    Writes --out only if the calibrated model is not worse than the nominal one. Prints what
    the log excites, the estimates with autocorrelation-consistent standard errors and
    correlations, which terms were kept, and the held-out residuals (and payload estimates) of the
    nominal and the calibrated model. See softctl.calibration.log for the log columns.
    """
    from ..calibration import calibrate, read_log, read_logs

    m, baseline = _models(model, param, params, chain, correction, fit)
    _distinct_logs(logs, validate)
    inputs = list(logs) + [validate, params, chain]
    out_path = _check_out(out, inputs, force)
    run = read_logs(logs, m, pressures=pressures, pressure_unit=unit, payload=payload)
    held = read_log(validate, m, pressures=pressures, pressure_unit=unit, payload=payload) if validate else None
    _warn_nan(run)
    if held is not None:
        _warn_nan(held)
    if fit is None:
        from ..calibration.run import default_fit

        fit_names = default_fit(correction, bool(run.payload.any()))
    else:
        fit_names = fit.split(",")
    res = calibrate(m, run, fit_names, length_std=length_std, angle_std=angle_std, correction=correction,
                    validate=held if held is not None else "blocks", baseline=baseline)
    _finish(res, out_path, force, params, json, {}, chain)


def _models(model: str, param, params, chain, correction, fit):
    """``(model, baseline)`` of ``calibrate fit`` / ``run``: the model to fit (without a
    parameter file's correction) and the one to validate against (with it). A chain: its
    --chain file; no output correction, and --fit is needed."""
    from ..errors import ParameterError

    if model != "chain":
        if chain is not None:
            raise ParameterError(f"--chain is for the model name 'chain', not {model!r}")
        return load_model(model, param, params, with_correction=False), load_model(model, param, params)
    m = load_arm(model, param, params, chain, with_correction=False)
    if correction:
        raise ParameterError("--correction is the output correction of a single bellows arm (its length and "
                             "bend); a chain has none: fit the chain's parameters without it")
    if not fit:
        raise ParameterError(f"calibrate chain needs --fit NAMES, segment-qualified (segment 1 at the base), "
                             f"e.g. s2.stiffness; float parameters: {', '.join(m.params.float_fields())}")
    return m, m


def _finish(res, out_path, force, params, json, extra: dict, chain=None) -> None:
    """Print the report, write --out if allowed (a chain's into a copy of its --chain file),
    exit 1 when refused."""
    from .hw import write_after_work

    wrote = failed = None
    if out_path is not None and (res.accepted or force):
        wiring = wiring_table_text(params)
        wrote, failed = write_after_work("--out", out_path,
                                         lambda: res.save(out_path, force=True, wiring_text=wiring, source=chain),
                                         "the calibration ran and its report is above")
    if json:
        d = dict(extra)
        d.update(res.as_dict())
        d["out"] = str(out_path) if out_path is not None else None
        d["written"] = str(wrote) if wrote else None
        d["write_error"] = failed
        emit_json(_clean(d))
    else:
        for line in res.lines():
            typer.echo(line)
        if wrote:
            typer.echo(f"  {'chain file' if chain else 'parameters'} written to {wrote}")
        elif out_path is None and res.refusals:
            typer.echo(f"  would be refused for --out: {'; '.join(res.refusals)}")
    if wrote and res.refusals:
        warn(f"{wrote} written despite: {'; '.join(res.refusals)}")
    if failed:
        raise InputError(failed)
    if out_path is not None and not wrote:
        typer.echo(f"softctl: error: calibration not written to {out_path}: {'; '.join(res.refusals)} "
                   "(--force writes it anyway)", err=True)
        raise typer.Exit(1)


@calibrate_app.command("plan", epilog=examples(
    "softctl calibrate plan extensa --out plan.csv",
    "softctl calibrate plan extensa --known-payload 2 --duration 30 --out plan-loaded.csv --json"))
def plan_cmd(
    model: choice(CALIBRATE_MODELS) = _MODEL,
    out: str = typer.Option(..., "--out", metavar="FILE.csv",
                            help="write the plan to this file (CSV: t in s, P1..PN in Pa, payload in kg)"),
    duration: float = typer.Option(20.0, "--duration", metavar="S", help="unloaded segment, s (2-3600)"),
    known_payload: float = typer.Option(0.0, "--known-payload", metavar="KG",
                                        help="known weight for a loaded segment, kg, >= 0 (0: no loaded segment)"),
    loaded_duration: Optional[float] = typer.Option(None, "--loaded-duration", metavar="S",
                                                    help="loaded segment, s (2-3600; default: half of --duration, "
                                                         "at least 6 s)"),
    rate: float = typer.Option(50.0, "--rate", metavar="HZ", help="samples per second of the plan, Hz (1-1000)"),
    hold: float = typer.Option(0.6, "--hold", metavar="S", help="time per pressure level, s (0.05-60)"),
    seed: int = typer.Option(0, "--seed", metavar="N", help=f"{SEED_HELP}: the pressure levels"),
    safety: Optional[List[str]] = typer.Option(None, "--safety", metavar=KEY_VALUE,
                                               help="safety option KEY=VALUE, repeatable: slew_rate (Pa/s), "
                                                    "p_min, p_max (Pa, may only narrow the model's limits): the "
                                                    "plan stays inside them (default: the safety layer's "
                                                    "defaults and the model's limits)"),
    param: Optional[List[str]] = param_option(),
    params: Optional[str] = params_option(),
    chain: Optional[str] = chain_option(),
    force: bool = typer.Option(False, "--force", help=f"{FORCE_HELP} (--out); without it an existing file is an "
                               "error"),
    json: bool = json_option("the plan's summary as one object"),
):
    """Write an excitation plan for calibrate run --plan.

    The plan holds random-level steps per bellows. The levels stay inside the pressure and
    pose limits and the slew limit, start from and return to 0 Pa, and a loaded segment
    follows for a known weight. A chain (--chain FILE) gets a plan over every segment's
    pressures, base first, inside the chain's limits.
    """
    import numpy as np

    from ..calibration.plan import make_plan
    from ..hardware.safety import SafetyConfig

    m = load_arm(model, param, params, chain, with_correction=False)
    out_path = _check_out(out, [params, chain], force, suffixes=PLAN_SUFFIXES)
    cfg = SafetyConfig.from_options(parse_kv(safety, "--safety"))
    limits = None
    if cfg.limits is not None:
        lo, hi = m.pressure_limits()
        _within_model(m, cfg.limits, lo, hi, parse_kv(safety, "--safety"))
        limits = (np.maximum(lo, cfg.limits[0]), np.minimum(hi, cfg.limits[1]))
    if loaded_duration is not None and known_payload == 0.0:
        no_effect("--loaded-duration", "the plan has no loaded segment (--known-payload 0)")
    plan = make_plan(m, duration=duration, known_payload=known_payload, loaded_duration=loaded_duration,
                     rate=rate, hold=hold, seed=seed, limits=limits, slew_rate=cfg.slew_rate)
    from .hw import write_after_work

    s = plan.summary(m)
    _, failed = write_after_work("--out", out_path, lambda: plan.save(out_path), "the plan's summary is above")
    if json:
        s["out"] = str(out_path)
        s["written"] = None if failed else str(out_path)
        s["write_error"] = failed
        emit_json(s)
    else:
        _echo_plan(s)
        if not failed:
            typer.echo(f"  plan written to {out_path}")
    if failed:
        raise InputError(failed)


def _echo_plan(s: dict) -> None:
    segs = ", ".join(f"{g['duration_s']:.3g} s at {g['payload_kg']:g} kg" for g in s["segments"])
    typer.echo(f"plan: {s['duration_s']:.3g} s in {len(s['segments'])} segment(s) ({segs})")
    typer.echo("  bellows range (kPa): " + ", ".join(
        f"{b['bellows']}: {b['min_pa'] / 1e3:.0f}..{b['max_pa'] / 1e3:.0f}" for b in s["bellows"])
        + f"; steepest {max(b['max_slope_pa_s'] for b in s['bellows']) / 1e3:.4g} kPa/s")
    typer.echo("  pressure patterns (std, kPa): " + ", ".join(
        f"{p['name']} {p['std'] / 1e3:.3g}" for p in s["patterns"]))


@calibrate_app.command("run", epilog=examples(
    "softctl calibrate run extensa --controller sim --sensor sim-length --sensor sim-imu --known-payload 2 "
    "--loaded-opt payload=2 --log calibration.csv --out arm.toml",
    "softctl calibrate run extensa --controller sim --sensor sim-length --plan plan.csv --log cal.csv --json"))
def run_cmd(
    model: choice(CALIBRATE_MODELS) = _MODEL,
    controller: str = controller_option(...),
    opt: Optional[List[str]] = typer.Option(None, "--opt", metavar=KEY_VALUE,
                                            help=f"{OPT_HELP}; a chain's simulated rig: params=TRUTH.toml"),
    sensor: Optional[List[str]] = sensor_option(),
    sensor_opt: Optional[List[str]] = sensor_opt_option(),
    safety: Optional[List[str]] = safety_option(),
    rate: float = typer.Option(50.0, "--rate", metavar="HZ", help="loop rate, Hz (50-1000)"),
    plan: Optional[str] = typer.Option(None, "--plan", metavar="FILE.csv",
                                       help="plan file (softctl calibrate plan; default: a plan made for this "
                                            "rig's limits and slew limit)"),
    duration: float = typer.Option(20.0, "--duration", metavar="S",
                                   help="unloaded segment of the default plan, s (2-3600)"),
    known_payload: float = typer.Option(0.0, "--known-payload", metavar="KG",
                                        help="known weight for a loaded segment of the default plan, kg, >= 0 "
                                             "(0: no loaded segment)"),
    loaded_duration: Optional[float] = typer.Option(None, "--loaded-duration", metavar="S",
                                                    help="loaded segment of the default plan, s (2-3600; default: "
                                                         "half of --duration, at least 6 s)"),
    loaded_opt: Optional[List[str]] = typer.Option(None, "--loaded-opt", metavar=KEY_VALUE,
                                                   help="controller option KEY=VALUE for the loaded segment, "
                                                        "repeatable (a rig that sets its own payload: sim "
                                                        "payload=KG); without it you are asked to hang the weight"),
    seed: int = typer.Option(0, "--seed", metavar="N", help=f"{SEED_HELP}: the default plan's pressure levels"),
    log: Optional[str] = typer.Option(None, "--log", metavar="FILE",
                                      help="log base name (.csv, .parquet or .mcap): segment k is logged "
                                           "to NAME-k.EXT, e.g. cal-1.csv (default: calibration-<time>.csv)"),
    fit: Optional[str] = typer.Option(None, "--fit", metavar="NAME,..",
                                      help=_FIT_HELP.replace("with --correction", "with the correction (default)")),
    correction: Optional[bool] = typer.Option(None, "--correction/--no-correction",
                                              help="fit the output correction (default: on; a chain has none)"),
    length_std: float = _LENGTH_STD,
    angle_std: float = _ANGLE_STD,
    out: Optional[str] = _OUT,
    force: bool = typer.Option(False, "--force", help=_FORCE_HELP % "--out, --log"),
    param: Optional[List[str]] = _PARAM,
    params: Optional[str] = params_option(": the fit's start values; its [wiring] table is the "
                                          "channel map (carried over to --out)"),
    chain: Optional[str] = _CHAIN,
    json: bool = _JSON,
):
    """Calibrate on the rig: run an excitation plan, log, fit, validate.

    Writes --out only if the calibration passes validation. The safety layer is on as always;
    each plan segment is one logged run of the loop.

    With --known-payload the plan has a loaded segment: the arm is vented and you are asked to hang the
    weight (or --loaded-opt sets it on a rig that simulates it); the held-out payload estimate of the
    calibrated model must then not be worse than the nominal model's.

    A chain (--chain FILE, --fit needed, no output correction): the simulated rig is built on the
    chain file (its hidden offsets on top), or on --opt params=TRUTH.toml, a second chain file.
    """
    import datetime

    from ..calibration.log import tool_payload
    from ..calibration.plan import load_plan, make_plan
    from ..calibration.run import calibration_run, segment_logs
    from ..errors import InputError
    from .hw import plant_from_cli, wiring_from_cli

    m, baseline = _models(model, param, params, chain, correction, fit)
    if correction is None:
        correction = model != "chain"
    if log:
        from pathlib import Path

        from ..errors import InputError

        if Path(log).suffix.lower() not in LOG_SUFFIXES:
            raise InputError(f"--log {log}: unsupported extension {Path(log).suffix or '(none)'!r}; use "
                             f"{', '.join(LOG_SUFFIXES)}")
    if plan:
        for name, given in (("--duration", duration != 20.0), ("--known-payload", known_payload != 0.0),
                            ("--loaded-duration", loaded_duration is not None), ("--seed", seed != 0)):
            if given:
                no_effect(name, f"it shapes the default plan; the plan is read from {plan}")
    from .track import plant_options

    table = wiring_from_cli(params)
    base_opts = plant_options(m, model, controller, opt)
    loaded_opts = {**base_opts, **parse_kv(loaded_opt, "--loaded-opt")}

    def plant_for(loaded: bool):
        return plant_from_cli(controller, None, sensor, sensor_opt, safety, rate, channel_map=table,
                              n_inputs=m.n_inputs, options=loaded_opts if loaded else base_opts)

    probe = plant_for(False)            # its limits and slew limit shape the plan; never opened
    lo, hi = probe.limits
    slew = probe.safe.slew_rate if probe.channel_map.is_identity else probe.channel_map.pick(probe.safe.slew_rate)
    if plan:
        the_plan = load_plan(plan, m)
    else:
        the_plan = make_plan(m, duration=duration, known_payload=known_payload, loaded_duration=loaded_duration,
                             rate=rate, seed=seed, limits=(lo, hi), slew_rate=slew)
    the_plan.check(lo, hi, slew)
    segs = the_plan.segments()
    loaded = [s for s in segs if s.payload > 0]
    if not loaded:
        why = f"the plan {plan} has no loaded segment" if plan else "the plan has no loaded segment (--known-payload 0)"
        for name, given in (("--loaded-opt", bool(loaded_opt)),
                            ("--loaded-duration", loaded_duration is not None and not plan)):
            if given:
                no_effect(name, why)
    tty = sys.stdin.isatty() and sys.stderr.isatty()
    if loaded and not loaded_opt and not tty:
        raise InputError(f"the plan has a loaded segment ({loaded[0].payload:g} kg): hang the weight when asked "
                         "(needs a terminal), or give --loaded-opt KEY=VALUE for a rig that sets its own payload "
                         f"(the simulated rig: --loaded-opt payload={tool_payload(m) + loaded[0].payload:g})")
    base = log or f"calibration-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}.csv"
    logs = segment_logs(base, len(segs))
    out_path = check_outputs([("--out", out, PARAMS_SUFFIXES)] + [("--log", str(p), LOG_SUFFIXES) for p in logs],
                             [params, plan, chain], force)["--out"]
    progress = _Progress(len(segs))
    started = []

    def before(seg):
        started.append(seg)
        progress.stop()
        if seg.payload > 0 and not loaded_opt:
            sys.stderr.write(f"segment {seg.index + 1}: hang the known {seg.payload:g} kg weight on the end plate "
                             "(the arm is vented), then press Enter; Ctrl-C aborts\n")
            sys.stderr.flush()
            sys.stdin.readline()
        progress.start(seg)

    try:
        done = calibration_run(m, the_plan, lambda seg: plant_for(seg.payload > 0), logs, fit=fit.split(",") if fit else None,
                               correction=correction, baseline=baseline, before_segment=before,
                               observer=progress.row, length_std=length_std, angle_std=angle_std)
    except BaseException as e:
        if json and started:            # the rig was driven: what ran, and the logs it left
            from .hw import stopped_report

            run = getattr(e, "run_result", None)
            emit_json(_clean(stopped_report({
                "plan": the_plan.summary(m), "segments_started": len(started),
                "logs": [str(p) for p in logs[:len(started)]],
                "last_segment_steps": getattr(run, "steps", None), "out": str(out_path) if out_path else None,
                "written": None}, e)))
        raise
    finally:
        progress.stop()
    extra = {"plan": the_plan.summary(m), "logs": [str(p) for p in done.logs],
             "segments": [{"payload_kg": s.payload, "duration_s": s.duration, "steps": r.steps,
                           "clamps": r.clamps, "slew_limited": r.slew_limited}
                          for s, r in zip(done.segments, done.runs)]}
    if not json:
        _echo_plan(extra["plan"])
        for k, (s, p) in enumerate(zip(extra["segments"], done.logs)):
            typer.echo(f"  segment {k + 1} ({s['payload_kg']:g} kg): {s['steps']} steps, {s['clamps']} clamped, "
                       f"{s['slew_limited']} slew-limited values; log {p}")
    _finish(done.result, out_path, force, params, json, extra, chain)


class _Progress:
    """The run's progress per plan segment (:class:`softctl.progress.Progress`: on stderr,
    only when it is a terminal), paused while the operator is asked to hang a weight."""

    def __init__(self, segments: int):
        self.segments = segments
        self.bar = None

    def start(self, seg) -> None:
        from ..progress import Progress

        self.bar = Progress(f"segment {seg.index + 1}/{self.segments} ({seg.payload:g} kg)",
                            total=max(seg.duration, 1e-9), unit="s")

    def row(self, row) -> None:
        if self.bar is not None and row.get("t") is not None:
            self.bar(min(float(row["t"]), self.bar.total))

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _distinct_logs(logs, validate) -> None:
    """The fitted logs given once each, and a --validate log that is not one of them (held-out
    data that was also fitted validates nothing)."""
    from pathlib import Path

    from ..errors import InputError

    def key(p):
        try:
            return Path(p).resolve()
        except OSError:
            return Path(p)

    no_duplicates("log", [key(p) for p in logs])
    if validate and key(validate) in {key(p) for p in logs}:
        raise InputError(f"--validate {validate} is also a fitted log: validate on a log that was not fitted "
                         "(or leave --validate out to hold out time blocks)")


def _within_model(model, limits, lo, hi, given) -> None:
    """Safety limits may only narrow the model's pressure limits (as they may only narrow a driver's)."""
    import numpy as np

    from ..errors import LimitError

    for name, v, ok in (("p_min", limits[0], np.all(np.asarray(limits[0]) >= lo - 1e-9)),
                        ("p_max", limits[1], np.all(np.asarray(limits[1]) <= hi + 1e-9))):
        if name in given and not ok:
            vals = np.atleast_1d(v)
            raise LimitError(f"safety {name} = {vals[0]:g} Pa is outside model {model.name}'s pressure limits "
                             f"[{np.min(lo):g}, {np.max(hi):g}] Pa: safety limits may only narrow them")


def _check_out(out, inputs, force, what: str = "--out", suffixes=PARAMS_SUFFIXES):
    """Where ``out`` may be written, checked before any work (:func:`.common.check_outputs`)."""
    return check_outputs([(what, out, suffixes)], inputs, force)[what]


def wiring_table_text(params_file: str | None) -> str:
    """The ``[wiring]`` table of ``params_file`` as written there (checked by
    :func:`softctl.hardware.wiring.load_wiring`), to carry over to the calibrated file."""
    if not params_file:
        return ""
    from pathlib import Path

    from ..hardware.wiring import TABLE, load_wiring

    if load_wiring(params_file) is None:
        return ""
    out, inside = [], False
    for line in Path(params_file).read_text().splitlines():
        s = line.split("#", 1)[0].strip()
        if s.startswith("["):
            inside = s == f"[{TABLE}]"
        if inside:
            out.append(line)
    return "\n".join(out).strip() + "\n"


def _warn_nan(log) -> None:
    n = log.skipped.get("nan", 0)
    if n:
        warn(f"{n} rows with NaN in a used column were skipped (first: {log.skipped['first_nan']}); "
              "leave a cell empty when a sensor has no value")


def _clean(obj):
    """JSON has no NaN or infinity: they become null."""
    import math

    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
