"""Extended Kalman filter for a loaded arm (the bellows arm, a chain of modules): pressures,
payload, rest-length drift, model parameters.

State ``x = [P_1 .. P_N, m, (dl0), (parameters)]``:

* ``P_i`` (Pa): bellows pressures, a first-order lag toward the commanded pressure,
  ``P+ = a P + (1 - a) u`` with ``a = exp(-dt/tau)`` (exact discretisation), the
  command delayed by ``dead_time``. A dead time of ``m + f`` steps (``0 <= f < 1``) means
  the valve sees the command sent ``m + 1`` steps before for the first ``f dt`` of the
  step and the one sent ``m`` steps before for the rest; exactly discretised, that is
  the lag toward ``u = w u_old + (1 - w) u_new`` with
  ``w = exp(-(1 - f) dt/tau) (1 - exp(-f dt/tau)) / (1 - a)``. Process noise
  ``pressure_process_noise`` (Pa/sqrt(s)) absorbs what the lag does not describe.
  Without a command (``set_command`` never called) the pressures are a random walk.
* ``m`` (kg): payload at the end plate, a random walk (``payload_process_noise``
  kg/sqrt(s)), so that added or removed weights are tracked.
* ``dl0`` (m, only with ``estimate_rest_length=True``): slow drift of the rest length,
  a random walk. With a length encoder alone it is told apart from the payload only
  through the payload's ``cos(alpha)`` dependence, i.e. when the arm bends; at a fixed
  pose the two are not separately observable (see :mod:`.observability`).
* any float parameters of the model named in :attr:`EKFConfig.param_states` (SI units),
  random walks: e.g. a chain's segment mass ``s2.mass`` (kg), a load the chain carries
  besides its payload. They enter the measurement model as symbolic parameters of the
  same model definition.

The transition is linear in this state, so ``F`` is the constant diagonal matrix of
the lag; the measurement model is nonlinear: the pose outputs of the model's loaded
equilibrium (ExtenSA: the *exact* eq. 19, ``payload_model="exact"``; a chain: its
equilibrium under its own weight and the payload) of the one model definition,
evaluated together with their Jacobian by a CasADi function that is built (and compiled)
once (no finite differences).

Measurements (chosen by :attr:`EKFConfig.sensors`; any subset). Which sensor keys
exist, and which model output predicts each, the model says
(:meth:`~softctl.models.base.ArmModel.sensor_outputs`): ExtenSA ``length``,
``alpha``/``beta`` and ``x, y, z``; a chain ``s<i>.length`` (its ExtenSA and silicone
segments), ``s<i>.alpha``/``s<i>.beta`` (every segment's own bend) and ``x, y, z``.

* ``"pressures"``: the bellows pressure sensors (optionally a subset of channels,
  :attr:`EKFConfig.pressure_channels`), ``z_i = P_i``;
* ``"length"``: every length encoder, ``z = l_m'`` (m); its noise variance is
  ``resolution^2/12 + length_noise^2`` (quantisation as uniform noise, valid when the
  noise dithers the quantiser, i.e. ``length_noise`` >~ resolution / 2);
* ``"imu"``: every IMU pair ``alpha``, ``beta`` (rad), converted to the bend vector
  ``alpha (cos beta, sin beta)`` for the update, because beta is undefined when the
  arm is straight; its covariance is ``sigma_alpha^2`` radially and
  ``max(alpha sigma_beta, sigma_alpha)^2`` tangentially (isotropic at the straight pose;
  ``beta_noise = 0`` for an accelerometer-type IMU whose noise is on the tilt vector,
  isotropic ``sigma_alpha`` per component);
* ``"tip"``: a tip tracker ``x, y, z`` (m, base frame), ``tip_noise`` per coordinate.

A measurement that is missing from :class:`~softctl.interfaces.Measurement` (key
absent, or ``pressures`` empty) is skipped, never fed as zero. A value that is stale
(its timestamp ``sensors["<key>_t"]`` equals the previous one, or is older than
``max_age``; for an IMU pair and the tip tracker the first key's, ``alpha_t``, ``x_t``)
is skipped and counted. NaN/inf and out-of-range values (outside ``pressure_range``,
``length_range``, ``0 <= alpha <= pi``) are rejected and counted in
:attr:`PayloadEKF.rejected`; a sensor key whose first :data:`RANGE_REFUSE_AFTER` readings
are all out of range is an :class:`~softctl.errors.InputError` instead (a length encoder
in mm, an IMU in degrees: every reading would be dropped and the estimate would stay at
its start without a word).

Innovation gate (outliers). The readings of the sensors in :attr:`EKFConfig.gate_sensors` are
tested one sensor at a time before the update: a length encoder (1 row), an IMU pair (2 rows),
and when listed the tip tracker (3 rows) and each pressure channel (1 row). The default gates the
cheap pose sensors, length encoders and IMUs. The tip tracker is not gated by default: it is a
precise lab instrument, and where it disagrees with the other sensors it is the model that is
off; on the two-module horizontal chain with its hidden per-segment offsets
(``tests/test_chain_control.py``) its honest readings failed even the 10-sigma gate given the
segment encoders 80 times in a 5 s run, and the re-openings (below) that followed moved the
payload estimate enough to raise the worst tracking error from 1.7 mm to 11 mm. The pressure
sensors are not gated by default either: they measure a state directly, and a large pressure
innovation is far more often a valve model that is off (lag, dead time) than a glitch, which
would then drop good readings; their glitches (NaN, out of range) are caught by the range check.

A reading is tested against its prediction given all the other readings of the step (its
deletion residual): with ``y = z - h(x)``, ``S = H P H^T + R`` of all the step's rows and
``w = S^-1 y``, its ``nis = w_u^T ((S^-1)_uu)^-1 w_u`` over its rows ``u``
(:func:`~softctl.estimation.functional.deletion_nis`) is the normalised innovation squared its
rows would have in an update after one with all the others. Against the prior alone the
pressures' prior variance (their process noise) would widen a length gate tenfold, although the
pressure sensors of the same step pin them; and a true change seen by two sensors (a payload
step: the length and the bend) is tested by each given the other, which agrees with it, where
a glitch of one disagrees with all the rest. When the model holds, ``nis`` is chi-square with
``d`` degrees of freedom; a reading with ``nis`` above the chi-square quantile ``1 -
gate_probability`` for its ``d`` (:meth:`EKFConfig.gate_thresholds`) is left out of the step
and counted in :attr:`PayloadEKF.rejected` as ``"<sensor>:gate"`` (``length:gate``,
``imu:gate``, ``tip:gate``, ``pressure:gate``); the update then runs on the rest.

The default probability :data:`GATE_PROBABILITY` (1.5e-23, a 10-sigma deviation: thresholds
100, 105, 109 for d = 1, 2, 3; about 6 mm for the 1 mm encoder) is a glitch gate, not a statistical
test. A +30 mm encoder spike has ``nis`` in the thousands, and any spike that would move the
payload by more than its own std has ``nis`` above ~100, so the far-tail threshold loses nothing
against them. A tighter one drops honest readings: the nominal chi-square understates real
innovations, which under the model errors of a real arm (per-bellows offsets; the simulated
rig's hidden ones, a model a few mm off) are correlated and wider. At 1e-6 (4.9 sigma) a 10 s
figure-8 on the default simulated rig with 0.5 kg dropped 150 of its 500 honest length
readings, and the lab design study's closed-loop payload compensation fell from 0.83 to 0.52
(six bellows) and from 0.88 to 0.40 (eight); at the default none is dropped and both are as
without a gate. ``gate_probability = 0`` turns the gate off.

Start-up: a sensor's first valid reading is used without the gate, and the gate applies from
its second. Until then the filter has only its prior for what that sensor sees, and with the
pressures measured that prior is narrow: the payload's ``payload_init_std`` (1 kg: 0.9 mm of
length) alone, which a real payload of several kg exceeds (8 kg: 7 mm, 6 sigma). The
first reading moves the estimate most of the way, and the readings after it are within the
gate; a first reading that is itself a glitch is undone by the rule below.

A sensor whose readings fail the gate :attr:`EKFConfig.gate_patience` times in a row is no
longer treated as glitching: a true change the filter's random walks have not followed
(weights added to the payload, a rest length that moved) looks exactly like that, and so does
a model that is off by more than the gate (which no state may absorb: a payload >= 0 cannot
explain a length that reads short). From its next reading on the sensor is believed: its
readings are used, gate or not, until one passes the gate again (then it is gated as before).
On the first of them the variances of the slowly varying states it depends on (payload,
rest-length drift, parameter states; a pressure sensor: its channel's pressure) are raised to
at least their initial values (``payload_init_std^2`` ...), so that the estimate jumps to the
new value instead of creeping toward it; these re-openings are counted in
:attr:`EKFStats.reopened` per sensor kind. A spike shorter than ``gate_patience`` readings
never reaches the state; a fault that persists is, after ``gate_patience`` readings, taken for
a real change (no filter can tell the two apart from that sensor alone). The default
10 readings (0.2 s at 50 Hz) outlasts a glitch burst and is short next to how long a gate that
never gives in holds an old payload: until the payload's random walk has widened it again
(~1 s for a 0.5 kg step seen by a 0.05 mm encoder on the simulated rig).

What the Estimate passes on: :attr:`~softctl.interfaces.Estimate.sensors` is the measurement's
sensor values without the readings the EKF judged and did not use in this step (stale, NaN/inf,
out of range, gated: every key of that sensor, e.g. both of an IMU pair). Keys the EKF does not
judge (not in :attr:`PayloadEKF.measurement_keys`, stamps ``<key>_t``) pass unchanged, and an
accepted reading passes as measured. So a consumer of the estimate (the MPC's offset-free
correction) sees a rejected glitch as a missing value, which it already handles, and the EKF's
verdict on a reading is made once, in the EKF.

Constraint ``m >= 0``: after each update a negative payload mean is projected onto
``m = 0`` in the metric of ``P^-1`` (estimate projection, Simon & Chia 2002):
``x' = x - P e_m x_m / P_mm``; the covariance is kept (conservative). The Estimate's
payload is therefore never negative.

The class derives from filterpy's ``ExtendedKalmanFilter``: ``predict_x`` is
overridden with the lag model (filterpy's default is linear ``F x + B u``), and
``predict``/``update`` have a lean implementation of the same equations for speed
(the tests check it against filterpy's methods and against the functional twin
:mod:`softctl.estimation.functional`). ``backend="filterpy"`` makes every step call
filterpy's own ``predict`` and ``update``.
"""
from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field, fields

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from ..errors import InputError, ParameterError, ShapeError

#: readings of a sensor key, all out of range and none accepted, after which the EKF refuses it
RANGE_REFUSE_AFTER = 20
from ..interfaces import Estimate, Measurement
from . import functional as fn

#: measurement groups the EKF understands
SENSORS = ("pressures", "length", "imu", "tip")
#: the innovation gate's default tail probability: a 10-sigma Gaussian deviation (two-sided),
#: so the threshold of a one-row reading is nis = 100 (module docstring, "Innovation gate")
GATE_PROBABILITY = math.erfc(10.0 / math.sqrt(2.0))
#: payload models of the measurement model (:attr:`EKFConfig.payload_model`)
PAYLOAD_MODELS = ("exact", "approx")


@dataclass(frozen=True)
class EKFConfig:
    """Configuration of :class:`PayloadEKF` (SI units).

    The defaults describe the ExtenSA rig of paper 003 at a 50 Hz loop: pressure
    sensors on all bellows, the 1 mm rope encoder, no IMU.
    """

    dt: float = 0.02                       #: s, filter step (the loop period)
    tau: float = 0.1                       #: s, time constant of the pressure lag
    dead_time: float = 0.0                 #: s, delay of the command (rounded to steps)
    sensors: tuple = ("pressures", "length")   #: any subset of :data:`SENSORS`
    pressure_channels: tuple | None = None  #: indices of the channels with a sensor (None: all)
    pressure_noise: float = 500.0          #: Pa, std of a pressure sensor
    length_resolution: float = 1e-3        #: m, length encoder quantisation step
    length_noise: float = 0.5e-3           #: m, std of the encoder noise before quantisation
    alpha_noise: float = math.radians(1.0)  #: rad, IMU bending angle std
    beta_noise: float = math.radians(2.0)   #: rad, IMU bending-plane angle std (0: noise on the tilt vector)
    pressure_process_noise: float = 5e3    #: Pa/sqrt(s), pressure model error
    payload_process_noise: float = 0.05    #: kg/sqrt(s), payload random walk
    payload_init: float = 0.0              #: kg, initial payload estimate
    payload_init_std: float = 1.0          #: kg, its standard deviation
    pressure_init_std: float = 10e3        #: Pa, std of the initial pressures
    estimate_rest_length: bool = False     #: add the rest-length drift dl0 to the state
    rest_length_process_noise: float = 2e-5  #: m/sqrt(s), drift rate of dl0
    rest_length_init_std: float = 2e-3     #: m, initial std of dl0
    pressure_range: tuple = (-100e3, 300e3)  #: Pa, valid pressure sensor readings
    length_range: tuple = (0.05, 0.60)     #: m, valid length readings
    max_age: float | None = None           #: s, older sensor values are stale (needs ``<key>_t``)
    payload_model: str = "exact"           #: model of the payload: exact (eq. 19) or approx (eqs. 20-21)
    tip_noise: float = 1e-3                #: m, std per coordinate of a tip tracker
    param_states: tuple = ()               #: model float parameters to estimate (e.g. ``("s2.mass",)``)
    param_init_std: tuple = ()             #: their initial std, SI (empty: half the model's value, 1 if 0)
    param_process_noise: tuple = ()        #: their random walk, SI/sqrt(s) (empty: 0, constant)
    #: probability that a reading that fits the model fails the innovation gate (its chi-square
    #: tail; 0: no gate); module docstring
    gate_probability: float = GATE_PROBABILITY
    #: readings of one sensor gated in a row, after which it is believed (used, the covariance
    #: re-opened once) until a reading passes the gate again: a true change; module docstring
    gate_patience: int = 10
    #: measurement groups the gate tests (any subset of :data:`SENSORS`); module docstring
    gate_sensors: tuple = ("length", "imu")

    def __post_init__(self):
        for name in ("dt", "tau", "pressure_noise", "length_resolution", "alpha_noise",
                     "payload_init_std", "pressure_init_std",
                     "rest_length_init_std", "tip_noise"):
            _positive(name, getattr(self, name))
        for name in ("dead_time", "length_noise", "beta_noise", "pressure_process_noise",
                     "payload_process_noise", "rest_length_process_noise", "payload_init"):
            v = getattr(self, name)
            if not _finite(v) or v < 0:
                raise ParameterError(f"EKFConfig.{name} = {v!r} must be finite and >= 0")
        p = self.gate_probability
        if not _finite(p) or not 0 <= p < 1:
            raise ParameterError(f"EKFConfig.gate_probability = {p!r} must be in [0, 1) (0: no innovation gate)")
        k = self.gate_patience
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ParameterError(f"EKFConfig.gate_patience = {k!r} must be an integer >= 1 (readings)")
        bad = [s for s in self.gate_sensors if s not in SENSORS]
        if bad or isinstance(self.gate_sensors, str):
            raise ParameterError(f"EKFConfig.gate_sensors = {self.gate_sensors!r}; choose a subset of "
                                 f"{', '.join(SENSORS)}")
        bad = [s for s in self.sensors if s not in SENSORS]
        if bad or not self.sensors:
            raise ParameterError(
                f"EKFConfig.sensors = {self.sensors!r}; choose a non-empty subset of {', '.join(SENSORS)}")
        for name in ("pressure_range", "length_range"):
            lo, hi = getattr(self, name)
            if not (_finite(lo) and _finite(hi) and lo < hi):
                raise ParameterError(f"EKFConfig.{name} = {(lo, hi)!r} must be (low, high), low < high")
        if self.payload_model not in PAYLOAD_MODELS:
            # the model definition also knows "none" (the payload left out), which would leave the
            # payload column of H zero: an estimate that stays at its prior without a word
            raise ParameterError(f"EKFConfig.payload_model = {self.payload_model!r}; allowed: "
                                 f"{', '.join(PAYLOAD_MODELS)} (the payload EKF needs a model in which the "
                                 "payload acts)")
        if self.max_age is not None and not (_finite(self.max_age) and self.max_age > 0):
            raise ParameterError(f"EKFConfig.max_age = {self.max_age!r} must be > 0 s or None")
        names = tuple(self.param_states)
        if not all(isinstance(x, str) for x in names) or len(set(names)) != len(names):
            raise ParameterError(f"EKFConfig.param_states = {self.param_states!r} must be distinct "
                                 "parameter names (e.g. ('s2.mass',))")
        for name, lo in (("param_init_std", 0.0), ("param_process_noise", -1.0)):
            vals = tuple(getattr(self, name))
            if vals and len(vals) != len(names):
                raise ParameterError(f"EKFConfig.{name} has {len(vals)} values; param_states has "
                                     f"{len(names)} (give one per parameter, or none)")
            if any(not _finite(v) or v <= lo or v < 0 for v in vals):
                raise ParameterError(f"EKFConfig.{name} = {vals!r} must be finite and "
                                     f"{'> 0' if lo == 0 else '>= 0'}")

    def replace(self, **changes) -> "EKFConfig":
        names = {f.name for f in fields(self)}
        bad = sorted(set(changes) - names)
        if bad:
            raise ParameterError(f"unknown EKF option {bad[0]!r}; known: {', '.join(sorted(names))}")
        import dataclasses

        return dataclasses.replace(self, **changes)

    @property
    def length_variance(self) -> float:
        """m^2: quantisation (``q^2/12``) plus noise variance of the length encoder."""
        return self.length_resolution ** 2 / 12.0 + self.length_noise ** 2

    def gate_thresholds(self) -> np.ndarray:
        """(4,) NIS thresholds of the innovation gate by a reading's dimension ``d`` (index
        1, 2, 3; index 0 unused): the chi-square quantile ``1 - gate_probability`` with ``d``
        degrees of freedom; ``inf`` (no gate) when ``gate_probability`` is 0."""
        if self.gate_probability == 0:
            return np.full(4, math.inf)
        from scipy.stats import chi2

        return np.array([math.inf] + [float(chi2.isf(self.gate_probability, d)) for d in (1, 2, 3)])

    @property
    def dead_steps(self) -> int:
        """Whole steps of the dead time (``floor(dead_time / dt)``)."""
        return int(math.floor(self.dead_time / self.dt + 1e-9))

    @property
    def dead_fraction(self) -> float:
        """Fraction of a step left of the dead time after :attr:`dead_steps`, in [0, 1)."""
        f = self.dead_time / self.dt - self.dead_steps
        return 0.0 if f < 1e-9 else float(f)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _positive(name, v):
    if not _finite(v) or v <= 0:
        raise ParameterError(f"EKFConfig.{name} = {v!r} must be finite and > 0")


@dataclass
class EKFStats:
    """Counters of a :class:`PayloadEKF` run.

    Attributes
    ----------
    steps : number of ``make_step`` calls
    updates : steps with at least one measurement used
    used : per sensor group, measurements used
    rejected : per ``"<sensor>:<reason>"`` (reason ``nan``, ``range`` or ``gate``), values rejected
    reopened : per sensor kind, readings used after ``gate_patience`` gated ones in a row
        (the covariance re-opened; module docstring)
    stale : per sensor key, values skipped as stale
    nis : normalised innovation squared of each update (when ``record_nis``)
    dof : its degrees of freedom (measurement dimension)
    """

    steps: int = 0
    updates: int = 0
    used: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)
    reopened: Counter = field(default_factory=Counter)
    stale: Counter = field(default_factory=Counter)
    nis: list = field(default_factory=list)
    dof: list = field(default_factory=list)


class PayloadEKF(ExtendedKalmanFilter):
    """EKF for pressures and payload of an arm with a payload (see the module docstring).

    Parameters
    ----------
    model : a model with a payload (``supports_payload``): :class:`~softctl.models.extensa.BellowsArm`
        or a :class:`~softctl.models.chain.Chain` (its parameters are the filter's model;
        calibrate them first, :mod:`softctl.calibration`)
    config : :class:`EKFConfig`
    backend : ``"lean"`` (default, fast) or ``"filterpy"`` (filterpy's predict/update)
    record_nis : keep the NIS of every update in :attr:`stats`
    compile : compile the measurement model to C (needs a C compiler; cached on disk,
        :mod:`softctl._codegen`): ~3x faster model evaluation, for real-time loops; ``"auto"``:
        compile if a C compiler works, else use the CasADi virtual machine
    correction : optional :class:`~softctl.calibration.OutputCorrection` (from
        ``softctl calibrate --correction``): the filter's model becomes the
        :class:`~softctl.calibration.CalibratedBellowsArm` (per-bellows differences the
        uniform model cannot hold); or pass that model directly
    command_source : optional callable returning the command (Pa, (N,)) last sent to the
        valves, or None; polled before every predict. In :func:`softctl.loop.run_loop`
        (estimate, control, then plant) use ``lambda: plant.last_command``: it is the
        command sent before the measurement, after the safety layer's clamps, in bellows
        order (a channel map applied back).

    Use ``x = ekf.make_step(y, u)`` with the command ``u`` (Pa, (N,)) sent before ``y``
    was measured, or ``ekf.set_command(u)`` then ``ekf.make_step(y)``, or a
    ``command_source``.
    """

    def __init__(self, model, config: EKFConfig | None = None, backend: str = "lean",
                 record_nis: bool = False, compile: bool = False, command_source=None,
                 correction=None):
        if not getattr(model, "supports_payload", False):
            raise ParameterError(f"the payload EKF needs a model with a payload; "
                                 f"{getattr(model, 'name', model)!r} has none")
        if backend not in ("lean", "filterpy"):
            raise ParameterError(f"backend = {backend!r}; allowed: lean, filterpy")
        self.model = model
        self.config = cfg = config if config is not None else EKFConfig()
        self.backend = backend
        self.record_nis = record_nis
        if command_source is not None and not callable(command_source):
            raise ParameterError("command_source must be a callable returning the last command or None")
        self.command_source = command_source
        self.correction = correction
        if correction is not None:
            from ..calibration import CalibratedBellowsArm

            model = CalibratedBellowsArm(model.params, correction)
            self.model = model
        N = self.n_pressures = model.n_inputs
        self.i_payload = N
        self.i_rest = N + 1 if cfg.estimate_rest_length else None
        known = model.params.float_fields()
        if cfg.estimate_rest_length and "rest_length" not in known:
            raise ParameterError(f"estimate_rest_length needs a model with a rest_length parameter; "
                                 f"{model.name!r} has none: estimate a parameter by name with "
                                 "param_states (e.g. ('s1.rest_length',))")
        bad = [name for name in cfg.param_states if name not in known]
        if bad:
            raise ParameterError(f"EKFConfig.param_states: {bad[0]!r} is not a float parameter of "
                                 f"{model.name}; known: {', '.join(known)}")
        #: names of the estimated parameters (EKFConfig.param_states) and their state indices
        self.param_names = tuple(cfg.param_states)
        first = N + 1 + (1 if cfg.estimate_rest_length else 0)
        self.i_params = tuple(range(first, first + len(self.param_names)))
        n = first + len(self.param_names)
        values = [model.params.value(name) for name in self.param_names]
        init_std = tuple(cfg.param_init_std) or tuple(0.5 * abs(v) or 1.0 for v in values)
        walk = tuple(cfg.param_process_noise) or (0.0,) * len(values)
        chans = tuple(range(N)) if cfg.pressure_channels is None else tuple(cfg.pressure_channels)
        if any((not isinstance(c, (int, np.integer))) or c < 0 or c >= N for c in chans) or \
                len(set(chans)) != len(chans):
            raise ParameterError(f"EKFConfig.pressure_channels = {cfg.pressure_channels!r}: "
                                 f"distinct channel indices in 0..{N - 1}")
        self._n_state = n
        self.pressure_channels = chans if "pressures" in cfg.sensors else ()
        self._setup_sensors(model, cfg)
        dim_z = len(self.pressure_channels) + len(self._length_rows) * self._use_length + \
            2 * len(self._imu_rows) * self._use_imu + 3 * (self._tip_keys is not None)
        super().__init__(dim_x=n, dim_z=max(dim_z, 1))
        # the same discretisation of lag and dead time as the MPC's prediction model:
        # x+ = a x + b_early u_old + b_late u_new with b_early + b_late = 1 - a, i.e. the
        # filter's effective command is w_old u_old + (1 - w_old) u_new
        from ..control.prediction import discretise_lag

        disc = discretise_lag(cfg.tau, cfg.dt, cfg.dead_time)
        self.a = float(disc.a[0])
        self._w_old = float(disc.b_early[0]) / (1.0 - self.a)
        self._F_driven = fn.transition_matrix(n, N, self.a, True)
        self._F_free = np.eye(n)
        self._f_driven = np.diag(self._F_driven).copy()
        q = np.empty(n)
        q[:N] = cfg.pressure_process_noise ** 2 * cfg.dt
        q[N] = cfg.payload_process_noise ** 2 * cfg.dt
        if self.i_rest is not None:
            q[self.i_rest] = cfg.rest_length_process_noise ** 2 * cfg.dt
        for i, w in zip(self.i_params, walk):
            q[i] = w ** 2 * cfg.dt
        self.Q = np.diag(q)
        self._qdiag = q
        self.F = self._F_driven
        self._FF = np.multiply.outer(self._f_driven, self._f_driven)
        self._diag = np.diag_indices(n)
        self.x = np.zeros(n)
        self.x[N] = cfg.payload_init
        self.x[list(self.i_params)] = values
        p0 = np.empty(n)
        p0[:N] = cfg.pressure_init_std ** 2
        p0[N] = cfg.payload_init_std ** 2
        if self.i_rest is not None:
            p0[self.i_rest] = cfg.rest_length_init_std ** 2
        p0[list(self.i_params)] = np.square(init_std)
        self.P = np.diag(p0)
        # the start state and variances, kept for the C export (softctl.export.c_tree)
        self._x0, self._p0 = self.x.copy(), p0.copy()
        self._initialised = False
        self._command = None
        self._queue: deque = deque()
        self._last_stamp: dict[str, float] = {}
        self.stats = EKFStats()
        self._range_only: dict[str, int] = {}   # keys with only out-of-range readings so far: their count
        self._Rl = np.full(len(self._length_rows), cfg.length_variance)
        self._Rt = np.full(3, cfg.tip_noise ** 2)
        self._build_measurement_model(compile)
        # one slot per sensor for the innovation gate, in the C step's order: the pressure
        # channels, the length encoders, the IMU pairs, the tip tracker
        nl, ni = len(self._length_rows), len(self._imu_rows)
        self._slot_keys = [()] * N + [(k,) for k, _ in self._length_rows] + \
            [tuple(pair) for pair, _ in self._imu_rows] + ([tuple(self._tip_keys)] if self._tip_keys else [])
        self._slot_kind = ["pressure"] * N + ["length"] * nl + ["imu"] * ni + ["tip"] * bool(self._tip_keys)
        self._streak = np.zeros(len(self._slot_keys), int)    # gated in a row, per slot (patience + 1: believed)
        self._seen = np.zeros(len(self._slot_keys), bool)     # a reading of that sensor used
        self._gate_thr = cfg.gate_thresholds()
        self._slot_gated = np.array([{"pressure": "pressures"}.get(k, k) in cfg.gate_sensors
                                     for k in self._slot_kind], bool)
        self._gate_on = bool(np.isfinite(self._gate_thr[1])) and bool(self._slot_gated.any())
        self._dropped: list = []          # keys of this step's readings judged and not used

    def _setup_sensors(self, model, cfg) -> None:
        """The model's sensor keys (:meth:`~softctl.models.base.ArmModel.sensor_outputs`) as
        rows of the measurement model: the pose rows ``h`` are every length output, then
        every IMU's bend vector (ExtenSA: ``[length, bx, by]``); a tip tracker's rows apart."""
        outs = list(model.sensor_outputs())
        #: (key, output) of every length encoder, in the order of the rows of h
        self._length_rows = [(o.keys[0], o.output) for o in outs if o.kind == "length"]
        #: ((alpha key, beta key), output) of every IMU, rows after the lengths
        self._imu_rows = [(tuple(o.keys), o.output) for o in outs if o.kind == "imu"]
        tips = [o for o in outs if o.kind == "tip"]
        self._use_length = "length" in cfg.sensors and bool(self._length_rows)
        self._use_imu = "imu" in cfg.sensors and bool(self._imu_rows)
        self._tip_output = tips[0].output if tips else None
        self._tip_keys = tuple(tips[0].keys) if tips and "tip" in cfg.sensors else None

    @property
    def measurement_keys(self) -> tuple:
        """Sensor keys the measurement model covers and the configuration uses: the length
        encoders' (``length``; a chain's ``s<i>.length``), the IMU pairs' (``alpha``, ``beta``;
        ``s<i>.alpha``, ``s<i>.beta``) and a tip tracker's (``x, y, z``)."""
        keys = [k for k, _ in self._length_rows] if self._use_length else []
        if self._use_imu:
            keys += [k for pair, _ in self._imu_rows for k in pair]
        return tuple(keys) + (self._tip_keys or ())

    @classmethod
    def for_plant(cls, model, plant, payload: float = 0.0, correction=None, compile=None,
                  **config) -> "PayloadEKF":
        """An EKF configured for a :class:`~softctl.hardware.plant.HardwarePlant`.

        ``dt`` from the plant's rate. Measurements: every one the filter has a model for
        (pressures, the length encoders, the IMUs: keys of the model's
        :meth:`~softctl.models.base.ArmModel.sensor_outputs`), whatever the sensors declare:
        a measurement that never comes is skipped, so a sensor without a ``keys`` attribute
        is used as soon as it reports (check what the sensors report with
        :meth:`check_sensor_keys` once the plant is open), a tip tracker (``x, y, z``) too. For
        the simulated rig its documented pressure noise and quantisation, valve lag and dead
        time; a sensor that declares ``length`` (``alpha``, ``x, y, z``) and has
        ``resolution`` and/or ``noise`` attributes sets the encoder's (IMU's, tracker's)
        noise, each attribute on its own; others get the :class:`EKFConfig` defaults. The command
        comes from the plant's last sent command (model side, after the safety layer and
        the channel map). ``payload`` (kg) is the initial estimate; ``config`` overrides
        :class:`EKFConfig` fields. ``compile`` defaults to ``"auto"`` for a plant on the wall
        clock (real hardware, ``--realtime``).
        """
        sensors = ["pressures", "length", "imu"]
        kw = {"dt": plant.dt, "payload_init": float(payload)}
        rig = getattr(getattr(plant, "safe", None), "inner", None)
        if hasattr(rig, "pressure_noise") and hasattr(rig, "tau"):
            kw.update(pressure_noise=max(math.sqrt(rig.pressure_noise ** 2 + rig.pressure_resolution ** 2 / 12),
                                         1.0),
                      tau=float(np.mean(rig.tau)), dead_time=float(np.mean(rig.dead_time)))
        outs = list(model.sensor_outputs())
        kind_of = {k: o.kind for o in outs for k in o.keys}
        tip = next((o.keys for o in outs if o.kind == "tip"), None)
        if tip is not None:          # used as soon as a tracker reports x, y, z, declared or not
            sensors.append("tip")
        for _, s in getattr(plant, "sensors", ()):
            keys_s = getattr(s, "keys", ())
            keys_s = () if callable(keys_s) else keys_s or ()
            kinds = {kind_of.get(k) for k in keys_s}
            if "length" in kinds and hasattr(s, "resolution"):
                kw["length_resolution"] = max(float(s.resolution), 1e-6)
            if "length" in kinds and hasattr(s, "noise"):
                kw["length_noise"] = float(s.noise)
            if "imu" in kinds and hasattr(s, "noise"):
                kw.update(alpha_noise=max(float(s.noise), 1e-6), beta_noise=0.0)   # noise on the tilt vector
            if tip is not None and set(tip) <= set(keys_s) and hasattr(s, "noise"):
                kw.update(tip_noise=max(float(s.noise), 1e-6))
        kw["sensors"] = tuple(dict.fromkeys(sensors))
        kw.update(config)
        if compile is None:
            compile = "auto" if getattr(plant, "realtime", False) else False
        last = getattr(plant, "last_command", None)
        source = (lambda: plant.last_command) if last is not None else (lambda: plant.safe.last_command)
        return cls(model, EKFConfig(**kw), compile=compile, correction=correction, command_source=source)

    def check_sensor_keys(self, keys) -> None:
        """Refuse a set of sensor keys that leaves the payload unobservable.

        ``keys``: what the sensors report (a plant's ``sensor_keys()`` once it is open: a
        sensor without ``keys`` has reported by then, else the plant refused it; the run loop
        calls this before the first command). The payload moves the lengths, the bends and the
        pressures: it needs a length encoder the model predicts (``length``; a chain's
        ``s<i>.length``, with ``"length"`` in :attr:`EKFConfig.sensors`), or an IMU pair
        together (``alpha`` and ``beta``; useful only while the arm bends), or a tip tracker
        (``x, y, z``, with ``"tip"``). Raises :class:`InputError` naming what the sensors
        report and what is missing.
        """
        keys = set(keys)
        if (self._use_length and any(k in keys for k, _ in self._length_rows)) or (
                self._use_imu and any(set(pair) <= keys for pair, _ in self._imu_rows)) or (
                self._tip_keys is not None and set(self._tip_keys) <= keys):
            return
        have = ", ".join(sorted(keys)) if keys else "no sensor values"
        half = ""
        for pair, _ in self._imu_rows:
            got = [k for k in pair if k in keys]
            if len(got) == 1:
                half = f" ({got[0]} alone is not enough: the IMU is used as a pair)"
                break
        need = []
        if self._length_rows:
            need.append("a length encoder reporting " + " or ".join(repr(k) for k, _ in self._length_rows)
                        + " (m)")
        if self._imu_rows:
            need.append("an IMU reporting " + " or ".join(f"{a!r} and {b!r}" for (a, b), _ in self._imu_rows)
                        + " (rad; informative only while the arm bends)")
        if self._tip_output is not None:
            need.append("a tip tracker reporting 'x', 'y', 'z' (m; with 'tip' in the EKF's sensors)")
        raise InputError(f"the payload is not observable with these measurements: pressures and {have}{half}; "
                         f"the payload EKF needs {', or '.join(need)}, e.g. --sensor sim-length")

    @property
    def pressure_channels(self) -> np.ndarray:
        """Indices of the pressure channels whose sensors are used (settable, e.g. when one fails)."""
        return self._channels

    @pressure_channels.setter
    def pressure_channels(self, chans):
        chans = np.array(chans, dtype=int).reshape(-1)
        self._channels = chans
        self.__dict__.pop("_fast", None)
        self._Hp = np.zeros((len(chans), self._n_state))
        self._Hp[np.arange(len(chans)), chans] = 1.0
        self._Rp = np.full(len(chans), self.config.pressure_noise ** 2)

    # -- model -------------------------------------------------------------------------
    def _build_measurement_model(self, compile: bool = False):
        """CasADi functions x -> (h, dh/dx), built once, called via buffers: the pose rows
        (:attr:`h_function`: lengths, then IMU bend vectors), the length rows alone
        (:attr:`h_length_function`) and, with a tip tracker, the tip (:attr:`h_tip_function`)."""
        import casadi as ca

        cfg, N, n = self.config, self.n_pressures, self.dim_x
        sym = (["rest_length"] if self.i_rest is not None else []) + list(self.param_names)
        wanted = [o for _, o in self._length_rows] + [o for _, o in self._imu_rows]
        if self._tip_keys is not None:
            wanted.append(self._tip_output)
        f = self.model.casadi_function(list(dict.fromkeys(wanted)), symbolic=sym,
                                       payload_model=cfg.payload_model)
        X = ca.SX.sym("x", n)
        args = [X[:N], X[N]]
        if sym:
            theta = [self.model.params.rest_length + X[self.i_rest]] if self.i_rest is not None else []
            theta += [X[i] for i in self.i_params]
            args.append(ca.vertcat(*theta))
        res = f(*args)
        res = dict(zip(dict.fromkeys(wanted), res if isinstance(res, (list, tuple)) else [res]))
        lengths = [res[o] for _, o in self._length_rows]
        bends = [res[o][j] for _, o in self._imu_rows for j in range(2)]
        h = ca.vertcat(*lengths, *bends)
        self.h_function = ca.Function("payload_ekf_h", [X], [h, ca.densify(ca.jacobian(h, X))],
                                      ["x"], ["h", "H"])
        # the length rows alone (no IMU in the step) cost half the instructions
        hl = ca.vertcat(*lengths)
        self.h_length_function = ca.Function("payload_ekf_hl", [X], [hl, ca.densify(ca.jacobian(hl, X))],
                                             ["x"], ["h", "H"])
        self.h_tip_function = None
        if self._tip_keys is not None:
            ht = ca.densify(res[self._tip_output])
            self.h_tip_function = ca.Function("payload_ekf_ht", [X], [ht, ca.densify(ca.jacobian(ht, X))],
                                              ["x"], ["h", "H"])
        self.compiled = False
        if compile:
            from .._codegen import compile_function

            funs = [self.h_function, self.h_length_function] + \
                ([self.h_tip_function] if self.h_tip_function is not None else [])
            done = [compile_function(fun) for fun in funs]
            if any(d is None for d in done):
                if compile != "auto":
                    raise InputError("compiling the EKF model needs a working C compiler ($CC, gcc, "
                                     "cc or clang on PATH); use compile=False or 'auto'")
            else:
                self.h_function, self.h_length_function = done[:2]
                if self.h_tip_function is not None:
                    self.h_tip_function = done[2]
                self.compiled = True
        # Preallocated buffers: a casadi Function call through numpy costs ~20 us, the buffer
        # interface ~2 us, which is what keeps predict + update under 50 us. casadi writes a
        # Jacobian column-major: (rows x n) lands as an (n, rows) C array.
        self._xbuf = np.zeros(n)
        nh, nl = int(h.numel()), int(hl.numel())
        self._hbuf, self._Hbuf = np.zeros(nh), np.zeros((n, nh))
        self._buf, self._eval = self.h_function.buffer()
        self._hlbuf, self._Hlbuf = np.zeros(nl), np.zeros((n, nl))
        self._lbuf, self._eval_length = self.h_length_function.buffer()
        bufs = [(self._buf, self._hbuf, self._Hbuf), (self._lbuf, self._hlbuf, self._Hlbuf)]
        if self.h_tip_function is not None:
            self._htbuf, self._Htbuf = np.zeros(3), np.zeros((n, 3))
            self._tbuf, self._eval_tip = self.h_tip_function.buffer()
            bufs.append((self._tbuf, self._htbuf, self._Htbuf))
        for buf, hb, Hb in bufs:
            buf.set_arg(0, memoryview(self._xbuf))
            buf.set_res(0, memoryview(hb))
            buf.set_res(1, memoryview(Hb))

    def model_outputs(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The pose rows ``h(x)`` and their Jacobian (rows, n) at state ``x``: every length
        (m), then every IMU's bend vector (rad); ExtenSA ``[length, bx, by]`` (3,)."""
        self._xbuf[:] = x
        self._eval()
        return self._hbuf.copy(), self._Hbuf.T.copy()

    def _model_length(self, x):
        """The length rows of ``h`` and ``H`` only (hot path without an IMU)."""
        self._xbuf[:] = x
        self._eval_length()
        return self._hlbuf.copy(), self._Hlbuf.T.copy()

    def tip_outputs(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The model tip (3,) m and its Jacobian (3, n) at state ``x`` (with ``"tip"`` in
        :attr:`EKFConfig.sensors` only)."""
        if self.h_tip_function is None:
            raise ParameterError("the EKF has no tip tracker in its measurements (add 'tip' to "
                                 "EKFConfig.sensors)")
        self._xbuf[:] = x
        self._eval_tip()
        return self._htbuf.copy(), self._Htbuf.T.copy()

    @property
    def pose_layout(self) -> str:
        """``"single"`` when the measurement model is one length encoder (``length``) and one
        IMU (``alpha``, ``beta``) and the state is pressures, payload and optionally the
        rest-length drift: the layout the exported C EKF step implements; else
        ``"general"``."""
        single = ([k for k, _ in self._length_rows] == ["length"]
                  and [pair for pair, _ in self._imu_rows] == [("alpha", "beta")]
                  and self._tip_keys is None and not self.param_names)
        return "single" if single else "general"

    # -- commands ----------------------------------------------------------------------
    def set_command(self, u) -> None:
        """Command (Pa, (N,)) sent to the valves for the coming step."""
        u = np.array(u, dtype=float)
        if u.shape != (self.n_pressures,):
            raise ShapeError(f"command must have shape ({self.n_pressures},); got {u.shape}")
        if not math.isfinite(u.sum()):
            raise InputError(f"command {u.tolist()} is not finite")
        self._queue.append(u)
        d = self.config.dead_steps
        # commands sent d and d+1 steps ago; before that many are known, the oldest one
        while len(self._queue) > d + 2:
            self._queue.popleft()
        q = self._queue
        new = q[-1 - d] if len(q) > d else q[0]
        old = q[-2 - d] if len(q) > d + 1 else q[0]
        self._command = new if self._w_old == 0.0 else self._w_old * old + (1.0 - self._w_old) * new

    # -- filterpy overrides ------------------------------------------------------------
    def predict_x(self, u=0):
        """Nonlinear-model state prediction (filterpy's default is ``F x + B u``)."""
        self.x = fn.transition(self.x, self._command, self.n_pressures, self.a)

    def predict(self, u=0):
        """``x = f(x, u)``, ``P = F P F^T + Q`` (lean: F is diagonal)."""
        self.F = self._F_driven if self._command is not None else self._F_free
        if self.backend == "filterpy":
            return ExtendedKalmanFilter.predict(self)
        N = self.n_pressures
        if self._command is not None:
            x = self.x
            x[:N] = self.a * x[:N] + (1.0 - self.a) * self._command
            self.P *= self._FF                     # F P F^T for diagonal F
        self.P[self._diag] += self._qdiag
        self.x_prior = self.x
        self.P_prior = self.P

    def _lean_update(self, z, hx, H, R, pre=None):
        if pre is not None:                    # P H^T, S, S^-1 from the gate
            PHt, S, Si = pre
        else:
            PHt = self.P @ H.T
            S = H @ PHt
            S += R
            Si = np.linalg.inv(S)
        K = PHt @ Si
        y = z - hx
        self.x = self.x + K @ y
        # (I - K H) P written as P - K (P H^T)^T, symmetrised: equal to filterpy's Joseph form
        # for the optimal gain (checked in the tests), at half the cost.
        P = self.P - K @ PHt.T
        self.P = 0.5 * (P + P.T)
        self.y, self.S, self.SI, self.K = y, S, Si, K
        return float(y @ Si @ y)

    # -- the step interface ------------------------------------------------------------
    def make_step(self, y: Measurement, u=None) -> Estimate:
        """Predict with the command, update with the fresh, valid measurements of ``y``.

        Parameters
        ----------
        y : :class:`~softctl.interfaces.Measurement` (pressures Pa (N,) or empty; sensors
            ``length`` m, ``alpha``/``beta`` rad, optional ``<key>_t`` timestamps s)
        u : command (Pa, (N,)) sent before ``y`` was measured; or use :meth:`set_command`

        Returns
        -------
        :class:`~softctl.interfaces.Estimate` with pressures (Pa), payload (kg, >= 0),
        payload_std (kg); ``extra`` holds ``nis`` and, if estimated, ``rest_length_offset``
        and ``rest_length_offset_std`` (m) and every parameter of ``param_states`` by its name
        (and ``<name>_std``), SI units; ``sensors`` are ``y``'s without the readings this step
        judged and did not use (stale, NaN/inf, out of range, gated; module docstring), so a
        controller's offset-free correction never sees a reading the EKF rejected.
        """
        if u is not None:
            self.set_command(u)
        elif self.command_source is not None:
            c = self.command_source()
            # nothing sent yet (None, or the safety layer's NaN before its first write)
            if c is not None and np.all(np.isfinite(c)):
                self.set_command(c)
        self.stats.steps += 1
        if not self._initialised:
            self._initialise(y)
        else:
            self.predict()
        z, hx, H, R, groups, slots = self._collect(y)
        nis = math.nan
        pre = None
        if z is not None and self._gate_on:
            z, hx, H, R, groups, pre = self._gate(z, hx, H, R, groups, slots)
        if z is not None:
            if self.backend == "filterpy":
                nis = fn.nis(z, hx, H, self.P, R)
                ExtendedKalmanFilter.update(self, z, lambda x: H, lambda x: hx, R=R)
            else:
                nis = self._lean_update(z, hx, H, R, pre)
            if self.x[self.i_payload] < 0:
                self.x = fn.project_nonnegative(self.x, self.P, self.i_payload)
            self.stats.updates += 1
            for g in groups:
                self.stats.used[g] += 1
            if self.record_nis:
                self.stats.nis.append(nis)
                self.stats.dof.append(len(z))
        return self.estimate(y, nis)

    def estimate(self, y: Measurement | None = None, nis: float = math.nan) -> Estimate:
        """The current estimate as an :class:`~softctl.interfaces.Estimate`; its ``sensors``
        are ``y``'s without the readings the last step judged and did not use (module
        docstring)."""
        N = self.n_pressures
        extra = {"nis": nis}
        if self.i_rest is not None:
            extra["rest_length_offset"] = float(self.x[self.i_rest])
            extra["rest_length_offset_std"] = float(math.sqrt(self.P[self.i_rest, self.i_rest]))
        for name, i in zip(self.param_names, self.i_params):
            extra[name] = float(self.x[i])
            extra[f"{name}_std"] = float(math.sqrt(max(self.P[i, i], 0.0)))
        sensors = dict(y.sensors) if y is not None else {}
        if y is not None and self._dropped:
            for k in self._dropped:
                sensors.pop(k, None)
        return Estimate(t=float(y.t) if y is not None else math.nan,
                        pressures=self.x[:N].copy(),
                        payload=float(max(self.x[N], 0.0)),
                        payload_std=float(math.sqrt(max(self.P[N, N], 0.0))),
                        sensors=sensors,
                        extra=extra)

    @property
    def rejected(self) -> Counter:
        """Rejected values per ``"<sensor>:<reason>"`` (reason ``nan``, ``range`` or ``gate``)."""
        return self.stats.rejected

    # -- internals -----------------------------------------------------------------------
    def _initialise(self, y: Measurement):
        """Start the pressures at the first valid readings (else the command, else 0)."""
        N = self.n_pressures
        p0 = self._command.copy() if self._command is not None else np.zeros(N)
        meas = _pressures_of(y, N)
        if meas is not None and len(self.pressure_channels):
            lo, hi = self.config.pressure_range
            for c in self.pressure_channels:
                v = meas[c]
                if math.isfinite(v) and lo <= v <= hi:
                    p0[c] = v
        self.x[:N] = p0
        self._initialised = True

    def _fresh(self, y: Measurement, key: str) -> bool:
        return stamp_fresh(y, key, self._last_stamp, self.stats.stale, self.config.max_age)

    def _fast_layout(self, pz, ph, zl):
        """The common step (every configured pressure valid + every length, no IMU or tip) in
        buffers preallocated for that layout: same numbers as the general path, fewer
        allocations."""
        buf = self.__dict__.get("_fast")
        k, nl = len(pz), len(zl)
        if buf is None:
            n = self.dim_x
            H = np.zeros((k + nl, n))
            H[:k] = self._Hp
            R = np.diag(np.r_[self._Rp, self._Rl])
            slots = np.r_[self._channels, self.n_pressures + np.arange(nl)].astype(int)
            buf = self._fast = (np.zeros(k + nl), np.zeros(k + nl), H, R, slots)
        z, hx, H, R, slots = buf
        z[:k] = pz
        z[k:] = zl
        hx[:k] = ph
        self._xbuf[:] = self.x
        self._eval_length()
        hx[k:] = self._hlbuf
        H[k:] = self._Hlbuf.T
        return z, hx, H, R, ["pressures", "length"], slots

    def _imu_noise(self, a, b):
        """2 x 2 covariance of an IMU's bend vector at alpha ``a``, beta ``b`` (module docstring)."""
        cfg = self.config
        c, s = math.cos(b), math.sin(b)
        sr2 = cfg.alpha_noise ** 2
        st2 = max(a * cfg.beta_noise, cfg.alpha_noise) ** 2
        return np.array([[sr2 * c * c + st2 * s * s, (sr2 - st2) * c * s],
                         [(sr2 - st2) * c * s, sr2 * s * s + st2 * c * c]])

    def _out_of_range(self, key: str, value: float, rng: str, hint: str) -> None:
        """Count an out-of-range reading of ``key``; refuse a key that never gave anything else."""
        n = self._range_only.get(key, 0)
        if n < 0:                    # it has given good readings: a glitch, counted and dropped
            return
        self._range_only[key] = n + 1
        if n + 1 >= RANGE_REFUSE_AFTER:
            raise InputError(f"sensor value {key!r} = {value:g} is outside the payload EKF's range {rng} in each "
                             f"of its first {n + 1} readings: {hint}")

    def _collect(self, y: Measurement):
        """The rows of this step's valid, fresh readings: ``(z, hx, H, R, groups, slots)``,
        ``slots`` (rows,) the gate slot of each row's sensor; records in :attr:`_dropped` the
        keys of the readings judged and not used (stale, NaN/inf, out of range)."""
        cfg, N, st = self.config, self.n_pressures, self.stats
        zs, hs, Hs, Rs, groups, slots = [], [], [], [], [], []
        drop = self._dropped = []
        if len(self.pressure_channels):
            meas = _pressures_of(y, N)
            if meas is not None:
                lo, hi = cfg.pressure_range
                idx = self.pressure_channels
                vals = meas[idx]
                ok = (vals >= lo) & (vals <= hi)          # False for NaN as well
                Hp, Rp = self._Hp, self._Rp
                if not ok.all():
                    nan = np.isnan(vals)
                    if nan.any():
                        st.rejected["pressure:nan"] += int(nan.sum())
                    if (~ok & ~nan).any():
                        st.rejected["pressure:range"] += int((~ok & ~nan).sum())
                    idx, vals, Hp, Rp = idx[ok], vals[ok], Hp[ok], Rp[ok]
                if len(idx):
                    zs.append(vals)
                    hs.append(self.x[idx])
                    Hs.append(Hp)
                    Rs.append(np.diag(Rp))
                    groups.append("pressures")
                    slots.append(idx)
        sensors = y.sensors
        lengths, imus = [], []              # (row of h, value) and (row, alpha, beta, IMU index)
        nl = len(self._length_rows)
        if self._use_length:
            lo, hi = cfg.length_range
            for row, (key, _) in enumerate(self._length_rows):
                if key not in sensors:
                    continue
                if f"{key}_t" in sensors and not self._fresh(y, key):
                    drop.append(key)
                    continue
                v = _as_float(sensors[key])
                if not math.isfinite(v):
                    st.rejected["length:nan"] += 1
                    drop.append(key)
                elif not lo <= v <= hi:
                    st.rejected["length:range"] += 1
                    drop.append(key)
                    self._out_of_range(key, v, f"[{lo:g}, {hi:g}] m (EKFConfig.length_range)",
                                       _length_hint(v, lo, hi))
                else:
                    self._range_only[key] = -1          # a good reading: later ones out of range are glitches
                    lengths.append((row, v))
        if self._use_imu:
            for j, ((ka, kb), _) in enumerate(self._imu_rows):
                if ka not in sensors or kb not in sensors:
                    continue
                if f"{ka}_t" in sensors and not self._fresh(y, ka):
                    drop += [ka, kb]
                    continue
                a, b = _as_float(sensors[ka]), _as_float(sensors[kb])
                if not (math.isfinite(a) and math.isfinite(b)):
                    st.rejected["imu:nan"] += 1
                    drop += [ka, kb]
                elif not 0.0 <= a <= math.pi:
                    st.rejected["imu:range"] += 1
                    drop += [ka, kb]
                    self._out_of_range(ka, a, "[0, pi] rad", _alpha_hint(a))
                else:
                    self._range_only[ka] = -1
                    imus.append((nl + 2 * j, a, b, j))
        tip = None
        keys = self._tip_keys
        if keys is not None and all(k in sensors for k in keys):
            if f"{keys[0]}_t" in sensors and not self._fresh(y, keys[0]):
                drop += list(keys)
            else:
                t = np.array([_as_float(sensors[k]) for k in keys])
                if not math.isfinite(float(t.sum())):
                    st.rejected["tip:nan"] += 1
                    drop += list(keys)
                else:
                    tip = t
        if (lengths and not imus and tip is None and groups == ["pressures"]
                and len(zs[0]) == len(self._channels) and len(lengths) == len(self._length_rows)):
            return self._fast_layout(zs[0], hs[0], np.array([v for _, v in lengths]))
        if lengths or imus:
            h, H = self.model_outputs(self.x) if imus else self._model_length(self.x)
            if lengths:
                rows = [r for r, _ in lengths]
                zs.append(np.array([v for _, v in lengths]))
                hs.append(h[rows])
                Hs.append(H[rows])
                Rs.append(np.diag(self._Rl[: len(rows)]))
                groups.append("length")
                slots.append(N + np.array(rows, int))
            for row, a, b, j in imus:
                zs.append(np.array([a * math.cos(b), a * math.sin(b)]))
                hs.append(h[row:row + 2])
                Hs.append(H[row:row + 2])
                Rs.append(self._imu_noise(a, b))
                slots.append(np.full(2, N + nl + j))
            if imus:
                groups.append("imu")
        if tip is not None:
            ht, Ht = self.tip_outputs(self.x)
            zs.append(tip)
            hs.append(ht)
            Hs.append(Ht)
            Rs.append(np.diag(self._Rt))
            groups.append("tip")
            slots.append(np.full(3, N + nl + len(self._imu_rows)))
        if not zs:
            return None, None, None, None, groups, None
        slots = np.concatenate(slots).astype(int)
        if len(zs) == 1:
            return zs[0], hs[0], Hs[0], Rs[0], groups, slots
        return (np.concatenate(zs), np.concatenate(hs), np.vstack(Hs), _block_diag(Rs), groups, slots)

    def _gate(self, z, hx, H, R, groups, slots):
        """The innovation gate (module docstring) on the rows of :meth:`_collect`: the rows of
        the readings it passes (and the groups left), with ``P H^T``, ``S`` and ``S^-1`` of
        those rows (None when the update must recompute them); may re-open the covariance."""
        P, N, st = self.P, self.n_pressures, self.stats
        PHt = P @ H.T
        S = H @ PHt
        S += R
        Si = np.linalg.inv(S)
        cache = self.__dict__.get("_gate_layout")
        if cache is not None and cache[0] is slots:     # the fast layout's buffer: the same rows
            ib, us, starts, dims = cache[1:]
        else:
            ib = np.flatnonzero(self._slot_gated[slots])
            sb = slots[ib]
            starts = np.flatnonzero(np.r_[True, sb[1:] != sb[:-1]]) if ib.size else ib
            dims = np.diff(np.r_[starts, ib.size])
            us = sb[starts]
            self._gate_layout = (slots, ib, us, starts, dims)
        if not ib.size:
            return z, hx, H, R, groups, (PHt, S, Si)
        w = Si @ (z - hx)
        if len(us) == 1 and dims[0] == 1:             # one encoder (the common step): on floats
            r, slot = int(ib[0]), int(us[0])
            fail = bool(self._seen[slot]) and w[r] * w[r] / Si[r, r] > self._gate_thr[1]
            self._seen[slot] = True
            if not fail:
                self._streak[slot] = 0
                return z, hx, H, R, groups, (PHt, S, Si)
            over = np.ones(1, bool)
        else:
            nis = np.array([w[ib[i]] ** 2 / Si[ib[i], ib[i]] if k == 1 else fn.deletion_nis(w, Si, ib[i:i + k])
                            for i, k in zip(starts, dims)])
            over = (nis > self._gate_thr[dims]) & self._seen[us]       # a sensor's first reading: no gate
            self._seen[us] = True
            if not over.any():
                self._streak[us] = 0
                return z, hx, H, R, groups, (PHt, S, Si)
        keep = np.ones(len(z), bool)
        opened = False
        self._streak[us[~over]] = 0
        for u in np.flatnonzero(over):
            slot, rows = us[u], ib[starts[u]:starts[u] + dims[u]]
            kind = self._slot_kind[slot]
            if self._streak[slot] >= self.config.gate_patience:
                # a true change, not a glitch: the sensor is believed until a reading passes
                # again; on the first, re-open the variances of the slow states it sees (a
                # pressure sensor: its channel's)
                if self._streak[slot] == self.config.gate_patience:
                    self._streak[slot] += 1
                    st.reopened[kind] += 1
                    seen = np.any(H[rows] != 0.0, axis=0)
                    if kind != "pressure":
                        seen[:N] = False
                    j = np.flatnonzero(seen)
                    P[j, j] = np.maximum(P[j, j], self._p0[j])
                    opened = True
            else:
                self._streak[slot] += 1
                st.rejected[f"{kind}:gate"] += 1
                keep[rows] = False
                self._dropped.extend(self._slot_keys[slot])
        if not keep.any():
            return None, None, None, None, [], None
        if keep.all() and not opened:
            return z, hx, H, R, groups, (PHt, S, Si)
        kinds = {self._slot_kind[s] for s in slots[keep]}
        groups = [g for g in groups if (g[:-1] if g == "pressures" else g) in kinds]
        z, hx, H, R = z[keep], hx[keep], H[keep], R[np.ix_(keep, keep)]
        return z, hx, H, R, groups, None


def stamp_fresh(y: Measurement, key: str, last: dict, stale: Counter, max_age: float | None) -> bool:
    """The staleness rule of the EKF's sensors (module docstring) for ``key``, whose stamp
    ``y.sensors["<key>_t"]`` (s) must be there: stale when it repeats ``last[key]`` or is
    older than ``max_age`` (then counted in ``stale[key]``); otherwise ``last`` records it.
    Shared with the C EKF's binding (:class:`softctl.export.ekf_binding.CPayloadEKF`)."""
    stamp = _as_float(y.sensors[f"{key}_t"])
    if (max_age is not None and y.t - stamp > max_age) or last.get(key) == stamp:
        stale[key] += 1
        return False
    last[key] = stamp
    return True


def _length_hint(v: float, lo: float, hi: float) -> str:
    """Why a length reading ``v`` (m) may lie outside ``[lo, hi]``: millimetres only when the
    value read as mm is a length in range; else a reading no arm pose explains."""
    if lo <= v * 1e-3 <= hi:
        return "is the encoder reporting metres (not mm)?"
    if v > hi:
        return ("longer than the arm can stretch: a payload beyond what it can carry, or a faulty "
                "encoder (a longer arm: widen EKFConfig.length_range)")
    return "no pose of the arm is that short: check the encoder's zero, sign and wiring"


def _alpha_hint(a: float) -> str:
    """Why a bending angle ``a`` (rad) may lie outside ``[0, pi]``."""
    if a < 0:
        return "a bending angle is never negative: check the IMU's alpha (its sign and zero)"
    if a <= 180.0:
        return "is the IMU reporting radians (not degrees)?"
    return "no bending angle is that large: check the IMU's alpha"


def _block_diag(blocks) -> np.ndarray:
    d = sum(b.shape[0] for b in blocks)
    out = np.zeros((d, d))
    i = 0
    for b in blocks:
        k = b.shape[0]
        out[i:i + k, i:i + k] = b
        i += k
    return out


def _as_float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _pressures_of(y: Measurement, n: int):
    p = y.pressures
    if p is None:
        return None
    if not (isinstance(p, np.ndarray) and p.dtype == np.float64 and p.ndim == 1):
        p = np.asarray(p, dtype=float).reshape(-1)
    if p.size == 0:
        return None
    if p.size != n:
        raise ShapeError(f"Measurement.pressures has {p.size} values; the model has {n} channels")
    return p
