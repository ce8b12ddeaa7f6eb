"""Wiring check (``softctl hw identify``): which driver channel drives which bellows.

Procedure (every command through the plant's safety layer, as always): for each
driver channel ``c`` in turn, hold everything vented for ``settle`` s (the
baseline), then hold channel ``c`` alone at a small test pressure for ``settle`` s
(10 % of its upper limit, at most 10 kPa, unless given; a vacuum-only channel gets
the mirror image), and vent again. Values are averaged over the second half of
each hold, so the valve lag and the arm's settling are over; a hold whose channel
reading still moves between the third and the last quarter by more than
:data:`SETTLED_SHARE` (2 %) of the test pressure, beyond three standard errors of its
noise, means ``settle`` is too short for the valves, and identification stops with
an error rather than report (or write) what a transient says. What changes between
the baseline and the hold:

* the **pressure reading** of channel ``c`` (``reading``, Pa);
* the **motion**: the bend vector ``alpha (cos beta, sin beta)`` from an IMU, else
  the tip's x-y displacement from a tip tracker (either gives the bending
  direction), and the length from a length encoder.

The model says what the same test pressure on each of its inputs alone would do
(unloaded, the arm's own model: :meth:`ArmModel.raw`); a channel's motion is
compared with every input's prediction, and channels are assigned to inputs by
the smallest relative vector error ``|m - p_i| / |p_i|`` (an optimal one-to-one
assignment, :func:`scipy.optimize.linear_sum_assignment`). The direction of the
bend gives the bellows' azimuth (every model bends *away* from the pressurised
bellows, MODELS.md), so the channel's installation angle is reported with the
model's for comparison.

Classification of a channel (thresholds as fractions of the test pressure and of
the predicted motion, arguments of :func:`identify`):

=====================  ==============================================================
``ok``                 it moves the arm as one input predicts and delivers >= 75 %
``leaking``            it moves the arm the right way, but less: the motion delivers
                       less than ``1 - leak_tolerance`` (75 %) of the test pressure
                       (the pressure does not hold in the bellows)
``unconnected``        its pressure reading responds, the arm does not move
``dead``               neither its reading nor the arm responds
``no reading``         the arm moves, its pressure reading does not respond
``extra``              it moves the arm like an input that another channel drives better
=====================  ==============================================================

Sensor sign and scale: ``gain = reading / (delivered x test pressure)`` with
``delivered`` the motion's share of the prediction (projection ratio). A negative
gain is a sensor wired with the wrong sign; a gain off 1 by more than
``scale_tolerance`` (20 %) and more than its noise (below) is a mis-scaled sensor; either
goes into the map's ``pressure_gain`` (a sign flip as -1, a scale error as its value rounded to 0.01),
others count as 1 (the estimate is only as good as the model, about 10 % before a
calibration). A channel without motion has no
delivered pressure: its gain is not known.

The gain is a ratio of two averages over the holds, so it carries their noise: its standard
error ``gain_se`` (delta method, ``se(g)^2 = g^2 ((se_r / r)^2 + (se_d / d)^2)``) combines the
standard error of the reading's rise ``r`` (the sample variances of the channel's reading over
the second half of the baseline and of the hold, each over its sample count) and of the
delivered share ``d`` (the same for the motion, projected on the predicted direction). On the
simulated rig it is the spread of the gains over the IMU's noise seeds (the samples are
independent there); it does not contain the bellows' own differences (a) below: those do not
vary from hold to hold, so no hold's samples can show them, and they are in the tolerance instead.

The decision: a measured gain ``g = s x h x (1 + e)`` is the sensor's scale ``s`` times ``h``,
the gain a sound sensor shows on that bellows (the model's motion per pascal over the bellows'
own, which its area and spring rate set: ``|h - 1|`` up to ``scale_tolerance``, 20 %; the simulated
rig's 5 % offsets give ``h`` a spread of 5.6 %, 0.87-1.17 over 40 rigs), times the noise ``e``
(standard error ``gain_se``). The two are independent, so the margin a sound sensor (``s = 1``)
can reach adds in quadrature: a scale error is written only when
``| |g| - 1 | > hypot(scale_tolerance, SCALE_SIGMAS x gain_se)`` (:func:`scale_bound`; 3 standard
errors). Reading the tolerance as the 3-sigma range of ``h``, that is 3 standard
deviations of the sum, a 0.27 % two-sided chance per sound channel; whatever the tolerance
covers (Gaussian differences and noise), a sound sensor is called an error no more often than
the larger of 3-sigma noise and the tolerance alone with noise-free (long) holds, because
``hypot(tolerance, 3 se) / hypot(sd(h), se) >= min(tolerance / sd(h), 3)``. Adding the two margins linearly (``tolerance + 3 x gain_se``) would assume the worst bellows
and a 3-sigma noise excursion at once: at the default 1 s holds (``gain_se`` about 5 %, from the
IMU) it would ask for a gain off by 35 %, and a sensor reading 0.6 x on a bellows with ``h = 1.16``
(0.69 +- 0.05) would not be called an error.
A gain beyond the tolerance but within the bound is ``inconclusive`` (reported in the channel's
note and the problems, "hold longer": the standard error falls as one over the square root of
the hold's samples, and the bound to the tolerance) and counts as 1, so that noise near the
tolerance does not write a wrong map. The sign of a negative gain is written (a sign flip is
far outside any noise). The standard error treats the hold's samples as independent (white
sensor noise, as the simulated rig's).

What the gain's spread is made of: offsets of the arm's pose (a rest-length difference
that tilts the vented arm) cancel, because motion and reading are both differences from
the vented baseline just before, and the unloaded force balance is affine in the pressures.
What remains is (a) the bellows' own differences in area and spring rate, which move the
arm more or less per pascal than the model's one bellows does, and which a motion alone
cannot tell from a sensor's scale, and (b) the pose sensor's noise over the holds
(the simulated IMU's 0.5 deg on a 2.6 deg bend at 10 kPa: about 5 % per channel at
``settle = 1``, less with a longer hold). On the simulated rig (5 % hidden differences)
the gains of its exact pressure sensors come out 0.93-1.18 (seed 0); without the IMU's
noise they equal the rig's own per-bellows response to 0.3 %.

Limits: the arm is assumed unloaded (a payload scales the motion but keeps its
direction: the map is still found, ``delivered`` reads low). A length encoder alone
cannot tell the bellows apart (every one lengthens the arm alike): it finds dead,
unconnected and leaking channels, but no map. Inputs the model predicts no motion
for (a gripper) cannot be placed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .wiring import ChannelMap

#: statuses of a channel (module docstring)
STATUSES = ("ok", "leaking", "unconnected", "dead", "no reading", "extra", "skipped")


@dataclass
class ChannelFinding:
    """What one driver channel did (0-based indices; angles in rad, base frame).

    Attributes
    ----------
    channel : driver channel, 0-based
    status : one of :data:`STATUSES`
    bellows : model input it drives, 0-based (None: none)
    test_pressure : Pa
    reading : rise of its pressure reading, Pa
    motion : measured motion, the direction feature (2,) (rad for an IMU, m for a tip tracker)
        or None without one; length change (m) in ``length_change`` (nan without an encoder)
    direction : bending direction of the motion, rad in [0, 2 pi) (None without one)
    azimuth : the bellows' azimuth it implies (opposite the bend), rad; ``model_azimuth`` the
        model's for the assigned input; ``angle_error`` their wrapped difference
    delivered : share of the predicted motion, ~1 for a sound channel (None: no motion)
    gain : pressure-sensor gain, reading / delivered pressure (None: unknown)
    gain_se : its standard error from the holds' samples (module docstring; None: unknown)
    scale : ``"ok"`` (within ``scale_tolerance``), ``"error"`` (off 1 by more than
        :func:`scale_bound`, the tolerance and :data:`SCALE_SIGMAS` standard errors in
        quadrature: written into the map), ``"inconclusive"`` (between the two: not written, hold
        longer) or None (no gain)
    """

    channel: int
    status: str
    bellows: int | None
    test_pressure: float
    reading: float
    motion: np.ndarray | None = None
    length_change: float = math.nan
    direction: float | None = None
    azimuth: float | None = None
    model_azimuth: float | None = None
    angle_error: float | None = None
    delivered: float | None = None
    gain: float | None = None
    gain_se: float | None = None
    scale: str | None = None
    note: str = ""

    def as_dict(self) -> dict:
        """JSON-ready, 1-based channel and bellows, angles in degrees."""
        deg = (lambda a: None if a is None else math.degrees(a))   # noqa: E731
        return {"channel": self.channel + 1, "status": self.status,
                "bellows": None if self.bellows is None else self.bellows + 1,
                "test_pressure_pa": self.test_pressure, "reading_pa": self.reading,
                "length_change_m": None if not math.isfinite(self.length_change) else self.length_change,
                "direction_deg": deg(self.direction), "azimuth_deg": deg(self.azimuth),
                "model_azimuth_deg": deg(self.model_azimuth), "angle_error_deg": deg(self.angle_error),
                "delivered": self.delivered, "gain": self.gain, "gain_se": self.gain_se,
                "scale": self.scale, "note": self.note}


@dataclass
class IdentifyResult:
    """Outcome of :func:`identify`.

    Attributes
    ----------
    model : model name; input_names : its inputs (people's labels)
    n_driver : driver channels tested
    findings : one :class:`ChannelFinding` per driver channel, in channel order
    channel_map : the map found (None unless every input has exactly one channel)
    missing : model inputs (0-based) no channel drives
    swapped : against ``current`` (the map given before): ``(bellows, was, now)`` 0-based
    layout_rotation : circular mean of the angle errors of the mapped channels, rad
    sensors : the sensor keys used
    problems : why there is no map, or what needs attention
    """

    model: str
    input_names: list
    n_driver: int
    findings: list
    channel_map: ChannelMap | None
    missing: list
    swapped: list = field(default_factory=list)
    layout_rotation: float | None = None
    sensors: list = field(default_factory=list)
    settle: float = 0.0
    problems: list = field(default_factory=list)
    current: ChannelMap | None = None

    @property
    def complete(self) -> bool:
        """True when every model input has exactly one channel (a map was found)."""
        return self.channel_map is not None

    def channels_with(self, status: str) -> list[int]:
        """0-based driver channels with ``status``."""
        return [f.channel for f in self.findings if f.status == status]

    def as_dict(self) -> dict:
        """JSON-ready (1-based channels and bellows, angles in degrees)."""
        return {"model": self.model, "driver_channels": self.n_driver, "settle_s": self.settle,
                "sensors": list(self.sensors), "channels": [f.as_dict() for f in self.findings],
                "channel_map": self.channel_map.as_dict() if self.channel_map is not None else None,
                "complete": self.complete, "missing_bellows": [i + 1 for i in self.missing],
                "dead": [c + 1 for c in self.channels_with("dead")],
                "unconnected": [c + 1 for c in self.channels_with("unconnected")],
                "leaking": [c + 1 for c in self.channels_with("leaking")],
                "sign_flipped": [f.channel + 1 for f in self.findings if f.gain is not None and f.gain < 0],
                "scale_error": [f.channel + 1 for f in self.findings if f.scale == "error"],
                "scale_inconclusive": [f.channel + 1 for f in self.findings if f.scale == "inconclusive"],
                "swapped": [{"bellows": b + 1, "was": w + 1, "now": n + 1} for b, w, n in self.swapped],
                "layout_rotation_deg": None if self.layout_rotation is None else math.degrees(self.layout_rotation),
                "problems": list(self.problems)}

    def table(self, unit: str = "kPa", scale: float = 1e3) -> str:
        """The report for people: one line per channel (readings in ``unit``, ``scale`` Pa per
        unit), then the map."""
        rows = [f"{'channel':>7}  {'status':<11}  {'bellows':>7}  {'azimuth':>8}  {'model':>6}  "
                f"{'reading':>12}  {'delivered':>9}  {'gain':>13}"]
        for f in self.findings:
            b = "-" if f.bellows is None else self.input_names[f.bellows]
            az = "-" if f.azimuth is None else f"{math.degrees(f.azimuth):.1f}"
            maz = "-" if f.model_azimuth is None else f"{math.degrees(f.model_azimuth):.1f}"
            dl = "-" if f.delivered is None else f"{100 * f.delivered:.0f} %"
            g = "-" if f.gain is None else (f"{f.gain:+.2f}" + ("" if f.gain_se is None else f" +- {f.gain_se:.2f}"))
            rows.append(f"{f.channel + 1:>7}  {f.status:<11}  {b:>7}  {az:>8}  {maz:>6}  "
                        f"{f.reading / scale:>7.2f} {unit:<4}  {dl:>9}  {g:>13}" + (f"  {f.note}" if f.note else ""))
        rows.append("(azimuth: of the bellows the channel drives, deg from +x, opposite its bend; model: the "
                    "model's azimuth of that bellows; gain: +- its standard error over the holds)")
        if self.channel_map is not None:
            rows.append(f"channel map: {self.channel_map.describe()}")
            rows.append(f"  as an option: --opt channel_map={self.channel_map.text()}")
        else:
            rows.append("no complete channel map")
        for b, w, n in self.swapped:
            rows.append(f"  {_who(self.input_names[b])}: channel {n + 1}, not {w + 1} as the current map says")
        if self.layout_rotation is not None and abs(self.layout_rotation) > math.radians(2.0):
            rows.append(f"  the bellows sit {math.degrees(self.layout_rotation):+.1f} deg from the model's layout "
                        "(mean angle error; ExtenSA: see the model parameter angle_offset)")
        rows += [f"  {p}" for p in self.problems]
        return "\n".join(rows)


# -- measurements ---------------------------------------------------------------------

def _features(samples: list, bend_source: str | None) -> tuple[np.ndarray | None, float, float, np.ndarray]:
    """Mean direction feature (2,), mean length, the feature's standard error over ``samples``
    (sensor dicts) and the covariance of the mean feature (2, 2) (zeros with fewer than 2 samples)."""
    vecs, lengths = [], []
    for s in samples:
        if bend_source == "imu" and "alpha" in s and "beta" in s:
            a, b = float(s["alpha"]), float(s["beta"])
            vecs.append((a * math.cos(b), a * math.sin(b)))
        elif bend_source == "tip" and "x" in s and "y" in s:
            vecs.append((float(s["x"]), float(s["y"])))
        if "length" in s:
            lengths.append(float(s["length"]))
    feat = np.mean(vecs, axis=0) if vecs else None
    se = float(np.linalg.norm(np.std(vecs, axis=0)) / math.sqrt(len(vecs))) if len(vecs) > 1 else 0.0
    cov = np.cov(np.asarray(vecs, float).T) / len(vecs) if len(vecs) > 1 else np.zeros((2, 2))
    return feat, (float(np.mean(lengths)) if lengths else math.nan), se, cov


#: a hold has settled when the driven channel's mean reading moves between the third and the
#: last quarter of the hold by at most this share of the test pressure (beyond its noise)
SETTLED_SHARE = 0.02


def _hold(plant, target: np.ndarray, steps: int):
    """Hold ``target`` for ``steps`` steps: the mean pressures and the sensor readings of the
    second half, the pressures' drift over it ``(mean of the last quarter - mean of the
    third, its standard error)`` per channel (the settle check), and the variance of the mean
    pressures per channel (sample variance over the sample count)."""
    pressures, sensors = [], []
    for k in range(steps):
        y = plant.make_step(target)
        if k >= steps // 2:
            pressures.append(np.asarray(y.pressures, float))
            sensors.append(dict(y.sensors))
    P = np.array(pressures)
    h = max(1, P.shape[0] // 2)
    a, b = P[:h], P[h:] if P.shape[0] > h else P[:h]
    drift = b.mean(axis=0) - a.mean(axis=0)
    se = np.sqrt(a.var(axis=0) / a.shape[0] + b.var(axis=0) / b.shape[0])
    var_mean = P.var(axis=0, ddof=1) / P.shape[0] if P.shape[0] > 1 else np.zeros(P.shape[1])
    return P.mean(axis=0), sensors, (drift, se), var_mean


def _check_settled(c: int, drift, p_test: float, settle: float) -> None:
    """Refuse a hold whose driven channel was still moving at its end: the averages would be
    those of a transient, and the wiring and gains that come out of them wrong."""
    d, se = float(drift[0][c]), float(drift[1][c])
    if abs(d) > SETTLED_SHARE * abs(p_test) + 3.0 * se:
        raise InputError(f"channel {c + 1}'s pressure reading was still changing at the end of its "
                         f"{settle:g} s hold ({d:+.4g} Pa over its last quarter, {100 * abs(d / p_test):.1f} % of "
                         f"the {p_test:g} Pa test pressure): the hold is too short for these valves; "
                         f"give a longer --settle (nothing was written)")


def _model_state(model, P: np.ndarray) -> dict:
    from .sim import _forward_state

    lo, hi = (np.broadcast_to(np.asarray(v, float), P.shape) for v in model.pressure_limits())
    return _forward_state(model.raw(np.clip(P, lo, hi)[None, :]))


def _predictions(model, p_test: float, bend_source: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Predicted (direction feature (n, 2), length change (n,)) of each input alone at ``p_test``."""
    n = model.n_inputs
    base = _model_state(model, np.zeros(n))
    feats, dls = np.zeros((n, 2)), np.zeros(n)
    for i in range(n):
        P = np.zeros(n)
        P[i] = p_test
        st = _model_state(model, P)
        if bend_source == "imu" and "bend" in st:
            feats[i] = st["bend"] - base["bend"]
        elif bend_source == "tip":
            feats[i] = (st["tip"] - base["tip"])[:2]
        dls[i] = st["length"] - base["length"]
    return feats, dls


def _wrap(a: float) -> float:
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def _bend_source(keys) -> str | None:
    keys = set(keys)
    if {"alpha", "beta"} <= keys:
        return "imu"
    if {"x", "y"} <= keys:
        return "tip"
    return None


def default_test_pressure(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """10 % of each channel's upper limit, at most 10 kPa (a vacuum-only channel: the mirror
    image; a channel held at 0 Pa: 0, skipped)."""
    pos = np.minimum(0.1 * hi, 10e3)
    neg = np.maximum(0.1 * lo, -10e3)
    return np.clip(np.where(hi > 0, pos, np.where(lo < 0, neg, 0.0)), lo, hi)


# -- the check ------------------------------------------------------------------------

def identify(plant, model, pressure: float | None = None, settle: float = 1.0,
             current: ChannelMap | None = None, motion_threshold: float = 0.25,
             reading_threshold: float = 0.25, leak_tolerance: float = 0.25,
             scale_tolerance: float = 0.2, progress=None) -> IdentifyResult:
    """Run the wiring check on an open-able plant (see the module docstring).

    Parameters
    ----------
    plant : :class:`~softctl.hardware.plant.HardwarePlant` over the driver's channels (no
        channel map: every driver channel is tested); it is opened and closed here
    model : arm model whose inputs the channels are assigned to
    pressure : test pressure, Pa (default: :func:`default_test_pressure` per channel)
    settle : hold time of the baseline and of the test pressure, s
    current : the map believed so far (for ``swapped``), or None
    motion_threshold : a channel moves the arm when its motion exceeds this fraction of the
        smallest predicted motion (and 5 standard errors of the reading)
    reading_threshold : its reading responds when it exceeds this fraction of the test pressure
    leak_tolerance : delivered share below ``1 - leak_tolerance`` is a leak
    scale_tolerance : a sensor gain further than this from +-1 is a scale error
    progress : optional callable ``(channel 0-based, n)`` called before each channel

    Returns
    -------
    IdentifyResult
    """
    from scipy.optimize import linear_sum_assignment

    if not (math.isfinite(settle) and 0 < settle <= 60):
        raise InputError(f"settle = {settle!r} s must be in (0, 60]")
    if not plant.channel_map.is_identity:
        raise InputError("identify drives the driver's own channels: build the plant without a channel map "
                         "and give the current map as current=")
    n_drv, n_in = plant.driver_channels, model.n_inputs
    if n_drv < n_in:
        raise InputError(f"the controller has {n_drv} channels, fewer than the {n_in} inputs of {model.name}")
    lo, hi = plant.limits
    if pressure is None:
        p_test = default_test_pressure(lo, hi)
    else:
        if not math.isfinite(pressure) or pressure == 0:
            raise InputError(f"test pressure {pressure!r} Pa must be finite and non-zero")
        p_test = np.full(n_drv, float(pressure))
        bad = np.flatnonzero((p_test < lo) | (p_test > hi))
        if bad.size:
            c = int(bad[0])
            raise InputError(f"test pressure {pressure:g} Pa is outside the limits of channel {c + 1}: "
                             f"[{lo[c]:g}, {hi[c]:g}] Pa")
    steps = max(2, int(math.ceil(settle * plant.rate)))
    measured = []
    with plant:
        keys = plant.sensor_keys()
        source = _bend_source(keys)
        if source is None and "length" not in keys:
            raise InputError(f"hw identify needs a pose sensor to see the arm move: an IMU (alpha, beta), a tip "
                             f"tracker (x, y, z) or a length encoder (length); the sensors report "
                             f"{', '.join(keys) if keys else 'nothing'}")
        zero = np.zeros(n_drv)
        for c in range(n_drv):
            if progress is not None:
                progress(c, n_drv)
            p0, s0, _, v0 = _hold(plant, zero, steps)
            if p_test[c] == 0:
                measured.append(None)
                continue
            target = zero.copy()
            target[c] = p_test[c]
            p1, s1, drift, v1 = _hold(plant, target, steps)
            _check_settled(c, drift, float(p_test[c]), settle)
            f0, l0, se0, c0 = _features(s0, source)
            f1, l1, se1, c1 = _features(s1, source)
            motion = None if f0 is None or f1 is None else f1 - f0
            measured.append((float(p1[c] - p0[c]), motion, l1 - l0, math.hypot(se0, se1),
                             float(math.sqrt(v0[c] + v1[c])), c0 + c1))
        _hold(plant, zero, steps)
    return _classify(model, measured, p_test, source, keys, current, settle, motion_threshold,
                     reading_threshold, leak_tolerance, scale_tolerance, linear_sum_assignment)


def _classify(model, measured, p_test, source, keys, current, settle, motion_threshold, reading_threshold,
              leak_tolerance, scale_tolerance, assign) -> IdentifyResult:
    n_drv, n_in = len(measured), model.n_inputs
    names = input_labels(model)
    preds = {}
    findings: list[ChannelFinding] = []
    noise: dict[int, tuple] = {}     # channel -> (se of the reading's rise, covariance of the motion)
    moving, cost_rows = [], []
    problems_later: list[str] = []
    for c, m in enumerate(measured):
        if m is None:
            findings.append(ChannelFinding(c, "skipped", None, 0.0, 0.0, note="limits hold it at 0 Pa"))
            continue
        reading, motion, dl, se = m[:4]
        pt = float(p_test[c])
        if pt not in preds:
            preds[pt] = _predictions(model, pt, source)
        feats, dls = preds[pt]
        if source is not None:
            size = np.linalg.norm(feats, axis=1)
            movable = size > 0
            ref = float(np.min(size[movable])) if movable.any() else 0.0
            moves = motion is not None and ref > 0 and np.linalg.norm(motion) > max(motion_threshold * ref, 5 * se)
        else:
            movable = np.abs(dls) > 0
            ref = float(np.min(np.abs(dls[movable]))) if movable.any() else 0.0
            moves = math.isfinite(dl) and ref > 0 and abs(dl) > motion_threshold * ref
        reads = abs(reading) > reading_threshold * abs(pt)
        f = ChannelFinding(c, "", None, pt, reading, motion=motion, length_change=dl)
        noise[c] = m[4:]
        if moves and motion is not None:
            f.direction = float(np.mod(math.atan2(motion[1], motion[0]), 2 * math.pi))
            f.azimuth = float(np.mod(f.direction + math.pi, 2 * math.pi))
        if not moves:
            f.status = "unconnected" if reads else "dead"
            if reads:
                f.note = "its pressure responds, the arm does not move"
            findings.append(f)
            continue
        findings.append(f)
        if source is None:
            continue
        moving.append(len(findings) - 1)
        rel = np.full(n_in, np.inf)
        for i in range(n_in):
            if movable[i]:
                rel[i] = float(np.linalg.norm(motion - feats[i]) / np.linalg.norm(feats[i]))
        cost_rows.append(rel)
    problems: list[str] = []
    unplaceable = []
    if source is not None:
        size0 = np.linalg.norm(next(iter(preds.values()))[0], axis=1) if preds else np.ones(n_in)
        unplaceable = [i for i in range(n_in) if not size0[i] > 0]
        for i in unplaceable:
            problems.append(f"{_who(names[i])}: the model predicts no motion for it, so no channel can be "
                            "assigned to it")
    else:
        problems.append("no IMU (alpha, beta) or tip tracker (x, y, z): a length encoder alone cannot tell "
                        "the bellows apart; dead, unconnected and leaking channels are found, no map")
    assigned: dict[int, int] = {}
    if moving:
        cost = np.array(cost_rows)
        big = 1e6
        rows, cols = assign(np.where(np.isfinite(cost), cost, big))
        for r, col in zip(rows, cols):
            if np.isfinite(cost[r, col]):
                assigned[moving[r]] = int(col)
    for k in moving:
        f = findings[k]
        if k not in assigned:
            f.status = "extra"
            rel = cost_rows[moving.index(k)]
            best = int(np.argmin(rel))
            f.note = f"moves the arm like {_who(names[best])}, which another channel drives"
            continue
        i = assigned[k]
        f.bellows = i
        feats, dls = preds[f.test_pressure]
        pred = feats[i]
        f.model_azimuth = float(np.mod(math.atan2(pred[1], pred[0]) + math.pi, 2 * math.pi))
        f.angle_error = _wrap(f.azimuth - f.model_azimuth)
        f.delivered = float(np.dot(f.motion, pred) / np.dot(pred, pred))
        if f.delivered > 0:
            f.gain = f.reading / (f.delivered * f.test_pressure)
            se_r, cov_m = noise.get(f.channel, (0.0, np.zeros((2, 2))))
            se_d = math.sqrt(max(float(pred @ cov_m @ pred), 0.0)) / float(np.dot(pred, pred))
            rel = math.hypot(se_r / abs(f.reading) if f.reading else math.inf, se_d / f.delivered)
            f.gain_se = abs(f.gain) * rel if math.isfinite(rel) else None
        leaking = f.delivered < 1.0 - leak_tolerance
        reads = abs(f.reading) > reading_threshold * abs(f.test_pressure) * max(f.delivered, 0.0)
        f.status = "leaking" if leaking else ("ok" if reads else "no reading")
        if f.status == "no reading":
            f.gain = f.gain_se = None
            f.note = "its pressure reading does not respond"
        elif f.gain is not None:
            f.scale = scale_decision(f.gain, f.gain_se, scale_tolerance)
            pm = "" if f.gain_se is None else f" +- {f.gain_se:.2f}"
            if f.gain < 0:
                f.note = "pressure sensor reads with the wrong sign"
            elif f.scale == "error":
                f.note = f"pressure sensor reads {f.gain:.2f}{pm} x the pressure"
            if f.scale == "inconclusive":
                bound = scale_bound(f.gain_se, scale_tolerance)
                why = (f"gain {abs(f.gain):.2f}{pm} is beyond the {scale_tolerance:.0%} tolerance but not beyond "
                       f"{bound:.0%}, the tolerance and {SCALE_SIGMAS:g} standard errors combined")
                f.note = (f"{f.note}; " if f.note else "") + f"scale inconclusive: hold longer ({why})"
                problems_later.append(f"channel {f.channel + 1}: sensor scale inconclusive ({why}): not written "
                                      "(counted as 1); hold longer (--settle) to decide")
        if leaking:
            f.note = (f"delivers {100 * f.delivered:.0f} % of the test pressure: the pressure does not hold"
                      + (f"; {f.note}" if f.note else ""))
        # an assignment far off the model's direction is a guess, not a finding
        sep = _min_separation(feats)
        if abs(f.angle_error) > 0.5 * sep:
            problems.append(f"channel {f.channel + 1} bends {math.degrees(f.angle_error):+.0f} deg off the model's "
                            f"direction for {_who(names[i])} (neighbours are {math.degrees(sep):.0f} deg apart): the "
                            "assignment is ambiguous")
    problems += problems_later
    by_input: dict[int, int] = {findings[k].bellows: findings[k].channel for k in assigned}
    missing = [i for i in range(n_in) if i not in by_input]
    cmap = None
    ambiguous = any("ambiguous" in p for p in problems)
    if not missing and not ambiguous:
        chans = tuple(by_input[i] for i in range(n_in))
        gains = []
        for i in range(n_in):
            fi = findings[by_input[i]]
            g = fi.gain
            if g is None:
                gains.append(1.0)
                continue
            # the sign is certain; the scale only beyond what model error and noise explain
            scale = round(abs(g), 2) if fi.scale == "error" else 1.0
            gains.append(math.copysign(scale, g))
        cmap = ChannelMap(chans, n_drv, tuple(gains) if any(g != 1.0 for g in gains) else (),
                          source="softctl hw identify")
    elif missing:
        problems.append(f"no channel drives {', '.join(_who(names[i]) for i in missing)}")
    swapped = []
    if current is not None and cmap is not None:
        swapped = [(i, current.channels[i], cmap.channels[i]) for i in range(min(n_in, current.n_model))
                   if current.channels[i] != cmap.channels[i]]
    errs = [findings[k].angle_error for k in assigned]
    rot = float(np.angle(np.mean(np.exp(1j * np.array(errs))))) if errs else None
    return IdentifyResult(model=model.name, input_names=names, n_driver=n_drv, findings=findings,
                          channel_map=cmap, missing=missing, swapped=swapped, layout_rotation=rot,
                          sensors=list(keys), settle=settle, problems=problems, current=current)


#: standard errors of a gain that, with ``scale_tolerance`` in quadrature, make the distance from 1
#: beyond which a gain is a scale error (:func:`scale_bound`)
SCALE_SIGMAS = 3.0


def scale_bound(se: float, tolerance: float, sigmas: float = SCALE_SIGMAS) -> float:
    """How far from 1 a gain with standard error ``se`` must be to be a scale error:
    ``hypot(tolerance, sigmas x se)`` (module docstring: the bellows' differences, which the
    tolerance covers, and the noise are independent, so their margins add in quadrature)."""
    return math.hypot(tolerance, sigmas * se)


def scale_decision(gain: float, se: float | None, tolerance: float, sigmas: float = SCALE_SIGMAS) -> str:
    """``"ok"``, ``"error"`` or ``"inconclusive"`` for a measured sensor gain with standard
    error ``se`` (module docstring): off 1 by at most ``tolerance`` is ok, by more than
    :func:`scale_bound` (``hypot(tolerance, sigmas x se)``) an error, in between inconclusive
    (no ``se``: beyond the tolerance is an error)."""
    off = abs(abs(gain) - 1.0)
    if off <= tolerance:
        return "ok"
    if se is None or off > scale_bound(se, tolerance, sigmas):
        return "error"
    return "inconclusive"


def input_labels(model) -> list[str]:
    """People's label of each model input: ``"3"`` for ExtenSA's ``P3`` (bellows 3), else the name."""
    names = [str(x) for x in getattr(model, "input_names", [str(i + 1) for i in range(model.n_inputs)])]
    return [nm[1:] if nm[:1] == "P" and nm[1:].isdigit() else nm for nm in names]


def _who(label: str) -> str:
    return f"bellows {label}" if label.isdigit() else f"input {label}"


def input_label(name: str) -> str:
    """A model input as people read it in plots: ``"bellows 3"`` for ``P3``, else the name."""
    name = str(name)
    return f"bellows {name[1:]}" if name[:1] == "P" and name[1:].isdigit() else name


def _min_separation(feats: np.ndarray) -> float:
    """Smallest angle between the predicted bending directions of two inputs, rad."""
    ang = [math.atan2(f[1], f[0]) for f in feats if np.linalg.norm(f) > 0]
    best = math.pi
    for a in range(len(ang)):
        for b in range(a + 1, len(ang)):
            best = min(best, abs(_wrap(ang[a] - ang[b])))
    return best
