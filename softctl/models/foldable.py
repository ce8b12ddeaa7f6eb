"""Foldable pneumatic module (paper 000): three bellows, N stacked slices, straight arm.

Geometry (paper's Figure 2, eq. 4). Bellows 1, 2, 3 (pressures ``P1, P2, P3``) are the
corners A, B, C of an equilateral triangle of side ``a``; in the paper's frame B0 is the
origin, ``A0 = (sqrt(3) a/2, -a/2, 0)``, ``C0 = (sqrt(3) a/2, a/2, 0)``. Every position this
model reports is relative to the base centroid ``c = (a/sqrt(3), 0, 0)`` of that frame
(MODELS.md), with the paper's axes. Seen from the centroid, bellows A, B, C lie at
azimuths -60, 180 and +60 deg.

Numbering (checked against the paper; no ambiguity): the pressure columns ``P1, P2, P3``
are bellows 1, 2, 3 = A, B, C. The paper pairs them so in eqs. 2-3 (``P_i``, ``dL_i``,
``L_i``) and eq. 10 (``v1, L1`` belong to ``A'``, ``v2, L2`` to ``B'``, ``v3, L3`` to ``C'``),
and Table 2's "bellow-1..3" are the same ``P1..P3``. People see them as bellows 1, 2, 3
(CLI, logs, plots); the Python API's column 0 is bellows 1 (A).

Slice (eqs. 1-14 in the closed form of MODELS.md). Elongations ``dL_i = P_i S / k`` with
``S = pi d_in^2 / 4``, lengths ``L_i = L0 + dL_i``, and

    d13 = dL1 - dL3,   q = 2 dL2 - dL1 - dL3,   D = (3 d13^2 + q^2) / 3.

The distance constraints (eq. 11) reduce to ``(u^2 + 1) sqrt(D) = 2 a u`` with the smaller
root ``u = (a - sqrt(a^2 - D)) / sqrt(D)`` and direction ``alpha = atan2(sqrt(3) d13, q)``.
They are written here through the *deflection vector*

    u (cos alpha, sin alpha) = (q / sqrt(3), d13) / (a + sqrt(a^2 - D)),

the same numbers without any ``sqrt(D)``: smooth and finite, with finite derivatives, at
``D = 0`` (equal pressures, the straight arm and the most common state). Lateral
deflections are ``v_i = u L_i`` and the end-plate tilt (eq. 8) is ``theta = 1.5 u``, so the
slice *bend vector* is ``1.5`` times the deflection vector.

Validity: ``D <= a^2`` (the paper's ``dL/a <= sqrt(3)/2``). The numeric side refuses
states outside it with :class:`~softctl.errors.GeometryError` naming ``D`` and ``a^2``. A
CasADi expression cannot raise: beyond the limit it evaluates to NaN (a square root of a
negative number) and its derivative grows without bound as ``D -> a^2``. The output
``margin = a^2 - D`` (m^2) is smooth everywhere, so an optimiser (issue 6) should impose
``margin >= 0`` (or a positive safety margin) as a constraint.

Chain (eqs. 15-19). One slice is the rigid transform ``(R, t)`` with ``R`` the rotation
that tilts the plate normal by ``theta`` toward ``alpha`` (eq. 15,
``M3(-alpha) M2(theta) M3(alpha)``; :func:`softctl.kinematics.bend_rotation`) and
``t = B0B1 = (v2 cos alpha, v2 sin alpha, L2)`` (eq. 18), the shift of corner B, expressed
in the frame of the slice's lower plate whose origin is its corner B. The actuator is
that transform applied ``N`` times (eq. 19, the same slice repeated): in the paper's
frame, corner B of plate ``j`` is ``p_j = sum_{k<j} R^k t`` and its centroid is
``p_j + R^j c`` (reported as ``p_j + R^j c - c``). Eq. 19's powers run to ``N - 1``; they
are indexed here as in eq. 20, so that plate ``N`` is the top of ``N`` slices.

Straight arm (eq. 20). Decision (MODELS.md): the arm of length ``L_S`` leaves the
*centroid* of the top plate along the top-plate normal, tip ``p_N + R^N (c + L_S e_z)``.
Eq. 20 attaches it at corner B, ``p_N + R^N L_S e_z``; the centroid is where the arm is
mounted, and the difference is the tilted centroid offset ``R^N c`` (``|c| = a/sqrt(3)``,
58 mm for Table 1). ``L_S`` is the parameter ``arm_length``: ``L_full`` (deployed, the
default) or ``L_empty`` (folded), see :meth:`FoldableParams.deployed` and
:meth:`FoldableParams.folded`; ``arm_length = 0`` gives the actuator alone (Figure 5).

Note: the tilt ``theta = 1.5 u`` comes from the beam model (eq. 8), as MODELS.md
prescribes; it is not the tilt of the plane through the corners A', B', C' of eq. 10
(that plane tilts by ``2 u`` to first order). The model uses the paper's value.

Because every slice turns about the same horizontal axis ``(-sin alpha, cos alpha, 0)``,
the whole backbone (plate centroids and arm tip, relative to the base centroid) lies in
the vertical plane through the base centroid at azimuth ``alpha``: its x-y projection is a
straight ray, as in the paper's Figures 3b and 4b.

Mirror symmetry (section 3.2, "almost symmetric about the Y-axis"). One bellows at
pressure ``p`` and a pair of bellows at ``p`` give the same ``D``; the pairing
1 alone <-> 1+2, 2 alone <-> 1+3, 3 alone <-> 2+3 gives the mirrored direction
``alpha -> pi - alpha`` (120 <-> 60, 0 <-> 180, 240 <-> 300 deg). So the bend vectors, tilts, plate normals and the direction of the tip's x-y
projection are exact mirror images about the y axis through the base centroid. The
distances along those rays are *not* equal: the two-bellows state has twice the mean
elongation, a different corner-B length ``L2`` and the opposite centroid offset along the
ray. For the default module at 0.1 MPa the tips' x-y distances from the base centroid
are 581.6 mm (bellows 1 alone) and 615.9 mm (1 and 2), 599.3 mm (2 alone) and 598.2 mm
(1 and 3): mirrored rays, lengths equal only to within about 6 per cent.

Table 1 defaults: ``L0 = 0.02 m, a = 0.1 m, N = 16, d_out = 0.05 m, d_in = 0.0488 m,
T = 0.02 m, L_empty = 0.2 m, L_full = 0.442 m``, ``k = 23 000 N/m``, pressures 0-0.1 MPa.
The workspace of section 3.3 is sampled over ``[0.01, 0.1] MPa`` (:meth:`workspace_limits`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import kinematics as kin
from ..errors import GeometryError
from .base import (ArmModel, Params, as_batch, check_pressure_limits, param, require_order,
                   require_positive)

SQRT3 = math.sqrt(3.0)
#: most slices the model takes. Table 1 has 16, the shipped design study 6 to 24. Every slice is
#: one rigid transform in every expression (numbers, CasADi, the MPC, the design NLP), so N sizes
#: them all; 128 slices of Table 1's 20 mm are a 2.6 m actuator, eight times the paper's.
MAX_SLICES = 128

#: Table 2 of the paper: the pressures (MPa) of the six vertices V-1 .. V-6 of the
#: hexagonal x-y workspace, rows = vertices, columns = bellows 1, 2, 3.
TABLE2_MPA = np.array([
    [0.1, 0.1, 0.0],
    [0.1, 0.0, 0.0],
    [0.1, 0.0, 0.1],
    [0.0, 0.0, 0.1],
    [0.0, 0.1, 0.1],
    [0.0, 0.1, 0.0],
])


@dataclass(frozen=True)
class FoldableParams(Params):
    """Parameters of the foldable pneumatic module (defaults: Table 1 of paper 000). SI units.

    Paper symbols: ``n_slices`` N, ``rest_length`` L0, ``side`` a, ``d_out``/``d_in`` the
    bellows diameters, ``slice_height`` T, ``arm_length_empty``/``arm_length_full``
    L_empty/L_full, ``arm_length`` L_S, ``stiffness`` k. ``n_slices`` is structural (an
    int; not available as a CasADi symbol); every float field is.
    """

    n_slices: int = param(16, "-", f"number N of identical stacked slices (1..{MAX_SLICES})")
    rest_length: float = param(0.02, "m", "rest length L0 of one bellows slice")
    side: float = param(0.1, "m", "side a of the bellows triangle (distance between bellows axes)")
    d_out: float = param(0.05, "m", "outer diameter of a bellows slice (wall area, eq. 7)")
    d_in: float = param(0.0488, "m", "inner diameter of a bellows slice (pressurised area S)")
    slice_height: float = param(0.02, "m", "height T of one bending unit (module length N T + L)")
    arm_length_empty: float = param(0.2, "m", "straight-arm length folded (evacuated), L_empty")
    arm_length_full: float = param(0.442, "m", "straight-arm length deployed (inflated), L_full")
    arm_length: float = param(0.442, "m", "straight-arm length L_S used by the model, 0..L_full")
    stiffness: float = param(23000.0, "N/m", "axial spring rate k of one bellows slice")
    p_min: float = param(0.0, "Pa", "lowest gauge pressure of every bellows (>= 0)")
    p_max: float = param(0.1e6, "Pa", "highest gauge pressure of every bellows")
    work_p_min: float = param(0.01e6, "Pa", "lowest pressure of the workspace study (sec. 3.3)")
    work_p_max: float = param(0.1e6, "Pa", "highest pressure of the workspace study (sec. 3.3)")
    bellows_areal_density: float = param(1.0, "kg/m^2", "mass per wall area (pi d_out L0) of a bellows "
                                         "slice (mass estimate, chains with gravity)")
    plate_areal_density: float = param(2.0, "kg/m^2", "mass per area of one constraint plate "
                                       "(mass estimate, chains with gravity)")
    arm_linear_density: float = param(0.2, "kg/m", "mass per deployed length of the straight arm "
                                      "(mass estimate, chains with gravity)")

    def __post_init__(self):
        n = self.n_slices
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise GeometryError(f"n_slices = {n!r} must be an integer >= 1")
        if n > MAX_SLICES:
            raise GeometryError(f"n_slices = {n} is above the limit {MAX_SLICES} of the model (Table 1 of "
                                "the paper has 16, the design studies 6 to 24)")
        for name, unit in (("rest_length", "m"), ("side", "m"), ("d_out", "m"), ("d_in", "m"),
                           ("slice_height", "m"), ("arm_length_empty", "m"),
                           ("arm_length_full", "m"), ("stiffness", "N/m")):
            require_positive(name, getattr(self, name), unit)
        require_order("d_in", self.d_in, "d_out", self.d_out)
        if self.arm_length_empty > self.arm_length_full:
            raise GeometryError(
                f"arm_length_empty = {self.arm_length_empty!r} m must not exceed "
                f"arm_length_full = {self.arm_length_full!r} m")
        if not (isinstance(self.arm_length, (int, float)) and math.isfinite(self.arm_length)
                and 0.0 <= self.arm_length <= self.arm_length_full):
            raise GeometryError(
                f"arm_length = {self.arm_length!r} m must lie in [0, arm_length_full = "
                f"{self.arm_length_full!r}] m (the fabric limits the inflated arm)")
        if not (isinstance(self.p_min, (int, float)) and math.isfinite(self.p_min)
                and self.p_min >= 0.0):
            raise GeometryError(
                f"p_min = {self.p_min!r} Pa must be >= 0: the slice model assumes elongations "
                "dL_i >= 0 (paper 000, before eq. 13)")
        require_order("p_min", self.p_min, "p_max", self.p_max)
        require_order("work_p_min", self.work_p_min, "work_p_max", self.work_p_max)
        for name in ("bellows_areal_density", "plate_areal_density", "arm_linear_density"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise GeometryError(f"{name} = {v!r} must be a finite number >= 0")
        if self.work_p_min < self.p_min or self.work_p_max > self.p_max:
            raise GeometryError(
                f"workspace pressures [{self.work_p_min!r}, {self.work_p_max!r}] Pa must lie "
                f"inside the pressure limits [{self.p_min!r}, {self.p_max!r}] Pa")

    def deployed(self) -> "FoldableParams":
        """A copy with the straight arm inflated: ``arm_length = arm_length_full``."""
        return self.replace(arm_length=self.arm_length_full)

    def folded(self) -> "FoldableParams":
        """A copy with the straight arm evacuated: ``arm_length = arm_length_empty``."""
        return self.replace(arm_length=self.arm_length_empty)

    @property
    def deployed_length(self) -> float:
        """Unpressurised module length with the arm deployed, ``N T + L_full`` (m).

        0.762 m for Table 1 (paper, section 4.2).
        """
        return self.n_slices * self.slice_height + self.arm_length_full

    @property
    def folded_length(self) -> float:
        """Unpressurised module length with the arm folded, ``N T + L_empty`` (m)."""
        return self.n_slices * self.slice_height + self.arm_length_empty


def pressure_area(p):
    """Pressurised area ``S = pi d_in^2 / 4`` (m^2) of a bellows slice: ``dL_i = P_i S / k``."""
    return math.pi * p.d_in * p.d_in / 4


def plate_area(p):
    """Area (m^2) of one constraint plate: the triangle of side ``a + d_out`` that holds the
    three bellows (mass estimate)."""
    return SQRT3 / 4 * (p.side + p.d_out) ** 2


def module_masses(p) -> dict:
    """Mass estimate (kg) of the module, for chains with gravity; works on floats, batched
    arrays and CasADi symbols.

    The paper gives no masses, only the geometry (Table 1) and the materials (SLS-printed
    nylon bellows and plates, a silicone bellows in a nylon-fabric sleeve for the arm).
    Estimate: each bellows slice is its wall area ``pi d_out L0`` times
    ``bellows_areal_density`` (1 kg/m^2: about 1 mm of nylon, the 0.6 mm wall of
    ``(d_out - d_in) / 2`` plus its convolutions); each of the ``N + 1`` constraint plates is
    :func:`plate_area` times ``plate_areal_density`` (2 kg/m^2: 2 mm of nylon); the arm is
    ``arm_linear_density`` (0.2 kg/m) times ``L_full`` (its fabric and bellows are there
    folded or not). These are the densities of the design optimiser's foldable mass
    metric. Table 1 gives 0.151 kg of bellows, 0.331 kg of plates, 0.088 kg of arm.

    Returns ``{"base", "top", "arm"}``: the two-node lumped masses of the actuator (base
    plate plus half of the bellows and inner plates at the base; top plate plus the other
    half at the top plate) and the arm's mass (at its midpoint).
    """
    n = int(p.n_slices)
    plate = p.plate_areal_density * plate_area(p)
    bellows = 3 * n * p.bellows_areal_density * math.pi * p.d_out * p.rest_length
    inner = 0.5 * (bellows + (n - 1) * plate)
    return {"base": plate + inner, "top": plate + inner,
            "arm": p.arm_linear_density * p.arm_length_full}


def _check_validity(margin, a, lengths) -> None:
    """Numeric side only: refuse states outside ``D <= a^2`` or with a non-positive length."""
    margin = np.atleast_1d(np.asarray(margin, float))
    bad = margin < 0
    if bad.any():
        i = int(np.argmax(bad))
        a2 = float(np.broadcast_to(np.asarray(a, float) ** 2, margin.shape)[i])
        d = a2 - float(margin[i])
        raise GeometryError(
            f"foldable slice outside the model's validity (sample {i}): D = {d:.6g} m^2 > "
            f"a^2 = {a2:.6g} m^2; the elongation differences are too large for side a "
            f"(the paper needs D <= a^2, i.e. dL/a <= sqrt(3)/2)")
    for j, length in enumerate(lengths):
        arr = np.atleast_1d(np.asarray(length, float))
        if (arr <= 0).any():
            i = int(np.argmax(arr <= 0))
            raise GeometryError(
                f"bellows {j + 1} slice length L{j + 1} = {arr[i]:.6g} m (sample {i}) must be > 0")


def foldable_equations(ops, pressures, p) -> dict:
    """The foldable module written once (see the module docstring).

    Parameters
    ----------
    ops : math namespace (:data:`softctl.backend.NUMPY` or :data:`~softctl.backend.CASADI`)
    pressures : three scalar-likes, Pa gauge, bellows 1 (A), 2 (B), 3 (C)
    p : parameter view (:class:`FoldableParams` or ``.view(...)`` with symbols / arrays)

    Returns
    -------
    dict of outputs (positions in m, relative to the base centroid, paper axes):

    * ``tip`` [x, y, z]: end of the straight arm;
    * ``backbone``: N + 2 points [x, y, z]: the centroid of every plate from the base
      (index 0, the origin) to the top plate (index N), then the arm tip;
    * ``bend_direction``: alpha (rad, [0, 2 pi)); 0 for a straight module;
    * ``tilt``: tilt N theta of the top plate (rad; the angle between its normal and z
      while N theta <= pi); a cone at the straight pose: use ``bend`` to differentiate
      (its gradient there is returned as 0, finite);
    * ``slice_tilt``: theta = 1.5 u of one slice (rad), same remark;
    * ``bend`` [bx, by] = N theta (cos alpha, sin alpha) (rad): smooth top-plate bend vector;
    * ``deflection`` [ux, uy] = u (cos alpha, sin alpha) (-): smooth slice deflection vector;
    * ``normal`` [nx, ny, nz]: unit normal of the top plate = direction of the arm;
    * ``rotation``: orientation R^N of the top plate (3x3, rows), whose third column is ``normal``;
    * ``margin``: a^2 - D (m^2), >= 0 where the model is valid;
    * ``limits`` [margin]: the row of :meth:`FoldableModule.limits`;
    * ``elongations`` [dL1, dL2, dL3] (m) of one slice;
    * ``slice_lengths`` [L1, L2, L3] (m): ``L_i = L0 + dL_i`` of one slice, > 0 where the model
      is valid (a chain's weight can compress a slice, :mod:`softctl.models.chain`);
    * ``lateral_force`` [R1, R2, R3] (N): the plate's lateral forces on the bellows of one
      slice, ``R_i = W / L_i`` with ``W = u / M``, ``M = S' / (3 k I)`` (eqs. 6, 7, 12; I is
      eq. 7 as printed, see MODELS.md).

    The numeric backend raises :class:`~softctl.errors.GeometryError` when ``D > a^2`` or a
    slice length is not positive; the CasADi backend cannot (see ``margin``).
    """
    n = int(p.n_slices)
    a = p.side
    area = pressure_area(p)
    dl = [P * area / p.stiffness for P in pressures]
    lengths = [p.rest_length + d for d in dl]
    d13 = dl[0] - dl[2]
    q = 2 * dl[1] - dl[0] - dl[2]
    big_d = (3 * d13 * d13 + q * q) / 3
    margin = a * a - big_d
    if ops.name == "numpy":
        _check_validity(margin, a, lengths)
    den = a + ops.sqrt(margin)
    ux = q / (SQRT3 * den)
    uy = d13 / den
    sbx, sby = 1.5 * ux, 1.5 * uy

    rot = kin.bend_rotation(ops, sbx, sby)
    step = [ux * lengths[1], uy * lengths[1], lengths[1]]
    cx = a / SQRT3
    rk, pk = kin.identity()
    backbone = [[0.0, 0.0, 0.0]]
    for _ in range(n):
        # corner B of the next plate, then that plate's orientation
        pk = kin.vadd(kin.matvec(rk, step), pk)
        rk = kin.matmul(rk, rot)
        backbone.append([pk[0] + cx * (rk[0][0] - 1), pk[1] + cx * rk[1][0], pk[2] + cx * rk[2][0]])
    normal = [rk[0][2], rk[1][2], rk[2][2]]
    top = backbone[-1]
    tip = [top[i] + p.arm_length * normal[i] for i in range(3)]
    backbone.append(tip)

    # Direction and tilt magnitude: kinks at the straight pose. Safe arguments keep the
    # branch that is not taken finite, so CasADi derivatives are finite (0) there.
    straight = big_d <= 0
    d_safe = ops.if_else(straight, 1.0, big_d)
    ang = ops.atan2(ops.if_else(straight, 0.0, uy), ops.if_else(straight, 1.0, ux))
    ang = ops.if_else(ang < 0, ang + 2 * math.pi, ang)
    bend_direction = ops.if_else(straight, 0.0, ang)
    u_mag = ops.if_else(straight, 0.0, ops.sqrt(d_safe) / den)
    slice_tilt = 1.5 * u_mag

    r_out, r_in = p.d_out / 2, p.d_in / 2
    inertia = math.pi * (r_out + r_in) ** 3 * (r_out - r_in) / 16
    wall = math.pi * (p.d_out * p.d_out - p.d_in * p.d_in) / 4
    m_coef = wall / (3 * p.stiffness * inertia)
    w_moment = u_mag / m_coef
    return {
        "tip": tip,
        "backbone": backbone,
        "bend_direction": bend_direction,
        "tilt": n * slice_tilt,
        "slice_tilt": slice_tilt,
        "bend": [n * sbx, n * sby],
        "deflection": [ux, uy],
        "normal": normal,
        "rotation": rk,
        "margin": margin,
        "limits": [margin],
        "elongations": dl,
        "slice_lengths": lengths,
        "lateral_force": [w_moment / length for length in lengths],
    }


@dataclass(frozen=True)
class FoldablePose:
    """Pose of the foldable module; arrays have a leading batch axis when the input had one.

    Attributes
    ----------
    tip : (..., 3) m, arm tip relative to the base centroid
    backbone : (..., N + 2, 3) m, plate centroids from base to top, then the arm tip
    bend_direction : (...) rad in [0, 2 pi), azimuth of the bend (0 when straight)
    tilt : (...) rad, tilt N theta of the top plate
    bend : (..., 2) rad, top-plate bend vector tilt (cos, sin)(bend_direction)
    margin : (...) m^2, validity margin a^2 - D (>= 0)
    """

    tip: np.ndarray
    backbone: np.ndarray
    bend_direction: np.ndarray
    tilt: np.ndarray
    bend: np.ndarray
    margin: np.ndarray

    def as_dicts(self) -> list[dict]:
        """JSON-ready records ``{"tip", "backbone", "bend_direction"}`` (SI), one per sample."""
        tip = np.reshape(self.tip, (-1, 3))
        bb = np.reshape(self.backbone, (tip.shape[0], -1, 3))
        bd = np.reshape(self.bend_direction, (-1,))
        return [{"tip": tip[i].tolist(), "backbone": bb[i].tolist(),
                 "bend_direction": float(bd[i])} for i in range(tip.shape[0])]

    def plot(self, path=None, title: str | None = None):
        """Backbones in 3-D and their x-z and y-z projections (mm). Writes ``path`` if given."""
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        bb = np.reshape(self.backbone, (-1,) + np.shape(self.backbone)[-2:]) * 1e3
        fig = plt.figure(figsize=(12, 4.5))
        ax = fig.add_subplot(1, 3, 1, projection="3d")
        ax2, ax3 = fig.add_subplot(1, 3, 2), fig.add_subplot(1, 3, 3)
        for b in bb:
            ax.plot(b[:-1, 0], b[:-1, 1], b[:-1, 2], "b-")
            ax.plot(b[-2:, 0], b[-2:, 1], b[-2:, 2], "r-")
            for axis, (i, j) in ((ax2, (0, 2)), (ax3, (1, 2))):
                axis.plot(b[:-1, i], b[:-1, j], "b.-", ms=3)
                axis.plot(b[-2:, i], b[-2:, j], "r-")
        ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]"); ax.set_zlabel("z [mm]")
        pts = bb.reshape(-1, 3)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1.0)
        ax.set_xlim(mid[0] - half, mid[0] + half); ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        for axis, lab in ((ax2, "x"), (ax3, "y")):
            axis.set_xlabel(f"{lab} [mm]"); axis.set_ylabel("z [mm]")
            axis.set_aspect("equal"); axis.grid(True, alpha=0.3)
        fig.suptitle(title or "foldable module: actuator (blue) and straight arm (red)")
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=120)
            plt.close(fig)
        return fig


class FoldableModule(ArmModel):
    """Foldable pneumatic module (paper 000): 3 bellows, N slices, straight arm."""

    name = "foldable"

    @classmethod
    def default_params(cls):
        return FoldableParams()

    @property
    def n_inputs(self) -> int:
        return 3

    @property
    def input_names(self) -> list[str]:
        return ["P1", "P2", "P3"]

    def limits(self):
        """Row of the ``limits`` output: the validity ``margin`` (``a^2 - D``, m^2) at least 0."""
        return [("margin", 0.0, math.inf)]

    def workspace_limits(self):
        """Pressure box of the workspace study (section 3.3), Pa: default [0.01, 0.1] MPa."""
        return np.full(3, self.params.work_p_min), np.full(3, self.params.work_p_max)

    def equations(self, ops, pressures, p, **options):
        if options:
            from ..errors import ParameterError

            raise ParameterError(
                f"the foldable model takes no options; got {', '.join(sorted(options))}")
        return foldable_equations(ops, pressures, p)

    def evaluate(self, pressures, check_pressures: bool = True) -> FoldablePose:
        """Pose for pressures of shape (3,) or (batch, 3), Pa gauge.

        Pressures outside ``[p_min, p_max]`` raise :class:`~softctl.errors.LimitError`
        (unless ``check_pressures=False``); states with ``D > a^2`` raise
        :class:`~softctl.errors.GeometryError`.
        """
        arr, single = as_batch(pressures, 3)
        if check_pressures:
            lo, hi = self.pressure_limits()
            check_pressure_limits(arr, lo, hi)
        r = self.raw(arr)
        pick = (lambda x: x[0]) if single else (lambda x: x)
        return FoldablePose(tip=pick(r["tip"]), backbone=pick(r["backbone"]),
                            bend_direction=pick(r["bend_direction"]), tilt=pick(r["tilt"]),
                            bend=pick(r["bend"]), margin=pick(r["margin"]))

    def pose_records(self, pressures, **kw) -> list[dict]:
        """JSON-ready dicts, one per pressure row: ``tip``, ``backbone``, ``bend_direction``."""
        if kw:
            from ..errors import ParameterError

            raise ParameterError(
                f"the foldable model takes no options; got {', '.join(sorted(kw))}")
        arr, _ = as_batch(pressures, 3)
        return self.evaluate(arr).as_dicts()

    def vertex_pressures(self) -> np.ndarray:
        """The six Table 2 vertex pressure sets, (6, 3) Pa, in the paper's order V-1 .. V-6.

        Table 2's 0 and 0.1 MPa are the pressure limits of the default parameters; with
        other limits the same pattern is used with ``p_min`` and ``p_max``.
        """
        p = self.params
        return p.p_min + (p.p_max - p.p_min) * (TABLE2_MPA / 0.1)

    def workspace_overlay(self):
        """Tips at the Table 2 vertex pressures, projected on x-y: ``(xy (6, 2) m, label)``.

        The rows follow V-1 .. V-6, which run counter-clockwise round the hexagon
        (bend azimuths 60, 120, ..., 360 deg), so they can be drawn as a closed polygon.
        """
        xy = self.raw(self.vertex_pressures())["tip"][:, :2]
        return xy, "Table 2 vertices V-1..V-6"
