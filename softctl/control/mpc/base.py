"""Shared part of the MPC controllers: reference preview, command history, offset-free
correction, fallback to the last feasible plan, the final clip of every command."""
from __future__ import annotations

import math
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
        """Next pressure command (n,), Pa, for the estimate ``x``; details in :attr:`info`."""
        t0 = time.perf_counter()
        if self.reference is None:
            raise InputError("no reference: call set_reference() or set_target() first")
        x0 = _vector(x.pressures, self.n, "estimate pressures")
        payload = check_payload(x.payload)
        ref = np.asarray(self.reference.preview(float(x.t), self.settings.dt, self.N), float)
        if ref.shape != (self.N, 3) or not math.isfinite(float(ref.sum())):
            raise ShapeError(f"reference preview must be a finite ({self.N}, 3) array; "
                             f"got shape {ref.shape}")
        self._x0 = x0
        self._update_disturbance(x0, payload, x.sensors)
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
                     "disturbance": self.disturbance.copy()}
        return u_sent.copy()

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
        complete set of their pose readings (:meth:`measured_tip`: a chain's segments)."""
        if not sensors:
            return
        tip_meas = self.measured_tip(sensors)
        if tip_meas is not None:
            g = self.settings.disturbance_gain
            tip = self.pred.pose_at(x0, payload)["tip"]
            self.disturbance = self.disturbance + g * (tip_meas - tip - self.disturbance)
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
        g = self.settings.disturbance_gain
        self.disturbance = self.disturbance + g * (tip_meas - pose["tip"] - self.disturbance)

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


