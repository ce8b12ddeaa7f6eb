"""Extensible bellows arm (ExtenSA, paper 003), generalised to N >= 3 bellows.

Force balance of N bellows between two plates (eqs. 1-18 of the paper, with the
errata of MODELS.md).

Numbering (the paper's, eqs. 9-10): pressure column ``i = 0 .. N-1`` of the Python
API is the paper's bellows ``i + 1``, at angle ``theta = 2 pi (i + 1) / N + angle_offset``
from +x of the base frame. With the defaults (``angle_offset = 0``) and six bellows,
bellows 1 (the first column) is at 60 deg and bellows 6 (the last) on the +x axis,
so a rig wired as the paper numbers it bends where the model says. People see the
1-based labels ``P1 .. PN`` everywhere (CLI, logs, plots); the Python API is 0-based.

Layouts: ``angle_offset`` (rad) rotates the whole layout (a rig mounted turned on
its flange). ``angles`` (rad, one per bellows) gives explicit installation angles
for a build whose bellows are not evenly spaced. The closed forms below use
``sum cos = sum sin = 0`` and ``sum cos^2 = sum sin^2 = N/2, sum cos sin = 0``
(eqs. 15-18), i.e. a layout whose first and second angular harmonics vanish;
evenly spaced layouts have that property, and so do others (two interleaved
triangles at any relative rotation, opposed pairs at 0/90/180/270 deg plus any
balanced set). A layout without it couples length and bending through the
pressures (the closed form does not hold), so :class:`BellowsArmParams` refuses it
with an error naming the sums; :func:`equilibrium` (full per-bellows force balance)
would handle it, but the model, MPC and EKF are built on the closed form.

Unloaded (eq. 18), written with the bend vector ``b = alpha (cos beta, sin beta)``
that is smooth through the straight pose:

    b = -(Phi_c, Phi_s) / C1,    l_m = A Phi_p / (N k) + l0,    C1 = N k R / (2 A)

so pressurising one bellows bends the arm away from it. Payload ``m`` hanging from
the end plate (the paper's inverted mount, gravity along +z of the base frame):

* ``payload_model="approx"``: eqs. 20-21, ``alpha' = 2ARC1/(2ARC1 + m g l_m) alpha``,
  ``l' = l_m + m g cos(alpha)/(N k)``;
* ``payload_model="exact"`` (default): eq. 19 solved exactly, ``alpha' = s alpha`` with
  ``s [C1 + (m g / (A R)) l'(s) (1 - cos s alpha)/(s alpha)^2] = C1`` and
  ``l'(s) = l_m + m g cos(s alpha)/(N k)``, by Newton iterations unrolled in the
  expression (six from the eq. 20 start reach machine precision for payloads up to
  the 20 kg of Table I; the residual is checked by the tests). The same code gives
  floats and CasADi, so the MPC differentiates the exact loaded equilibrium.

The arm's own weight is neglected, as in the paper. :func:`solve_wrench` is the
corrected eq. 17 for a general external wrench, and :func:`equilibrium` solves the
full force balance with per-bellows area, spring rate and rest length (numpy);
the simulated rig uses it as its physics, the tests use it as an independent check.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import GeometryError, ParameterError
from .base import (ArmModel, Params, as_batch, check_payload, check_pressure_limits, param, require_finite,
                   require_order, require_positive)

GRAVITY = 9.81
PAYLOAD_MODELS = ("exact", "approx", "none")
_NEWTON_STEPS = 6
#: most bellows the model takes. The published arms have 6 (ExtenSA, paper 003); the design
#: studies enumerate 3 to 8 (design/studies/*.toml; the design problem's own bound on
#: n_bellows is only ">= 3", and it lets this model refuse what it does not cover), the MPC
#: scaling benchmark runs 12. 64 leaves room above every one of them while keeping what
#: scales with the count bounded: a model with N bellows has N pressure channels, so N sizes
#: every pressure vector, the MPC's QP (N per knot), the C export and every message that
#: names the channels (P1 .. PN). Evenly spaced, 64 bellows are 5.6 deg apart on the circle.
MAX_BELLOWS = 64


@dataclass(frozen=True)
class BellowsArmParams(Params):
    """Parameters of a bellows arm (defaults: ExtenSA, MODELS.md). SI units."""

    n_bellows: int = param(6, "-", f"number of bellows, evenly spaced on a circle (3..{MAX_BELLOWS})")
    radius: float = param(0.11, "m", "installation radius R of the bellows axes")
    area: float = param(2.8e-3, "m^2", "effective area A of one bellows")
    stiffness: float = param(1900.0, "N/m", "axial spring rate k of one bellows")
    rest_length: float = param(0.25, "m", "rest length l0 at zero gauge pressure")
    p_min: float = param(-100e3, "Pa", "lowest gauge pressure of every bellows")
    p_max: float = param(200e3, "Pa", "highest gauge pressure of every bellows")
    length_min: float = param(0.10, "m", "shortest centreline length (mechanical limit)")
    length_max: float = param(0.50, "m", "longest centreline length (mechanical limit)")
    alpha_max: float = param(math.radians(100.0), "rad", "largest bending angle")
    arm_mass: float = param(0.8, "kg", "mass of the arm (design estimates; not in the equilibrium)")
    gravity: float = param(GRAVITY, "m/s^2", "gravitational acceleration")
    angle_offset: float = param(0.0, "rad", "rotation of the bellows layout: bellows i (1-based) at "
                                "2 pi i / N + angle_offset (0: the paper's numbering, bellows 1 at 2 pi / N)",
                                structural=True)
    angles: tuple = param((), "rad", "explicit installation angle of each bellows, bellows 1 first "
                          "(empty: evenly spaced as above); the layout must be balanced (see the model)",
                          structural=True)

    def __post_init__(self):
        if isinstance(self.n_bellows, bool) or not isinstance(self.n_bellows, int):
            raise GeometryError(f"n_bellows = {self.n_bellows!r} must be an integer in 3..{MAX_BELLOWS}")
        if self.n_bellows < 3:
            raise GeometryError(
                f"n_bellows = {self.n_bellows} is below 3: the force-balance model needs N >= 3 "
                "evenly spaced bellows (the identities sum cos = 0, sum cos^2 = N/2 fail otherwise)")
        if self.n_bellows > MAX_BELLOWS:
            raise GeometryError(
                f"n_bellows = {self.n_bellows} is above the limit {MAX_BELLOWS} of the model (the published "
                f"arms have 6, the design studies 3 to 8)")
        for name, unit in (("radius", "m"), ("area", "m^2"), ("stiffness", "N/m"),
                           ("rest_length", "m"), ("alpha_max", "rad"), ("gravity", "m/s^2")):
            require_positive(name, getattr(self, name), unit)
        require_order("p_min", self.p_min, "p_max", self.p_max)
        require_order("length_min", self.length_min, "length_max", self.length_max)
        require_finite("arm_mass", self.arm_mass)
        if self.arm_mass < 0:
            raise GeometryError(f"arm_mass = {self.arm_mass!r} kg must be >= 0 (a chain carries it as weight)")
        if not (isinstance(self.angle_offset, (int, float)) and math.isfinite(self.angle_offset)):
            raise GeometryError(f"angle_offset = {self.angle_offset!r} rad must be a finite number")
        if self.angles:
            check_layout(self.angles, self.n_bellows)


#: balance tolerance of explicit bellows angles, per bellows (:func:`check_layout`)
BALANCE_TOL = 2e-7


def check_layout(angles, n: int) -> None:
    """Refuse explicit bellows angles the closed-form model cannot represent.

    ``angles``: (n,) rad. They must be finite, distinct (mod 2 pi), and balanced:
    ``sum exp(1j theta) = 0`` and ``sum exp(2j theta) = 0``, the identities eqs. 15-18 use
    (module docstring), to within ``2e-7 n``: angles typed to 7 decimals (rad) of a balanced
    layout always pass (each sum then errs by at most ``2 n 5e-8``), and the closed form's
    error from so small an imbalance is of the same relative order, far below anything a
    bellows arm is built or measured to (decision: MODELS.md is silent on a tolerance).
    """
    th = np.asarray(angles, dtype=float)
    if th.shape != (n,):
        raise GeometryError(f"angles has {th.size} values; n_bellows = {n} needs {n} (rad, bellows 1 first)")
    if not np.all(np.isfinite(th)):
        raise GeometryError(f"angles = {list(angles)!r} must be finite (rad)")
    w = np.mod(th, 2 * np.pi)
    d = np.abs(np.angle(np.exp(1j * (w[:, None] - w[None, :]))))
    d[np.diag_indices(n)] = np.inf
    if d.min() < 1e-6:
        i, j = np.unravel_index(np.argmin(d), d.shape)
        raise GeometryError(f"angles: bellows {i + 1} and {j + 1} are at the same angle "
                            f"{math.degrees(w[i]):.6g} deg")
    h1, h2 = np.exp(1j * th).sum(), np.exp(2j * th).sum()
    tol = BALANCE_TOL * n
    if abs(h1) > tol or abs(h2) > tol:
        raise GeometryError(
            "angles: the layout is not balanced, so the closed-form force balance (eqs. 15-18) does not "
            f"hold: sum cos = {h1.real:.3g}, sum sin = {h1.imag:.3g}, sum cos 2theta = {h2.real:.3g}, "
            f"sum sin 2theta = {h2.imag:.3g} (all must be 0, to within {BALANCE_TOL:g} n = {tol:.2g}; evenly "
            "spaced layouts and interleaved regular polygons are balanced, typed to 7 decimals in rad)")


def bellows_angles(p) -> np.ndarray:
    """Installation angles of the bellows (rad), shape (N,), pressure column order.

    ``p``: parameters (:class:`BellowsArmParams` or a view of them), or an int N for the
    paper's layout. Column ``i`` (0-based) is the paper's bellows ``i + 1`` at
    ``2 pi (i + 1) / N + angle_offset``, unless ``p.angles`` lists them explicitly.
    """
    if isinstance(p, (int, np.integer)):
        n, offset, explicit = int(p), 0.0, ()
    else:
        n, offset, explicit = int(p.n_bellows), float(p.angle_offset), tuple(p.angles)
    if explicit:
        return np.asarray(explicit, dtype=float)
    return 2 * np.pi * np.arange(1, n + 1) / n + offset


def bending_constant(p):
    """``C1 = N k R / (2 A)`` (Pa/rad): Phi magnitude per radian of bending (eqs. 15, 18).

    Works on floats, batched arrays and CasADi symbols alike (``p`` is a parameter view).
    """
    return p.n_bellows * p.stiffness * p.radius / (2 * p.area)


def _phi(pressures, p):
    th = bellows_angles(p)
    phi_c = sum(p * float(math.cos(t)) for p, t in zip(pressures, th))
    phi_s = sum(p * float(math.sin(t)) for p, t in zip(pressures, th))
    phi_p = sum(pressures)
    return phi_c, phi_s, phi_p


def eq20_scale(c1, kload, l_free):
    """Eq. 20, ``s = alpha'/alpha = C1 / (C1 + kload l_m / 2)`` with ``kload = m g / (A R)``
    (``2 A R C1 / (2 A R C1 + m g l_m)``): the ``"approx"`` payload model's bend, the start of
    the exact solve of eq. 19 and of the full force balance :func:`equilibrium`. Floats,
    arrays or SX."""
    return c1 / (c1 + 0.5 * kload * l_free)


def eq19_length(ops, l_free, wl, y):
    """Eq. 19's loaded length ``l_free + (m g / (N k)) cos^2(alpha' / 2)`` with ``wl = m g / (N k)``
    and ``y = alpha'^2`` (the loaded bend squared): the exact payload model's length, the
    Newton residual of :func:`_exact_scale` and the start of :func:`equilibrium`. Floats, arrays
    or SX."""
    return l_free + wl * kin.cos_sq(ops, y)


def _exact_scale(ops, c1, kload, l_free, a2, wl):
    """Solve eq. 19 for ``s = alpha'/alpha`` by unrolled Newton (smooth in alpha**2).

    ``c1``: C1; ``kload = m g / (A R)``; ``l_free``: unloaded length; ``a2``: alpha**2;
    ``wl = m g / (N k)``.
    """
    s = eq20_scale(c1, kload, l_free)                # eq. 20 as the start
    for _ in range(_NEWTON_STEPS):
        y = s * s * a2
        f = kin.cosc_sq(ops, y)
        df = kin.dcosc_sq(ops, y)
        lp = eq19_length(ops, l_free, wl, y)
        dlp = -wl * (f + y * df) * 2 * s * a2          # d cos_sq/dy = -(cosc + y dcosc)
        g = s * (c1 + kload * lp * f) - c1
        dg = c1 + kload * lp * f + s * kload * (dlp * f + lp * df * 2 * s * a2)
        s = s - g / dg
    return s


def extensa_equations(ops, pressures, p, payload=0.0, payload_model="exact"):
    """The ExtenSA model written once (see module docstring). Returns a dict of outputs.

    ``limits`` [length (m), alpha^2 (rad^2)]: the rows of :meth:`BellowsArm.limits`, smooth
    at the straight pose (unlike alpha).

    Outputs: ``bend`` [bx, by] (rad), ``alpha`` (rad; a cone at 0, not differentiable
    there: use ``bend`` in optimisation), ``beta`` (rad, [0, 2 pi)), ``length`` (m),
    ``tip`` [x, y, z] (m, base frame), ``bellows_lengths`` (m, each bellows axis),
    ``phi`` [Phi_c, Phi_s, Phi_p] (Pa), ``payload_scale`` ``s = alpha'/alpha`` (-; 1 without
    a payload): defined at the straight pose too, as the limit of a small bend there.
    """
    if payload_model not in PAYLOAD_MODELS:
        raise ParameterError(
            f"payload_model = {payload_model!r}; allowed: {', '.join(PAYLOAD_MODELS)}")
    n = p.n_bellows
    phi_c, phi_s, phi_p = _phi(pressures, p)
    c1 = bending_constant(p)
    bx0, by0 = -phi_c / c1, -phi_s / c1
    l_free = p.area * phi_p / (n * p.stiffness) + p.rest_length
    a2 = bx0 * bx0 + by0 * by0
    w = payload * p.gravity
    if isinstance(payload, (int, float)) and payload == 0:
        payload_model = "none"          # identical result (s = 1 exactly), without the Newton work
    if payload_model == "none":
        s, length = 1.0, l_free
    elif payload_model == "approx":
        kload = w / (p.area * p.radius)
        s = eq20_scale(c1, kload, l_free)
        length = l_free + w * kin.cos_sq(ops, a2) / (n * p.stiffness)
    else:
        kload = w / (p.area * p.radius)
        wl = w / (n * p.stiffness)
        s = _exact_scale(ops, c1, kload, l_free, a2, wl)
        length = eq19_length(ops, l_free, wl, s * s * a2)
    bx, by = s * bx0, s * by0
    alpha, beta = kin.bend_angles(ops, bx, by)
    th = bellows_angles(p)
    lengths = [length - p.radius * (bx * float(math.cos(t)) + by * float(math.sin(t))) for t in th]
    return {
        "limits": [length, bx * bx + by * by],
        "bend": [bx, by],
        "alpha": alpha,
        "beta": beta,
        "length": length,
        "tip": kin.cc_tip(ops, length, bx, by),
        "bellows_lengths": lengths,
        "phi": [phi_c, phi_s, phi_p],
        "payload_scale": s,
    }


def pose_violations(p, alpha, length) -> list[list[str]]:
    """For each sample, the length and bending limits of ``p`` that the pose breaks.

    ``alpha`` (rad) and ``length`` (m): arrays of shape (batch,). Empty lists: within limits.
    """
    viol = []
    for a, l in zip(alpha, length):
        v = []
        if l < p.length_min:
            v.append(f"length {l:.4g} m < length_min {p.length_min:.4g} m")
        if l > p.length_max:
            v.append(f"length {l:.4g} m > length_max {p.length_max:.4g} m")
        if a > p.alpha_max:
            v.append(f"alpha {math.degrees(a):.4g} deg > alpha_max {math.degrees(p.alpha_max):.4g} deg")
        viol.append(v)
    return viol


@dataclass(frozen=True)
class BellowsArmPose:
    """Pose of the bellows arm; arrays have a leading batch axis when the input had one.

    Attributes
    ----------
    alpha, beta : bending angle and bending-plane angle (rad), beta in [0, 2 pi)
    length : centreline length l_m (m)
    tip : tip position (m), shape (..., 3), base frame
    bend : bend vector alpha (cos beta, sin beta) (rad), shape (..., 2)
    within_limits : bool, length and bending inside the arm's limits
    violations : for each sample, the limits it breaks (empty when within limits)
    """

    alpha: np.ndarray
    beta: np.ndarray
    length: np.ndarray
    tip: np.ndarray
    bend: np.ndarray
    within_limits: np.ndarray
    violations: list

    def as_dicts(self) -> list[dict]:
        a, b, l, t, w = (np.atleast_1d(self.alpha), np.atleast_1d(self.beta),
                         np.atleast_1d(self.length), np.atleast_2d(self.tip),
                         np.atleast_1d(self.within_limits))
        v = [self.violations] if np.ndim(self.alpha) == 0 else self.violations
        return [{"alpha": float(a[i]), "beta": float(b[i]), "length": float(l[i]),
                 "tip": [float(x) for x in t[i]], "within_limits": bool(w[i]), "violations": list(v[i])}
                for i in range(a.shape[0])]


class BellowsArm(ArmModel):
    """ExtenSA-type bellows arm. See the module docstring for the equations."""

    name = "extensa"
    casadi_scalar_inputs = ("payload",)
    supports_payload = True

    @classmethod
    def default_params(cls):
        return BellowsArmParams()

    @property
    def n_inputs(self) -> int:
        return self.params.n_bellows

    @property
    def input_names(self) -> list[str]:
        return [f"P{i + 1}" for i in range(self.n_inputs)]

    def equations(self, ops, pressures, p, payload=0.0, payload_model="exact"):
        return extensa_equations(ops, pressures, p, payload=payload, payload_model=payload_model)

    def evaluate(self, pressures, payload: float = 0.0, payload_model: str = "exact",
                 check_pressures: bool = True) -> BellowsArmPose:
        """Pose for pressures of shape (N,) or (batch, N), Pa gauge; payload in kg.

        Pressures outside ``[p_min, p_max]`` raise :class:`~softctl.errors.LimitError`
        (unless ``check_pressures=False``); a pose outside the length or bending limits
        is returned with ``within_limits=False`` and the broken limits named in
        ``violations`` (never clipped).
        """
        arr, single = as_batch(pressures, self.n_inputs)
        check_payload(payload)
        if check_pressures:
            lo, hi = self.pressure_limits()
            check_pressure_limits(arr, lo, hi)
        r = self.raw(arr, payload=payload, payload_model=payload_model)
        alpha, length = r["alpha"], r["length"]
        viol = pose_violations(self.params, alpha, length)
        ok = np.array([not v for v in viol])
        pick = (lambda x: x[0]) if single else (lambda x: x)
        return BellowsArmPose(alpha=pick(alpha), beta=pick(r["beta"]), length=pick(length),
                              tip=pick(r["tip"]), bend=pick(r["bend"]), within_limits=pick(ok),
                              violations=viol[0] if single else viol)


    def limits(self):
        """Rows of the ``limits`` output: ``length`` in ``[length_min, length_max]`` (m) and
        ``bend_sq`` (``alpha^2``, rad^2) at most ``alpha_max^2``."""
        p = self.params
        return [("length", p.length_min, p.length_max), ("bend_sq", -math.inf, p.alpha_max ** 2)]

    def sensor_outputs(self):
        """The rope encoder (``length``, m), the end-plate IMU (``alpha``, ``beta``, rad) and a
        tip tracker (``x, y, z``, m)."""
        from .base import SensorOutput

        return [SensorOutput("length", ("length",), "length"), SensorOutput("imu", ("alpha", "beta"), "bend"),
                SensorOutput("tip", ("x", "y", "z"), "tip")]

    def pose_records(self, pressures, payload: float = 0.0, payload_model: str = "exact"):
        """JSON-ready dicts, one per pressure row: alpha, beta, length, tip, within_limits and
        ``violations``, the length and bending limits the pose breaks (empty when within)."""
        arr, _ = as_batch(pressures, self.n_inputs)
        return self.evaluate(arr, payload, payload_model).as_dicts()

    def defaults_note(self) -> str:
        """How these parameters relate to Table I of paper 003 (``softctl models`` prints it).

        The unloaded model at the pressure limits (every bellows at one limit; the 2**N
        corners for the bending) against the mechanical limits that bound the poses.
        """
        p, n = self.params, self.n_inputs
        ends = self.raw(np.stack([np.full(n, p.p_min), np.full(n, p.p_max)]))["length"]
        bits = (np.arange(2 ** min(n, 12))[:, None] >> np.arange(n)) & 1
        bend = math.degrees(float(np.max(self.raw(np.where(bits == 1, p.p_max, p.p_min))["alpha"])))
        return (f"Table I: 0.1-0.5 m, bending up to 100 deg (A and k are not published). At the pressure "
                f"limits this model gives {ends[0]:.3f}-{ends[1]:.3f} m and up to {bend:.1f} deg; the mechanical "
                f"limits {p.length_min:.2f}-{p.length_max:.2f} m and {math.degrees(p.alpha_max):.0f} deg bound "
                "the poses: beyond them a pose is reported with within_limits: false, never clipped")


def solve_wrench(ops, phi_c, phi_s, phi_p, p, torque_alpha=0.0, torque_beta=0.0, force=0.0):
    """Corrected eq. 17: pose under an external wrench (MODELS.md errata).

    With ``tau_a = T_alpha/(A R)``, ``tau_b = T_beta/(A R)``:
    ``C1 alpha = tau_a + sqrt(Phi_c^2 + Phi_s^2 - tau_b^2)``,
    ``beta = atan2(Phi_s, Phi_c) - atan2(tau_b, -sqrt(Phi_c^2 + Phi_s^2 - tau_b^2))``,
    ``l_m = (A Phi_p - F)/(N k) + l0``. Returns ``(alpha, beta, l_m)``; beta wrapped to
    [0, 2 pi). At zero wrench this is eq. 18. ``torque_*`` in N m, ``force`` in N
    (positive = compressive, as in eq. 4).
    """
    n = p.n_bellows
    c1 = bending_constant(p)
    ta = torque_alpha / (p.area * p.radius)
    tb = torque_beta / (p.area * p.radius)
    root = ops.sqrt(phi_c * phi_c + phi_s * phi_s - tb * tb)
    alpha = (ta + root) / c1
    beta = ops.atan2(phi_s, phi_c) - ops.atan2(tb, -root)     # in (-2 pi, 2 pi)
    beta = kin.wrap_angle(ops, ops.if_else(beta <= -math.pi, beta + 2 * math.pi, beta))
    length = (p.area * phi_p - force) / (n * p.stiffness) + p.rest_length
    return alpha, beta, length


def balance_matrices(params: BellowsArmParams, area=None, stiffness=None, rest_length=None):
    """The linear part of the full force balance (:func:`equilibrium`), for given offsets.

    With bellows lengths ``l_i = l_m - R (bx cos theta_i + by sin theta_i)`` (eq. 2) and
    forces ``F_i = P_i A_i - k_i (l_i - l0_i)`` (eq. 1), the axial force ``sum F_i`` and the
    moments ``sum F_i R (cos, sin)(theta_i)`` are ``b0 + M u`` with ``u = (l_m, bx, by)`` and
    ``b0 = WA P + c`` (P: (N,) or (batch, N) pressures, Pa).

    Parameters
    ----------
    area, stiffness, rest_length : arrays (N,) (m^2, N/m, m) or None (the uniform parameter)

    Returns
    -------
    WA : (3, N) m^2 (rows 2, 3 times m): the pressure's share of ``b0``
    c : (3,) N (rows 2, 3: N m): the springs' rest-length share of ``b0``
    M : (3, 3): ``d(b0 + M u)/du`` without the payload
    """
    n = params.n_bellows
    A = np.broadcast_to(params.area if area is None else np.asarray(area, float), (n,))
    k = np.broadcast_to(params.stiffness if stiffness is None else np.asarray(stiffness, float), (n,))
    l0 = np.broadcast_to(params.rest_length if rest_length is None
                         else np.asarray(rest_length, float), (n,))
    R = params.radius
    th = bellows_angles(params)
    wvec = np.stack([np.ones(n), R * np.cos(th), R * np.sin(th)])      # (3, n)
    # F_i = P_i A_i + k_i l0_i - k_i [1, -R c_i, -R s_i] . u
    G = np.stack([np.ones(n), -R * np.cos(th), -R * np.sin(th)], axis=1)  # (n, 3)
    M = -(wvec * k) @ G                                                   # (3, 3)
    return wvec * A, wvec @ (k * l0), M


def balance_residual(ops, u, b0, M, mg):
    """Residual of the full force balance at ``u = (l_m, bx, by)``, written once for
    :func:`equilibrium` (numpy, batched) and :func:`equilibrium_function` (CasADi).

    ``sum F_i + m g cos(alpha)`` and ``sum F_i R (cos, sin)(theta_i) + m g l_m (1 - cos
    alpha)/alpha^2 (bx, by)``: the linear part ``b0 + M u`` (:func:`balance_matrices`) plus
    the hanging payload's pull and moment (exact eq. 19 in vector form). ``u``, ``b0``:
    3 scalar-likes each (floats, (batch,) arrays or SX); ``M``: 3x3 (indexable
    ``M[i][j]``); ``mg``: payload weight, N. Returns a list of 3 (N, N m, N m).
    """
    l, bx, by = u
    y = bx * bx + by * by
    f = kin.cosc_sq(ops, y)
    ext = (mg * kin.cos_sq(ops, y), mg * l * f * bx, mg * l * f * by)
    return [b0[i] + M[i][0] * l + M[i][1] * bx + M[i][2] * by + ext[i] for i in range(3)]


#: Newton steps of :func:`equilibrium_function`: from the unloaded start, 5 reach the
#: solver's tolerance for payloads up to the 20 kg of Table I over the whole pressure box
#: (tests); the rest is margin (a converged step changes nothing)
EQUILIBRIUM_STEPS = 8


def equilibrium_function(n: int, steps: int = EQUILIBRIUM_STEPS):
    """A fast Newton solve of the force balance of :func:`equilibrium` as one CasADi function,
    for one sample.

    Plain Newton steps (no line search) from the unloaded start, ``steps`` times unrolled, on
    the residual of :func:`balance_residual` (its Jacobian by CasADi's AD rather than the
    numpy solver's analytic one): where it converges to a physical pose
    (:func:`physical_pose`) that is the root :func:`equilibrium` finds; with a heavy payload
    on a bent arm it may not converge, or converge to a root that is not a pose of the arm,
    so the caller checks both. Inputs: ``p`` (n,) Pa, ``mg`` (N), and ``WA`` (3, n),
    ``c`` (3,), ``M`` (3, 3) of :func:`balance_matrices` (so one function serves every
    offset draw of an arm with n bellows). Output ``out`` (10,): ``l_m`` (m), ``bx``,
    ``by``, ``alpha``, ``beta`` (rad), tip ``x, y, z`` (m), the largest residual after the
    last step (N), and ``max |b0|`` (N, the scale of the convergence test): the caller
    accepts the result when the residual is below ``tol * max(1, scale)``, as
    :func:`equilibrium` does, and the pose is physical, and uses :func:`equilibrium` otherwise.
    """
    import casadi as ca

    from ..backend import CASADI as ops

    P = ca.SX.sym("p", n)
    mg = ca.SX.sym("mg")
    WA = ca.SX.sym("WA", 3, n)
    c = ca.SX.sym("c", 3)
    M = ca.SX.sym("M", 3, 3)
    b0 = ca.mtimes(WA, P) + c
    Mrows = [[M[i, j] for j in range(3)] for i in range(3)]
    b0s = [b0[i] for i in range(3)]
    u = ca.solve(M, -b0)                                           # unloaded start
    U = ca.SX.sym("u", 3)
    r = ca.vertcat(*balance_residual(ops, [U[0], U[1], U[2]], b0s, Mrows, mg))
    newton = ca.Function("newton", [U, P, mg, WA, c, M], [U - ca.solve(ca.jacobian(r, U), r), r])
    for _ in range(steps):
        u, _ = newton(u, P, mg, WA, c, M)
    _, res = newton(u, P, mg, WA, c, M)
    l, bx, by = u[0], u[1], u[2]
    alpha, beta = kin.bend_angles(ops, bx, by)
    tip = kin.cc_tip(ops, l, bx, by)
    out = ca.vertcat(l, bx, by, alpha, beta, *tip, ca.mmax(ca.fabs(res)), ca.mmax(ca.fabs(b0)))
    return ca.Function("extensa_equilibrium", [P, mg, WA, c, M], [out], ["p", "mg", "WA", "c", "M"], ["out"])


def physical_pose(params: BellowsArmParams, length, bend) -> np.ndarray:
    """Whether poses are poses of the arm at all: every bellows longer than 0 and ``alpha < pi``.

    ``length``: (batch,) m; ``bend``: (batch, 2) rad. A pose outside the mechanical limits
    (:func:`pose_violations`) can be physical; one with a bellows of negative length (eq. 2:
    ``l_i = l_m - R (bx cos theta_i + by sin theta_i)``) or bent by pi or more cannot. The force
    balance with a heavy payload has such roots (the payload's moment changes sign with
    ``l_m``), which :func:`equilibrium` must not land on. Returns (batch,) bool.
    """
    l = np.atleast_1d(np.asarray(length, float))
    b = np.atleast_2d(np.asarray(bend, float))
    th = bellows_angles(params)
    shortest = l - params.radius * np.max(b[:, :1] * np.cos(th) + b[:, 1:2] * np.sin(th), axis=1)
    return (shortest > 0) & (b[:, 0] * b[:, 0] + b[:, 1] * b[:, 1] < math.pi ** 2)


#: halvings of the Newton step :func:`equilibrium` tries before it keeps the iterate
_LINE_SEARCH_STEPS = 40


def equilibrium(params: BellowsArmParams, pressures, payload: float = 0.0,
                area=None, stiffness=None, rest_length=None, tol: float = 1e-12,
                max_iter: int = 50):
    """Full force balance with per-bellows area, spring rate and rest length (numpy).

    Solves, for ``u = (l_m, bx, by)``, with bellows lengths
    ``l_i = l_m - R (bx cos theta_i + by sin theta_i)`` (eq. 2) and forces
    ``F_i = P_i A_i - k_i (l_i - l0_i)`` (eq. 1):

    ``sum F_i + m g cos(alpha) = 0`` and
    ``sum F_i R (cos, sin)(theta_i) + m g l_m (1 - cos alpha)/alpha^2 (bx, by) = 0``,

    the hanging payload's pull and moment (exact eq. 19 in vector form;
    :func:`balance_residual`, shared with the compiled single-sample solve
    :func:`equilibrium_function`). Without offsets it has the closed form of
    :func:`extensa_equations`. Solved here, batched, by Newton's method with the analytic
    Jacobian and a backtracking line search, from the unloaded (linear) solution with the
    payload's effect applied as the closed form's exact solve starts: eq. 20's bend
    (:func:`eq20_scale`) and eq. 19's length at that bend.

    Why not the plain Newton iteration from the unloaded pose: with a heavy payload on a bent
    arm (100 kg at a bend of 2 rad) the payload's moment there is far from the one at the
    root, the full steps leave the arm's poses and either diverge or end on a root with a
    negative length (e.g. -1.28 m and alpha 16.9 rad at 100 kg; -0.005 m and 2.3 rad at
    500 kg). From that start Newton converges in about four steps over the whole
    pressure box for payloads up to 500 kg (tests), past the 461.8 kg at which the default arm
    hangs at ``length_max`` even with every bellows at ``p_min`` (the simulated rig refuses
    heavier payloads). The line search halves a step until it lowers the
    squared residual and, from a physical pose (:func:`physical_pose`), stays physical; the
    full step is taken whenever it does, so where the plain iteration converged the root is
    the same. ``physical`` in the result says whether the pose is one of the arm.

    Parameters
    ----------
    pressures : array (N,) or (batch, N), Pa
    payload : kg
    area, stiffness, rest_length : arrays (N,) or None (use the uniform parameter)
    tol : convergence test, largest residual below ``tol * max(1, max |b0|)`` (N)
    max_iter : most Newton steps

    Returns
    -------
    dict with ``length`` (batch,), ``bend`` (batch, 2), ``alpha``, ``beta``, ``tip`` (batch, 3),
    ``residual`` (batch,) the largest force residual (N), ``converged`` (batch,) bool (the
    residual passed ``tol``), ``physical`` (batch,) bool (:func:`physical_pose`).
    """
    n = params.n_bellows
    P, single = as_batch(pressures, n)
    WA, c, M = balance_matrices(params, area, stiffness, rest_length)
    b0 = P @ WA.T + c                                                      # (batch, 3)
    mg = payload * params.gravity
    ops = NUMPY
    u = np.linalg.solve(M, -b0.T).T                                        # unloaded pose
    if mg:
        # eq. 20's bend and eq. 19's length at that bend, as the closed form's exact solve starts
        # (eq. 21's cos of the unloaded alpha would shorten a strongly bent arm: a poor start)
        s = eq20_scale(bending_constant(params), mg / (params.area * params.radius), u[:, 0])
        y = s * s * (u[:, 1] ** 2 + u[:, 2] ** 2)
        u = np.stack([eq19_length(ops, u[:, 0], mg / (n * params.stiffness), y), s * u[:, 1], s * u[:, 2]], axis=1)

    def residual(u):
        return np.stack(balance_residual(ops, (u[:, 0], u[:, 1], u[:, 2]), b0.T, M, mg), axis=1)

    res = residual(u)
    limit = tol * max(1.0, float(np.max(np.abs(b0))))
    for _ in range(max_iter):
        done = np.max(np.abs(res), axis=1) < limit
        if np.all(done):
            break
        l, bx, by = u[:, 0], u[:, 1], u[:, 2]
        y = bx * bx + by * by
        f = kin.cosc_sq(ops, y)
        df = kin.dcosc_sq(ops, y)
        J = np.broadcast_to(M, (u.shape[0], 3, 3)).copy()
        dcos = -(f + y * df)                 # d cos_sq / dy
        J[:, 0, 1] += mg * dcos * 2 * bx
        J[:, 0, 2] += mg * dcos * 2 * by
        J[:, 1, 0] += mg * f * bx
        J[:, 2, 0] += mg * f * by
        J[:, 1, 1] += mg * l * (f + bx * df * 2 * bx)
        J[:, 1, 2] += mg * l * bx * df * 2 * by
        J[:, 2, 1] += mg * l * by * df * 2 * bx
        J[:, 2, 2] += mg * l * (f + by * df * 2 * by)
        step = np.linalg.solve(J, res[..., None])[..., 0]
        inside = physical_pose(params, u[:, 0], u[:, 1:])
        norm = np.sum(res * res, axis=1)
        t = np.ones(u.shape[0])
        for _ in range(_LINE_SEARCH_STEPS):
            trial = u - t[:, None] * step
            rt = residual(trial)
            # converged samples take the full step (rounding may raise their residual a little)
            ok = (done | (np.sum(rt * rt, axis=1) <= (1 - 1e-4 * t) * norm)) & \
                (physical_pose(params, trial[:, 0], trial[:, 1:]) | ~inside)
            if np.all(ok):
                break
            t = np.where(ok, t, 0.5 * t)
        u = np.where(ok[:, None], trial, u)
        res = np.where(ok[:, None], rt, res)
    l, bx, by = u[:, 0], u[:, 1], u[:, 2]
    alpha, beta = kin.bend_angles(ops, bx, by)
    tip = np.stack(kin.cc_tip(ops, l, bx, by), axis=1)
    out = {"length": l, "bend": np.stack([bx, by], axis=1), "alpha": alpha, "beta": beta,
           "tip": tip, "residual": np.max(np.abs(res), axis=1),
           "converged": np.max(np.abs(res), axis=1) < limit,
           "physical": physical_pose(params, l, np.stack([bx, by], axis=1))}
    if single:
        out = {key: v[0] for key, v in out.items()}
    return out
