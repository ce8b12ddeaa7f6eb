"""Shared part of the MPC controllers: reference preview, command history, offset-free
correction, fallback to the last feasible plan, the final clip of every command."""
from __future__ import annotations

import logging
import math
import operator
import time
from dataclasses import replace

import numpy as np

from ... import kinematics as kin
from ...backend import NUMPY
from ...errors import InputError, ShapeError
from ...interfaces import Estimate
from ...models.base import check_payload
from ..prediction import PredictionModel, knot_matrix
from .settings import MPCSettings

_log = logging.getLogger(__name__)

#: an estimated pressure is plausible within its channel's bounds widened on either side by
#: this many times the widest channel's span (ExtenSA: [-100, 200] kPa -> [-400, 500] kPa);
#: beyond, the estimate is a sensor fault or a unit error, refused with :class:`InputError`
ESTIMATE_MARGIN = 1.0


class _Reference:
    """Constant tip target (m) as a preview source."""

    def __init__(self, tip):
        self.tip = np.asarray(tip, float).reshape(3)

    def preview(self, t, dt, n):
        return np.broadcast_to(self.tip, (n, 3))


class _GridReference:
    """Reference given on a time grid (the run loop's preview): used as it is when the
    controller asks for exactly that grid, interpolated (held at the ends) otherwise."""

    def __init__(self, times, values):
        self.t, self.v = times, values

    def preview(self, t, dt, n):
        tt = self.t
        if (tt.size >= n + 1 and abs(tt[0] - t) <= 1e-9 * max(1.0, abs(t))
                and abs((tt[1] - tt[0]) - dt) <= 1e-12 * max(1.0, dt)):
            return self.v[1: n + 1]
        times = t + dt * np.arange(1, n + 1)
        return np.stack([np.interp(times, tt, self.v[:, i]) for i in range(3)], axis=1)


class MPCBase:
    """Shared part of the two controllers: reference, history, disturbance, fallback.

    Parameters
    ----------
    model : arm model (``ArmModel`` interface)
    settings : :class:`MPCSettings` (or keyword overrides of the defaults)
    reference : object with ``preview(t, dt, n) -> (n, 3)`` tip positions (m), e.g. a
        :class:`~softctl.control.trajectory.Trajectory`; or set later with
        :meth:`set_reference` / :meth:`set_target`
    u_init : (n,) the command in force before the first step, Pa (default: zeros
        clipped to the bounds)

    Attributes
    ----------
    reach : the model's reach, m: the largest distance of its tip from the base over the
        pressure box (at zero payload; sampled at the box's corners for up to 10 channels,
        its centre and 256 seeded uniform points)
    innovation_max : the offset-free correction's bound, m (``settings.innovation_max``, or
        :attr:`reach`): see :meth:`_update_disturbance`
    estimate_lo, estimate_hi : (n,) the plausible range of an estimated pressure, Pa: the
        bounds widened by :data:`ESTIMATE_MARGIN` times the widest channel's span; an
        estimate outside it is refused (:class:`InputError`)
    disturbance_rejects : measured tips the offset-free correction rejected so far
    """

    name = "mpc"

    def __init__(self, model, settings: MPCSettings | None = None, reference=None, u_init=None,
                 **overrides):
        s = settings if settings is not None else MPCSettings()
        if overrides:
            s = replace(s, **overrides)
        self.settings = s
        self.model = model
        knots = s.knot_list() if self._uses_knots() else None
        self.pred = PredictionModel(model, s.dt, s.horizon, s.tau, s.dead_time,
                                    payload_model=s.payload_model, compile=s.compile)
        self.n, self.N = self.pred.n, self.pred.N
        self.lo, self.hi = self.pred.lo, self.pred.hi
        self.B, self.knots = knot_matrix(self.N, knots)
        self.K = self.knots.size
        d = self.pred.disc.delay_steps
        self.n_hist = d + 1
        u0 = np.zeros(self.n) if u_init is None else _vector(u_init, self.n, "u_init")
        u0 = np.clip(u0, self.lo, self.hi)
        self.hist = np.tile(u0, (self.n_hist, 1))        # u_{-d-1} .. u_{-1}
        self.u_last = u0.copy()
        self.plan = None                                   # (N, n) per-step plan of the last good solve
        self.plan_index = 0
        self.disturbance = np.zeros(3)
        self.reference = reference
        self.pins: dict[int, float] = {}
        self.info: dict = {}
        self.steps = 0
        apow, G = self.pred.response_matrices()
        self.apow = apow
        self.G_hist = G[:, :, : self.n_hist]                # (n, N, d+1)
        self.Gh = np.ascontiguousarray(self.G_hist.transpose(1, 2, 0))   # (N, d+1, n)
        Gf = G[:, :, self.n_hist:]                          # (n, N, N)
        self.T = np.einsum("ckm,mj->kjc", Gf, self.B)      # (N, K, n): x_k[c] += T[k,j,c] U_j[c]
        # shift of the knots by one step: U'_j = u_plan(t_j + 1), held after the horizon
        Bext = np.vstack([self.B, self.B[-1:] * 0])
        Bext[-1, -1] = 1.0
        self.B_shift = Bext[np.minimum(self.knots + 1, self.N)]
        self._tip_ok = self._check_pose_tip()
        margin = ESTIMATE_MARGIN * max(float(np.max(self.hi - self.lo)), 1.0)
        self.estimate_lo, self.estimate_hi = self.lo - margin, self.hi + margin
        self._est_lo, self._est_hi = self.estimate_lo.tolist(), self.estimate_hi.tolist()
        self.reach = self._tip_reach()
        im = s.innovation_max
        self.innovation_max = float(self.reach if im is None else im)
        if not (math.isfinite(self.innovation_max) and self.innovation_max > 0):
            raise InputError(f"the model's tip does not move over its pressure box (reach "
                             f"{self.reach!r} m): give MPCSettings.innovation_max")
        self._innovation_max_sq = self.innovation_max * self.innovation_max
        self.disturbance_rejects = 0
        self._reject_streak = 0
        self._innovation = None
        self._rejected = False

    def _tip_reach(self) -> float:
        """The model's reach, m (:attr:`reach`), from the controller's own stage function."""
        n, N = self.n, self.N
        lo, hi = self.lo, self.hi
        P = [0.5 * (lo + hi)[None, :]]
        if n <= 10:
            bits = (np.arange(2 ** n)[:, None] >> np.arange(n)) & 1
            P.append(lo + (hi - lo) * bits)
        P.append(lo + (hi - lo) * np.random.default_rng(0).random((256, n)))
        P = np.vstack(P)
        best = 0.0
        for i in range(0, P.shape[0], N):
            X = P[i: i + N]
            if X.shape[0] < N:                    # the stage function takes N rows: pad
                X = np.vstack([X, np.repeat(X[-1:], N - X.shape[0], axis=0)])
            tip = self.pred.evaluate_stages(X, 0.0)[0]
            best = max(best, float(np.max(np.sqrt(np.sum(tip * tip, axis=1)))))
        return best

    def _uses_knots(self) -> bool:
        return True

    @property
    def horizon(self) -> int:
        """Predicted steps N (the run loop sizes its reference preview with it)."""
        return self.N

    # -- reference -----------------------------------------------------------------------
    def set_reference(self, reference, values=None) -> None:
        """Reference preview source.

        Either an object with ``preview(t, dt, n) -> (n, 3)`` tip positions (m), e.g. a
        :class:`~softctl.control.trajectory.Trajectory`, or, as the run loop calls it,
        ``set_reference(times (m,), values (m, 3))``: tip positions at those times,
        interpolated for the preview.
        """
        if values is None:
            self.reference = reference
            return
        t = np.asarray(reference, float).ravel()
        v = np.asarray(values, float)
        if v.ndim != 2 or v.shape != (t.size, 3):
            raise ShapeError(f"reference values must have shape ({t.size}, 3); got {v.shape}")
        self.reference = _GridReference(t, v)

    def set_target(self, tip) -> None:
        """Track a constant tip position (3,), m."""
        self.reference = _Reference(tip)

    def pin_channel(self, channel: int, value: float | None) -> None:
        """Command ``channel`` to ``value`` (Pa) instead of optimising it; None releases it.

        For channels the tip does not depend on, such as the manipulator's gripper: the
        channel ramps to ``value`` at the rate bound and stays there, while the other
        channels track the reference. ``value`` must lie within the channel's bounds.
        """
        c = int(channel)
        if not 0 <= c < self.n:
            raise InputError(f"channel {channel!r} does not exist; the model has {self.n} (0..{self.n - 1})")
        if value is None:
            self.pins.pop(c, None)
            return
        v = float(value)
        if not (math.isfinite(v) and self.lo[c] <= v <= self.hi[c]):
            raise InputError(f"pin value {value!r} Pa of channel {c} is outside "
                             f"[{self.lo[c]:.6g}, {self.hi[c]:.6g}] Pa")
        self.pins[c] = v

    def _pinned_bounds(self):
        """Per-knot equal bounds (K, n) for the pinned channels: the value, reachable at the
        rate bound from the last command (NaN where not pinned)."""
        out = np.full((self.K, self.n), np.nan)
        r = self.settings.rate_max * (self.knots + 1.0)
        for c, v in self.pins.items():
            out[:, c] = np.clip(v, self.u_last[c] - r, self.u_last[c] + r)
        return out

    # -- the step ----------------------------------------------------------------------------
    def make_step(self, x: Estimate) -> np.ndarray:
        """Next pressure command (n,), Pa, for the estimate ``x``; details in :attr:`info`.

        An estimated pressure outside [:attr:`estimate_lo`, :attr:`estimate_hi`] (a sensor
        fault, pressures not in Pa) is an :class:`InputError` naming the value and the
        range; the step then changes nothing."""
        t0 = time.perf_counter()
        if self.reference is None:
            raise InputError("no reference: call set_reference() or set_target() first")
        x0 = _vector(x.pressures, self.n, "estimate pressures")
        self._check_estimate(x0)
        payload = check_payload(x.payload)
        ref = np.asarray(self.reference.preview(float(x.t), self.settings.dt, self.N), float)
        if ref.shape != (self.N, 3) or not math.isfinite(float(ref.sum())):
            raise ShapeError(f"reference preview must be a finite ({self.N}, 3) array; "
                             f"got shape {ref.shape}")
        self._x0 = x0
        self._update_disturbance(x0, payload, x.sensors)
        self._bound_disturbance()
        if self._rejected:
            self.disturbance_rejects += 1
        self._note_rejection(self._rejected, self._innovation)
        ok, U, status, iters = self._solve(x0, ref, payload)
        elapsed = time.perf_counter() - t0
        deadline = self.settings.deadline_s
        late = deadline is not None and elapsed > deadline
        if ok and not late and math.isfinite(U.sum()):
            plan = self._plan(U)
            self.plan, self.plan_index = plan, 0
            self._accept(U)
            u = plan[0]
            fallback = False
        else:
            fallback = True
            if late and ok:
                status = f"late ({elapsed * 1e3:.3f} ms > {deadline * 1e3:.3f} ms)"
            if self.plan is not None and self.plan_index + 1 < self.N:
                self.plan_index += 1
                u = self.plan[self.plan_index]
            else:
                u = self.u_last
            self._reject()
        rmax = self.settings.rate_max
        u_sent = np.minimum(np.maximum(u, self.u_last - rmax), self.u_last + rmax)
        np.minimum(np.maximum(u_sent, self.lo, out=u_sent), self.hi, out=u_sent)
        if self.n_hist > 1:
            self.hist[:-1] = self.hist[1:]
        self.hist[-1] = u_sent
        self.u_last = u_sent
        self.steps += 1
        spent = time.perf_counter() - t0
        self.info = {"status": status, "solve_time_s": spent, "solve_time": spent,
                     "fallback": fallback, "qp_iterations": iters, "solver": self.name,
                     "disturbance": self.disturbance.copy(),
                     **self._disturbance_info(self._rejected, self._innovation)}
        return u_sent.copy()

    def _check_estimate(self, x0) -> None:
        """:class:`InputError` when an estimated pressure of ``x0`` (n,) Pa is outside its
        plausible range [:attr:`estimate_lo`, :attr:`estimate_hi`]."""
        # on floats: four numpy calls cost several microseconds of a ~100 us step (x0 is finite here)
        xs = x0.tolist()
        if not (all(map(operator.le, self._est_lo, xs)) and all(map(operator.le, xs, self._est_hi))):
            c = int(np.argmax((x0 < self.estimate_lo) | (x0 > self.estimate_hi)))
            raise InputError(
                f"estimate pressures[{c}] = {x0[c]:.6g} Pa is outside the plausible range "
                f"[{self.estimate_lo[c]:.6g}, {self.estimate_hi[c]:.6g}] Pa of channel {c} (its bounds "
                f"[{self.lo[c]:.6g}, {self.hi[c]:.6g}] Pa widened by the widest channel's span): a "
                f"sensor fault or pressures not in Pa")

    def _disturbance_info(self, rejected, innovation) -> dict:
        return {"disturbance_rejects": int(self.disturbance_rejects),
                "disturbance_rejected": bool(rejected),
                "disturbance_innovation_m": innovation}

    def _note_rejection(self, rejected, innovation) -> None:
        """Log the first rejected measurement of a run of them (a warning), and the first
        accepted one after it (info): a glitching sensor at 1 kHz logs two lines, not a
        thousand a second."""
        if rejected:
            if self._reject_streak == 0:
                _log.warning("offset-free correction: measured tip rejected, %.3g m from the model's "
                             "tip (innovation_max %.3g m); the disturbance estimate is held until a "
                             "plausible reading (%d rejected so far)", innovation, self.innovation_max,
                             self.disturbance_rejects)
            self._reject_streak += 1
        elif innovation is not None and self._reject_streak:
            _log.info("offset-free correction: measured tip accepted again after %d rejected",
                      self._reject_streak)
            self._reject_streak = 0

    # -- offset-free correction ------------------------------------------------------------
    def _check_pose_tip(self) -> bool:
        """Whether the model's tip is the CC tip of its ``length`` and ``bend`` outputs.

        Then a measured pose (length, alpha, beta) gives a measured tip; otherwise pose
        sensors are not used for the disturbance estimate (the decision is recorded in
        :attr:`uses_pose_sensors`).
        """
        if not self.pred.has_pose:
            self.uses_pose_sensors = False
            return False
        rng = np.random.default_rng(0)
        ok = True
        for _ in range(3):
            p = self.lo + (self.hi - self.lo) * rng.random(self.n)
            pose = self.pred.pose_at(p, 0.0)
            tip = np.array(kin.cc_tip(NUMPY, pose["length"], *pose["bend"]), float)
            ok &= bool(np.allclose(tip, pose["tip"], atol=1e-9))
        self.uses_pose_sensors = ok
        return ok

    #: sensor keys of a tip tracker (m, base frame), used by every model
    TIP_KEYS = ("x", "y", "z")

    @property
    def measurement_keys(self) -> tuple:
        """Sensor keys the offset-free correction reads: a tip tracker's ``x, y, z`` always,
        and ``length``, ``alpha``, ``beta`` when the model's tip is their constant-curvature
        tip (:attr:`uses_pose_sensors`)."""
        pose = ("length", "alpha", "beta") if self._tip_ok else tuple(self.model.measured_tip_keys())
        return self.TIP_KEYS + pose

    def keys_read(self, reported) -> tuple:
        """The keys of :attr:`measurement_keys` the offset-free correction reads when the sensors
        report the keys ``reported``: a model's tip-reconstruction keys
        (:meth:`~softctl.models.base.ArmModel.measured_tip_keys`, a chain's ``s<i>.length``,
        ``s<i>.alpha``, ``s<i>.beta``) only as a complete set, since :meth:`measured_tip` is None
        without one of them (an IMU-only chain's angles are read by nothing here)."""
        keys = self.measurement_keys
        if self._tip_ok:
            return keys
        needed = set(self.model.measured_tip_keys())
        if needed <= set(reported):
            return keys
        return tuple(k for k in keys if k not in needed or k in self.TIP_KEYS)

    def measured_tip(self, sensors):
        """The tip (3,) m that ``sensors`` measure directly: a tip tracker (``x, y, z``), else a
        complete set of the model's pose readings it reconstructs the tip from
        (:meth:`~softctl.models.base.ArmModel.measured_tip`: a chain's segment encoders and
        IMUs); None when neither is there (or not finite)."""
        if all(k in sensors for k in self.TIP_KEYS):
            tip = np.array([float(sensors[k]) for k in self.TIP_KEYS])
            if math.isfinite(float(tip.sum())):
                return tip
        if self._tip_ok:
            return None
        return self.model.measured_tip(sensors)

    def _update_disturbance(self, x0, payload, sensors) -> None:
        """Filter the output disturbance ``d`` (m): the difference between a measured tip and
        the model's at the estimated pressures. The tip is measured by a tip tracker
        (``x, y, z``, any model; used first, as the direct measurement), or follows from the
        measured pose: for a single bending segment (:attr:`uses_pose_sensors`) from
        ``length``, ``alpha``, ``beta`` (missing ones from the model), for other models from a
        complete set of their pose readings (:meth:`measured_tip`: a chain's segments).

        A reading with a NaN or inf is no measurement: the step keeps ``d``. A finite one
        whose innovation ``|tip_meas - tip_model|`` exceeds :attr:`innovation_max` (default
        the arm's reach: no model mismatch moves the tip that far, a glitching tracker does)
        is rejected for this step: ``d`` is kept and ``info["disturbance_rejects"]`` counts
        it. ``d`` is filtered as ``d += g (innovation - d)``, a convex combination, so it
        stays within ``innovation_max`` too (:meth:`_bound_disturbance` makes sure)."""
        self._innovation = None
        self._rejected = False
        if not sensors:
            return
        tip_meas = self.measured_tip(sensors)
        if tip_meas is not None:
            tip = self.pred.pose_at(x0, payload)["tip"]
            self._filter_disturbance(tip_meas, tip)
            return
        if not self._tip_ok:
            return
        keys = [k for k in ("length", "alpha", "beta") if k in sensors]
        if not keys:
            return
        pose = self.pred.pose_at(x0, payload)
        length = float(sensors.get("length", pose["length"]))
        bx, by = pose["bend"]
        th = math.hypot(bx, by)
        if "alpha" in sensors and "beta" in sensors:
            a, b = float(sensors["alpha"]), float(sensors["beta"])
            bx, by = a * math.cos(b), a * math.sin(b)
        elif "alpha" in sensors and th > 1e-9:
            bx, by = bx * float(sensors["alpha"]) / th, by * float(sensors["alpha"]) / th
        elif "beta" in sensors:
            b = float(sensors["beta"])
            bx, by = th * math.cos(b), th * math.sin(b)
        vals = (length, bx, by)
        if not all(math.isfinite(v) for v in vals):
            return
        tip_meas = np.array(kin.cc_tip(NUMPY, length, bx, by), float)
        self._filter_disturbance(tip_meas, pose["tip"])

    def _filter_disturbance(self, tip_meas, tip) -> None:
        """One step of the disturbance filter with the measured tip ``tip_meas`` (3,) m and the
        model's ``tip`` (3,) m, unless the innovation is implausible (then only noted)."""
        # on floats, the operations of the C step in its order (the same IEEE results as numpy's
        # elementwise d + g (inn - d), in a third of its time)
        m0, m1, m2 = tip_meas.tolist()
        t0, t1, t2 = tip.tolist()
        i0, i1, i2 = m0 - t0, m1 - t1, m2 - t2
        n2 = i0 * i0 + i1 * i1 + i2 * i2
        self._innovation = math.sqrt(n2)
        if not n2 <= self._innovation_max_sq:
            self._rejected = True
            return
        g = self.settings.disturbance_gain
        d0, d1, d2 = self.disturbance.tolist()
        self.disturbance = np.array([d0 + g * (i0 - d0), d1 + g * (i1 - d1), d2 + g * (i2 - d2)])

    def _bound_disturbance(self) -> None:
        """Keep ``d`` within :attr:`innovation_max` (scaled back onto that sphere; a NaN or
        inf, which the filter cannot produce but a caller setting :attr:`disturbance` can,
        resets it to zero): the QP's residuals stay of the arm's size."""
        d0, d1, d2 = self.disturbance.tolist()
        if d0 * d0 + d1 * d1 + d2 * d2 <= self._innovation_max_sq:
            return
        big = max(abs(d0), abs(d1), abs(d2))
        if not math.isfinite(big):
            self.disturbance = np.zeros(3)
            return
        s0, s1, s2 = d0 / big, d1 / big, d2 / big
        r = big * math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        if r > self.innovation_max:
            self.disturbance = self.disturbance * (self.innovation_max / r)

    # -- subclass hooks ----------------------------------------------------------------------
    def free_response(self, x0) -> np.ndarray:
        """(N, n) predicted pressures, Pa, with the plan's knots all zero: the lag from the
        estimate ``x0`` (n,) Pa and the commands already sent (:attr:`hist`)."""
        if self.n_hist == 1:
            return self.apow * x0 + self.Gh[:, 0, :] * self.hist[0]
        return self.apow * x0 + (self.Gh * self.hist).sum(axis=1)

    def _solve(self, x0, ref, payload):  # pragma: no cover - overridden
        """One solve from the estimate ``x0`` (n,) Pa, the preview ``ref`` (N, 3) m and the
        payload (kg): returns ``(ok, U (K n,) Pa, status, iterations)``."""
        raise TypeError("_solve not defined")

    def _plan(self, U) -> np.ndarray:
        """The (N, n) per-step plan, Pa, of the solved knots ``U`` (K n,) Pa."""
        return self.B @ U.reshape(self.K, self.n)

    def _accept(self, U) -> None:
        pass

    def _reject(self) -> None:
        pass


def _vector(v, n, what) -> np.ndarray:
    try:
        a = np.asarray(v, float)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be numbers, got {v!r}") from None
    if a.shape != (n,):
        raise ShapeError(f"{what} must have shape ({n},); got {np.shape(v)}")
    # a finite sum means every entry is finite; only an inf/NaN sum needs the full check
    if not math.isfinite(float(a.sum())) and not np.all(np.isfinite(a)):
        raise InputError(f"{what} = {a.tolist()} contains NaN or inf")
    return a


