"""Chain parameters: segments, rigid sections, base orientation, gravity (SI units)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from ...errors import GeometryError, InputError, ParameterError
from ..base import Params, check_payload
from .segments import KINDS, _Kind

GRAVITY = 9.81
#: Largest gravitational acceleration of a chain (``gravity``, ``[base] gravity``), m/s^2: five
#: times the Earth's. It covers every place a rig stands (the Moon's 1.6 m/s^2, Jupiter's
#: 24.8 m/s^2 at 2.5 g) and the static load factor of a base on a vehicle or a swinging robot
#: arm (a few g); no soft arm is run beyond that, and the papers' static models were checked
#: at 1 g only. What it rejects is a unit slip (cm/s^2: 981) or a typo (1e6), which would
#: otherwise fail deep inside the equilibrium solve or give a nonsense pose.
GRAVITY_MAX = 5.0 * GRAVITY
#: Largest mass of one part of a chain, kg: a segment's own mass (``s<i>.mass``, a chain
#: file's segment ``mass``), the mass its parameters give when it has none (ExtenSA's
#: ``arm_mass``, the foldable densities, the silicone ``linear_density``) and a rigid
#: section's (``s<i>.rigid.mass``). The modules of the three papers weigh 0.15 kg (silicone,
#: 150 mm), 0.57 kg (foldable, Table 1) and 0.8 kg (ExtenSA, Table I); the heaviest load any
#: of them is tested with is ExtenSA's 20 kg (Table I). 50 kg is over 60 times the heaviest
#: module and more than twice that load: no bellows, silicone or printed-nylon module these
#: models describe (nor a flange or dead section between two of them) comes near it, so a
#: larger value is a unit slip (g for kg: 800) or a typo. The payload (the model's input) is
#: not one of these masses.
MASS_MAX = 50.0

_Q_UPRIGHT = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_Q_HANGING = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
_Q_HORIZONTAL = ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0))
#: Named base orientations: rotation Q (rows) from the base frame to the world (z up).
ORIENTATIONS = {"upright": _Q_UPRIGHT, "hanging": _Q_HANGING, "horizontal": _Q_HORIZONTAL}


def _is_zero(x) -> bool:
    return isinstance(x, (int, float)) and x == 0


def _check_number(name, v, lo=None, hi=None, unit=""):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise GeometryError(f"{name} = {v!r} must be a finite number")
    if lo is not None and v < lo:
        raise GeometryError(f"{name} = {v!r} must be >= {lo}")
    if hi is not None and v > hi:
        raise GeometryError(above_limit(name, v, hi, unit))


def above_limit(name, v, hi, unit) -> str:
    """The message of a value ``v`` of ``name`` above its limit ``hi`` (:data:`GRAVITY_MAX`,
    :data:`MASS_MAX`), with the reason of the limit."""
    why = ("five times the Earth's gravity, GRAVITY_MAX" if hi == GRAVITY_MAX else
           "no soft module or rigid section weighs more, MASS_MAX" if hi == MASS_MAX else "")
    return (f"{name} = {v!r} {unit} is above the limit {hi:g} {unit} of a chain"
            + (f" ({why}: softctl.models.chain.params)" if why else ""))


def estimated_mass_error(model: str, params, prefix: str = "") -> str | None:
    """Why the mass that the parameters ``params`` of a ``model`` segment give (its mass
    estimate, :mod:`softctl.models.chain`) is out of bounds, naming the parameters it is made
    of (``prefix`` before each name); None when it is within ``[0, MASS_MAX]``."""
    kind = KINDS[model]
    total = float(sum(kind.masses(params).values()))
    if total <= MASS_MAX:
        return None
    keys = kind.mass_keys
    given = ", ".join(f"{prefix}{k} = {getattr(params, k)!r}" for k in keys)
    if keys == ("arm_mass",):
        return above_limit(f"{prefix}arm_mass", params.arm_mass, MASS_MAX, "kg")
    verb = "give" if len(keys) > 1 else "gives"
    return (f"{given} {verb} (with the segment's geometry) a mass of {total:.4g} kg, above the limit "
            f"{MASS_MAX:g} kg of a chain "
            "(no soft module or rigid section weighs more, MASS_MAX: softctl.models.chain.params)")


@dataclass(frozen=True)
class Rigid:
    """A rigid section after a segment (SI units).

    Attributes
    ----------
    translation : (3,) m, from the segment's end along its end frame's axes
        (``(0, 0, d)``: a straight piece of length d, 001's dead section, eq. 16)
    twist : rad, turn of what follows about the section's z axis (a module mounted rotated)
    mass : kg, at the section's midpoint
    """

    translation: tuple = (0.0, 0.0, 0.0)
    twist: float = 0.0
    mass: float = 0.0

    def __post_init__(self):
        t = tuple(self.translation)
        if len(t) != 3:
            raise GeometryError(f"rigid translation = {self.translation!r} must have 3 values (m)")
        for i, v in enumerate(t):
            _check_number(f"rigid translation[{i}]", v)
        object.__setattr__(self, "translation", tuple(float(v) for v in t))
        _check_number("rigid twist", self.twist)
        _check_number("rigid mass", self.mass, 0.0, MASS_MAX, "kg")

    def transform(self):
        """``(R, p)``: the section as a rigid transform (nested lists)."""
        c, s = math.cos(self.twist), math.sin(self.twist)
        return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], list(self.translation)


@dataclass(frozen=True)
class Segment:
    """One segment of a chain.

    Attributes
    ----------
    model : ``"extensa"``, ``"foldable"`` or ``"module"``
    params : the module's parameters (:class:`~softctl.models.extensa.BellowsArmParams`,
        :class:`~softctl.models.foldable.FoldableParams`,
        :class:`~softctl.models.multidof.ModuleParams`); None: the defaults
    mass : kg, the segment's own mass; None: estimated from its parameters (module docstring)
    rigid : a rigid section after the segment, or None

    ``mass``, the estimate from the parameters (whether ``mass`` replaces it or not) and the
    rigid section's mass are at most :data:`MASS_MAX` (50 kg; its comment gives the reason).
    """

    model: str
    params: Any = None
    mass: float | None = None
    rigid: Rigid | None = None

    def __post_init__(self):
        if self.model not in KINDS:
            raise GeometryError(f"segment model = {self.model!r}; allowed: {', '.join(KINDS)}")
        kind = KINDS[self.model]
        if self.params is None:
            object.__setattr__(self, "params", kind.params_class())
        elif not isinstance(self.params, kind.params_class):
            raise GeometryError(f"segment model {self.model!r} needs {kind.params_class.__name__}, "
                                f"got {type(self.params).__name__}")
        if self.mass is not None:
            _check_number("segment mass", self.mass, 0.0, MASS_MAX, "kg")
        problem = estimated_mass_error(self.model, self.params)
        if problem:
            raise GeometryError(problem)
        if self.rigid is not None and not isinstance(self.rigid, Rigid):
            raise GeometryError(f"segment rigid = {self.rigid!r} must be a Rigid")

    @property
    def kind(self) -> _Kind:
        return KINDS[self.model]


#: Largest ``|Q Q^T - I|`` of a base orientation given as a matrix: its entries written to three
#: decimals (``0.707`` for cos 45 deg, off by 3e-4) are a rotation; the nearest rotation is used.
ROTATION_TOLERANCE = 1e-3


def _rotation(orientation) -> np.ndarray:
    """The base rotation Q (3, 3) of a named orientation or an explicit matrix (validated).

    A matrix within :data:`ROTATION_TOLERANCE` of a rotation becomes the nearest rotation
    (the orthogonal factor of its polar decomposition), so that every length is kept; one
    orthonormal to rounding is kept as given.
    """
    if isinstance(orientation, str):
        if orientation not in ORIENTATIONS:
            raise GeometryError(f"orientation = {orientation!r}; allowed: {', '.join(ORIENTATIONS)} "
                                "or a 3x3 rotation matrix")
        return np.array(ORIENTATIONS[orientation], dtype=float)
    try:
        q = np.array(orientation, dtype=float)
    except (TypeError, ValueError):
        raise GeometryError(f"orientation = {orientation!r} must be a name or a 3x3 matrix") from None
    if q.shape != (3, 3):
        raise GeometryError(f"orientation must be a 3x3 matrix of finite numbers; got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        r, c = (int(i) for i in np.argwhere(~np.isfinite(q))[0])
        raise GeometryError(f"orientation must be a 3x3 matrix of finite numbers; row {r + 1}, column {c + 1} "
                            f"is {q[r, c]}")
    err = float(np.max(np.abs(q @ q.T - np.eye(3))))
    if not err <= ROTATION_TOLERANCE or np.linalg.det(q) < 0:
        raise GeometryError(f"orientation is not a rotation (|Q Q^T - I| = {err:.3g}, det = "
                            f"{np.linalg.det(q):.6g}; need orthonormal columns to {ROTATION_TOLERANCE:g} "
                            "and det = +1)")
    if err <= 1e-12:         # a rotation to rounding: kept as given
        return q
    u, _, vt = np.linalg.svd(q)
    return u @ vt


@dataclass(frozen=True)
class ChainParams(Params):
    """A chain: its segments (base first), base orientation, gravity and payload. SI units.

    Float parameters that may be made symbolic, batched or fitted are named
    ``gravity``, ``s<i>.<field>`` (segment ``i``, 1-based, a float field of its module),
    ``s<i>.mass`` and ``s<i>.rigid.mass``; ``payload`` is the model's scalar input instead.

    ``gravity`` is in ``[0, GRAVITY_MAX]`` (five times the Earth's, 49.05 m/s^2) and every
    mass in ``[0, MASS_MAX]`` (50 kg): the comments of :data:`GRAVITY_MAX` and
    :data:`MASS_MAX` give the reasons. Beyond them a :class:`~softctl.errors.GeometryError`
    names the parameter, its value and the limit.
    """

    segments: tuple = (Segment("extensa"),)
    orientation: Any = "upright"
    gravity: float = GRAVITY
    payload: float = 0.0

    def __post_init__(self):
        segs = tuple(self.segments)
        if not segs or not all(isinstance(s, Segment) for s in segs):
            raise GeometryError("a chain needs at least one Segment")
        object.__setattr__(self, "segments", segs)
        if not isinstance(self.orientation, str):
            object.__setattr__(self, "orientation",
                               tuple(tuple(float(v) for v in row) for row in _rotation(self.orientation)))
        _rotation(self.orientation)
        _check_number("gravity", self.gravity, 0.0, GRAVITY_MAX, "m/s^2")
        check_payload(self.payload)
        for i, s in enumerate(segs):
            if s.model == "extensa" and s.params.gravity != GRAVITY:
                raise GeometryError(f"segment {i + 1}: params gravity = {s.params.gravity!r}: a chain's "
                                    "gravity is set for the whole chain (ChainParams.gravity, [base] gravity)")

    @property
    def rotation(self) -> np.ndarray:
        """The base orientation Q (3, 3): columns are the base axes in world coordinates."""
        return _rotation(self.orientation)

    # -- the parameter protocol of ArmModel, over nested segment parameters ---------------
    def float_fields(self) -> list[str]:
        names = ["gravity"]
        for i, s in enumerate(self.segments):
            names += [f"s{i + 1}.{f}" for f in s.params.float_fields()]
            names.append(f"s{i + 1}.mass")
            if s.rigid is not None:
                names.append(f"s{i + 1}.rigid.mass")
        return names

    def value(self, name: str) -> float:
        """The value of the float parameter ``name`` (:meth:`float_fields`); ``s<i>.mass`` is
        the segment's mass in the equilibrium (given, or estimated from its parameters)."""
        if name not in self.float_fields():
            raise ParameterError(f"{name!r} is not a float parameter of the chain; known: "
                                 f"{', '.join(self.float_fields())}")
        if name == "gravity":
            return float(self.gravity)
        _, per = self._split({name: None})
        i = next(j for j, o in enumerate(per) if o)
        field = next(iter(per[i]))
        s = self.segments[i]
        if field == "mass":
            return float(sum(self.view().segments[i].masses.values()))
        if field == "rigid.mass":
            return float(s.rigid.mass)
        return float(getattr(s.params, field))

    def _split(self, overrides: dict) -> tuple[dict, list[dict]]:
        top, per = {}, [{} for _ in self.segments]
        for k, v in overrides.items():
            seg, _, field = k.partition(".")
            if k in ("gravity", "payload"):
                top[k] = v
            elif seg.startswith("s") and seg[1:].isdigit() and 1 <= int(seg[1:]) <= len(per) and field:
                per[int(seg[1:]) - 1][field] = v
            else:
                raise ParameterError(f"unknown chain parameter {k!r}; names are gravity, payload, "
                                     f"s<i>.<parameter>, s<i>.mass, s<i>.rigid.mass (i = 1..{len(per)})")
        return top, per

    def view(self, **overrides) -> SimpleNamespace:
        """Attribute view with some values replaced (symbols or batched arrays), unvalidated.

        ``segments`` holds one namespace per segment (``kind``, ``p``: its parameter view,
        ``masses``, ``rigid``, ``rigid_mass``); every override also appears flat under its
        own name, so that :meth:`ArmModel.raw` sees batched arrays.
        """
        top, per = self._split(overrides)
        segs = []
        for i, (s, o) in enumerate(zip(self.segments, per)):
            if s.rigid is None and "rigid.mass" in o:
                raise ParameterError(f"s{i + 1}.rigid.mass: segment {i + 1} has no rigid section")
            mass = o.pop("mass", s.mass)
            rigid_mass = o.pop("rigid.mass", s.rigid.mass if s.rigid is not None else 0.0)
            pv = s.params.view(**o)
            est = s.kind.masses(pv)
            if mass is not None:
                total = est["base"] + est["top"] + est["arm"]
                if _is_zero(total):
                    est = {"base": 0.5 * mass, "top": 0.5 * mass, "arm": 0.0}
                else:
                    est = {k: v * mass / total for k, v in est.items()}
            segs.append(SimpleNamespace(kind=s.kind, p=pv, masses=est, rigid=s.rigid,
                                        rigid_mass=rigid_mass))
        q = self.rotation
        down = [float(v) for v in -q[2, :]]         # Q^T (0, 0, -1): world down in the base frame
        ns = SimpleNamespace(segments=segs, gravity=top.get("gravity", self.gravity),
                             payload=top.get("payload", self.payload), down=down)
        for k, v in overrides.items():
            setattr(ns, k, v)
        return ns

    def describe(self) -> list[dict[str, Any]]:
        """Rows ``{name, value, unit, doc}``: base, gravity, payload, then every segment's."""
        q = self.rotation
        rows = [{"name": "orientation", "value": self.orientation if isinstance(self.orientation, str)
                 else q.tolist(), "unit": "-", "doc": "base orientation (upright, hanging, horizontal "
                 "or a rotation matrix)"},
                {"name": "gravity", "value": self.gravity, "unit": "m/s^2", "doc": "gravitational acceleration"},
                {"name": "payload", "value": self.payload, "unit": "kg", "doc": "default payload at the tip"}]
        for i, s in enumerate(self.segments):
            rows.append({"name": f"s{i + 1}.model", "value": s.model, "unit": "-", "doc": "module type"})
            rows.append({"name": f"s{i + 1}.mass", "value": s.mass, "unit": "kg",
                         "doc": "own mass (None: estimated from the parameters)"})
            rows += [dict(r, name=f"s{i + 1}.{r['name']}") for r in s.params.describe()]
            if s.rigid is not None:
                rows += [{"name": f"s{i + 1}.rigid.translation", "value": list(s.rigid.translation),
                          "unit": "m", "doc": "rigid section after the segment"},
                         {"name": f"s{i + 1}.rigid.twist", "value": s.rigid.twist, "unit": "rad",
                          "doc": "turn about the section's z"},
                         {"name": f"s{i + 1}.rigid.mass", "value": s.rigid.mass, "unit": "kg",
                          "doc": "mass at the section's midpoint"}]
        return rows

    def with_strings(self, assignments):
        """Apply ``NAME=VALUE`` strings: ``gravity``, ``payload``, ``s<i>.<parameter>``,
        ``s<i>.mass``, ``s<i>.rigid.mass`` (CLI ``--param``)."""
        changes: dict[str, str] = {}
        for item in assignments:
            if "=" not in item:
                raise ParameterError(f"parameter {item!r} is not of the form NAME=VALUE")
            name, value = (x.strip() for x in item.split("=", 1))
            changes[name] = value
        top, per = self._split(changes)
        segs = list(self.segments)
        for i, o in enumerate(per):
            if o:
                segs[i] = _with_strings(i, segs[i], o)
        return dataclasses.replace(self, segments=tuple(segs),
                                   **{k: _float_arg(k, v) for k, v in top.items()})


def _with_strings(i: int, s: Segment, changes: dict) -> Segment:
    """Segment ``s`` (index ``i``, 0-based) with ``changes`` (field -> string) applied; an error
    names the assignments as given (``s<i>.<name>=<value>``), whatever part refuses them."""
    given = ", ".join(f"s{i + 1}.{k}={v}" for k, v in changes.items())
    o = dict(changes)
    try:
        mass = _float_arg(f"s{i + 1}.mass", o.pop("mass")) if "mass" in o else s.mass
        rigid = s.rigid
        if "rigid.mass" in o:
            if rigid is None:
                raise ParameterError(f"s{i + 1}.rigid.mass: segment {i + 1} has no rigid section")
            rigid = dataclasses.replace(rigid, mass=_float_arg(f"s{i + 1}.rigid.mass", o.pop("rigid.mass")))
        params = s.params.with_strings([f"{k}={v}" for k, v in o.items()]) if o else s.params
        return Segment(s.model, params, mass, rigid)
    except InputError as e:
        raise type(e)(f"{given}: {e}") from None


def _float_arg(name, value) -> float:
    try:
        return float(value)
    except ValueError:
        raise ParameterError(f"parameter {name}={value!r} is not a valid float") from None
