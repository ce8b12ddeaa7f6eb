"""Parameter files (``--params FILE.toml``).

Format::

    model = "extensa"          # optional; checked against the model it is applied to
    [params]                   # SI units, names as in ``softctl models``
    area = 2.9e-3
    stiffness = 1850.0
    angle_offset = 0.0         # rad: bellows i at 2 pi i / N + angle_offset
    angles = []                # rad, explicit per-bellows angles, bellows 1 first (empty: even)

    [wiring]                   # optional: the bench's channel map (softctl.hardware.wiring)
    channel_map = [3, 4, 1, 2, 6, 5]   # driver channel (1-based) of bellows 1..N
    driver_channels = 8

    [correction]               # optional: softctl calibrate --correction

Unknown names are an error naming the key and the known names. A file may hold
only a ``[wiring]`` or ``[correction]`` table (``softctl hw identify --out`` writes
one with ``[wiring]`` alone): the model's parameters then stay as they are.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from .errors import FileFormatError, InputError
from .io import read_toml


def load_params(path, base, model_name: str | None = None):
    """Apply the ``[params]`` table of ``path`` to the parameter dataclass ``base``.

    If the file names a ``model`` and ``model_name`` is given, they must agree.
    """
    data = read_toml(path)
    table = data.get("params")
    if table is None and any(k in data for k in ("wiring", "correction")):
        table = {}
    if not isinstance(table, dict):
        raise FileFormatError(f"{path}: missing [params] table")
    model = data.get("model")
    out = params_from_table(table, base, path, "[params]")
    if model is not None and not isinstance(model, str):
        raise FileFormatError(f"{path}: model = {model!r} must be a string")
    if model is not None and model_name is not None and model != model_name:
        raise FileFormatError(f"{path}: parameters are for model {model!r}, not {model_name!r}")
    return out


def params_from_table(table: dict, base, path, name: str):
    """``base`` (a parameter dataclass) with the values of the TOML table ``name`` applied.

    Values are converted to each field's type (int, float, tuple of floats). Unknown
    names, values of the wrong kind and invalid geometry raise :class:`FileFormatError`
    naming the file and the key (``"{path}: {name}.{key} ..."``).
    """
    names = {f.name: f for f in dataclasses.fields(base)}
    changes = {}
    for k, v in table.items():
        if k not in names:
            raise FileFormatError(
                f"{path}: unknown parameter {name}.{k}; known: {', '.join(sorted(names))}")
        default = getattr(base, k)
        if isinstance(default, bool) or isinstance(v, bool):
            raise FileFormatError(f"{path}: {name}.{k} = {v!r} must be a number")
        if isinstance(default, int):
            if not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
                raise FileFormatError(f"{path}: {name}.{k} = {v!r} must be an integer")
            v = int(v)
        elif isinstance(default, float):
            if not isinstance(v, (int, float)):
                raise FileFormatError(f"{path}: {name}.{k} = {v!r} must be a number")
            v = float(v)
        elif isinstance(default, tuple):
            if not isinstance(v, list) or not all(isinstance(x, (int, float)) for x in v):
                raise FileFormatError(f"{path}: {name}.{k} must be a list of numbers")
            v = tuple(float(x) for x in v)
        changes[k] = v
    try:
        return base.replace(**changes)
    except InputError as e:                 # unknown name or invalid geometry
        raise FileFormatError(f"{path}: {e}") from None


def save_params(path, params, model: str, comment: str = "") -> None:
    """Write every field of ``params`` (with its unit as a comment) to a parameter file
    that :func:`load_params` reads back."""
    Path(path).write_text(params_toml(params, model, comment))


def params_toml(params, model: str, comment: str = "") -> str:
    """The text :func:`save_params` writes."""
    lines = []
    if comment:
        lines += [f"# {c}" for c in comment.splitlines()]
    lines += [f'model = "{model}"', "", "[params]"]
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        unit = f.metadata.get("unit", "")
        if isinstance(v, tuple):
            lines.append(f"{f.name} = [{', '.join(repr(float(x)) for x in v)}]  # {unit}")
        elif isinstance(v, bool):
            continue
        elif isinstance(v, int):
            lines.append(f"{f.name} = {v}  # {unit}")
        else:
            lines.append(f"{f.name} = {float(v)!r}  # {unit}")
    return "\n".join(lines) + "\n"
