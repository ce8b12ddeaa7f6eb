"""Multi-DOF silicone module and the two-module manipulator (paper 001).

Everything below is written once against a math namespace (:mod:`softctl.backend`),
so the same code gives floats, numpy batches and CasADi expressions.

Kinematics
----------
A module has ``n >= 3`` channels ``j = 1 .. n`` at ``phi_j = 2 pi (j - 1) / n`` from +x
(Ch1 on +x, counter-clockwise: 0, 90, 180, 270 deg for four channels, fig. 5 of the
paper), each at distance ``b`` from the axis, with arc lengths ``l_j``. The
least-squares constant-curvature (CC) map (MODELS.md) is::

    l = mean(l_j),    theta b (cos phi, sin phi) = -(2/n) sum_j l_j (cos phi_j, sin phi_j)

It is the least-squares solution of eq. 2, ``l_j = l - theta b cos(phi_j - phi)``, for
any ``n >= 3`` evenly spaced channels; for ``n = 4`` it is eq. 5 for ``phi`` and equals
eq. 7 for ``kappa = theta / l`` whenever ``l1 + l3 = l2 + l4`` (eq. 7 divides by
``l4 - l2`` and is singular for every pure x-bend, so it is not used). The map is
carried as the *bend vector* ``(bx, by) = theta (cos phi, sin phi)``, which is linear in
the channel lengths and smooth through the straight pose; ``theta``, ``kappa`` and
``phi`` are reported from it (``phi`` wrapped to [0, 2 pi), 0 for a straight segment;
``theta`` and ``kappa`` have a cone at zero bending: differentiate ``bend`` instead).
A module bends away from its longest (pressurised) channel.

Segment transform: eq. 15, the Webster-Jones CC transform bending toward ``phi``, via
:func:`softctl.kinematics.cc_transform`. (Eq. 15 as printed has ``cos phi_i`` in row 3,
column 3; it must be ``cos theta_i``, otherwise the rotation is not orthonormal.)
Dead section: translation ``d_s`` along the local z (eq. 16). Manipulator:
``T = T_1s T_1d T_2s T_2d`` (eq. 17). The inverse of eqs. 8/11/13 (corrected per
MODELS.md) is :func:`cc_inverse`, a numeric helper.

Pressure -> channel elongation (fitted; the paper gives no law)
---------------------------------------------------------------
With ``u_j = P_j / P_REF`` (``P_REF`` = 10 kPa), the strain of channel ``j`` is::

    eps_j = a u_j exp(c u_j) / (1 + s Q),   Q = sum_{j<k} w_jk u_j u_k,
    w_jk = max(0, -cos(phi_j - phi_k)),     l_j = L (1 + eps_j)

* ``a u exp(c u)``: nonlinear per-channel elongation. A thin Ecoflex wall balloons as
  it approaches its limit point, so the strain grows faster than the pressure; the
  exponential is a simple smooth law with that behaviour (analytic at 0, slope ``a``
  there, one coefficient more than a linear law). This is what makes two adjacent
  channels at 9.32 kPa bend *less* than one channel at 10.19 kPa despite the sqrt(2)
  of superposition (adjacent channels are not coupled: at equal pressures two of them
  bend exactly sqrt(2) times one).
* ``1 / (1 + s Q)``: antagonistic stiffening. Pressurising two *opposing* channels
  pre-stretches the whole section (Ecoflex stiffens under stretch, Yeoh model) and
  the module resists bending and elongation more; ``Q`` counts co-pressurised
  opposing pairs (``w = 1`` for opposite channels, 0 for adjacent ones when n = 4;
  ``w = 1/2`` for the 120-deg pairs of a three-channel module, an extrapolation).
  This is what brings Ch1+Ch2+Ch3 down to a quarter of the single-channel bend and
  the all-channel elongation to 14.75 mm.

Strain (not elongation) is fitted so that the law transfers to modules of other
lengths (123 mm and 78 mm in the manipulator); both manipulator modules use the same
coefficients (same channel section and material). The law is smooth at zero pressure,
and ``1 + s Q >= 1`` for the admissible (non-negative) pressures.

Fit (:func:`fit_pressure_law`, scipy ``least_squares`` on the relative residuals of
the seven published points, evaluated with this module's own equations on the
150 mm, four-channel characterisation module, ``b`` = 15.21 mm): the stored
defaults :data:`FIT_GAIN`, :data:`FIT_RATE`, :data:`FIT_STIFFENING` are its result
(start (0.4, 0, 0), bounds >= 0; other starts reach the same minimum). Residuals
(model - published) per point:

==========  ===============  =========  ==========  ===========  ========
source      channels         P [kPa]    published   model        residual
==========  ===============  =========  ==========  ===========  ========
experiment  Ch1              10.19      123.95 deg  125.19 deg   +1.00 %
experiment  Ch1+Ch2          9.32       115.00 deg  114.71 deg   -0.25 %
experiment  Ch1+Ch2+Ch3      9.04       28.91 deg   29.34 deg    +1.50 %
FEM         Ch1              10.19      124.50 deg  125.19 deg   +0.55 %
FEM         Ch1+Ch2          9.32       116.70 deg  114.71 deg   -1.71 %
FEM         Ch1+Ch2+Ch3      9.04       29.36 deg   29.34 deg    -0.06 %
FEM         Ch1..Ch4         10.19 (a)  14.75 mm    14.59 mm     -1.10 %
==========  ===============  =========  ==========  ===========  ========

RMS of the relative residuals 1.05 %, largest 1.71 % (2.0 deg). (a) The paper gives no
pressure for the FEM elongation case; it is taken at 10.19 kPa, the pressure of the
FEM/experiment Ch1 comparison, i.e. the FEM was run to the same top pressure. The
FEM angles are taken at the experiment's pressures of the same case.

What the law cannot represent: hysteresis (the paper pre-cycles three times to
"break" it; loading and unloading curves differ), gravity and payload (the paper's
assumption (c); the characterisation module stood upright), dynamics and
viscoelastic creep, channel-to-channel manufacturing differences, twist, radial
ballooning, the part of the channel lengths that is not constant curvature (the
least-squares map projects it away), and the shape of the bend-pressure curves
between 0 and the maximum points: only the seven end points are published as numbers,
so intermediate pressures are not validated (the law predicts about 8 deg at 5 kPa on
one channel). Above 10.19 kPa it would extrapolate an exponential: the pressure
limit stops there.

Decisions (the paper is silent or ambiguous)
--------------------------------------------
* Channel numbering: the paper gives ``phi_1 = 0, phi_2 = 90, phi_3 = 180, phi_4 = 270`` deg
  (section 2.2, the sentence after eq. 2, with Fig. 5(c)) but not the sense in which they
  are counted. Decision: counter-clockwise about +z (z along the module from base to tip,
  right-handed), the sense in which eq. 15 rotates the bending plane by ``phi`` about Z;
  so Ch1 is on +x and Ch2 on +y. Pressure column ``j`` (0-based) is Ch ``j + 1``; people see
  ch1..ch4 (``m1.ch1`` .. for the manipulator). A rig numbered the other way round is a
  channel map away (:mod:`softctl.hardware.wiring`: Ch2 and Ch4 swapped).
* Channels of the manipulator: the paper says "eight independent channels", the gripper
  is driven "through a single channel", and the pick-and-place sequence uses Ch4 of
  module 1 and Ch1 of module 2. Hence 4 + 3 + 1: module 1 (123 mm) has four channels,
  module 2 (78 mm) three at 120 deg, the eighth input is the gripper (module 2's
  channel count is inferred from that count; the paper describes only the
  four-channel module). Input order:
  ``m1.ch1 .. m1.ch4, m2.ch1 .. m2.ch3, gripper``. ``channels_2 = 4`` gives the
  4 + 4 + gripper variant (nine inputs) with the same equations.
* Channel distance ``b``: from the section of section 2.1 (47 mm wide, 3 mm walls),
  :func:`channel_geometry`: semicircular channels, flat side toward the central
  cavity, arc touching the 3 mm outer wall, 3 mm septum between neighbouring channels;
  ``b`` is the distance of the channel-section centroid (where the resultant of the
  pressure on the end cap acts), 15.21 mm. Module 2 uses the same ``b``.
* Module lengths 123 and 78 mm are the bending (channelled) arc lengths at zero
  pressure. Dead sections: 10 mm each, the two 5 mm cast covers (section 2.3) bonded
  together: module 1's top cover + module 2's bottom cover, and module 2's top cover +
  the gripper's base (taken as 5 mm as well). The base frame sits at the start of
  module 1's bending section (its bottom cover is in the mount).
* Gripper: three fingers 65 mm long at 120 deg, one channel; it does not move the
  chain. Outputs ``gripper_closure = P_g / grip_close_pressure`` (smooth, >= 1 means
  closed) and ``grasp_point``, the point on the tip axis ``grasp_offset`` beyond the
  palm (half a finger length, 32.5 mm: where a held object's centre sits). The paper
  gives no gripper pressure; ``grip_close_pressure`` = 8 kPa is an assumption to be set
  from the rig.
* Pressure limits: 0 .. 10.19 kPa on every channel (gripper included): the paper's
  highest applied pressure; beyond it the law is unvalidated and the thin walls risk
  rupture. No vacuum (a vacuum collapses the channels, outside this model).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import GeometryError, InputError, LimitError
from .base import ArmModel, Params, as_batch, param, require_finite, require_order, require_positive

#: Reference pressure of the law's normalised pressure ``u = P / P_REF`` (Pa).
P_REF = 10e3

# Result of fit_pressure_law() on CHARACTERISATION (see module docstring); the tests re-run the fit.
FIT_GAIN = 0.00766796382334
FIT_RATE = 3.96268621855
FIT_STIFFENING = 1.71263947264

#: Bending angle (rad) below which a segment is reported straight (``phi = 0``).
STRAIGHT_THETA = 1e-12

#: Highest pressure the paper applied (Ch1 characterisation), Pa.
P_MAX_CHARACTERISED = 10.19e3


# --- geometry --------------------------------------------------------------------------

@dataclass(frozen=True)
class ChannelGeometry:
    """Cross-section of a four-channel module (m, m^2), see :func:`channel_geometry`.

    Attributes
    ----------
    offset : distance ``b`` of the channel-section centroid from the axis (m)
    radius : semicircle radius of one channel (m)
    flat_distance : distance of the channel's flat side from the axis (m)
    area : channel cross-section (m^2)
    cavity_half_width : half width of the square central cavity (m)
    """

    offset: float
    radius: float
    flat_distance: float
    area: float
    cavity_half_width: float


def channel_geometry(width: float = 0.047, wall: float = 0.003) -> ChannelGeometry:
    """Channel layout of the module's section from its width and wall thickness.

    Four semicircular channels (radius ``rho``), flat side toward the axis at distance
    ``d``, arc reaching the outer wall: ``d + rho = width/2 - wall``; neighbouring
    channels' closest corners ``(d, rho)`` and ``(rho, d)`` are ``wall`` apart:
    ``sqrt(2) (d - rho) = wall``. The channel centroid lies ``4 rho / (3 pi)`` beyond the
    flat side, so ``b = d + 4 rho / (3 pi)``. Defaults (47 mm, 3 mm, section 2.1)
    give ``b`` = 15.21 mm, ``rho`` = 9.19 mm, a central cavity 16.6 mm wide.
    """
    require_positive("width", width, "m")
    require_positive("wall", wall, "m")
    free = width / 2 - wall
    d = 0.5 * (free + wall / math.sqrt(2.0))
    rho = 0.5 * (free - wall / math.sqrt(2.0))
    if rho <= 0 or d - wall <= 0:
        raise GeometryError(f"width = {width!r} m is too small for walls of {wall!r} m")
    return ChannelGeometry(offset=d + 4 * rho / (3 * math.pi), radius=rho, flat_distance=d,
                           area=0.5 * math.pi * rho * rho, cavity_half_width=d - wall)


DEFAULT_OFFSET = channel_geometry().offset

#: Density of Ecoflex 00-50, kg/m^3 (Smooth-On technical bulletin: specific gravity 1.07).
ECOFLEX_DENSITY = 1070.0


def section_area(width: float = 0.047, wall: float = 0.003) -> float:
    """Rubber area (m^2) of the module's section: the ``width`` disc less the four channels
    and the square central cavity of :func:`channel_geometry` (9.28e-4 m^2 for 47 mm / 3 mm)."""
    g = channel_geometry(width, wall)
    return math.pi * width * width / 4 - 4 * g.area - (2 * g.cavity_half_width) ** 2


#: Channel cross-section of the paper's section (semicircle of radius 9.19 mm), m^2.
DEFAULT_CHANNEL_AREA = channel_geometry().area
#: Mass per length of the cast body, kg/m: Ecoflex 00-50 times :func:`section_area` (0.99 kg/m).
DEFAULT_LINEAR_DENSITY = ECOFLEX_DENSITY * section_area()


def _snap(v: float) -> float:
    half = round(2 * v) / 2
    return half if abs(v - half) < 1e-14 else v


def channel_directions(n: int) -> list[tuple[float, float]]:
    """``(cos phi_j, sin phi_j)`` of the channels, exact where the value is 0, +-1/2 or +-1.

    Channels ``j`` and ``n - j`` get mirror-image sines, so that ``sum cos = sum sin = 0``
    holds exactly in floating point and equal channel lengths give an exactly zero bend.
    """
    out = []
    for j in range(n):
        a = 2 * math.pi * min(j, n - j) / n
        sign = 1.0 if j <= n - j else -1.0
        out.append((_snap(math.cos(a)), _snap(sign * math.sin(a))))
    return out


def antagonism_weights(n: int) -> list[tuple[int, int, float]]:
    """Pairs ``(j, k, w_jk)`` (0-based, j < k) with ``w_jk = max(0, -cos(phi_j - phi_k)) > 0``."""
    d = channel_directions(n)
    out = []
    for j in range(n):
        for k in range(j + 1, n):
            w = _snap(max(0.0, -(d[j][0] * d[k][0] + d[j][1] * d[k][1])))
            if w > 0:
                out.append((j, k, w))
    return out


# --- the equations, written once -----------------------------------------------------

def channel_strains(ops, pressures, gain, rate, stiffening):
    """Channel strains ``eps_j`` (-) of one module for pressures ``P_j`` (Pa): the fitted law.

    ``eps_j = a u_j exp(c u_j) / (1 + s Q)`` with ``u = P / P_REF`` and ``Q`` the weighted
    sum of opposing-pair products (module docstring).
    """
    u = [pj / P_REF for pj in pressures]
    stiff = law_stiffening(u, stiffening)
    return [gain * uj * ops.exp(rate * uj) / stiff for uj in u]


def law_stiffening(u, stiffening):
    """The law's antagonistic stiffening ``1 + s Q`` for normalised pressures ``u = P / P_REF``."""
    q = 0.0
    for j, k, w in antagonism_weights(len(u)):
        q = q + w * u[j] * u[k]
    return 1 + stiffening * q


def channel_axial_stiffness(pressures, p):
    """Axial stiffness ``EA`` (N) of one channel's share of the section, from the fitted law.

    The law says what strain a channel pressure causes: the end-cap force ``P A_ch`` of
    channel ``j`` strains it by ``a u_j exp(c u_j) / (1 + s Q)``. Read as elasticity at small
    pressure (``exp(c u) -> 1``; the ballooning factor is the pressure's own action, the
    end cap growing as the wall balloons, not a property of the section), a force ``f`` on
    the channel strains it by ``f a / (A_ch P_REF (1 + s Q))``, so
    ``EA_ch = A_ch P_REF (1 + s Q) / a``: antagonistic pre-stretch stiffens the module
    against external loads exactly as the law says it stiffens it against its own
    pressures. Through the least-squares CC map this gives the module the axial stiffness
    ``n EA_ch / l`` (N/m) and the bending stiffness ``n b^2 EA_ch / (2 l)`` (N m/rad).
    ``A_ch`` is ``p.channel_area`` (semicircular channel of :func:`channel_geometry`).
    """
    stiff = law_stiffening([pj / P_REF for pj in pressures], p.stiffening)
    return p.channel_area * P_REF * stiff / p.elong_gain


def cc_from_channels(ops, lengths, offset):
    """Least-squares CC map: channel arc lengths (m) -> ``(l, bx, by)`` (m, rad, rad)."""
    n = len(lengths)
    dirs = channel_directions(n)
    cx = sum(lj * c for lj, (c, _) in zip(lengths, dirs) if c != 0.0)
    cy = sum(lj * s for lj, (_, s) in zip(lengths, dirs) if s != 0.0)
    scale = -2.0 / (n * offset)
    return sum(lengths) / n, scale * cx, scale * cy


def arc_parameters(ops, length, bx, by):
    """``(theta, kappa, phi)`` of a segment from its length and bend vector.

    ``phi`` in [0, 2 pi), 0 for a straight segment (``theta`` below :data:`STRAIGHT_THETA`,
    where the direction is rounding noise); ``theta`` and ``kappa`` are not
    differentiable at zero bending (use the bend vector there).
    """
    y = bx * bx + by * by
    theta = ops.sqrt(y)
    phi = ops.atan2(by, bx)
    phi = ops.if_else(phi < 0, phi + 2 * math.pi, phi)
    phi = ops.if_else(phi >= 2 * math.pi, phi - 2 * math.pi, phi)
    phi = ops.if_else(y > STRAIGHT_THETA ** 2, phi, 0.0)
    return theta, theta / length, phi


def dead_transform(d):
    """Eq. 16: translation ``d`` (m) along the local z."""
    r, _ = kin.identity()
    return r, [0.0, 0.0, d]


def chain_transforms(ops, segments):
    """Eq. 17: frames along the chain ``T_1s T_1d T_2s T_2d ...``.

    ``segments``: list of ``(length, bx, by, dead)``. Returns the list of ``(R, p)``
    after each bending section and after each dead section (base frame), in order.
    """
    frame = kin.identity()
    frames = []
    for length, bx, by, dead in segments:
        frame = kin.compose(frame, kin.cc_transform(ops, length, bx, by))
        frames.append(frame)
        frame = kin.compose(frame, dead_transform(dead))
        frames.append(frame)
    return frames


def module_state(ops, pressures, length, offset, gain, rate, stiffening, load_strains=None):
    """One module: pressures (Pa) -> channel lengths (m), ``l`` (m), bend ``(bx, by)`` (rad).

    ``load_strains``: extra strain of each channel from an external load (chains with
    gravity, :func:`channel_axial_stiffness`), added to the law's strains; None: no load.
    """
    eps = channel_strains(ops, pressures, gain, rate, stiffening)
    if load_strains is not None:
        eps = [e + x for e, x in zip(eps, load_strains)]
    lengths = [length * (1 + e) for e in eps]
    l, bx, by = cc_from_channels(ops, lengths, offset)
    return lengths, l, bx, by


def module_equations(ops, pressures, p, load_strains=None):
    """Single module (the characterisation module by default). Returns a dict of outputs.

    Outputs: ``channel_lengths`` (m), ``length`` (m), ``bend`` [bx, by] (rad), ``theta``
    (rad), ``kappa`` (1/m), ``phi`` (rad), ``tip`` [x, y, z] (m), ``rotation`` (3x3).
    ``load_strains`` (one per channel, -): see :func:`module_state` (chains only).
    """
    lengths, l, bx, by = module_state(ops, pressures, p.length, p.offset,
                                      p.elong_gain, p.elong_rate, p.stiffening, load_strains)
    theta, kappa, phi = arc_parameters(ops, l, bx, by)
    rot, tip = kin.cc_transform(ops, l, bx, by)
    return {"channel_lengths": lengths, "length": l, "bend": [bx, by], "theta": theta,
            "kappa": kappa, "phi": phi, "tip": tip, "rotation": rot}


def manipulator_equations(ops, pressures, p):
    """The two-module manipulator with gripper (eq. 17). Returns a dict of outputs.

    ``pressures``: ``channels_1 + channels_2 + 1`` scalar-likes (Pa), the last the gripper.
    Outputs: ``channel_lengths`` (m, all bending channels), ``lengths`` [l1, l2] (m),
    ``bend`` [[bx1, by1], [bx2, by2]] (rad), ``theta``, ``kappa``, ``phi`` (per module),
    ``joints`` (ends of bending section 1, dead section 1, bending section 2, dead
    section 2; m, base frame), ``tip`` (= last joint), ``rotation`` (tip frame, 3x3),
    ``grasp_point`` (m), ``gripper_closure`` (-).
    """
    n1, n2 = p.channels_1, p.channels_2
    groups = [(pressures[:n1], p.length_1, p.offset_1, p.dead_1),
              (pressures[n1:n1 + n2], p.length_2, p.offset_2, p.dead_2)]
    all_lengths, ls, bends, thetas, kappas, phis, segs = [], [], [], [], [], [], []
    for pr, length, offset, dead in groups:
        lengths, l, bx, by = module_state(ops, pr, length, offset,
                                          p.elong_gain, p.elong_rate, p.stiffening)
        theta, kappa, phi = arc_parameters(ops, l, bx, by)
        all_lengths += lengths
        ls.append(l)
        bends.append([bx, by])
        thetas.append(theta)
        kappas.append(kappa)
        phis.append(phi)
        segs.append((l, bx, by, dead))
    frames = chain_transforms(ops, segs)
    rot, tip = frames[-1]
    axis = [rot[0][2], rot[1][2], rot[2][2]]
    grasp = [tip[i] + p.grasp_offset * axis[i] for i in range(3)]
    return {"channel_lengths": all_lengths, "lengths": ls, "bend": bends, "theta": thetas,
            "kappa": kappas, "phi": phis, "joints": [f[1] for f in frames], "tip": tip,
            "rotation": rot, "grasp_point": grasp,
            "gripper_closure": pressures[n1 + n2] / p.grip_close_pressure}


# --- inverse of eqs. 8/11/13 -------------------------------------------------------------

@dataclass(frozen=True)
class CCInverse:
    """Arc parameters of a CC segment recovered from its tip (arrays, shape of the input batch).

    Attributes
    ----------
    kappa : curvature (1/m), eq. 11
    theta : bending angle (rad), eq. 13 corrected
    phi : bending-plane angle (rad) in [0, 2 pi), eq. 9 (0 when straight)
    length : arc length theta / kappa (m; z when straight)
    """

    kappa: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    length: np.ndarray


def cc_inverse(tip) -> CCInverse:
    """Tip (m) of a CC segment from the base frame -> its arc parameters (numeric helper).

    Eqs. 11, 13 (corrected per MODELS.md: the paper prints ``cos`` for ``arccos``)::

        kappa = 2 rho / (rho^2 + z^2),    theta = arccos(1 - kappa rho),    rho = hypot(x, y)

    ``arccos(1 - v)`` is evaluated as ``2 arcsin(sqrt(v/2))`` (the same function,
    accurate near zero bending), and the branch beyond 180 deg, which eq. 13 leaves
    out, is chosen by the sign of ``z = sin(theta)/kappa``: ``theta = 2 pi - arccos(...)``
    for ``z < 0``. Valid for ``0 <= theta < 2 pi``.

    Parameters
    ----------
    tip : array (3,) or (batch, 3), m
    """
    t = np.asarray(tip, dtype=float)
    if t.shape[-1:] != (3,) or t.ndim > 2:
        raise InputError(f"tip must have shape (3,) or (batch, 3); got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise InputError("tip contains NaN or inf")
    x, y, z = t[..., 0], t[..., 1], t[..., 2]
    rho = np.hypot(x, y)
    r2 = rho * rho + z * z
    if np.any(r2 == 0):
        raise InputError("tip at the base origin has no CC segment")
    kappa = 2 * rho / r2
    v = np.clip(kappa * rho, 0.0, 2.0)
    theta = 2 * np.arcsin(np.sqrt(v / 2))
    theta = np.where(z < 0, 2 * np.pi - theta, theta)
    phi = np.mod(np.arctan2(y, x), 2 * np.pi)
    straight = rho == 0
    kap_safe = np.where(straight, 1.0, kappa)
    length = np.where(straight, z, theta / kap_safe)
    return CCInverse(kappa=kappa, theta=theta, phi=np.where(straight, 0.0, phi), length=length)


# --- parameters ---------------------------------------------------------------------------

def _check_law(p):
    require_positive("elong_gain", p.elong_gain, "-")
    for name in ("elong_rate", "stiffening"):
        require_finite(name, getattr(p, name))
        if getattr(p, name) < 0:
            raise GeometryError(f"{name} = {getattr(p, name)!r} must be >= 0")


def _check_limits(p_min, p_max):
    require_order("p_min", p_min, "p_max", p_max)
    if p_min < 0:
        raise GeometryError(
            f"p_min = {p_min!r} Pa must be >= 0: the channels collapse under vacuum and the "
            "fitted law is only defined for non-negative gauge pressures")


#: most channels a module takes: the published module has 4 (paper 001); the bound keeps what
#: scales with the count (pressure vectors, the MPC's QP, every message naming Ch1 .. ChN)
#: bounded, as :data:`softctl.models.extensa.MAX_BELLOWS` does for the bellows arm
MAX_CHANNELS = 64


def _check_channels(name, n):
    if isinstance(n, bool) or not isinstance(n, int) or n < 3:
        raise GeometryError(
            f"{name} = {n!r} must be an integer >= 3 (the least-squares CC map needs at "
            "least three evenly spaced channels)")
    if n > MAX_CHANNELS:
        raise GeometryError(f"{name} = {n} is above the limit {MAX_CHANNELS} of the model (the published module "
                            "has 4 channels)")


@dataclass(frozen=True)
class ModuleParams(Params):
    """One multi-DOF module (defaults: the 150 mm characterisation module of 001). SI units."""

    n_channels: int = param(4, "-", f"channels, evenly spaced, Ch1 on +x (3..{MAX_CHANNELS})")
    length: float = param(0.150, "m", "bending arc length at zero pressure")
    offset: float = param(DEFAULT_OFFSET, "m", "channel distance b from the axis (centroid)")
    elong_gain: float = param(FIT_GAIN, "-", "law: strain slope a at zero pressure (per u = P/10 kPa)")
    elong_rate: float = param(FIT_RATE, "-", "law: ballooning rate c of the exponential")
    stiffening: float = param(FIT_STIFFENING, "-", "law: antagonistic stiffening s")
    p_min: float = param(0.0, "Pa", "lowest gauge pressure of every channel")
    p_max: float = param(P_MAX_CHARACTERISED, "Pa", "highest gauge pressure of every channel")
    channel_area: float = param(DEFAULT_CHANNEL_AREA, "m^2", "channel cross-section A_ch (stiffness "
                                "under external loads: chains with gravity)")
    linear_density: float = param(DEFAULT_LINEAR_DENSITY, "kg/m", "mass per length of the cast body "
                                  "(Ecoflex 00-50 section; chains with gravity)")

    def __post_init__(self):
        _check_channels("n_channels", self.n_channels)
        require_positive("length", self.length, "m")
        require_positive("offset", self.offset, "m")
        _check_law(self)
        _check_limits(self.p_min, self.p_max)
        require_positive("channel_area", self.channel_area, "m^2")
        require_finite("linear_density", self.linear_density)
        if self.linear_density < 0:
            raise GeometryError(f"linear_density = {self.linear_density!r} kg/m must be >= 0")


@dataclass(frozen=True)
class ManipulatorParams(Params):
    """The two-module manipulator with a three-finger gripper (defaults: 001). SI units."""

    channels_1: int = param(4, "-", "channels of module 1 (base)")
    channels_2: int = param(3, "-", "channels of module 2 (the gripper is the input after them)")
    length_1: float = param(0.123, "m", "bending arc length of module 1 at zero pressure")
    length_2: float = param(0.078, "m", "bending arc length of module 2 at zero pressure")
    dead_1: float = param(0.010, "m", "dead section after module 1 (two bonded 5 mm covers)")
    dead_2: float = param(0.010, "m", "dead section after module 2 (cover + gripper base)")
    offset_1: float = param(DEFAULT_OFFSET, "m", "channel distance b of module 1")
    offset_2: float = param(DEFAULT_OFFSET, "m", "channel distance b of module 2")
    elong_gain: float = param(FIT_GAIN, "-", "law: strain slope a at zero pressure (per u = P/10 kPa)")
    elong_rate: float = param(FIT_RATE, "-", "law: ballooning rate c of the exponential")
    stiffening: float = param(FIT_STIFFENING, "-", "law: antagonistic stiffening s")
    p_min: float = param(0.0, "Pa", "lowest gauge pressure of every bending channel")
    p_max: float = param(P_MAX_CHARACTERISED, "Pa", "highest gauge pressure of every bending channel")
    gripper_p_max: float = param(P_MAX_CHARACTERISED, "Pa", "highest gripper pressure")
    grip_close_pressure: float = param(8e3, "Pa", "gripper pressure at which the fingers are closed (assumed)")
    grasp_offset: float = param(0.0325, "m", "grasp point beyond the palm along the tip axis")
    finger_length: float = param(0.065, "m", "finger length (drawing only)")

    def __post_init__(self):
        _check_channels("channels_1", self.channels_1)
        _check_channels("channels_2", self.channels_2)
        for name in ("length_1", "length_2", "offset_1", "offset_2", "grip_close_pressure",
                     "finger_length"):
            require_positive(name, getattr(self, name))
        for name in ("dead_1", "dead_2", "grasp_offset"):
            require_finite(name, getattr(self, name))
            if getattr(self, name) < 0:
                raise GeometryError(f"{name} = {getattr(self, name)!r} m must be >= 0")
        _check_law(self)
        _check_limits(self.p_min, self.p_max)
        require_order("p_min", self.p_min, "gripper_p_max", self.gripper_p_max)


# --- results ------------------------------------------------------------------------------

def _segment_dicts(lengths, kappa, phi, theta, bend, channel_lengths, splits):
    out = []
    start = 0
    for i, n in enumerate(splits):
        out.append({"length": float(lengths[i]), "kappa": float(kappa[i]), "phi": float(phi[i]),
                    "theta": float(theta[i]), "bend": [float(v) + 0.0 for v in bend[i]],
                    "channel_lengths": [float(v) for v in channel_lengths[start:start + n]]})
        start += n
    return out


@dataclass(frozen=True)
class ManipulatorPose:
    """Pose of the manipulator (or of one module) for a batch of pressure rows.

    Every array has a leading batch axis ``B``; ``M`` is the number of modules.

    Attributes
    ----------
    pressures : (B, n_inputs) Pa
    tip : (B, 3) m, end of the chain (eq. 17), base frame
    rotation : (B, 3, 3) tip frame orientation
    lengths, theta, kappa, phi : (B, M) m, rad, 1/m, rad (phi in [0, 2 pi))
    bend : (B, M, 2) rad, bend vectors theta (cos phi, sin phi)
    channel_lengths : (B, sum of channels) m
    joints : (B, 2M, 3) m, ends of every bending and dead section ((B, 1, 3) for one module)
    grasp_point : (B, 3) m, or None for a single module
    gripper_pressure, gripper_closure : (B,) Pa, -; None for a single module
    backbone : (B, K, 3) m, points along the chain (base first), for plots
    splits : channels per module
    """

    pressures: np.ndarray
    tip: np.ndarray
    rotation: np.ndarray
    lengths: np.ndarray
    theta: np.ndarray
    kappa: np.ndarray
    phi: np.ndarray
    bend: np.ndarray
    channel_lengths: np.ndarray
    joints: np.ndarray
    backbone: np.ndarray
    splits: tuple
    grasp_point: np.ndarray | None = None
    gripper_pressure: np.ndarray | None = None
    gripper_closure: np.ndarray | None = None
    finger_length: float = field(default=0.065)

    @property
    def gripper_closed(self) -> np.ndarray | None:
        """(B,) bool, gripper pressure at or above the closing pressure."""
        return None if self.gripper_closure is None else self.gripper_closure >= 1.0

    def as_dicts(self) -> list[dict]:
        """JSON-ready records (the ``softctl pose --json`` format), one per row."""
        recs = []
        for b in range(self.tip.shape[0]):
            r = {"tip": [float(v) + 0.0 for v in self.tip[b]],
                 "segments": _segment_dicts(self.lengths[b], self.kappa[b], self.phi[b],
                                            self.theta[b], self.bend[b], self.channel_lengths[b],
                                            self.splits)}
            if self.grasp_point is not None:
                r["grasp_point"] = [float(v) for v in self.grasp_point[b]]
                r["gripper_pressure"] = float(self.gripper_pressure[b])
                r["gripper_closure"] = float(self.gripper_closure[b])
                r["gripper_closed"] = bool(self.gripper_closed[b])
            recs.append(r)
        return recs

    def plot(self, path=None, labels=None, title: str | None = None):
        """Backbones in a 3-D view and the x-z / y-z side views (mm); gripper fingers sketched.

        The fingers are drawn straight from the palm, splayed 25 deg when open and
        converging when closed (illustration only: the model has no finger kinematics).
        Returns the figure; writes it to ``path`` if given.
        """
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from matplotlib.lines import Line2D

        from ..workspace import _ZOOM_3D, _uncrowd_3d_ticks

        fig = plt.figure(figsize=(15, 5.5), layout="constrained")
        ax3 = fig.add_subplot(1, 3, 1, projection="3d")
        axes2 = [fig.add_subplot(1, 3, 2), fig.add_subplot(1, 3, 3)]
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for b in range(self.tip.shape[0]):
            c = colors[b % len(colors)]
            bb = self.backbone[b] * 1e3
            lab = labels[b] if labels is not None else f"pose {b}"
            ax3.plot(bb[:, 0], bb[:, 1], bb[:, 2], color=c, lw=2, label=lab)
            j = self.joints[b] * 1e3
            ax3.scatter(j[:, 0], j[:, 1], j[:, 2], color=c, s=12)
            fingers = self._fingers(b)
            for ax, (i0, i1) in zip(axes2, ((0, 2), (1, 2))):
                ax.plot(bb[:, i0], bb[:, i1], color=c, lw=2, label=lab)
                ax.plot(j[:, i0], j[:, i1], "o", color=c, ms=3)
                for f in fingers:
                    ax.plot(f[:, i0], f[:, i1], color=c, lw=1)
            for f in fingers:
                ax3.plot(f[:, 0], f[:, 1], f[:, 2], color=c, lw=1)
        ax3.set_xlabel("x [mm]"); ax3.set_ylabel("y [mm]"); ax3.set_zlabel("z [mm]")
        ax3.set_title("3-D view")
        pts = self.backbone.reshape(-1, 3) * 1e3
        span = np.maximum(np.ptp(pts, axis=0), 1.0)
        ax3.set_box_aspect(tuple(span / span.max()), zoom=_ZOOM_3D)     # its labels inside its axes
        for ax, (a, bname) in zip(axes2, (("x", "z"), ("y", "z"))):
            ax.set_xlabel(f"{a} [mm]"); ax.set_ylabel(f"{bname} [mm]")
            ax.set_title(f"side view, {a}-{bname} plane")
            ax.set_aspect("equal"); ax.grid(True, alpha=0.3)
        axes2[0].legend(loc="best", fontsize=8, title="pose (colour)", title_fontsize=8)
        # the right panel's key: what the marks are (the colours are the middle panel's poses)
        key = [Line2D([], [], color="0.3", lw=2), Line2D([], [], color="0.3", ls="", marker="o", ms=3)]
        names = ["backbone", "section ends"]
        if self.gripper_closure is not None:
            key.append(Line2D([], [], color="0.3", lw=1))
            names.append("gripper fingers (sketch)")
        axes2[1].legend(key, names, loc="best", fontsize=8)
        fig.suptitle(title or "multi-DOF manipulator backbones (eq. 17)")
        _uncrowd_3d_ticks(fig, ax3)
        if path is not None:
            fig.savefig(path, dpi=120)
            plt.close(fig)
        return fig

    def _fingers(self, b):
        if self.gripper_closure is None:
            return []
        closure = float(np.clip(self.gripper_closure[b], 0.0, 1.0))
        tilt = math.radians(25.0 - 40.0 * closure)
        rot, tip = self.rotation[b], self.tip[b]
        out = []
        for k in range(3):
            psi = 2 * math.pi * k / 3
            radial = np.array([math.cos(psi), math.sin(psi), 0.0])
            base = tip + rot @ (0.012 * radial)
            direction = rot @ (math.sin(tilt) * radial + np.array([0.0, 0.0, math.cos(tilt)]))
            out.append(np.stack([base, base + self.finger_length * direction]) * 1e3)
        return out


# --- models ---------------------------------------------------------------------------------

def _check_named_limits(arr, lo, hi, names):
    bad = (arr < lo - 1e-9) | (arr > hi + 1e-9)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        v = arr[r, c]
        row = f" (row {r})" if arr.shape[0] > 1 else ""
        raise LimitError(
            f"pressure {names[c]} = {v:.6g} Pa{row} is outside the limits "
            f"[{lo[c]:.6g}, {hi[c]:.6g}] Pa")


def _backbone(segments, points: int) -> np.ndarray:
    """Backbone points (B, K, 3) m along the chain, from per-row ``(l, bx, by, dead)`` arrays."""
    ops = NUMPY
    pts = [np.zeros((segments[0][0].shape[0], 3))]
    for i, (l, bx, by, _) in enumerate(segments):
        before = list(segments[:i])
        for f in np.linspace(0.0, 1.0, points)[1:]:
            # a CC arc cut at fraction f is the CC segment of length f l and bend f (bx, by)
            frames = chain_transforms(ops, before + [(f * l, f * bx, f * by, 0.0)])
            pts.append(np.stack(frames[-2][1], axis=1))
        frames = chain_transforms(ops, segments[:i + 1])
        pts.append(np.stack(frames[-1][1], axis=1))
    return np.stack(pts, axis=1)


class Module(ArmModel):
    """Multi-DOF silicone module (001): n channels, least-squares CC map, fitted pressure law."""

    name = "module"

    @classmethod
    def default_params(cls):
        return ModuleParams()

    @property
    def n_inputs(self) -> int:
        return self.params.n_channels

    @property
    def input_names(self) -> list[str]:
        return [f"ch{j + 1}" for j in range(self.n_inputs)]

    def equations(self, ops, pressures, p):
        return module_equations(ops, pressures, p)

    def evaluate(self, pressures, check_pressures: bool = True, backbone_points: int = 15):
        """Pose for pressures (n,) or (batch, n), Pa gauge; see :class:`ManipulatorPose`.

        Pressures outside ``[p_min, p_max]`` raise :class:`~softctl.errors.LimitError`
        (unless ``check_pressures=False``).
        """
        arr, _ = as_batch(pressures, self.n_inputs)
        if check_pressures:
            _check_named_limits(arr, *self.pressure_limits(), self.input_names)
        r = self.raw(arr)
        seg = [(r["length"], r["bend"][:, 0], r["bend"][:, 1], np.zeros(arr.shape[0]))]
        return ManipulatorPose(
            pressures=arr, tip=r["tip"], rotation=r["rotation"], lengths=r["length"][:, None],
            theta=r["theta"][:, None], kappa=r["kappa"][:, None], phi=r["phi"][:, None],
            bend=r["bend"][:, None, :], channel_lengths=r["channel_lengths"],
            joints=r["tip"][:, None, :], backbone=_backbone(seg, backbone_points),
            splits=(self.n_inputs,))

    def pose_records(self, pressures):
        """JSON-ready dicts, one per pressure row: ``tip`` and one entry in ``segments``."""
        return self.evaluate(pressures).as_dicts()


class Manipulator(ArmModel):
    """Two multi-DOF modules and a three-finger gripper (001, eq. 17), 4 + 3 + 1 channels."""

    name = "manipulator"

    @classmethod
    def default_params(cls):
        return ManipulatorParams()

    @property
    def n_inputs(self) -> int:
        return self.params.channels_1 + self.params.channels_2 + 1

    @property
    def input_names(self) -> list[str]:
        p = self.params
        return ([f"m1.ch{j + 1}" for j in range(p.channels_1)]
                + [f"m2.ch{j + 1}" for j in range(p.channels_2)] + ["gripper"])

    @property
    def gripper_index(self) -> int:
        """Column of the gripper pressure in the input vector."""
        return self.n_inputs - 1

    def pressure_limits(self):
        p = self.params
        lo = np.full(self.n_inputs, p.p_min)
        hi = np.full(self.n_inputs, p.p_max)
        hi[-1] = p.gripper_p_max
        return lo, hi

    def equations(self, ops, pressures, p):
        return manipulator_equations(ops, pressures, p)

    def evaluate(self, pressures, check_pressures: bool = True,
                 backbone_points: int = 15) -> ManipulatorPose:
        """Pose for pressures (n_inputs,) or (batch, n_inputs), Pa gauge.

        Pressures outside the limits raise :class:`~softctl.errors.LimitError` naming the
        channel (unless ``check_pressures=False``). Always returns batched arrays.
        """
        arr, _ = as_batch(pressures, self.n_inputs)
        if check_pressures:
            _check_named_limits(arr, *self.pressure_limits(), self.input_names)
        r = self.raw(arr)
        p = self.params
        batch = arr.shape[0]
        segs = [(r["lengths"][:, i], r["bend"][:, i, 0], r["bend"][:, i, 1],
                 np.full(batch, d)) for i, d in enumerate((p.dead_1, p.dead_2))]
        return ManipulatorPose(
            pressures=arr, tip=r["tip"], rotation=r["rotation"], lengths=r["lengths"],
            theta=r["theta"], kappa=r["kappa"], phi=r["phi"], bend=r["bend"],
            channel_lengths=r["channel_lengths"], joints=r["joints"],
            backbone=_backbone(segs, backbone_points), splits=(p.channels_1, p.channels_2),
            grasp_point=r["grasp_point"], gripper_pressure=arr[:, -1],
            gripper_closure=r["gripper_closure"], finger_length=p.finger_length)

    def pose_records(self, pressures):
        """JSON-ready dicts per pressure row: ``tip``, ``segments`` (length, kappa, phi, theta,
        bend, channel_lengths), ``grasp_point``, ``gripper_pressure``, ``gripper_closure``,
        ``gripper_closed``."""
        return self.evaluate(pressures).as_dicts()


# --- the fit of the pressure law -----------------------------------------------------------

@dataclass(frozen=True)
class CharacterisationPoint:
    """A published point of 001: ``channels`` (1-based) at ``pressure`` (Pa) gave ``value``.

    ``quantity`` is ``"bend"`` (rad, bending angle theta) or ``"elongation"`` (m, change of
    the module length).
    """

    source: str
    channels: tuple
    pressure: float
    quantity: str
    value: float


CHARACTERISATION = (
    CharacterisationPoint("experiment", (1,), 10.19e3, "bend", math.radians(123.95)),
    CharacterisationPoint("experiment", (1, 2), 9.32e3, "bend", math.radians(115.0)),
    CharacterisationPoint("experiment", (1, 2, 3), 9.04e3, "bend", math.radians(28.91)),
    CharacterisationPoint("FEM", (1,), 10.19e3, "bend", math.radians(124.5)),
    CharacterisationPoint("FEM", (1, 2), 9.32e3, "bend", math.radians(116.7)),
    CharacterisationPoint("FEM", (1, 2, 3), 9.04e3, "bend", math.radians(29.36)),
    CharacterisationPoint("FEM", (1, 2, 3, 4), 10.19e3, "elongation", 14.75e-3),
)

#: Start of the fit: a linear law with no stiffening.
FIT_START = (0.4, 0.0, 0.0)


@dataclass(frozen=True)
class PointResidual:
    """One characterisation point against the model: ``model`` and ``published`` in the
    point's unit (rad or m), ``relative = model / published - 1``."""

    point: CharacterisationPoint
    model: float
    relative: float

    @property
    def absolute(self) -> float:
        return self.model - self.point.value


@dataclass(frozen=True)
class PressureLawFit:
    """Result of :func:`fit_pressure_law`: coefficients ``(a, c, s)`` and residuals per point."""

    gain: float
    rate: float
    stiffening: float
    residuals: tuple
    success: bool
    message: str

    @property
    def rms_relative(self) -> float:
        return float(np.sqrt(np.mean([r.relative ** 2 for r in self.residuals])))

    @property
    def max_relative(self) -> float:
        return float(max(abs(r.relative) for r in self.residuals))

    def table(self) -> str:
        """The residual table as text (deg and mm)."""
        rows = []
        for r in self.residuals:
            pt = r.point
            f, unit = (math.degrees, "deg") if pt.quantity == "bend" else (lambda v: v * 1e3, "mm")
            rows.append(f"{pt.source:<10s} {'+'.join(f'Ch{c}' for c in pt.channels):<16s} "
                        f"{pt.pressure / 1e3:6.2f} kPa  {f(pt.value):8.2f} {unit}  "
                        f"{f(r.model):8.2f} {unit}  {100 * r.relative:+6.2f} %")
        return "\n".join(rows)


def law_predictions(gain, rate, stiffening, points=CHARACTERISATION,
                    params: ModuleParams | None = None) -> np.ndarray:
    """Model values (rad or m) of the characterisation ``points`` for law coefficients.

    Evaluated with :func:`module_equations` on ``params`` (default: the 150 mm
    four-channel characterisation module).
    """
    model = Module(params if params is not None else ModuleParams())
    n = model.n_inputs
    P = np.zeros((len(points), n))
    for i, pt in enumerate(points):
        for c in pt.channels:
            P[i, c - 1] = pt.pressure
    view = model.params.view(elong_gain=gain, elong_rate=rate, stiffening=stiffening)
    r = model.raw(P, params_view=view)
    out = np.empty(len(points))
    for i, pt in enumerate(points):
        out[i] = r["theta"][i] if pt.quantity == "bend" else r["length"][i] - model.params.length
    return out


def fit_pressure_law(points=CHARACTERISATION, start=FIT_START,
                     params: ModuleParams | None = None) -> PressureLawFit:
    """Fit ``(a, c, s)`` of the pressure law to ``points`` (scipy least squares).

    Minimises the sum of squared relative residuals ``model/published - 1`` over the
    points, with ``a, c, s >= 0``. The module defaults are the result of this call with
    its defaults (see the module docstring for the table).
    """
    from scipy.optimize import least_squares

    targets = np.array([pt.value for pt in points])

    def resid(x):
        return law_predictions(x[0], x[1], x[2], points, params) / targets - 1

    sol = least_squares(resid, np.asarray(start, float), bounds=([1e-12, 0.0, 0.0], np.inf),
                        x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    model = law_predictions(*sol.x, points, params)
    res = tuple(PointResidual(pt, float(m), float(m / pt.value - 1)) for pt, m in zip(points, model))
    return PressureLawFit(gain=float(sol.x[0]), rate=float(sol.x[1]), stiffening=float(sol.x[2]),
                          residuals=res, success=bool(sol.success), message=str(sol.message))
