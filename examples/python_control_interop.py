"""softctl arms in python-control: a NonlinearIOSystem, its StateSpace, LQR and MPC loops.

1. The ExtenSA arm with the pressure lag and dead time of the MPC's prediction model
   (50 Hz, tau = 0.1 s, 20 ms dead time) as a discrete ``control.NonlinearIOSystem``.
2. Its linearisation at the pressures that put the tip on a target (softctl's static
   inverse), as a ``control.StateSpace``, checked against ``control.linearize``.
3. A discrete LQR on the tip error (``control.dlqr``) closed around the *nonlinear* arm
   with ``control.interconnect``, simulated with ``control.input_output_response``.
4. python-control's own MPC (``control.optimal.create_mpc_iosystem``) on the four-channel
   silicone module, with its pressure limits as input constraints.

Run: ``.venv/bin/python examples/python_control_interop.py``
"""
from __future__ import annotations

import time

import control
import control.optimal as opt
import numpy as np

from softctl.cli.common import ExampleParser
from softctl.control.interop import ArmIO
from softctl.control.inverse import StaticInverse
from softctl.control.prediction import PredictionModel
from softctl.models import get_model


def extensa_lqr():
    arm = get_model("extensa")
    pm = PredictionModel(arm, dt=0.02, horizon=20, tau=0.1, dead_time=0.02, compile=False)
    io = ArmIO.from_prediction(pm, outputs=("tip", "state"), unit="kPa")
    sys = io.nonlinear_system("extensa")
    print(f"{sys.name}: {sys.ninputs} inputs {sys.input_labels[:2]}..., {sys.nstates} states "
          f"{sys.state_labels[:2]}... {sys.state_labels[-1]}, outputs {sys.output_labels[:3]} + state, dt {sys.dt} s")

    target = np.array([-0.08, 0.05, 0.30])                     # m, base frame
    pressures = StaticInverse(arm).solve_tip(target, exact=True).pressures
    lin = io.linearize(pressures)
    op = io.operating_point(pressures)
    ref = control.linearize(sys, op.x, op.u, eps=1e-3)          # 1 Pa steps (kPa units)
    dev = np.abs(np.asarray(lin.C)[:3] - np.asarray(ref.C)[:3]).max() / np.abs(np.asarray(lin.C)[:3]).max()
    print(f"linearised at {np.round(pressures / 1e3, 1).tolist()} kPa: C (CasADi) vs control.linearize: "
          f"largest difference {dev:.1e} of the largest entry")

    C = np.asarray(lin.C)[:3]
    K, _, _ = control.dlqr(lin.A, lin.B, 1e6 * C.T @ C + 1e-3 * np.eye(lin.nstates), 1.0 * np.eye(6))
    ctrl = control.nlsys(None, lambda t, x, u, params: op.u - K @ (u - op.x), inputs=io.state_names,
                         outputs=io.input_names, dt=io.dt, name="dlqr")
    loop = control.interconnect([sys, ctrl], inputs=[], outputs=io.output_names[:3] + io.input_names,
                                name="tip_lqr")
    T = np.arange(50) * io.dt
    resp = control.input_output_response(loop, T, 0, X0=np.zeros(sys.nstates))
    err = 1e3 * np.linalg.norm(resp.outputs[:3] - target[:, None], axis=0)
    print(f"dlqr tip regulator from rest: tip error {err[0]:.1f} mm -> {err[10]:.2g} mm after "
          f"{T[10]:.2f} s -> {err[-1]:.1e} mm after {T[-1]:.2f} s; commands "
          f"{resp.outputs[3:].min():.0f} .. {resp.outputs[3:].max():.0f} kPa (an LQR knows no limits; the arm's are "
          f"{arm.params.p_min / 1e3:.0f} .. {arm.params.p_max / 1e3:.0f} kPa: see the MPC below)")


def module_mpc():
    arm = get_model("module")
    lo, hi = (np.asarray(v) for v in arm.pressure_limits())
    target_p = np.array([0.8, 0.4, 0.4, 0.4]) * hi
    io = ArmIO(arm, tau=0.1, dt=0.02, outputs=("tip", "state"), unit="kPa")
    lin = io.linearize(target_p)
    op = io.operating_point(target_p)
    C = np.asarray(lin.C)[:3]
    cost = opt.quadratic_cost(lin, 1e4 * C.T @ C + 1e-4 * np.eye(4), 1e-4 * np.eye(4), x0=op.x, u0=op.u)
    limits = opt.input_range_constraint(lin, lo / 1e3, hi / 1e3)
    mpc = opt.create_mpc_iosystem(lin, np.arange(3) * io.dt, cost, [limits], name="mpc")
    loop = control.interconnect([io.nonlinear_system("module"), mpc], inputs=[],
                                outputs=io.output_names[:3] + io.input_names, name="tip_mpc")
    t0 = time.perf_counter()
    T = np.arange(10) * io.dt
    resp = control.input_output_response(loop, T, 0, X0=np.r_[np.zeros(4), np.tile(op.u, 3)])
    wall = time.perf_counter() - t0
    err = 1e3 * np.linalg.norm(resp.outputs[:3] - op.y[:3, None], axis=0)
    u = resp.outputs[3:]
    print(f"python-control MPC (horizon 3, module, kPa): tip error {err[0]:.1f} mm -> {err[-1]:.2f} mm in "
          f"{T[-1]:.2f} s, commands within [{u.min():.2f}, {u.max():.2f}] kPa (limits "
          f"[{lo.min() / 1e3:.2f}, {hi.max() / 1e3:.2f}]); {wall:.1f} s of scipy optimisation")


if __name__ == "__main__":
    ExampleParser(__doc__.splitlines()[0]).parse()         # no options: --help, or an error for any
    extensa_lqr()
    module_mpc()
