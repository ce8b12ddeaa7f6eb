"""Chain files (TOML): one ``[[segment]]`` table per segment, base first (format: :data:`FILE_FORMAT`)."""
from __future__ import annotations

import math

from ...errors import FileFormatError, GeometryError, InputError
from .params import (GRAVITY, GRAVITY_MAX, MASS_MAX, ORIENTATIONS, ChainParams, Rigid, Segment, _rotation,
                     above_limit, estimated_mass_error)
from .segments import KINDS


#: The chain file format, as ``softctl models`` prints it.
FILE_FORMAT = """\
payload = 0.5                  # kg at the tip (optional; --payload overrides it)
[base]                         # optional
orientation = "hanging"        # upright (default) | hanging | horizontal | [[..], [..], [..]] (base -> world)
gravity = 9.81                 # m/s^2, 0 (no gravity) to 49.05 (5 g)
[[segment]]                    # one table per segment, base first
model = "extensa"              # extensa | foldable | module
mass = 0.8                     # kg, at most 50 (as every mass), optional (default: estimated)
[segment.params]               # optional: the model's parameters, names as in `softctl models`
radius = 0.11
[segment.rigid]                # optional rigid section after this segment
length = 0.02                  # m along the end's z axis (or translation = [x, y, z], m)
twist_deg = 0.0                # turn of what follows about z, deg
mass = 0.0                     # kg at the section's midpoint"""

_TOP_KEYS = {"payload", "base", "segment"}
_BASE_KEYS = {"orientation", "gravity"}
_SEGMENT_KEYS = {"model", "mass", "params", "rigid"}
_RIGID_KEYS = {"length", "translation", "twist_deg", "mass"}


def _unknown(path, where, table, known):
    bad = sorted(set(table) - known)
    if bad:
        raise FileFormatError(f"{path}: unknown key {where}{bad[0]}; known: {', '.join(sorted(known))}")


def _number(path, key, v, lo=None, hi=None, unit="") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FileFormatError(f"{path}: {key} = {v!r} must be a finite number")
    if lo is not None and v < lo:
        raise FileFormatError(f"{path}: {key} = {v!r} must be >= {lo}")
    if hi is not None and v > hi:
        raise FileFormatError(f"{path}: {above_limit(key, v, hi, unit)}")
    return float(v)


def load_chain(path) -> ChainParams:
    """Read a chain file (format: :data:`FILE_FORMAT`, README "Chains of modules").

    Every error is a :class:`~softctl.errors.FileFormatError` naming the file and the key
    (segments are numbered from 1, base first). ``[base] gravity`` is in ``[0, GRAVITY_MAX]``
    (m/s^2), every mass (a segment's ``mass``, the one its ``[segment.params]`` give, a rigid
    section's ``mass``) in ``[0, MASS_MAX]`` (kg): :mod:`softctl.models.chain.params` gives
    the reasons.
    """
    from ...io import read_toml
    from ...params import params_from_table

    data = read_toml(path)
    _unknown(path, "", data, _TOP_KEYS)
    payload = _number(path, "payload", data.get("payload", 0.0), 0.0)
    base = data.get("base", {})
    if not isinstance(base, dict):
        raise FileFormatError(f"{path}: base must be a table ([base])")
    _unknown(path, "base.", base, _BASE_KEYS)
    orientation = base.get("orientation", "upright")
    if isinstance(orientation, str):
        if orientation not in ORIENTATIONS:
            raise FileFormatError(f"{path}: base.orientation = {orientation!r}; allowed: "
                                  f"{', '.join(ORIENTATIONS)} or a 3x3 rotation matrix")
    else:
        try:
            _rotation(orientation)
        except GeometryError as e:
            raise FileFormatError(f"{path}: base.{e}") from None
    gravity = _number(path, "base.gravity", base.get("gravity", GRAVITY), 0.0, GRAVITY_MAX, "m/s^2")
    tables = data.get("segment")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise FileFormatError(f"{path}: no segments: give one [[segment]] table per segment, base first")
    segs = []
    for i, t in enumerate(tables):
        where = f"segment {i + 1}"
        _unknown(path, f"{where}: ", t, _SEGMENT_KEYS)
        model = t.get("model")
        if "model" not in t:
            raise FileFormatError(f"{path}: {where}: model = None: the key is missing; allowed: {', '.join(KINDS)}")
        if model not in KINDS:
            raise FileFormatError(f"{path}: {where}: model = {model!r}; allowed: {', '.join(KINDS)}")
        kind = KINDS[model]
        table = t.get("params", {})
        if not isinstance(table, dict):
            raise FileFormatError(f"{path}: {where}: params must be a table ([segment.params])")
        if model == "extensa" and "gravity" in table:
            raise FileFormatError(f"{path}: {where}: params.gravity: a chain's gravity is set for the whole "
                                  "chain in [base] gravity")
        params = params_from_table(table, kind.params_class(), f"{path}: {where}", "params")
        problem = estimated_mass_error(model, params, "params.")
        if problem:
            raise FileFormatError(f"{path}: {where}: {problem}")
        mass = _number(path, f"{where}: mass", t["mass"], 0.0, MASS_MAX, "kg") if "mass" in t else None
        rigid = None
        if "rigid" in t:
            r = t["rigid"]
            if not isinstance(r, dict):
                raise FileFormatError(f"{path}: {where}: rigid must be a table ([segment.rigid])")
            _unknown(path, f"{where}: rigid.", r, _RIGID_KEYS)
            if "length" in r and "translation" in r:
                raise FileFormatError(f"{path}: {where}: rigid: give length or translation, not both")
            if "translation" in r:
                tr = r["translation"]
                if not isinstance(tr, list) or len(tr) != 3:
                    raise FileFormatError(f"{path}: {where}: rigid.translation = {tr!r} must be [x, y, z] (m)")
                tr = tuple(_number(path, f"{where}: rigid.translation[{k}]", v) for k, v in enumerate(tr))
            else:
                tr = (0.0, 0.0, _number(path, f"{where}: rigid.length", r.get("length", 0.0), 0.0))
            rigid = Rigid(translation=tr,
                          twist=math.radians(_number(path, f"{where}: rigid.twist_deg", r.get("twist_deg", 0.0))),
                          mass=_number(path, f"{where}: rigid.mass", r.get("mass", 0.0), 0.0, MASS_MAX, "kg"))
        try:
            segs.append(Segment(model, params, mass, rigid))
        except InputError as e:
            raise FileFormatError(f"{path}: {where}: {e}") from None
    try:
        return ChainParams(segments=tuple(segs), orientation=orientation, gravity=gravity, payload=payload)
    except InputError as e:
        raise FileFormatError(f"{path}: {e}") from None


def chain_toml(params: ChainParams, source, comment: str = "") -> str:
    """The chain file ``source`` with the values of ``params`` that differ from it written in.

    ``params`` is the chain of ``source`` with some parameters changed (a calibration):
    every segment parameter that differs goes into its ``[segment.params]`` table, a
    segment's ``mass``, a rigid section's ``mass``, ``[base] gravity`` and ``payload`` into
    their keys; every other key and value of ``source`` is kept as it is (of its comments only
    its opening block: the file is written anew, ``comment`` on top). :func:`load_chain` reads the text
    back as ``params``.
    """
    import dataclasses

    from ...io import read_toml

    data = read_toml(source)
    start = load_chain(source)
    if [s.model for s in start.segments] != [s.model for s in params.segments]:
        raise InputError(f"{source}: its segments ({', '.join(s.model for s in start.segments)}) are not the "
                         f"calibrated chain's ({', '.join(s.model for s in params.segments)})")
    if params.payload != start.payload:
        data["payload"] = float(params.payload)
    if params.gravity != start.gravity:
        data.setdefault("base", {})["gravity"] = float(params.gravity)
    for table, s, s0 in zip(data["segment"], params.segments, start.segments):
        for f in dataclasses.fields(s.params):
            v = getattr(s.params, f.name)
            if v != getattr(s0.params, f.name):
                table.setdefault("params", {})[f.name] = list(v) if isinstance(v, tuple) else v
        if s.mass != s0.mass and s.mass is not None:
            table["mass"] = float(s.mass)
        if s.rigid is not None and s0.rigid is not None and s.rigid.mass != s0.rigid.mass:
            table["rigid"]["mass"] = float(s.rigid.mass)
    from pathlib import Path

    head = []
    for line in Path(source).read_text().splitlines():     # the file's own opening comment
        if not line.startswith("#"):
            break
        head.append(line)
    lines = [f"# {c}" if c else "#" for c in comment.splitlines()] + (["#"] if comment and head else []) + head
    return "\n".join(lines + _toml_lines(data)).strip() + "\n"


def _toml_lines(table: dict, prefix: str = "") -> list[str]:
    """TOML text of a table read by ``tomllib`` (scalars, arrays, tables, arrays of tables)."""
    def is_tables(v):
        return isinstance(v, list) and v and all(isinstance(x, dict) for x in v)

    out = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()
           if not isinstance(v, dict) and not is_tables(v)]
    for k, v in table.items():
        name = prefix + _toml_key(k)
        if isinstance(v, dict):
            out += ["", f"[{name}]"] + _toml_lines(v, name + ".")
        elif is_tables(v):
            for t in v:
                out += ["", f"[[{name}]]"] + _toml_lines(t, name + ".")
    return out


def _toml_key(k: str) -> str:
    import json
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise FileFormatError(f"cannot write {v!r} ({type(v).__name__}) to a chain file")
