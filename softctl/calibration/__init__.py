"""Calibration that never makes a good model worse.

One concept per module:

* :mod:`~.log`: reading logged runs (CSV with line/column errors; Parquet, MCAP and
  any other format through :func:`softctl.loop.read_log`): columns, units, missing
  and bad cells;
* :mod:`~.fit`: nonlinear least squares of the model parameters with the CasADi
  Jacobian, significance (autocorrelation-consistent standard errors, backward
  elimination), plausibility flags, the :class:`CalibrationResult` and its file;
* :mod:`~.correction`: the affine output correction for per-bellows differences and
  :class:`CalibratedBellowsArm`, the ExtenSA model that carries it through corrected
  force sums (so the exact payload model and CasADi still come from the one definition);
* :mod:`~.excitation`: what a log excites (pressure patterns, ranges, payloads) and
  what is missing;
* :mod:`~.validation`: time-block split, held-out residuals and payload estimates of
  the calibrated against the nominal model, and the refusal rules;
* :mod:`~.stats`: the standard errors and the significance rule;
* :mod:`~.plan`: excitation plans (``softctl calibrate plan``) played by
  :class:`softctl.control.program.PressureProgram`;
* :mod:`~.run`: the guided calibration run (``softctl calibrate run``).

Every name of the former single module is importable from here.
"""
from __future__ import annotations

from .correction import CORRECTABLE, CalibratedBellowsArm, OutputCorrection, fit_correction, load_correction
from .excitation import ExcitationReport, excitation, pressure_modes
from .fit import (ALIASES, CalibrationRefused, CalibrationResult, NotExcited, calibrate, calibrate_file,
                  resolve_names)
from .log import LOOP_COMMANDED, LOOP_MEASURED, RunLog, read_log, read_logs
from .plan import Plan, load_plan, make_plan
from .run import CalibrationRun, calibration_run
from .validation import ValidationReport, split_blocks, validate

__all__ = ["ALIASES", "CORRECTABLE", "LOOP_COMMANDED", "LOOP_MEASURED", "CalibratedBellowsArm",
           "CalibrationRefused", "CalibrationResult", "CalibrationRun", "ExcitationReport", "NotExcited",
           "OutputCorrection", "Plan", "RunLog", "ValidationReport", "calibrate", "calibrate_file",
           "calibration_run", "excitation", "fit_correction", "load_correction", "load_plan", "make_plan",
           "pressure_modes", "read_log", "read_logs", "split_blocks", "validate"]
