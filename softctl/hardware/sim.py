"""The simulated rig: the default pressure controller, and its pose sensors.

The rig is deliberately *not* the controller's model. It adds what a real rig has
and a model leaves out:

* per-channel valve dynamics: the set-point reaches the valve after a dead time
  ``dead_time`` (s), and the pressure follows it with a first-order lag of time
  constant ``tau`` (s); both scalars or one value per channel. The lag is
  integrated exactly (piecewise-constant delayed set-point, ``exp(-h/tau)``), so
  the result does not depend on the loop rate;
* pressure sensors with noise (``pressure_noise``, Pa, std) and quantisation
  (``pressure_resolution``, Pa; 100 Pa = 1 mbar, the VTEM's unit); for an
  estimator's noise model the reading's std is about
  ``sqrt(pressure_noise**2 + pressure_resolution**2 / 12)`` (58 Pa by default);
* arm physics, for ``model="extensa"`` (default), from the exact loaded force
  balance :func:`softctl.models.extensa.equilibrium` with a payload (kg) and
  per-bellows offsets of area, spring rate and rest length that the controller
  does not know: ``A_i = A (1 + s z)``, ``k_i = k (1 + s z)``, ``l0_i = l0 (1 + s_l z)``
  with independent ``z ~ N(0, 1)`` clipped to +-3, ``s = offset_scale`` (default 0.05)
  and ``s_l = rest_length_offset`` (default 0.01: 2.5 mm, which already tilts the
  unpressurised arm by about a degree), drawn from ``offset_seed``; solved per step by
  :func:`softctl.models.extensa.equilibrium_function` (the same Newton solve on the same
  residual, compiled: microseconds instead of the batched solve's hundreds), with the numpy
  solve wherever that result is not finite, misses its tolerance or is not a pose of the
  arm (a bellows of length <= 0 or alpha >= pi: a heavy payload's force balance has such
  roots, which the plain Newton iteration from the unloaded pose can reach); the numpy
  solve (a line search from eq. 20's loaded pose) must give a
  converged physical pose, or the rig raises a HardwareError instead of reporting one the
  arm cannot have. Payloads above :attr:`SimRig.payload_limit` (the arm stretched past
  ``length_max`` even at its lowest pressures) are refused. For the other
  models (``"foldable"``, ``"manipulator"``, ``"chain"``, any name of
  :mod:`softctl.models`) the arm is the model's forward map with the float parameters
  named in ``perturb`` scaled by ``1 + s z`` (default: the model's
  :meth:`~softctl.models.base.ArmModel.uncertain_parameters`, none for the single
  models; for a chain every segment's pressure-law parameters and mass, its
  ``*rest_length`` by ``1 + s_l z``), and a payload for models that take one (a chain).
  It is evaluated through a CasADi function of that perturbed model (the SX virtual
  machine: a few hundred microseconds for an 18-pressure chain, where the numpy solve
  takes tens of milliseconds), checked against the model's numeric forward map once at
  set-up; where the CasADi value is not finite or the chain's equilibrium residual is
  above 1e-9, the numeric map is used (and raises where the model has no pose: outside
  the foldable's validity, a chain that buckles). A chain comes with ``params``: a
  chain file (``model="chain", params="arm.toml"``: ``--opt model=chain --opt
  params=arm.toml``) or a :class:`~softctl.models.chain.ChainParams`;
* simulated time: the rig's clock advances only through :meth:`SimRig.advance`,
  which the run loop calls with ``dt`` per step (as fast as the host can run) or
  with the elapsed wall time in real-time mode;
* a bench's wiring, for wiring checks (:mod:`softctl.hardware.identify`), all of it
  behind the safety layer like any driver: ``channels`` driver channels (default:
  one per bellows), ``wiring`` (the 1-based driver channel that feeds bellows 1, 2,
  ..., as a channel map states it; default 1:1), ``dead`` channels whose valve does
  nothing (their pressure stays 0), ``leak`` (``CH:FRACTION``: the channel loses that
  fraction of its set-point at steady state, exactly a first-order lag toward
  ``(1 - f) u`` with time constant ``(1 - f) tau``), and ``pressure_gain``
  (``CH:GAIN``: that channel's pressure sensor reads ``gain`` times the pressure;
  -1 is a sensor wired with the wrong sign). Driver channels that feed no bellows
  still have valves and sensors: pressure, but no motion.

Options are keyword arguments; the plug-in machinery converts ``--opt K=V``
strings through the annotations. ``payload_steps="2:0.51,6:0.9"`` changes the
payload at those simulated times (s:kg), for load-estimation experiments.

Sensors (entry points in ``softctl.sensors``), attached to a rig with the
``controller=`` keyword. What they report is what the model predicts
(:meth:`~softctl.models.base.ArmModel.sensor_outputs`, listed by
:attr:`SimRig.sensor_groups`), so the EKF's measurement model and the rig's sensors use
the same keys:

* ``sim-length`` (:class:`SimLengthEncoder`): centreline length, m, 1 mm resolution:
  ``length`` (ExtenSA; other single models: their ``length`` output, else the base-tip
  distance), or one encoder per segment on a chain, ``s<i>.length`` (ExtenSA and
  silicone segments);
* ``sim-imu`` (:class:`SimIMU`): bending angle ``alpha`` and bending-plane angle
  ``beta`` (rad), from the end-plate tilt vector with Gaussian noise; on a chain one per
  segment, ``s<i>.alpha``, ``s<i>.beta``, the segment's bend relative to its base;
* ``sim-tip`` (:class:`SimTipTracker`): tip position ``x, y, z`` (m), a motion-capture marker.
"""
from __future__ import annotations

import functools
import math
import os
from collections import deque

import numpy as np

from ..errors import HardwareError, InputError, LimitError, ParameterError
from ..models.base import Params
from .options import per_channel, rated_limits


def _nonneg(value, what: str, unit: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0):
        raise InputError(f"{what} = {value!r} {unit} must be finite and >= 0")
    return v


def _seed(owner: str, name: str, value) -> int:
    """A seed option: an integer >= 0 (an int, an integral float or a string of one), exactly.

    numpy's generators take only non-negative integers; anything else is refused here with a
    :class:`ParameterError` naming ``owner`` (the plug-in), the option and the value, like the
    other option checks (:func:`softctl.hardware.options.number`).
    """
    v = None
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        v = int(value)
    elif isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        v = int(value)
    elif isinstance(value, str):
        try:
            v = int(value.strip())
        except ValueError:
            pass
    if v is None or v < 0:
        raise ParameterError(f"{owner}: option {name}={value!r} must be an integer >= 0")
    return v


def _pairs(option: str, text, form: str, kinds=(float, float), error=InputError) -> list[tuple]:
    """``"a:b,c:d"`` -> ``[(a, b), (c, d)]`` converted by ``kinds``; errors name the item and ``form``."""
    out = []
    for item in str(text).split(","):
        if ":" not in item:
            raise error(f"{option} item {item.strip()!r} is not of the form {form}")
        a, b = item.split(":", 1)
        try:
            out.append((kinds[0](a), kinds[1](b)))
        except ValueError:
            raise error(f"{option} item {item.strip()!r}: not {form} with numbers") from None
    return out


def _parse_schedule(text: str | None) -> list[tuple[float, float]]:
    if not text:
        return []
    return sorted((_nonneg(t, "payload_steps time", "s"), _nonneg(m, "payload_steps payload", "kg"))
                  for t, m in _pairs("payload_steps", text, "TIME:KG"))


class SimRig:
    """Simulated rig: valve lag and dead time, sensor noise, hidden payload and parameter offsets.

    See the module docstring for the physics.

    Parameters
    ----------
    model : a model name (``softctl models``): "extensa", "foldable", "manipulator", ...
    payload : true payload at the end plate / chain tip, kg (models with a payload: extensa,
        chain); None: the model's own default (a chain file's ``payload``; 0 for extensa).
        On extensa at most :attr:`payload_limit`, the payload that stretches the arm to its
        ``length_max`` at its lowest pressures (461.8 kg for the default arm without offsets;
        :meth:`_payload_limit`);
        a heavier one, here, in ``payload_steps`` or through :meth:`set_payload`, is refused
        with a :class:`~softctl.errors.LimitError` naming the value and the limit
    tau : valve time constant(s), s, scalar or comma-separated per channel
    dead_time : valve dead time(s), s, scalar or per channel
    pressure_noise : std of the pressure sensor noise, Pa
    pressure_resolution : quantisation step of the pressure readings, Pa (0: none)
    offset_scale : relative std of the hidden per-bellows area and spring-rate offsets,
        and of the perturbed parameters of the other models (0: none)
    rest_length_offset : relative std of the hidden per-bellows rest-length offsets (0: none)
    offset_seed : seed of the offsets (default: ``seed``), an integer >= 0
    seed : seed of the measurement noise, an integer >= 0
    perturb : comma-separated float parameter names to perturb (models other than extensa)
    payload_steps : "t:kg,t:kg" payload changes at simulated times
    params : base parameters of the model: a Params object or a parameter file (TOML,
        ``softctl.params``; e.g. the output of a calibration); default: the model's defaults
    channels : number of driver channels (default: the model's input count)
    wiring : 1-based driver channel of each bellows, bellows 1 first ("3,4,1,2,6,5");
        default: bellows i on channel i
    dead : 1-based driver channels whose valve does not respond ("2,7")
    leak : "CH:FRACTION,..." fraction of the set-point a channel loses at steady state (0..1)
    pressure_gain : "CH:GAIN,..." gain of a channel's pressure sensor (reading = gain x pressure)

    ``tau`` and ``dead_time`` given per channel are per *driver* channel.
    p_min, p_max : limits, Pa gauge (one value or a comma list per channel); they may only
        narrow the model's pressure limits (the rig's rated range), never widen them
    """

    #: what the sensors riding on the rig may read (softctl.hardware.safety.ControllerView)
    sensor_attributes = ("time", "seed", "model_name", "state", "true_pressures", "sensor_groups")

    def __init__(self, model: str = "extensa", payload: float | None = None, tau: str | float = 0.1,
                 dead_time: str | float = 0.01, pressure_noise: float = 50.0,
                 pressure_resolution: float = 100.0, offset_scale: float = 0.05,
                 rest_length_offset: float = 0.01, offset_seed: int | None = None,
                 seed: int = 0, perturb: str = "", payload_steps: str = "",
                 params: "str | os.PathLike | Params | None" = None, channels: int | None = None,
                 wiring: str = "", dead: str = "", leak: str = "", pressure_gain: str = "",
                 p_min: str | float | None = None, p_max: str | float | None = None):
        from ..models import get_model, model_class, model_names

        if model not in model_names():
            raise ParameterError(f"sim model = {model!r}; allowed: {', '.join(model_names())}")
        self.model_name = model
        try:
            if isinstance(params, (str, os.PathLike)):
                # a parameter file, or the model's own format (a chain file for "chain")
                params = model_class(model).params_from_file(params)
            self._model = get_model(model, params)
        except ImportError as e:
            raise ParameterError(f"sim model {model!r} is not available in this installation: {e}") from None
        self.base_params = self._model.params
        nb = int(self._model.n_inputs)
        self.n_bellows = nb
        n = nb if channels is None else int(channels)
        if n < nb:
            raise ParameterError(f"sim: channels = {channels} is fewer than the {nb} inputs of {model}")
        self.n_channels = n
        self.wiring = _parse_wiring(wiring, nb, n)
        self.dead = _parse_channel_set("dead", dead, n)
        self.leak = _parse_channel_values("leak", leak, n, 0.0, lo=0.0, hi=1.0, hi_open=True)
        self.pressure_gain = _parse_channel_values("pressure_gain", pressure_gain, n, 1.0)
        lo, hi = self._model.pressure_limits()
        lo, hi = np.broadcast_to(np.asarray(lo, float), (nb,)), np.broadcast_to(np.asarray(hi, float), (nb,))
        # every driver channel is rated like the bellows it feeds; spare ones like the loosest bellows
        clo, chi = np.full(n, float(np.min(lo))), np.full(n, float(np.max(hi)))
        clo[list(self.wiring)], chi[list(self.wiring)] = lo, hi
        self.limits = rated_limits("sim", n, (clo, chi), p_min, p_max)
        self.tau = per_channel("sim", "tau", tau, n, "s", lo=0.0, strict=True)
        self.dead_time = per_channel("sim", "dead_time", dead_time, n, "s", lo=0.0)
        self.pressure_noise = _nonneg(pressure_noise, "pressure_noise", "Pa")
        self.pressure_resolution = _nonneg(pressure_resolution, "pressure_resolution", "Pa")
        self.offset_scale = _nonneg(offset_scale, "offset_scale", "")
        self.rest_length_offset = _nonneg(rest_length_offset, "rest_length_offset", "")
        if payload is None:
            payload = float(getattr(self.base_params, "payload", 0.0))
        self._payload = _nonneg(payload, "payload", "kg")
        self._schedule = _parse_schedule(payload_steps)
        if (self._payload or self._schedule) and not getattr(self._model, "supports_payload", False):
            raise ParameterError(f"payload is simulated only for models with a payload (extensa, chain), "
                                 f"not {model}")
        self.seed = _seed("sim", "seed", seed)
        self._rng = np.random.default_rng([self.seed, 1])
        orng = np.random.default_rng([self.seed if offset_seed is None
                                      else _seed("sim", "offset_seed", offset_seed), 2])
        self._setup_offsets(orng, perturb)
        self.payload_limit = self._payload_limit()
        for what, m in [("payload", self._payload)] + [(f"payload_steps payload at {t:g} s", m)
                                                       for t, m in self._schedule]:
            self._check_payload_limit(m, what)
        self._groups = _sensor_groups(self._model)
        self._arm = None if model == "extensa" else _FastArm(self._model)
        self._physics: _ExtensaPhysics | None = None      # built by open() (or the first state())
        self._t = 0.0
        self._p = np.zeros(n)
        # per channel: queue of (time the set-point reaches the valve, set-point)
        self._pending: list[deque] = [deque() for _ in range(n)]
        self._target = np.zeros(n)
        self._open = False
        self._state_cache: tuple[float, dict] | None = None
        self.writes = 0
        # values outside the limits that reached the rig: stays 0 behind the safety layer
        self.out_of_limits = 0

    def _setup_offsets(self, rng, perturb: str) -> None:
        s = self.offset_scale
        p = self.base_params
        z = lambda size: np.clip(rng.standard_normal(size), -3, 3)   # noqa: E731
        if self.model_name == "extensa":
            n = self.n_bellows
            self.area = p.area * (1 + s * z(n))
            self.stiffness = p.stiffness * (1 + s * z(n))
            self.rest_length = p.rest_length * (1 + self.rest_length_offset * z(n))
            if np.any(self.area <= 0) or np.any(self.stiffness <= 0) or np.any(self.rest_length <= 0):
                raise InputError(f"offset_scale = {s} makes a bellows parameter <= 0; use a smaller scale")
            self.true_params = p
            if perturb:
                raise ParameterError("perturb is for the models other than extensa; extensa uses "
                                     "per-bellows offsets (offset_scale, rest_length_offset)")
        else:
            names = [x.strip() for x in str(perturb).split(",") if x.strip()] or \
                list(self._model.uncertain_parameters())
            known = p.float_fields()
            changes = {}
            for name in names:
                if name not in known:
                    raise ParameterError(f"perturb: {name!r} is not a float parameter of {self.model_name}; "
                                         f"known: {', '.join(known)}")
                scale = self.rest_length_offset if name.endswith("rest_length") else s
                changes[name] = float(p.value(name) * (1 + scale * z(1)[0]))
            #: the perturbed values, by name (the hidden truth)
            self.offsets = changes
            self.true_params = p.with_strings([f"{k}={v!r}" for k, v in changes.items()]) if changes else p
            self._model = type(self._model)(self.true_params)

    def _payload_limit(self) -> float:
        """Heaviest payload (kg) the ExtenSA arm carries within its length; inf for the others.

        Decision (MODELS.md sets no payload limit; Table I says "more than 20 kg" vertically):
        the bellows are linear springs, so a physical equilibrium exists for any payload, but a
        payload that stretches the arm past ``length_max`` at the lowest pressures the rig can
        hold (every bellows at its rated ``p_min``, ``(1 - leak) p_min`` for a leaking channel,
        0 for a dead one) leaves it past its mechanical stop whatever is commanded: the arm
        cannot carry it. From the straight arm's axial force balance (eq. 21 with alpha = 0,
        per bellows): ``m_max = (sum k_i (length_max - l0_i) - sum A_i p_low_i) / g``, 461.8 kg
        with the default parameters and no offsets (449 kg with the default offsets, seed 0).
        Bending does not shorten a loaded arm below that (it needs higher pressures), so beyond
        ``m_max`` every pose is longer than ``length_max`` (tests).
        """
        if self.model_name != "extensa":
            return math.inf
        p = self.base_params
        lo = self.limits[0]
        low = np.array([0.0 if ch in self.dead else (1.0 - self.leak[ch]) * lo[ch] for ch in self.wiring])
        m = (float(np.sum(self.stiffness * (p.length_max - self.rest_length)))
             - float(np.sum(self.area * low))) / p.gravity
        return max(m, 0.0)

    def _check_payload_limit(self, kg: float, what: str = "payload") -> None:
        if kg > self.payload_limit:
            raise LimitError(
                f"sim: {what} = {kg:g} kg is more than the arm can carry: even at its lowest pressures "
                f"it would stretch the arm past length_max = {self.base_params.length_max:g} m (payload "
                f"limit {self.payload_limit:.4g} kg)")

    # -- time ----------------------------------------------------------------------
    def clock(self) -> float:
        """Simulated time, s."""
        return self._t

    @property
    def time(self) -> float:
        return self._t

    @property
    def payload(self) -> float:
        """True payload now, kg."""
        return self._payload

    def set_payload(self, kg: float) -> None:
        """Change the true payload (kg), e.g. a weight added during a run.

        :class:`~softctl.errors.LimitError` above :attr:`payload_limit` (see
        :meth:`_payload_limit`), as at construction."""
        m = _nonneg(kg, "payload", "kg")
        self._check_payload_limit(m)
        self._payload = m
        self._state_cache = None

    def advance(self, dt: float) -> None:
        """Integrate the valves over ``dt`` s of simulated time (exact for the first-order lag)."""
        dt = float(dt)
        if not (math.isfinite(dt) and dt >= 0):
            raise InputError(f"advance dt = {dt!r} s must be finite and >= 0")
        t_end = self._t + dt
        for i in range(self.n_channels):
            t = self._t
            p = self._p[i]
            u = self._target[i]
            q = self._pending[i]
            # a leak is a lag toward (1 - f) u with time constant (1 - f) tau (module docstring)
            keep = 1.0 - self.leak[i]
            tau = self.tau[i] * keep
            while q and q[0][0] <= t_end:
                ts, v = q.popleft()
                if ts > t:
                    p = keep * u + (p - keep * u) * math.exp(-(ts - t) / tau)
                    t = ts
                u = v
            p = keep * u + (p - keep * u) * math.exp(-(t_end - t) / tau)
            self._p[i] = 0.0 if i in self.dead else p
            self._target[i] = u
        while self._schedule and self._schedule[0][0] <= t_end:
            self._payload = self._schedule.pop(0)[1]
        self._t = t_end
        self._state_cache = None

    # -- PressureController ----------------------------------------------------------
    def open(self) -> None:
        if self.model_name == "extensa" and self._physics is None:
            # built here, not in the first step: generating (and the first time compiling) the
            # function takes 0.2-3 s, which would make a real-time loop's first step late
            self._physics = _ExtensaPhysics(self.base_params, self.area, self.stiffness, self.rest_length)
        self._open = True

    def close(self) -> None:
        self._open = False

    def _require_open(self, what: str):
        if not self._open:
            raise HardwareError(f"sim rig: {what} while not open")

    def write(self, pressures) -> None:
        """Set-points, Pa, shape (n,); they reach the valves after the dead time.

        Like a real terminal the rig saturates at its limits; values outside them are
        counted in :attr:`out_of_limits` (the tests check that the safety layer keeps
        it at 0).
        """
        self._require_open("write")
        p = np.asarray(pressures, dtype=float)
        if p.shape != (self.n_channels,) or not all(map(math.isfinite, p.tolist())):
            raise HardwareError(f"sim rig: invalid set-point {pressures!r}")
        lo, hi = self.limits
        q = np.minimum(np.maximum(p, lo), hi)       # np.clip's dispatch costs more than both
        self.out_of_limits += int(np.count_nonzero(q != p))
        self.writes += 1
        t = self._t
        for i, (v, dead) in enumerate(zip(q.tolist(), self.dead_time.tolist())):
            pend = self._pending[i]
            ts = t + dead
            # a later command with the same arrival time replaces an earlier one
            while pend and pend[-1][0] >= ts:
                pend.pop()
            if ts <= t:
                self._target[i] = v
            else:
                pend.append((ts, v))

    def read(self) -> np.ndarray:
        """Measured pressures, Pa, (n,) per driver channel: gain x true pressure + noise, quantised."""
        self._require_open("read")
        m = self.pressure_gain * self._p + self.pressure_noise * self._rng.standard_normal(self.n_channels)
        return _quantise(m, self.pressure_resolution)

    def vent(self) -> None:
        """Set-points to 0 Pa now (exhaust valves: no dead time)."""
        self._require_open("vent")
        for q in self._pending:
            q.clear()
        self._target[:] = 0.0

    # -- truth, for sensors and tests --------------------------------------------------
    @property
    def true_pressures(self) -> np.ndarray:
        """Pressures in the bellows now, Pa, (n_bellows,), bellows order (no noise)."""
        return self._p[list(self.wiring)].copy()

    @property
    def channel_pressures(self) -> np.ndarray:
        """Pressures of every driver channel now, Pa, (n_channels,) (no noise)."""
        return self._p.copy()

    def state(self) -> dict:
        """True arm state now: ``length`` (m), ``alpha``, ``beta`` (rad), ``bend`` (2,), ``tip`` (3,) m,
        ``pressures`` (n,) Pa, ``payload`` kg. Cached per simulated instant."""
        if self._state_cache is not None and self._state_cache[0] == self._t:
            return self._state_cache[1]
        P = self.true_pressures
        if self.model_name == "extensa":
            if self._physics is None:
                self._physics = _ExtensaPhysics(self.base_params, self.area, self.stiffness,
                                                self.rest_length)
            st = self._physics.state(P, self._payload)
            st["outputs"] = {"length": st["length"], "bend": st["bend"], "tip": st["tip"]}
        else:
            st = self._arm.state(P, self._payload)
        st["pressures"] = P
        st["payload"] = self._payload
        self._state_cache = (self._t, st)
        return st

    @property
    def sensor_groups(self) -> dict:
        """What the simulated sensors report, per kind (``"length"``, ``"imu"``, ``"tip"``):
        a list of ``(keys, output)`` from the model's
        :meth:`~softctl.models.base.ArmModel.sensor_outputs` (empty for a kind the model
        does not declare: the sensor then reads the rig's generic ``length``/tilt)."""
        return {k: list(v) for k, v in self._groups.items()}

    def truth(self) -> dict[str, float]:
        """The hidden truth now as named floats, for logs: ``length``, ``alpha``, ``beta``
        (when the model has them), every length the sensors can report (a chain's
        ``s<i>.length``), ``x, y, z`` (tip, m), ``payload`` (kg), ``p_<i>`` (Pa, the
        pressure in bellows ``i``, 1-based)."""
        st = self.state()
        out = {k: float(st[k]) for k in ("length", "alpha", "beta") if k in st}
        out.update({keys[0]: float(st["outputs"][o]) for keys, o in self._groups["length"]})
        x, y, z = np.asarray(st["tip"], float).tolist()
        out.update(x=x, y=y, z=z, payload=float(st["payload"]))
        p = np.asarray(st["pressures"], float).tolist()
        out.update(zip([f"p_{i + 1}" for i in range(len(p))], p))
        return out

    def describe(self) -> dict:
        """JSON-ready summary of the hidden truth (for logs and reports)."""
        d = {"model": self.model_name, "payload": self._payload, "tau": self.tau.tolist(),
             "dead_time": self.dead_time.tolist(), "pressure_noise": self.pressure_noise,
             "pressure_resolution": self.pressure_resolution, "offset_scale": self.offset_scale}
        if self.model_name == "extensa":
            d.update(area=self.area.tolist(), stiffness=self.stiffness.tolist(),
                     rest_length=self.rest_length.tolist())
        else:
            d.update(offsets={k: float(v) for k, v in self.offsets.items()})
        d.update(channels=self.n_channels, wiring=[c + 1 for c in self.wiring],
                 dead=sorted(c + 1 for c in self.dead),
                 leak={str(c + 1): float(f) for c, f in enumerate(self.leak) if f},
                 pressure_gain={str(c + 1): float(g) for c, g in enumerate(self.pressure_gain) if g != 1.0})
        return d


def sim_options(model, **options) -> dict:
    """Options of the ``sim`` controller plug-in for a rig built on ``model``'s parameters.

    ``{"model": model.name, "params": model.params}`` plus ``options``: the rig's base is
    the controller's model (a chain from its file, a calibrated parameter set), its hidden
    offsets (:class:`SimRig`) on top. For :func:`softctl.hardware.build_plant` and
    :func:`softctl.control.tracking.run_tracking` (``options=sim_options(chain)``); a CLI
    may pass the file instead (``model=chain``, ``params=arm.toml``).
    """
    return {"model": model.name, "params": model.params, **options}


def _parse_wiring(text, nb: int, n: int) -> tuple:
    """The rig's hidden wiring: 0-based driver channel of each bellows (default 1:1)."""
    from .wiring import parse_labels

    if text is None or (isinstance(text, str) and not text.strip()):
        return tuple(range(nb))
    chans = parse_labels(text, "sim: wiring")
    if len(chans) != nb:
        raise ParameterError(f"sim: wiring has {len(chans)} channels; the model has {nb} bellows "
                             "(give the driver channel of each, bellows 1 first)")
    bad = [c for c in chans if c >= n]
    if bad:
        raise ParameterError(f"sim: wiring names channel {bad[0] + 1}; the rig has channels 1..{n}")
    if len(set(chans)) != len(chans):
        raise ParameterError(f"sim: wiring {text!r} gives one channel to two bellows")
    return chans


def _parse_channel_set(name: str, text, n: int) -> frozenset:
    """"2,7" -> {1, 6} (1-based in, 0-based out), each in 1..n."""
    from .wiring import parse_labels

    if text is None or (isinstance(text, str) and not text.strip()):
        return frozenset()
    chans = parse_labels(text, f"sim: {name}")
    bad = [c for c in chans if c >= n]
    if bad:
        raise ParameterError(f"sim: {name} names channel {bad[0] + 1}; the rig has channels 1..{n}")
    return frozenset(chans)


def _parse_channel_values(name: str, text, n: int, default: float, lo=None, hi=None,
                          hi_open: bool = False) -> np.ndarray:
    """"CH:VALUE,CH:VALUE" (1-based channels) -> array (n,) with ``default`` elsewhere."""
    out = np.full(n, float(default))
    if text is None or (isinstance(text, str) and not text.strip()):
        return out
    for ch, val in _pairs(f"sim: {name}", text, "CHANNEL:VALUE", (int, float), ParameterError):
        if not 1 <= ch <= n:
            raise ParameterError(f"sim: {name} names channel {ch}; the rig has channels 1..{n}")
        if not math.isfinite(val) or (lo is not None and val < lo) or (
                hi is not None and (val >= hi if hi_open else val > hi)):
            rng = f"in [{lo}, {hi}{')' if hi_open else ']'}" if lo is not None else "finite"
            raise ParameterError(f"sim: {name} of channel {ch} = {val!r} must be {rng}")
        out[ch - 1] = val
    return out


def _forward_state(r: dict) -> dict:
    """Arm state from a model's numeric outputs (one row of ``ArmModel.raw``).

    ``length``: the model's ``length`` output if it has one, else the straight-line
    distance base -> tip (what a draw-wire encoder anchored at the base centre reads).
    End-plate tilt (what an IMU sees): from the tip frame's z axis (``rotation``
    output, 3x3) or the end-plate ``normal``; else a 2-vector ``bend``; with
    ``alpha = angle(axis, z)``, ``beta = atan2(axis_y, axis_x)`` and
    ``bend = alpha (cos beta, sin beta)``.
    """
    tip = np.asarray(r["tip"][0], float)
    st = {"tip": tip}
    st["length"] = float(np.ravel(r["length"])[0]) if "length" in r else float(np.linalg.norm(tip))
    axis = None
    if "rotation" in r and np.shape(r["rotation"])[1:] == (3, 3):
        axis = np.asarray(r["rotation"][0], float)[:, 2]
    elif "normal" in r and np.shape(r["normal"])[1:] == (3,):
        axis = np.asarray(r["normal"][0], float)
    if axis is not None:
        lateral = math.hypot(axis[0], axis[1])
        alpha = math.atan2(lateral, axis[2])
        beta = math.atan2(axis[1], axis[0]) if lateral > 0 else 0.0
        st["bend"] = np.array([alpha * math.cos(beta), alpha * math.sin(beta)])
    elif "bend" in r and np.shape(r["bend"])[1:] == (2,):
        st["bend"] = np.asarray(r["bend"][0], float)
    if "bend" in st:
        b = st["bend"]
        st["alpha"] = float(np.hypot(b[0], b[1]))
        st["beta"] = float(np.mod(np.arctan2(b[1], b[0]), 2 * np.pi))
    return st


def _sensor_groups(model) -> dict:
    """The model's sensor outputs per kind: ``{kind: [(keys, output), ...]}``."""
    groups: dict = {"length": [], "imu": [], "tip": []}
    for o in model.sensor_outputs():
        groups[o.kind].append((tuple(o.keys), o.output))
    return groups


class _FastArm:
    """The rig's forward map of a model other than ExtenSA: a CasADi function (SX virtual
    machine) of the outputs the rig's state needs, on preallocated buffers, checked once
    against the numeric forward map; the numeric map where the CasADi value is not finite
    or the equilibrium residual is above 1e-9 (see the module docstring)."""

    #: outputs :func:`_forward_state` reads, when the model has them
    STATE_OUTPUTS = ("tip", "rotation", "normal", "bend", "length")

    def __init__(self, model):
        import casadi as ca

        from .._codegen import FastFunction

        self.model = model
        self.n = int(model.n_inputs)
        lo, hi = (np.asarray(v, float) for v in model.pressure_limits())
        probe = lo + 0.3 * (hi - lo)
        self.scalars = tuple(getattr(model, "casadi_scalar_inputs", ()))
        kw = {"payload": 0.3} if "payload" in self.scalars else {}
        ref = model.raw(probe, **kw)
        wanted = [k for k in self.STATE_OUTPUTS if k in ref]
        wanted += [o.output for o in model.sensor_outputs() if o.output in ref]
        if "residual" in ref:
            wanted += ["residual", "loads"]
        self.names = list(dict.fromkeys(wanted))
        self.shapes = {k: ref[k].shape[1:] for k in self.names}
        f = model.casadi_function(self.names)
        P = ca.SX.sym("p", self.n)
        sc = {k: ca.SX.sym(k) for k in self.scalars}
        res = f(P, *sc.values())
        res = res if isinstance(res, (list, tuple)) else [res]
        fun = ca.Function("sim_arm", [P, *sc.values()], [ca.densify(e) for e in res])
        self.fun = FastFunction(fun, compile=False)
        got = self._call(probe, kw.get("payload", 0.0))
        for k in self.names:
            if k != "residual" and not np.allclose(got[k], ref[k][0], rtol=1e-9, atol=1e-12):
                raise ParameterError(f"sim: the CasADi forward map of {model.name} disagrees with its numeric "
                                     f"one at output {k!r}")

    def _call(self, P, payload):
        ins = self.fun.inputs
        ins[0][...] = P
        for i, k in enumerate(self.scalars):
            ins[1 + i][...] = payload if k == "payload" else 0.0
        outs = self.fun()
        return {k: np.array(o, float).reshape(self.shapes[k]) for k, o in zip(self.names, outs)}

    def state(self, P, payload) -> dict:
        out = self._call(P, payload)
        ok = all(np.all(np.isfinite(v)) for v in out.values())
        if ok and "residual" in out:          # the chain's load residual, N and N m
            ok = float(np.max(np.abs(out["residual"]))) <= 1e-9 * (1.0 + float(np.max(np.abs(out["loads"]))))
        if not ok:
            kw = {"payload": payload} if "payload" in self.scalars else {}
            raw = self.model.raw(np.asarray(P, float)[None, :], **kw)
            out = {k: np.asarray(raw[k][0], float) for k in self.names}
        st = _forward_state({k: v[None] for k, v in out.items()})
        st["outputs"] = out
        return st


def _extensa_equilibrium(params, P, payload, area, stiffness, rest_length):
    from ..models.extensa import equilibrium

    return equilibrium(params, P, payload, area=area, stiffness=stiffness, rest_length=rest_length)


@functools.lru_cache(maxsize=None)
def _equilibrium_casadi(n: int, compile):
    """The compiled (or, without a compiler, SX) single-sample ExtenSA equilibrium of n
    bellows, built once per process: every rig of that size shares the code, not the buffers."""
    from .._codegen import compile_function
    from ..models.extensa import equilibrium_function

    f = equilibrium_function(n)
    ext = compile_function(f, compile) if compile else None
    return ext if ext is not None else f


class _ExtensaPhysics:
    """The rig's ExtenSA physics, one sample per step.

    :func:`softctl.models.extensa.equilibrium_function` (the Newton solve of
    :func:`~softctl.models.extensa.equilibrium` on the same residual, as one compiled CasADi
    function, a few microseconds where the batched numpy solve takes hundreds) on buffers
    that stay allocated; where its value is not finite or its force residual is not below the
    numpy solver's tolerance, the numpy solve is used instead and counted in
    :attr:`fallbacks`.

    Parameters
    ----------
    params : the rig's base :class:`~softctl.models.extensa.BellowsArmParams`
    area, stiffness, rest_length : (N,) per-bellows values (m^2, N/m, m)
    compile : "auto" (compile when a C compiler is found), False (the SX function)
    """

    TOL = 1e-12          # equilibrium()'s default: residual below TOL * max(1, max |b0|)

    def __init__(self, params, area, stiffness, rest_length, compile="auto"):
        from .._codegen import FastFunction
        from ..models.extensa import balance_matrices, bellows_angles

        self.params, self.area, self.stiffness, self.rest_length = params, area, stiffness, rest_length
        self.fun = FastFunction(_equilibrium_casadi(int(params.n_bellows), compile), compile=False)
        WA, c, M = balance_matrices(params, area, stiffness, rest_length)
        ins = self.fun.inputs
        ins[2][...] = WA.T            # FastFunction buffers are column-major: (columns, rows)
        ins[3][...] = c.reshape(ins[3].shape)
        ins[4][...] = M.T
        self._out = self.fun.outputs[0].reshape(-1)
        th = bellows_angles(params)
        self._dirs = params.radius * np.stack([np.cos(th), np.sin(th)])      # (2, N), m
        self.fallbacks = 0

    def _physical(self, length, bx, by) -> bool:
        """:func:`~softctl.models.extensa.physical_pose` for one pose (every bellows longer than 0,
        alpha < pi), on floats and the precomputed bellows directions: a tenth of its cost."""
        shortest = length - float(np.max(bx * self._dirs[0] + by * self._dirs[1]))
        return shortest > 0 and bx * bx + by * by < math.pi ** 2

    def state(self, P, payload) -> dict:
        """True pose at pressures ``P`` ((N,) Pa, bellows order) and ``payload`` (kg):
        ``length`` (m), ``alpha``, ``beta`` (rad), ``bend`` (2,), ``tip`` (3,) m.

        The compiled solve's pose is taken when it is finite, converged and physical (the
        plain Newton iteration from the unloaded pose can end on a root with a negative
        length under a heavy payload); otherwise the numpy solve's (a line search from eq. 20's
        loaded pose), which must be converged and physical too: if it is not,
        :class:`~softctl.errors.HardwareError` names the pressures and the payload rather
        than the rig reporting a pose the arm cannot have.
        """
        ins = self.fun.inputs
        ins[0][...] = P
        ins[1][...] = payload * self.params.gravity
        self.fun()
        o = self._out[:10].tolist()       # floats: cheaper to test one by one than numpy scalars
        if math.isfinite(o[8]) and o[8] < self.TOL * max(1.0, o[9]) and all(map(math.isfinite, o[:8])) \
                and self._physical(o[0], o[1], o[2]):
            return {"length": o[0], "alpha": o[3], "beta": o[4],
                    "bend": np.array(o[1:3]), "tip": np.array(o[5:8])}
        self.fallbacks += 1
        r = _extensa_equilibrium(self.params, P, payload, self.area, self.stiffness, self.rest_length)
        if not (bool(r["converged"]) and bool(r["physical"])):
            kpa = ", ".join(f"{v / 1e3:.4g}" for v in np.asarray(P, float).tolist())
            raise HardwareError(
                f"sim rig: no physical equilibrium of the arm at pressures [{kpa}] kPa with payload "
                f"{payload:g} kg (force residual {float(r['residual']):.3g} N, length "
                f"{float(r['length']):.4g} m, alpha {float(r['alpha']):.4g} rad)")
        return {"length": float(r["length"]), "alpha": float(r["alpha"]), "beta": float(r["beta"]),
                "bend": np.asarray(r["bend"], float), "tip": np.asarray(r["tip"], float)}


def _rig_view(controller):
    """The read-only view of ``controller`` if it is (or wraps) a SimRig, else None."""
    from .safety import ControllerView, SafeController, controller_view

    if not isinstance(controller, (SimRig, SafeController, ControllerView)):
        return None
    view = controller_view(controller)
    return view if issubclass(view.driver_type, SimRig) else None


def _quantise(x, q):
    if q > 0:
        return np.rint(np.asarray(x, float) / q) * q      # np.round's rounding, without its wrapper
    return np.asarray(x, float)


class _SimSensor:
    """Common part of the simulated sensors.

    Rides on a :class:`SimRig` (the ``controller`` keyword: the rig, a SafeController
    around it, or a :class:`~softctl.hardware.safety.ControllerView` of either), through
    the read-only view only: it reads what the rig lists in ``SimRig.sensor_attributes``
    and cannot write. It seeds its noise from the rig's seed unless ``seed`` is given,
    and offers two options every simulated sensor has:

    * ``rate`` (Hz): a fresh value only every ``1/rate`` s of rig time; in between
      ``read()`` returns ``{}`` (nothing fresh: estimators skip the measurement);
    * ``freeze_at`` (s): from that rig time on, the sensor repeats its last value,
      a stuck sensor for fault-injection runs.
    """

    keys: tuple[str, ...] = ()
    stuck_after: int | None = None
    #: the plug-in name (entry point in ``softctl.sensors``), for messages
    plugin = "sim sensor"

    def __init__(self, controller=None, seed: int | None = None, rate: float | None = None,
                 freeze_at: float | None = None):
        rig = _rig_view(controller)
        if rig is None:
            raise ParameterError(f"{type(self).__name__} needs the simulated rig as its controller "
                                 f"(got {type(controller).__name__}); use --controller sim")
        self.rig = rig
        s = rig.seed if seed is None else _seed(self.plugin, "seed", seed)
        self._rng = np.random.default_rng([s, 3, sum(map(ord, type(self).__name__))])
        if rate is not None and not (math.isfinite(float(rate)) and float(rate) > 0):
            raise InputError(f"sensor rate = {rate!r} Hz must be finite and > 0")
        self.period = None if rate is None else 1.0 / float(rate)
        self.freeze_at = None if freeze_at is None else _nonneg(freeze_at, f"{self.plugin}: freeze_at", "s")
        self._next = -math.inf
        self._last: dict[str, float] | None = None
        self._open = False

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def read(self) -> dict[str, float]:
        if not self._open:
            raise HardwareError(f"{type(self).__name__}: read while not open")
        t = self.rig.time
        if self.freeze_at is not None and t >= self.freeze_at and self._last is not None:
            return dict(self._last)
        if self.period is not None:
            if t < self._next - 1e-12:
                return {}
            self._next = (math.floor(t / self.period + 1e-9) + 1) * self.period
        self._last = self._sample(self.rig.state())
        return dict(self._last)

    def _sample(self, state: dict) -> dict[str, float]:  # pragma: no cover - overridden
        raise TypeError(f"{type(self).__name__} must define _sample()")


class SimLengthEncoder(_SimSensor):
    """Length encoder on the simulated rig: centreline length in m, 1 mm resolution.

    Reports ``length`` (m), quantised to ``resolution``; on a model that declares several
    length encoders (a chain: ``s<i>.length``) one reading per key, each with its own noise.

    Parameters
    ----------
    controller : the :class:`SimRig` (given by the loop)
    resolution : encoder step, m (default 1 mm)
    noise : std of additive noise before quantisation, m (default 0)
    seed, rate, freeze_at : see :class:`_SimSensor`
    """

    plugin = "sim-length"
    keys = ("length",)

    def __init__(self, controller=None, resolution: float = 1e-3, noise: float = 0.0,
                 seed: int | None = None, rate: float | None = None, freeze_at: float | None = None):
        super().__init__(controller, seed, rate, freeze_at)
        self.resolution = _nonneg(resolution, "resolution", "m")
        self.noise = _nonneg(noise, "noise", "m")
        #: (key, model output) of each encoder; output None: the rig's generic ``length``
        self._outputs = [(keys[0], o) for keys, o in self.rig.sensor_groups["length"]] or [("length", None)]
        self.keys = tuple(k for k, _ in self._outputs)

    def _sample(self, state):
        out = {}
        for key, o in self._outputs:
            length = state["length"] if o is None else float(state["outputs"][o])
            if self.noise:
                length = length + self.noise * float(self._rng.standard_normal())
            out[key] = float(_quantise(length, self.resolution))
        return out


class SimIMU(_SimSensor):
    """IMU on the simulated end plate: bending and bending-plane angle in rad, with noise.

    Reports ``alpha`` and ``beta`` (rad); on a model that declares several IMUs (a chain:
    ``s<i>.alpha``, ``s<i>.beta``, each segment's bend relative to its base) every pair.

    The noise is added to the tilt vector ``alpha (cos beta, sin beta)`` (std ``noise``
    rad per component), as an accelerometer sees it, so ``beta`` is noisy in
    proportion to ``noise / alpha`` near the straight pose, as on a real IMU.

    Parameters
    ----------
    controller : the :class:`SimRig`
    noise : std per tilt component, rad (default 0.5 deg)
    seed, rate, freeze_at : see :class:`_SimSensor`

    With noise, ``stuck_after = 25``: 25 identical readings in a row mean a dead bus
    returning a cached value, and the loop stops (see :class:`~softctl.hardware.plant.HardwarePlant`).
    """

    plugin = "sim-imu"
    keys = ("alpha", "beta")

    def __init__(self, controller=None, noise: float = math.radians(0.5), seed: int | None = None,
                 rate: float | None = None, freeze_at: float | None = None):
        super().__init__(controller, seed, rate, freeze_at)
        self.noise = _nonneg(noise, "noise", "rad")
        self.stuck_after = 25 if self.noise > 0 else None
        if "bend" not in self.rig.state():
            raise ParameterError(f"sim-imu: model {self.rig.model_name} reports no end-plate orientation")
        #: ((alpha key, beta key), model output) of each IMU; output None: the rig's tip-frame tilt
        self._outputs = list(self.rig.sensor_groups["imu"]) or [(("alpha", "beta"), None)]
        self.keys = tuple(k for keys, _ in self._outputs for k in keys)

    def _sample(self, state):
        out = {}
        for (ka, kb), o in self._outputs:
            bend = state["bend"] if o is None else np.asarray(state["outputs"][o], float)
            b = bend + self.noise * self._rng.standard_normal(2)
            out[ka] = float(np.hypot(b[0], b[1]))
            out[kb] = float(np.mod(np.arctan2(b[1], b[0]), 2 * np.pi))
        return out


class SimTipTracker(_SimSensor):
    """Motion-capture marker at the simulated tip: position in m, with noise.

    Reports ``x, y, z`` (m, base frame) with Gaussian noise of std ``noise`` (m).

    Parameters
    ----------
    controller : the :class:`SimRig`
    noise : std per coordinate, m (default 1 mm)
    seed, rate, freeze_at : see :class:`_SimSensor`
    """

    plugin = "sim-tip"
    keys = ("x", "y", "z")

    def __init__(self, controller=None, noise: float = 1e-3, seed: int | None = None,
                 rate: float | None = None, freeze_at: float | None = None):
        super().__init__(controller, seed, rate, freeze_at)
        self.noise = _nonneg(noise, "noise", "m")
        self.stuck_after = 25 if self.noise > 0 else None

    def _sample(self, state):
        tip = state["tip"] + self.noise * self._rng.standard_normal(3)
        return {"x": float(tip[0]), "y": float(tip[1]), "z": float(tip[2])}
