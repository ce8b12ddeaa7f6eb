"""ctypes binding of the generated payload EKF step (``softctl_ekf.h``).

:class:`CPayloadEKF` runs ``softctl_ekf_step`` of a library built from a tree with an
EKF (:func:`softctl.export.export_c`, :func:`softctl.export.build.build_library`) with
the step interface of :class:`~softctl.estimation.ekf.PayloadEKF`:
``est = ekf.make_step(y, u)``, for both layouts of the tree (the single module's scalar
measurement, the general one's arrays: a chain's per-segment encoders and IMUs, a tip
tracker, parameter states). The layout and its sensor keys are read from the library
itself (``softctl_ekf_dims``, ``softctl_ekf_keys``), so the binding cannot disagree
with the tree. Used by the tests (C against Python at every step) and the benchmarks.
"""
from __future__ import annotations

import ctypes
import math
from collections import Counter

import numpy as np

from ..errors import InputError, ShapeError
from ..estimation.ekf import _as_float, _pressures_of, stamp_fresh
from ..interfaces import Estimate, Measurement

#: the C step's rejection counters (``softctl_ekf_counters``), after steps and updates
KINDS = ("pressure", "length", "imu", "tip")


class CPayloadEKF:
    """The C EKF step of a loaded library.

    Parameters
    ----------
    lib : ``ctypes.CDLL`` of the library (:func:`softctl.export.build.load_library`)
    n : pressure channels of the exported EKF (checked against the library)
    precision : ``"double"`` or ``"single"`` (as the library was built)
    max_age : s, as :attr:`~softctl.estimation.ekf.EKFConfig.max_age`: the C step has no
        clock, so the binding applies PayloadEKF's staleness rule (a value whose
        ``<key>_t`` stamp repeats the previous one, or is older than ``max_age``, is
        flagged absent and counted in :attr:`stale`) before the call

    Attributes
    ----------
    general : whether the library has the general layout
    length_keys, imu_keys, tip_keys, param_names : its sensor keys and parameter states,
        in the C arrays' index order
    stale : Counter of values skipped as stale, per sensor key
    """

    def __init__(self, lib, n: int, precision: str = "double", max_age: float | None = None):
        real = ctypes.c_float if precision == "single" else ctypes.c_double
        if lib.softctl_real_size() != ctypes.sizeof(real):
            raise InputError("the library's floating-point size does not match its precision")
        self.lib = lib
        self.dtype = np.float32 if precision == "single" else np.float64
        dims = list((ctypes.c_int * 10).in_dll(lib, "softctl_ekf_dims"))
        general, n_lib, nl, ni, tip, npar, _, _, use_l, use_i = dims
        if int(n) != n_lib:
            raise ShapeError(f"the library's EKF has {n_lib} pressure channels; n = {n}")
        self.n, self.general, self.max_age = n_lib, bool(general), max_age
        nk = nl + 2 * ni + 3 * tip + npar
        keys = [k.decode() for k in (ctypes.c_char_p * max(nk, 1)).in_dll(lib, "softctl_ekf_keys")][:nk]
        self.length_keys = tuple(keys[:nl]) if use_l else ()
        self.imu_keys = tuple(zip(keys[nl:nl + 2 * ni:2], keys[nl + 1:nl + 2 * ni:2])) if use_i else ()
        self.tip_keys = tuple(keys[nl + 2 * ni:nl + 2 * ni + 3 * tip])
        self.param_names = tuple(keys[nl + 2 * ni + 3 * tip:])
        self.stale: Counter = Counter()
        self._dropped: list = []
        self._n_len, self._n_imu = nl, ni
        self._last_stamp: dict[str, float] = {}
        nl1, ni1, np1 = max(nl, 1), max(ni, 1), max(npar, 1)

        if self.general:
            class Meas(ctypes.Structure):
                _fields_ = [("pressures", ctypes.c_void_p), ("has_length", ctypes.c_int * nl1),
                            ("length", real * nl1), ("has_imu", ctypes.c_int * ni1), ("alpha", real * ni1),
                            ("beta", real * ni1), ("has_tip", ctypes.c_int), ("tip", real * 3)]
            params = [("params", real * np1), ("params_std", real * np1)]
        else:
            class Meas(ctypes.Structure):
                _fields_ = [("pressures", ctypes.c_void_p), ("has_length", ctypes.c_int),
                            ("has_imu", ctypes.c_int), ("length", real), ("alpha", real), ("beta", real)]
            params = []

        self._nslot = self.n + nl + ni + tip

        class Est(ctypes.Structure):
            _fields_ = [("pressures", real * self.n), ("payload", real), ("payload_std", real),
                        ("rest_length_offset", real), ("nis", real), ("dim_z", ctypes.c_int),
                        ("dim_valid", ctypes.c_int)] + params + \
                       [("accepted", ctypes.c_int * self._nslot)]

        self._y, self._e = Meas(), Est()
        self._mem = ctypes.create_string_buffer(lib.softctl_ekf_sizeof() + 64)
        addr = ctypes.addressof(self._mem)
        self._h = ctypes.c_void_p(addr + (-addr) % 64)
        vp = ctypes.c_void_p
        lib.softctl_ekf_init.argtypes = [vp]
        lib.softctl_ekf_set_command.argtypes = [vp, vp]
        lib.softctl_ekf_step.argtypes = [vp, vp, vp]
        lib.softctl_ekf_counters.argtypes = [vp, vp]
        lib.softctl_ekf_gate_counters.argtypes = [vp, vp]
        lib.softctl_ekf_init(self._h)
        self._p = np.zeros(self.n, self.dtype)
        self._u = np.zeros(self.n, self.dtype)
        self._counters = (ctypes.c_long * 6)()
        self._gate_counters = (ctypes.c_long * 8)()
        # gate slot -> sensor keys (softctl_ekf.h, SOFTCTL_EKF_NSLOT): pressures have none
        self._slot_keys = [()] * self.n + [(k,) for k in keys[:nl]] + \
            list(zip(keys[nl:nl + 2 * ni:2], keys[nl + 1:nl + 2 * ni:2])) + ([self.tip_keys] if tip else [])
        self._step = lib.softctl_ekf_step
        self._yp, self._ep = ctypes.addressof(self._y), ctypes.addressof(self._e)

    def set_command(self, u) -> None:
        """Command (Pa, (n,)) sent to the valves for the coming step."""
        u = np.asarray(u, float)
        if u.shape != (self.n,):
            raise ShapeError(f"command must have shape ({self.n},); got {u.shape}")
        self._u[:] = u
        if self.lib.softctl_ekf_set_command(self._h, self._u.ctypes.data) != 0:
            raise InputError(f"command {u.tolist()} is not finite")

    def _fresh(self, y: Measurement, keys) -> bool:
        """Every key of ``keys`` in ``y.sensors`` and the first one's value fresh (the rule of
        :class:`~softctl.estimation.ekf.PayloadEKF`: a ``<key>_t`` stamp repeating the
        previous one, or older than ``max_age``, is stale; its keys are then dropped from the
        estimate's sensors)."""
        s = y.sensors
        if not all(k in s for k in keys):
            return False
        key = keys[0]
        if f"{key}_t" not in s or stamp_fresh(y, key, self._last_stamp, self.stale, self.max_age):
            return True
        self._dropped.extend(keys)
        return False

    def make_step(self, y: Measurement, u=None) -> Estimate:
        """Predict with the command, update with the fresh values of ``y`` (as PayloadEKF):
        pressures (Pa) and the sensor keys of the library (:attr:`length_keys`, ...)."""
        if u is not None:
            self.set_command(u)
        m = self._y
        self._dropped = []
        p = _pressures_of(y, self.n)
        if p is not None:
            self._p[:] = p
            m.pressures = self._p.ctypes.data
        else:
            m.pressures = None
        s = y.sensors
        if self.general:
            for i, k in enumerate(self.length_keys):
                m.has_length[i] = self._fresh(y, (k,))
                if m.has_length[i]:
                    m.length[i] = _as_float(s[k])
            for i, (ka, kb) in enumerate(self.imu_keys):
                m.has_imu[i] = self._fresh(y, (ka, kb))
                if m.has_imu[i]:
                    m.alpha[i], m.beta[i] = _as_float(s[ka]), _as_float(s[kb])
            m.has_tip = bool(self.tip_keys) and self._fresh(y, self.tip_keys)
            if m.has_tip:
                m.tip[:] = [_as_float(s[k]) for k in self.tip_keys]
        else:
            m.has_length = bool(self.length_keys) and self._fresh(y, self.length_keys)
            if m.has_length:
                m.length = _as_float(s[self.length_keys[0]])
            m.has_imu = bool(self.imu_keys) and self._fresh(y, self.imu_keys[0])
            if m.has_imu:
                m.alpha, m.beta = _as_float(s[self.imu_keys[0][0]]), _as_float(s[self.imu_keys[0][1]])
        self._step(self._h, self._yp, self._ep)
        e = self._e
        # as PayloadEKF: the estimate carries the sensor values without those judged and not used
        n, pose = self.n, len(self._slot_keys) - self.n
        if self.general:
            flagged = list(m.has_length[:len(self.length_keys)]) + [0] * (self._n_len - len(self.length_keys)) \
                + list(m.has_imu[:len(self.imu_keys)]) + [0] * (self._n_imu - len(self.imu_keys)) \
                + ([m.has_tip] if self.tip_keys else [])
        else:
            flagged = [m.has_length] * self._n_len + [m.has_imu] * self._n_imu
        for i in range(pose):
            if flagged[i] and not e.accepted[n + i]:
                self._dropped.extend(self._slot_keys[n + i])
        sens = dict(s)
        for k in self._dropped:
            sens.pop(k, None)
        extra = {"nis": float(e.nis) if e.dim_z else math.nan, "rest_length_offset": float(e.rest_length_offset)}
        for i, name in enumerate(self.param_names):
            extra[name] = float(e.params[i])
            extra[f"{name}_std"] = float(e.params_std[i])
        return Estimate(t=float(y.t), pressures=np.array(e.pressures[:], float), payload=float(e.payload),
                        payload_std=float(e.payload_std), sensors=sens, extra=extra)

    @property
    def counters(self) -> dict:
        """The C step's counters: ``steps``, ``updates`` and rejected values per kind
        (``pressure``, ``length``, ``imu``, ``tip``; NaN/inf and out of range together); ``gate``
        and ``reopened``: per kind, readings the innovation gate dropped, and readings used after
        ``gate_patience`` gated ones in a row."""
        self.lib.softctl_ekf_counters(self._h, self._counters)
        self.lib.softctl_ekf_gate_counters(self._h, self._gate_counters)
        c, g = list(self._counters), list(self._gate_counters)
        return {"steps": c[0], "updates": c[1], **{k: v for k, v in zip(KINDS, c[2:])},
                "gate": dict(zip(KINDS, g[:4])), "reopened": dict(zip(KINDS, g[4:]))}
