"""The guided calibration run: plan, rig, logs, fit, validation, parameter file.

:func:`calibration_run` plays an excitation plan (:mod:`~.plan`) on a plant, one run of
:func:`softctl.loop.run_loop` per segment (each starts vented and ends vented, so a
known weight can be hung between them), with the open-loop
:class:`~softctl.control.program.PressureProgram` as the controller and the measured
pressures as the estimate: every command passes the safety layer as always. Each
segment writes its own log (``<stem>-<k><suffix>``, k = 1, 2, ...), which records the
segment's known payload in ``ctrl_known_payload``. The logs are then read back
(:func:`~.log.read_logs`), fitted and validated on held-out time blocks
(:func:`~.fit.calibrate`), exactly as ``softctl calibrate LOG...`` does offline with the
same logs.

Defaults: the output correction with a known weight fits the spring rate jointly
(``--fit k``), without one the correction alone; without the correction, A, k, l0
with a weight and A, l0 without.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import InputError


@dataclass
class CalibrationRun:
    """What :func:`calibration_run` did: the fit, and per segment its log and run result."""

    result: object
    logs: list
    runs: list = field(default_factory=list)
    segments: list = field(default_factory=list)


def segment_logs(base, n: int) -> list[Path]:
    """Log paths of ``n`` segments: ``run.csv`` -> ``run-1.csv``, ``run-2.csv``, ..."""
    base = Path(base)
    return [base.with_name(f"{base.stem}-{k + 1}{base.suffix}") for k in range(n)]


def default_fit(correction: bool, loaded: bool) -> list[str]:
    """Parameters fitted by default (module docstring)."""
    if correction:
        return ["k"] if loaded else ["none"]
    return ["A", "k", "l0"] if loaded else ["A", "l0"]


def _check_known_payloads(logs, segs, tool: float = 0.0) -> None:
    """A rig that reports its true payload (the simulated rig's ``true_payload``) must carry the
    weight the plan says is hung (on a chain's ``tool`` kg, :func:`~.log.tool_payload`): a
    forgotten weight would be fitted as a model error."""
    import numpy as np

    from ..loop import read_log

    for path, seg in zip(logs, segs):
        d = read_log(path)
        true = d.get("true_payload")
        if true is None or true.dtype.kind != "f" or not np.any(np.isfinite(true)):
            continue
        m = float(np.nanmedian(true))
        want = tool + seg.payload
        if abs(m - want) > 1e-6 + 0.01 * want:
            on = f" on the chain's {tool:g} kg tool" if tool else ""
            raise InputError(f"segment {seg.index + 1}: the rig reports a payload of {m:g} kg, but the plan's known "
                             f"weight is {seg.payload:g} kg{on} (was the weight hung? the simulated rig hangs it "
                             f"with --loaded-opt payload={want:g}); log {path} kept, nothing fitted")


def calibration_run(model, plan, make_plant: Callable, logs, *, fit=None, correction: bool = True,
                    baseline=None, before_segment: Callable | None = None,
                    observer: Callable | None = None, **calibrate_options) -> CalibrationRun:
    """Play ``plan`` on the plants ``make_plant(segment)`` gives, log, fit and validate.

    Parameters
    ----------
    model : the arm model to calibrate (its parameters are the start values)
    plan : :class:`~.plan.Plan`
    make_plant : ``segment -> HardwarePlant`` (a fresh plant per segment: e.g. the
        rig's options for a loaded segment)
    logs : one log path per segment (:func:`segment_logs`)
    fit : parameter names (default :func:`default_fit`)
    correction : fit the output correction
    baseline : the model the lab uses now, to validate against (default ``model``)
    before_segment : called with each segment before its plant opens (e.g. to ask the
        operator to hang the weight)
    observer : called with every logged row (progress)
    calibrate_options : passed to :func:`~.fit.calibrate` (``length_std`` ...)
    """
    from ..loop import run_loop
    from .fit import calibrate
    from .log import read_logs, tool_payload

    segs = plan.segments()
    logs = [Path(p) for p in logs]
    if len(logs) != len(segs):
        raise InputError(f"{len(logs)} log paths for {len(segs)} plan segments")
    outputs = {k: o for o in model.sensor_outputs() for k in o.keys}

    def sensors_serve_the_fit(plant):
        """Before the first command (vented): the sensors must measure one of the model's pose
        outputs, else the plan would pressurise the arm for a log that cannot be fitted."""
        keys = plant.sensor_keys()
        if not any(all(k in keys for k in outputs[key].keys) for key in keys if key in outputs):
            kinds = sorted({f"{o.kind} ({', '.join(o.keys)})" for o in outputs.values()})
            raise InputError(f"calibration needs a pose sensor the model predicts: {'; '.join(kinds)}; the sensors "
                             f"report {', '.join(keys) if keys else 'nothing'} (nothing was pressurised)")

    runs = []
    for seg, path in zip(segs, logs):
        if before_segment is not None:
            before_segment(seg)
        plant = make_plant(seg)
        steps = int(round(seg.duration * plant.rate)) + 1
        runs.append(run_loop(plant, plan.controller(seg), None, steps=steps, log=path, observer=observer,
                             before_start=sensors_serve_the_fit))
    _check_known_payloads(logs, segs, tool_payload(model))
    log = read_logs(logs, model)
    if fit is None:
        fit = default_fit(correction, bool(log.payload.any()))
    res = calibrate(model, log, fit, correction=correction, validate="blocks", baseline=baseline,
                    **calibrate_options)
    return CalibrationRun(result=res, logs=logs, runs=runs, segments=segs)
