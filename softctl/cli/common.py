"""Helpers shared by the CLI commands: option parsing, JSON output, model set-up."""
from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np

from ..errors import InputError, ParameterError


def parse_kv(items: list[str] | None, what: str = "--opt") -> dict[str, str]:
    """``["a=1", "b=x"]`` -> ``{"a": "1", "b": "x"}``; a malformed item raises ParameterError."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ParameterError(f"{what} {item!r} is not of the form KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def parse_floats(text: str, what: str) -> np.ndarray:
    """Comma-separated numbers -> array; names the bad item."""
    vals = []
    for i, s in enumerate(text.split(",")):
        try:
            v = float(s)
        except ValueError:
            raise InputError(f"{what} item {i + 1}: {s.strip()!r} is not a number") from None
        if not math.isfinite(v):
            raise InputError(f"{what} item {i + 1}: {s.strip()!r} is not finite")
        vals.append(v)
    return np.array(vals)


def _default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def emit_json(obj) -> None:
    """One JSON object on one line of stdout, flushed."""
    sys.stdout.write(json.dumps(obj, default=_default) + "\n")
    sys.stdout.flush()


def load_model(name: str, params: list[str] | None = None, params_file: str | None = None,
               with_correction: bool = True):
    """Model ``name`` with ``--params FILE.toml`` then ``--param NAME=VALUE`` applied.

    A parameter file with a ``[correction]`` table (``softctl calibrate --correction``)
    gives the :class:`~softctl.calibration.CalibratedBellowsArm` (bellows arms), so every
    command uses the calibrated model; ``with_correction=False`` ignores the table (the
    calibration itself starts from the plain model).
    """
    from ..models import get_model, model_class

    cls = model_class(name)
    p = cls.default_params()
    if params_file:
        from ..params import load_params

        p = load_params(params_file, p, name)
    if params:
        p = p.with_strings(params)
    m = get_model(name, p)
    if params_file and with_correction and getattr(m, "supports_payload", False):
        from ..calibration import CalibratedBellowsArm, load_correction

        corr = load_correction(params_file, m.n_inputs)
        if corr is not None:
            m = CalibratedBellowsArm(m.params, corr)
    return m
