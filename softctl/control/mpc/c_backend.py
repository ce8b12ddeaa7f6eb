"""``RTIController(..., backend="c")``: the whole step in the generated C library.

:class:`CStep` writes the controller's C tree (:func:`softctl.export.write_tree`, from
the controller's own set-up), compiles it into softctl's checked cache
(:func:`softctl.export.build.build_library`) and calls ``softctl_mpc_step`` through
ctypes, on buffers allocated once. The C library holds the controller state (plan,
shifted linearisation point, active sets, disturbance estimate); the Python object
mirrors ``u_last``, ``disturbance``, ``disturbance_rejects``, ``steps`` and ``info``
after each step.
"""
from __future__ import annotations

import ctypes
import math
import tempfile
import time

import numpy as np

from ...errors import InputError, ParameterError, ShapeError
from ...models.base import check_payload
from .base import _vector


class CStep:
    """The C step of one :class:`~softctl.control.mpc.RTIController`.

    Parameters
    ----------
    ctl : the controller (set up; its tables are exported)
    precision : ``"double"`` (default) or ``"single"``
    cflags : compiler flags (default :data:`softctl.export.build.CFLAGS`)

    Attributes
    ----------
    library : path of the compiled library
    """

    def __init__(self, ctl, precision: str = "double", cflags=None):
        from ...export.build import build_library, load_library
        from ...export.c_tree import write_tree

        if ctl.settings.deadline_s is not None:
            raise ParameterError("backend = 'c' has no deadline (the C step has no clock; its worst "
                                 "case is bounded by max_iter): set deadline_s = None")
        self.ctl = ctl
        with tempfile.TemporaryDirectory(prefix="softctl-c-") as tmp:
            tree = write_tree(ctl, tmp, demo_reference=np.zeros((1, 3)))
            self.library = build_library(tree, precision=precision, cflags=cflags)
        self.lib = lib = load_library(self.library)
        real = ctypes.c_float if precision == "single" else ctypes.c_double
        if lib.softctl_real_size() != ctypes.sizeof(real):
            raise ParameterError("the C library's floating-point size does not match its precision")
        self.dtype = np.float32 if precision == "single" else np.float64
        self.real = real

        class Sensors(ctypes.Structure):
            _fields_ = [("has_length", ctypes.c_int), ("has_alpha", ctypes.c_int),
                        ("has_beta", ctypes.c_int), ("length", real), ("alpha", real), ("beta", real),
                        ("has_tip", ctypes.c_int), ("tip", real * 3)]

        class Info(ctypes.Structure):
            _fields_ = [("fallback", ctypes.c_int), ("soft_qp", ctypes.c_int),
                        ("qp_exitflag", ctypes.c_int), ("qp_iterations", ctypes.c_int),
                        ("disturbance", real * 3), ("mu", real),
                        ("disturbance_rejected", ctypes.c_int), ("disturbance_rejects", ctypes.c_long),
                        ("innovation", real)]

        self._sens = Sensors()
        self._info = Info()
        nx, n, k = ctypes.c_int(), ctypes.c_int(), ctypes.c_int()
        lib.softctl_mpc_dims(ctypes.byref(nx), ctypes.byref(n), ctypes.byref(k))
        if (nx.value, n.value, k.value) != (ctl.n, ctl.N, ctl.K):
            raise ParameterError("the C library's dimensions do not match the controller")
        self._mem = ctypes.create_string_buffer(lib.softctl_mpc_sizeof() + 64)
        addr = ctypes.addressof(self._mem)
        self._m = ctypes.c_void_p(addr + (-addr) % 64)
        self._x0 = np.zeros(ctl.n, self.dtype)
        self._ref = np.zeros((ctl.N, 3), self.dtype)
        self._u = np.zeros(ctl.n, self.dtype)
        vp = ctypes.c_void_p
        lib.softctl_mpc_init.argtypes = [vp, vp]
        lib.softctl_mpc_step.argtypes = [vp, vp, real, vp, vp, vp, vp]
        lib.softctl_mpc_pin.argtypes = [vp, ctypes.c_int, real]
        lib.softctl_mpc_unpin.argtypes = [vp, ctypes.c_int]
        lib.softctl_mpc_free.argtypes = [vp]
        lib.softctl_mpc_routes.argtypes = [vp, vp]
        lib.softctl_mpc_bounds.argtypes = [vp, vp]
        self._lo, self._hi = np.zeros(ctl.n, self.dtype), np.zeros(ctl.n, self.dtype)
        lib.softctl_mpc_bounds(self._lo.ctypes.data, self._hi.ctypes.data)
        self.pins: dict = {}
        self._routes = (ctypes.c_long * 5)()
        u0 = np.asarray(ctl.u_last, self.dtype)
        if lib.softctl_mpc_init(self._m, u0.ctypes.data) != 0:
            raise ParameterError("softctl_mpc_init failed (DAQP set-up)")
        self._step = lib.softctl_mpc_step
        self._args = (self._m, self._x0.ctypes.data, None, self._ref.ctypes.data, None,
                      self._u.ctypes.data, ctypes.addressof(self._info))
        self._sens_p = ctypes.addressof(self._sens)
        self._free = lib.softctl_mpc_free

    def __del__(self):
        free = getattr(self, "_free", None)
        if free is not None:
            free(self._m)

    def routes(self) -> dict:
        """How the C step's QPs were solved since it was made (``softctl_mpc_routes``):
        ``minimiser`` (limit-free QP, no row active), ``least_distance`` (limit-free QP
        with active rows or a pin, DAQP on the least-distance form of the step's own
        factorisation), ``daqp`` (limit-free QP by DAQP's own set-up), ``soft_least_distance``
        and ``soft_daqp`` (the QP with the soft limits, by the same two routes)."""
        self.lib.softctl_mpc_routes(self._m, self._routes)
        return dict(zip(("minimiser", "least_distance", "daqp", "soft_least_distance", "soft_daqp"),
                        self._routes))

    #: return codes of softctl_mpc_pin / softctl_mpc_unpin (softctl_mpc.h)
    _CODES = {-1: "SOFTCTL_E_INPUT", -2: "SOFTCTL_E_SETUP", -3: "SOFTCTL_E_CHANNEL"}

    def set_pins(self, pins: dict) -> None:
        """Pin the channels of ``pins`` (``{channel: Pa}``) and release every other one, in the
        C struct. A channel or value the C step refuses (``softctl_mpc_pin`` returns an error)
        raises :class:`InputError` naming it, the code and the bounds; the pins then are
        those of the last call that succeeded."""
        try:
            for c, v in pins.items():
                self._call("softctl_mpc_pin", self.lib.softctl_mpc_pin(self._m, int(c), float(v)), c, v)
            for c in range(self.ctl.n):
                if c not in pins:
                    self._call("softctl_mpc_unpin", self.lib.softctl_mpc_unpin(self._m, c), c, None)
        except InputError:
            for c in range(self.ctl.n):          # back to the pins that were in force (all valid)
                if c in self.pins:
                    self.lib.softctl_mpc_pin(self._m, c, self.pins[c])
                else:
                    self.lib.softctl_mpc_unpin(self._m, c)
            raise
        self.pins = {int(c): float(v) for c, v in pins.items()}

    def _call(self, fun, rc, c, v) -> None:
        if rc == 0:
            return
        what = f"channel {c!r}" if v is None else f"channel {c!r} to {v!r} Pa"
        n = self.ctl.n
        if isinstance(c, int) and 0 <= c < n:
            lim = f"its bounds are [{float(self._lo[c]):.6g}, {float(self._hi[c]):.6g}] Pa"
        else:
            lim = f"the channels are 0..{n - 1}"
        raise InputError(f"the C step refused to {'pin' if v is not None else 'unpin'} {what}: {fun} "
                         f"returned {rc} ({self._CODES.get(rc, 'unknown code')}); {lim}")

    def make_step(self, x):
        """The controller's ``make_step`` in C (same checks and ``info`` keys as in Python)."""
        ctl = self.ctl
        t0 = time.perf_counter()
        if ctl.reference is None:
            raise InputError("no reference: call set_reference() or set_target() first")
        x0 = _vector(x.pressures, ctl.n, "estimate pressures")
        ctl._check_estimate(x0)
        self._x0[:] = x0
        payload = check_payload(x.payload)
        ref = np.asarray(ctl.reference.preview(float(x.t), ctl.settings.dt, ctl.N), float)
        if ref.shape != (ctl.N, 3) or not math.isfinite(float(ref.sum())):
            raise ShapeError(f"reference preview must be a finite ({ctl.N}, 3) array; got shape {ref.shape}")
        self._ref[...] = ref
        sens = x.sensors
        sp = None
        if sens:
            s = self._sens
            s.has_length = s.has_alpha = s.has_beta = s.has_tip = 0
            tip = ctl.measured_tip(sens)        # a tracker, or a chain's segment readings
            if tip is not None:
                s.has_tip = 1
                s.tip[:] = tip.tolist()
            given = False
            if ctl._tip_ok:
                if "length" in sens:
                    s.has_length, s.length, given = 1, float(sens["length"]), True
                if "alpha" in sens:
                    s.has_alpha, s.alpha, given = 1, float(sens["alpha"]), True
                if "beta" in sens:
                    s.has_beta, s.beta, given = 1, float(sens["beta"]), True
            if given or tip is not None:
                sp = self._sens_p
        a = self._args
        rc = self._step(a[0], a[1], payload, a[3], sp, a[5], a[6])
        if rc != 0:
            raise InputError(f"the C step refused its input (code {rc})")
        u = np.array(self._u, float)
        info = self._info
        ctl.u_last = u.copy()
        ctl.steps += 1
        d = np.array(info.disturbance, float)
        ctl.disturbance = d
        ctl.disturbance_rejects = int(info.disturbance_rejects)
        rejected = bool(info.disturbance_rejected)
        innovation = float(info.innovation) if info.innovation >= 0 else None
        ctl._note_rejection(rejected, innovation)
        soft = bool(info.soft_qp)
        ctl.soft_used = soft
        flag = info.qp_exitflag
        spent = time.perf_counter() - t0
        ctl.info = {"status": "solved" if flag in (1, 4) else f"daqp exit flag {flag}",
                    "solve_time_s": spent, "solve_time": spent, "fallback": bool(info.fallback),
                    "qp_iterations": int(info.qp_iterations), "solver": ctl.name,
                    "disturbance": d.copy(), **ctl._disturbance_info(rejected, innovation),
                    "soft_qp": soft, "qp_solver": "daqp", "backend": "c"}
        return u
