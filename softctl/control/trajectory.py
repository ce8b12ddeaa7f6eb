"""Reference trajectories for tracking: built-in shapes, CSV files, preview, workspace check.

A :class:`Trajectory` holds sample times and tip positions (m, base frame), and is
interpolated linearly at any time (held at its ends). It serves the MPC's reference
preview (:meth:`Trajectory.preview`).

Built-ins (:func:`builtin`):

* ``figure8``: for ExtenSA-type arms (models with ``bend``/``length`` outputs) the
  benchmark shape of the MPC issue, in pose space: bend vector
  ``b = (40 + 20 sin wt, 15 sin 2wt)`` deg (bending 20-60 deg, a 1:2 Lissajous
  figure-eight), length ``0.35 + 0.03 sin 2wt`` m (0.32-0.38 m), one loop per
  ``period``; for other models a 1:2 Lissajous path generated in pressure space
  (around the middle of the pressure box, along the directions that move the tip in
  x and in y), so that it is reachable by construction;
* ``circle``: as figure8 with a 1:1 Lissajous (a loop at constant bending);
* ``step``: hold the first pose of ``figure8`` for a quarter period, then step to its
  point at a quarter period.

Every built-in starts where the arm is at rest, at its vented pressures (0 Pa, clipped to
the pressure limits), and joins its shape smoothly: the reference is
``rest + s(t) (shape(t) - rest)``, with ``s`` the quintic smooth step
``10 x^3 - 15 x^4 + 6 x^5`` (zero speed and acceleration at both ends) of ``x = t /
approach`` over the first ``approach`` seconds (:data:`APPROACH_S`, at most a quarter of
the duration). The blend is taken where the shape is defined: in pose space (bend vector,
length) for ExtenSA-type arms, in pressure space for the others, so each blended point is
a convex combination of two reachable points of a space in which the reachable set is
convex (the ExtenSA pose is linear in the pressures; the pressure box is a box). The
tracking error of a run is then the controller's error, not the jump from rest to the
shape's first point. ``approach=0`` gives the bare shape (a periodic reference).

A CSV file has a header and columns ``t,x,y,z`` (tip, m) or ``t,alpha,beta,length``
(rad, rad, m; converted to the tip with the constant-curvature map of the model's
``length``/``bend`` outputs, i.e. for ExtenSA-type arms); time must increase strictly, and
an angle beyond a full turn (``|alpha|`` or ``|beta|`` > 2 pi: degrees written for rad) is
refused. Errors name the file, line and column (:func:`softctl.io.read_numeric_csv`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import kinematics as kin
from ..backend import NUMPY
from ..errors import FileFormatError, InputError, UnknownNameError

BUILTINS = ("figure8", "circle", "step")
#: default time over which a built-in joins its shape from the rest pose, s
APPROACH_S = 1.5


@dataclass(frozen=True)
class Trajectory:
    """Tip reference over time.

    Attributes
    ----------
    t : (T,) strictly increasing times, s
    tip : (T, 3) tip positions, m
    name : where it came from
    pose : (T, 3) ``(bx, by, length)`` (rad, rad, m) when defined in pose space, else None
    """

    t: np.ndarray
    tip: np.ndarray
    name: str = ""
    pose: np.ndarray | None = None

    def __post_init__(self):
        t = np.asarray(self.t, float)
        if t.ndim != 1 or t.size < 1:
            raise InputError("trajectory needs at least one sample time")
        if np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0))
            raise InputError(f"trajectory time must increase: t[{i + 1}] = {t[i + 1]} <= t[{i}] = {t[i]}")

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def at(self, times) -> np.ndarray:
        """Tip positions (len(times), 3), m, linearly interpolated, held at the ends.

        On a uniformly sampled trajectory (the built-ins, resampled files) the segment
        index is computed from the time rather than searched: the run loop asks for the
        horizon's reference every step. The values agree with the search to rounding.
        """
        times = np.atleast_1d(np.asarray(times, float))
        t = self.t
        if t.size == 1:
            return np.repeat(self.tip, times.size, axis=0)
        g = self._grid()
        if g is not None:
            t0, h, last, dtip = g
            s = np.minimum(np.maximum((times - t0) / h, 0.0), last)
            i = np.minimum(s.astype(np.intp), last - 1)
            return self.tip[i] + (s - i)[:, None] * dtip[i]
        tc = np.minimum(np.maximum(times, t[0]), t[-1])
        i = np.clip(np.searchsorted(t, tc, side="right") - 1, 0, t.size - 2)
        w = ((tc - t[i]) / (t[i + 1] - t[i]))[:, None]
        return self.tip[i] * (1 - w) + self.tip[i + 1] * w

    def _grid(self):
        """``(t0, h, last index, tip differences (T, 3))`` of a uniform sampling, else None;
        computed once (the dataclass is frozen, so the samples do not change)."""
        g = self.__dict__.get("_grid_cache", False)
        if g is False:
            tt = np.asarray(self.t, float)
            h = float(tt[1] - tt[0]) if tt.size > 1 else 0.0
            g = None
            if tt.size > 2 and np.allclose(np.diff(tt), h, rtol=1e-9, atol=0):
                tip = np.asarray(self.tip, float)
                g = (float(tt[0]), h, tt.size - 1, np.vstack([np.diff(tip, axis=0), np.zeros((1, 3))]))
            object.__setattr__(self, "_grid_cache", g)
        return g

    def preview(self, t: float, dt: float, n: int) -> np.ndarray:
        """Reference at ``t + dt, ..., t + n dt`` (n, 3), m: the MPC's horizon preview.

        Same values as :meth:`at`; on a uniformly sampled trajectory the segment index is
        computed directly (the controller calls this every step), and when ``dt`` is a whole
        number of sample steps and ``t`` a sample time (to 1e-9 of a step) the preview is
        those samples themselves, a read-only view (interpolation would add at most 1e-9
        of a sample's difference).
        """
        c = self.__dict__.get("_preview_cache")
        if c is None or c[0] != (dt, n):
            tt = self.t
            h = float(tt[1] - tt[0]) if tt.size > 1 else 0.0
            uniform = tt.size > 2 and np.allclose(np.diff(tt), h, rtol=1e-9, atol=0)
            dtip = np.vstack([np.diff(self.tip, axis=0), np.zeros((1, 3))])
            steps = dt * np.arange(1, n + 1)
            # the preview's step a whole number of samples: a preview starting on a sample
            # is every stride-th sample (a read-only view), no interpolation
            ratio = dt / h if uniform else 0.0
            stride = round(ratio) if uniform and abs(ratio - round(ratio)) <= 1e-12 * ratio else 0
            tip = np.asarray(self.tip, float).view()
            tip.flags.writeable = False
            c = ((dt, n), uniform, steps / h if uniform else steps, h, dtip, stride, tip)
            object.__setattr__(self, "_preview_cache", c)
        _, uniform, steps, h, dtip, stride, tip = c
        if not uniform:
            return self.at(t + steps)
        last = self.t.size - 1
        s0 = (t - self.t[0]) / h
        if stride:
            i0 = round(s0)
            if abs(s0 - i0) <= 1e-9 and 0 <= i0 and i0 + stride * n <= last:
                return tip[i0 + stride: i0 + stride * n + 1: stride]
        s = np.minimum(np.maximum(s0 + steps, 0.0), last)
        i = s.astype(np.intp)
        return self.tip[i] + (s - i)[:, None] * dtip[i]

    def resample(self, dt: float, duration: float | None = None) -> "Trajectory":
        """Samples every ``dt`` s from ``t[0]`` over ``duration`` (default: the whole)."""
        dur = self.duration if duration is None else float(duration)
        times = self.t[0] + dt * np.arange(sample_count(dur, dt, "a resampled trajectory"))
        return Trajectory(times, self.at(times), self.name)


def sample_count(duration: float, dt: float, what: str = "a trajectory") -> int:
    """Samples of ``duration`` s every ``dt`` s (both ends included), checked against the
    memory limit (:mod:`softctl.budget`) before anything is allocated."""
    from ..budget import check_samples

    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt = {dt!r} s must be finite and > 0")
    if not (math.isfinite(duration) and duration >= 0):
        raise InputError(f"duration = {duration!r} s must be finite and >= 0")
    n = math.floor(duration / dt + 1e-9) + 1
    return check_samples(f"{what} of {duration:g} s every {dt:g} s", n)


def _has_pose(model) -> bool:
    f = model.casadi_function(None)
    names = {f.name_out(i) for i in range(f.n_out())}
    return {"bend", "length"} <= names


def _benchmark_pose(model) -> bool:
    """The pose-space benchmark shape is for ExtenSA-type arms: a pose (bend, length) and the
    bending limit of a bellows arm (the silicone module's 150 mm cannot reach its 0.35 m)."""
    return hasattr(model.params, "alpha_max") and _has_pose(model)


def smooth_step(x) -> np.ndarray:
    """``10 x^3 - 15 x^4 + 6 x^5`` of ``x`` clipped to [0, 1]: 0 -> 1 with zero speed and
    acceleration at both ends."""
    x = np.clip(np.asarray(x, float), 0.0, 1.0)
    return x ** 3 * (10.0 + x * (-15.0 + 6.0 * x))


def rest_pressures(model) -> np.ndarray:
    """The vented pressures the arm starts from, (n,) Pa: 0 Pa clipped to the limits."""
    lo, hi = (np.asarray(v, float) for v in model.pressure_limits())
    return np.clip(np.zeros(model.n_inputs), lo, hi)


def pose_to_tip(bx, by, length) -> np.ndarray:
    """CC tip (T, 3) m of bend vectors (rad) and lengths (m) (ExtenSA-type arms)."""
    return np.stack(kin.cc_tip(NUMPY, np.asarray(length, float), np.asarray(bx, float),
                               np.asarray(by, float)), axis=1)


def figure8_pose(t, period: float = 10.0, ratio: int = 2):
    """The benchmark figure-eight in pose space: ``(bx, by, length)`` arrays (rad, rad, m)."""
    w = 2 * math.pi / period
    bx = np.radians(40.0 + 20.0 * np.sin(w * t))
    by = np.radians(15.0 * np.sin(ratio * w * t)) if ratio == 2 else np.radians(20.0 * np.cos(w * t))
    length = 0.35 + 0.03 * np.sin(2 * w * t)
    return bx, by, length


def _pressure_lissajous(model, t, period, ratio):
    """A tip path traced by pressures p(t) = p_mid + A1 sin(wt) v1 + A2 sin(r wt) v2.

    v1, v2: pressure directions of least norm that move the tip along x and y at
    p_mid (from the model's CasADi Jacobian); amplitudes use 35 % of the room to the
    pressure bounds, so the path is reachable.
    """
    import casadi as ca

    lo, hi = (np.asarray(v, float) for v in model.pressure_limits())
    mid = 0.5 * (lo + hi)
    f = model.casadi_function(["tip"])
    P = ca.SX.sym("p", model.n_inputs)
    extra = [0.0] * (f.n_in() - 1)
    J = np.asarray(ca.Function("j", [P], [ca.jacobian(f(P, *extra), P)])(mid))
    pinv = np.linalg.pinv(J)
    v1, v2 = pinv[:, 0], pinv[:, 1]
    room = 0.5 * (hi - lo)

    def amp(v):
        m = np.max(np.abs(v) / room)
        return 0.35 / m if m > 0 else 0.0

    w = 2 * math.pi / period
    P = (mid[None, :] + amp(v1) * np.sin(w * t)[:, None] * v1[None, :]
         + amp(v2) * (np.sin(ratio * w * t) if ratio != 1 else np.cos(w * t))[:, None] * v2[None, :])
    return np.asarray(model.raw(P)["tip"], float), P


def builtin(name: str, model, duration: float = 10.0, dt: float = 0.02,
            period: float | None = None, approach: float | None = None) -> Trajectory:
    """Built-in trajectory ``name`` (figure8, circle, step) for ``model``, sampled every dt.

    Parameters
    ----------
    duration, dt : s
    period : s of one loop of the shape (default: the duration)
    approach : s over which the reference joins the shape from the rest pose (module
        docstring); default :data:`APPROACH_S`, at most a quarter of the duration; 0: none
    """
    if name not in BUILTINS:
        raise UnknownNameError(f"unknown trajectory {name!r}; built-in: {', '.join(BUILTINS)}, "
                               "or a CSV file t,x,y,z / t,alpha,beta,length")
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"duration = {duration!r} s must be > 0")
    if period is not None and not (math.isfinite(period) and period > 0):
        raise InputError(f"period = {period!r} s must be finite and > 0")
    ta = min(APPROACH_S, duration / 4) if approach is None else float(approach)
    if not (math.isfinite(ta) and ta >= 0):
        raise InputError(f"approach = {approach!r} s must be finite and >= 0")
    period = float(period if period is not None else max(duration, 1e-9))
    t = dt * np.arange(sample_count(duration, dt, f"trajectory {name!r}"))
    ratio = 1 if name == "circle" else 2
    ts = t
    if name == "step":
        ts = np.where(t < period / 4, 0.0, period / 4)
    s = smooth_step(t / ta)[:, None] if ta > 0 else np.ones((t.size, 1))
    if _benchmark_pose(model):
        pose = np.stack(figure8_pose(ts, period, ratio), axis=1)
        rest = model.raw(rest_pressures(model)[None, :])
        rest_pose = np.array([*np.ravel(rest["bend"])[:2], float(np.ravel(rest["length"])[0])])
        pose = rest_pose + s * (pose - rest_pose)
        bx, by, length = pose.T
        return Trajectory(t, pose_to_tip(bx, by, length), name, pose)
    _, P = _pressure_lissajous(model, ts, period, ratio)
    p0 = rest_pressures(model)
    P = p0 + s * (P - p0)
    return Trajectory(t, np.asarray(model.raw(P)["tip"], float).reshape(-1, 3), name)


def from_csv(path, model=None) -> Trajectory:
    """Trajectory from a CSV with header ``t,x,y,z`` or ``t,alpha,beta,length``.

    Raises
    ------
    FileFormatError : missing column, non-numeric cell (line and column named),
        non-increasing time (line named), an angle beyond a full turn (line and column
        named), pose columns for a model without a pose.
    """
    from ..budget import check_file
    from ..io import read_numeric_csv

    check_file(path, "trajectory file")
    data, header = read_numeric_csv(path)
    if header is None:
        raise FileFormatError(f"{path} line 1: a header is required: t,x,y,z or t,alpha,beta,length")
    if {"alpha", "beta", "length"} & set(header) and not {"x", "y", "z"} <= set(header):
        cols = ["t", "alpha", "beta", "length"]
    else:
        cols = ["t", "x", "y", "z"]
    extra = [c for c in header if c not in cols]
    if extra:
        both = " (both a tip and a pose: give one)" if {"x", "y", "z"} <= set(header) and cols[1] == "x" \
            and extra and set(extra) & {"alpha", "beta", "length"} else ""
        raise FileFormatError(f"{path} line 1: column {extra[0]!r} is not a trajectory column{both}; the header is "
                              "t,x,y,z or t,alpha,beta,length (nothing else is read, so nothing is ignored)")
    data, _ = read_numeric_csv(path, required=cols)
    t = data[:, 0]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise FileFormatError(f"{path} line {i + 2}, column 1: time {t[i]:g} s does not increase "
                              f"(previous {t[i - 1]:g} s)")
    if cols[1] == "x":
        return Trajectory(t, data[:, 1:4].copy(), str(path))
    if model is not None and not _has_pose(model):
        raise FileFormatError(f"{path}: columns alpha,beta,length need a model with a pose "
                              f"(bend, length); {model.name} has none: give t,x,y,z")
    alpha, beta, length = data[:, 1], data[:, 2], data[:, 3]
    for k, name in ((1, "alpha"), (2, "beta")):
        # an angle beyond a full turn is one written in degrees: the pose it names would be
        # wound round several times, and the run would chase a tip nobody meant
        over = np.nonzero(np.abs(data[:, k]) > 2 * math.pi)[0]
        if over.size:
            i, v = int(over[0]), float(data[over[0], k])
            raise FileFormatError(f"{path} line {i + 2}, column {header.index(name) + 1}: {name} = {v:g} rad is "
                                  f"more than a full turn (|{name}| <= 2 pi = 6.2832 rad): angles are in rad "
                                  f"({v:g} deg = {math.radians(v):.4g} rad)")
    bx, by = alpha * np.cos(beta), alpha * np.sin(beta)
    return Trajectory(t, pose_to_tip(bx, by, length), str(path), np.stack([bx, by, length], axis=1))


def load(spec: str, model, duration: float | None = None, dt: float = 0.02,
         period: float | None = None) -> Trajectory:
    """``spec`` is a built-in name or a CSV path."""
    if spec in BUILTINS:
        return builtin(spec, model, duration if duration is not None else 10.0, dt, period)
    from pathlib import Path

    if not str(spec).strip():
        raise UnknownNameError(f"trajectory {spec!r} is empty: give a built-in ({', '.join(BUILTINS)}) or a CSV "
                               "file (t, x, y, z)")
    if Path(spec).is_dir():
        raise UnknownNameError(f"trajectory {spec} is a folder: give a built-in ({', '.join(BUILTINS)}) or a CSV "
                               "file (t, x, y, z)")
    if not Path(spec).exists():
        raise UnknownNameError(f"unknown trajectory {spec!r}: not a built-in "
                               f"({', '.join(BUILTINS)}) and no such file")
    return from_csv(spec, model)
