"""Segment types of a chain: what the chain needs of each module (layout, masses, loaded pose).

A wrench on a segment's end acts on its actuators as the statically equivalent axial forces
at their positions (:func:`equivalent_forces`), exactly as the pressure forces do; each
module's own pressure model then gives the loaded pose (see :mod:`softctl.models.chain`).
"""
from __future__ import annotations

import math

from ... import kinematics as kin
from ..extensa import BellowsArm, BellowsArmParams, bellows_angles, extensa_equations
from ..foldable import FoldableModule, FoldableParams, foldable_equations, module_masses, pressure_area
from ..multidof import Module, ModuleParams, channel_axial_stiffness, channel_directions, module_equations

_SQRT3 = math.sqrt(3.0)
#: Foldable corners A, B, C seen from the plate centroid (unit directions, paper axes).
_TRIANGLE = ((0.5, -0.5 * _SQRT3), (-1.0, 0.0), (0.5, 0.5 * _SQRT3))


def equivalent_forces(dirs, radius, force, mx, my):
    """Axial forces on actuators at ``radius (c_i, s_i)`` equivalent to a wrench on the end.

    ``dirs``: unit directions ``(c_i, s_i)`` of a balanced layout (``sum c = sum s = 0``,
    ``sum c^2 = sum s^2 = n / 2``, ``sum c s = 0``: evenly spaced actuators and ExtenSA's
    balanced layouts). ``force`` (N, along the end normal, outward positive) and moment
    ``(mx, my)`` (N m, end frame). Returns ``f_i`` (N, outward positive) with
    ``sum f_i = force`` and ``sum r_i x f_i e_z = (mx, my)``: the least-norm solution
    ``f_i = force / n + 2 (mx s_i - my c_i) / (n radius)`` (the only one for n = 3).
    """
    n = len(dirs)
    k = 2.0 / (n * radius)
    return [force / n + k * (mx * s - my * c) for c, s in dirs]


class _Kind:
    """What the chain needs of a module type: its model, actuator layout and loaded pose."""

    name = ""
    params_class: type = object
    model_class: type = object
    #: single-model outputs passed through per segment (positions are re-expressed)
    outputs: tuple = ()
    #: the parameters the mass estimate (:meth:`masses`) is made of (named in its errors)
    mass_keys: tuple = ()

    def model(self, params):
        return self.model_class(params)

    def masses(self, p):  # pragma: no cover - overridden
        raise TypeError

    def pose(self, ops, pressures, p, load):  # pragma: no cover - overridden
        raise TypeError


class _Extensa(_Kind):
    name = "extensa"
    params_class = BellowsArmParams
    model_class = BellowsArm
    outputs = ("bend", "alpha", "beta", "length", "bellows_lengths")
    mass_keys = ("arm_mass",)

    def masses(self, p):
        return {"base": 0.5 * p.arm_mass, "top": 0.5 * p.arm_mass, "arm": 0.0}

    def pose(self, ops, pressures, p, load):
        if load is not None:
            dirs = [(float(math.cos(t)), float(math.sin(t))) for t in bellows_angles(p)]
            f = equivalent_forces(dirs, p.radius, *load)
            pressures = [pi + fi / p.area for pi, fi in zip(pressures, f)]
        out = extensa_equations(ops, pressures, p, payload=0.0, payload_model="none")
        bx, by = out["bend"]
        end = out["tip"]
        return kin.bend_rotation(ops, bx, by), end, end, None, out


class _Foldable(_Kind):
    name = "foldable"
    params_class = FoldableParams
    model_class = FoldableModule
    outputs = ("bend", "tilt", "slice_tilt", "bend_direction", "deflection", "margin",
               "elongations", "slice_lengths", "lateral_force")
    mass_keys = ("bellows_areal_density", "plate_areal_density", "arm_linear_density")

    def masses(self, p):
        return module_masses(p)

    def pose(self, ops, pressures, p, load):
        if load is not None:
            f = equivalent_forces(_TRIANGLE, p.side / _SQRT3, *load)
            s = pressure_area(p)
            pressures = [pi + fi / s for pi, fi in zip(pressures, f)]
        out = foldable_equations(ops, pressures, p)
        top, normal = out["backbone"][-2], out["normal"]
        arm = [top[i] + 0.5 * p.arm_length * normal[i] for i in range(3)]
        return out["rotation"], out["tip"], top, arm, out


class _Module(_Kind):
    name = "module"
    params_class = ModuleParams
    model_class = Module
    outputs = ("length", "bend", "theta", "kappa", "phi", "channel_lengths")
    mass_keys = ("linear_density",)

    def masses(self, p):
        m = p.linear_density * p.length
        return {"base": 0.5 * m, "top": 0.5 * m, "arm": 0.0}

    def pose(self, ops, pressures, p, load):
        strains = None
        if load is not None:
            ea = channel_axial_stiffness(pressures, p)
            f = equivalent_forces(channel_directions(len(pressures)), p.offset, *load)
            strains = [fj / ea for fj in f]
        out = module_equations(ops, pressures, p, strains)
        return out["rotation"], out["tip"], out["tip"], None, out


KINDS = {k.name: k for k in (_Extensa(), _Foldable(), _Module())}
