"""Inputs the MPC refuses, in Python and in the C step: estimated pressures far outside the
model's range (1e12 Pa), and pins the C step refuses (the return codes of
``softctl_mpc_pin`` / ``softctl_mpc_unpin`` are checked by the binding).

The C half needs a C compiler; without one those tests skip, saying so.
"""
import ctypes
import math

import numpy as np
import pytest

from softctl._codegen import find_compiler
from softctl.control.mpc import MPCSettings, RTIController
from softctl.errors import InputError
from softctl.interfaces import Estimate
from softctl.models import get_model

DT = 0.02
needs_cc = pytest.mark.skipif(find_compiler() is None,
                              reason="no C compiler ($CC, gcc, cc or clang): the C backend cannot be built")
BACKENDS = ["python", pytest.param("c", marks=needs_cc)]


def make(model, backend, **kw):
    c = RTIController(model, MPCSettings(dt=DT, horizon=8, qp_solver="daqp", **kw), backend=backend)
    c.set_target([0.02, 0.0, 0.3] if model.name == "extensa" else model.tip(np.zeros(model.n_inputs)))
    return c


def test_plausible_range_is_the_bounds_widened_by_the_span():
    # closed form from the model's own limits: [lo - (hi - lo), hi + (hi - lo)]
    for name in ("extensa", "foldable", "manipulator"):
        m = get_model(name)
        lo, hi = (np.asarray(v, float) for v in m.pressure_limits())
        span = float(np.max(hi - lo))
        c = RTIController(m, MPCSettings(dt=DT, horizon=4))
        assert np.array_equal(c.estimate_lo, lo - span) and np.array_equal(c.estimate_hi, hi + span), name
    c = RTIController(get_model("extensa"), MPCSettings(dt=DT, horizon=4))
    assert c.estimate_lo.tolist() == [-400e3] * 6 and c.estimate_hi.tolist() == [500e3] * 6


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("value, limit", [(1e12, "500000"), (-1e12, "-400000"), (5.000001e5, "500000")])
def test_far_out_of_range_estimate_is_an_input_error(backend, value, limit):
    arm = get_model("extensa")
    c = make(arm, backend)
    x = np.zeros(6)
    u = c.make_step(Estimate(t=0.0, pressures=x))
    x[3] = value
    with pytest.raises(InputError) as e:
        c.make_step(Estimate(t=DT, pressures=x))
    msg = str(e.value)
    assert "pressures[3]" in msg and f"{value:.6g} Pa" in msg and limit in msg
    assert "[-100000, 200000]" in msg                     # and the channel's own bounds
    # nothing changed: the step did not count, and the last command stands
    assert c.steps == 1 and np.array_equal(c.u_last, u)
    # at the edge of the range an estimate is still taken (a pressure sensor may overshoot)
    x[3] = 500e3
    c.make_step(Estimate(t=DT, pressures=x))
    assert c.steps == 2


@needs_cc
def test_c_step_refuses_an_implausible_estimate_itself():
    # softctl_mpc_step called directly (the binding checks first): SOFTCTL_E_INPUT, u_out the
    # last command, the state unchanged; the edge of the range is accepted as in Python
    arm = get_model("extensa")
    cc = make(arm, "c")
    c = cc._c
    c._ref[...] = cc.reference.preview(0.0, DT, cc.N)
    args = lambda: (c._m, c._x0.ctypes.data, 0.0, c._ref.ctypes.data, None, c._u.ctypes.data,   # noqa: E731
                    ctypes.addressof(c._info))
    c._x0[:] = 0.0
    assert c._step(*args()) == 0
    u1 = np.array(c._u)
    # the same second step twice: once after refused calls in between, once on a fresh twin
    for bad in (1e12, -1e12, np.nextafter(500e3, np.inf), np.nextafter(-400e3, -np.inf)):
        c._x0[:] = 0.0
        c._x0[2] = bad
        c._u[:] = 7.0
        assert c._step(*args()) == -1, bad
        assert np.array_equal(np.array(c._u), u1), bad
    c._x0[:] = 0.0
    c._x0[2] = 500e3
    assert c._step(*args()) == 0
    twin = make(arm, "c")
    twin.make_step(Estimate(t=0.0, pressures=np.zeros(6)))
    x = np.zeros(6)
    x[2] = 500e3
    assert np.array_equal(twin.make_step(Estimate(t=0.0, pressures=x)), np.array(c._u, float))


@needs_cc
def test_set_pins_raises_on_the_c_steps_error_codes():
    m = get_model("manipulator")
    lo, hi = m.pressure_limits()
    cc = make(m, "c")
    c = cc._c
    grip = m.n_inputs - 1
    cc.pin_channel(grip, float(hi[grip]))                   # a valid pin, held in C
    for pins, code, what in (({grip: 1e9}, "-3 (SOFTCTL_E_CHANNEL)", f"[{lo[grip]:.6g}, {hi[grip]:.6g}] Pa"),
                             ({grip: math.nan}, "-3 (SOFTCTL_E_CHANNEL)", "bounds"),
                             ({99: 0.0}, "-3 (SOFTCTL_E_CHANNEL)", f"channels are 0..{m.n_inputs - 1}"),
                             ({-1: 0.0}, "-3 (SOFTCTL_E_CHANNEL)", "channels are")):
        with pytest.raises(InputError, match="softctl_mpc_pin") as e:
            c.set_pins(pins)
        assert code in str(e.value) and what in str(e.value), str(e.value)
    assert c.pins == {grip: float(hi[grip])}
    # after the refusals the C struct still holds the valid pin: the same commands as Python's
    py = make(m, "python")
    py.pin_channel(grip, float(hi[grip]))
    x = np.clip(np.zeros(m.n_inputs), lo, hi)
    a = math.exp(-DT / 0.1)
    for k in range(25):
        e = Estimate(t=k * DT, pressures=x)
        u1, u2 = py.make_step(e), cc.make_step(e)
        assert np.max(np.abs(u1 - u2)) <= py.settings.qp_tol * cc.pscale, k
        x = a * x + (1 - a) * u1
    assert u2[grip] == pytest.approx(hi[grip])


@needs_cc
def test_pin_channel_keeps_python_and_c_pins_together_when_c_refuses(monkeypatch):
    m = get_model("manipulator")
    cc = make(m, "c")
    grip = m.n_inputs - 1
    # a C library that refuses every pin (a struct not set up: SOFTCTL_E_SETUP)
    monkeypatch.setattr(cc._c.lib, "softctl_mpc_pin", lambda *a: -2)
    with pytest.raises(InputError, match=r"returned -2 \(SOFTCTL_E_SETUP\)"):
        cc.pin_channel(grip, 5000.0)
    assert cc.pins == {} and cc._c.pins == {}
    monkeypatch.undo()
    cc.pin_channel(grip, 5000.0)
    assert cc.pins == cc._c.pins == {grip: 5000.0}
    cc.pin_channel(grip, None)
    assert cc.pins == cc._c.pins == {}
