"""python-control systems of softctl arms as a control engineer uses them: a chain's segment
outputs, its own payload, linearisations that python-control can use, user payloads checked.

References: finite differences of the numpy model (``model.raw`` / ``evaluate``), independent of
the CasADi Jacobian the linearisation is built from, and python-control's own ``linearize``.
"""
import math

import control
import numpy as np
import pytest

from softctl.control.interop import ArmIO
from softctl.errors import GeometryError, InputError, ParameterError
from softctl.models import get_model
from softctl.models.chain import Chain, ChainParams, Rigid, Segment

#: a bent pose of the two-module chain, Pa (segment 1, then segment 2)
CHAIN_P = np.r_[np.full(6, 40e3), [60e3, 40e3, 20e3, 10e3, 20e3, 40e3]]


def _chain():
    """Two ExtenSA modules mounted horizontally with a flange between them, carrying a 0.5 kg tool
    (as in ``examples/chains/extensa_two_horizontal.toml``)."""
    flange = Rigid(translation=(0.0, 0.0, 0.02), mass=0.1)
    segments = (Segment("extensa", rigid=flange), Segment("extensa"))
    return Chain(ChainParams(segments=segments, orientation="horizontal", payload=0.5))


def _fd(f, p, h=1.0):
    """Central differences of ``f`` at ``p`` (Pa), step ``h`` Pa: (outputs, len(p))."""
    return np.stack([(f(p + h * e) - f(p - h * e)) / (2 * h) for e in np.eye(len(p))], axis=1)


def test_a_chains_segment_outputs_are_python_control_signals():
    """``s2.tip`` cannot be a python-control signal name (no '.'): it is ``s2_tip_x`` .., and the
    linearisation's rows are the numpy model's derivatives of that segment's outputs."""
    chain = _chain()
    io = ArmIO(chain, outputs=("tip", "s2.tip", "s1.bend", "s1.length"))
    sys = io.nonlinear_system("chain")
    assert sys.output_labels == ["tip_x", "tip_y", "tip_z", "s2_tip_x", "s2_tip_y", "s2_tip_z",
                                 "s1_bx", "s1_by", "s1_length"]
    assert sys.input_labels[:2] == ["u_s1_P1", "u_s1_P2"] and sys.input_labels[6] == "u_s2_P1"
    lin = io.linearize(CHAIN_P)
    assert lin.output_labels == sys.output_labels
    raw = lambda q: np.r_[chain.raw(q)["s2.tip"].ravel(), chain.raw(q)["s1.bend"].ravel(),  # noqa: E731
                          chain.raw(q)["s1.length"].ravel()]
    fd = _fd(raw, CHAIN_P)
    np.testing.assert_allclose(lin.C[3:, :12], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # the signals are usable by name: segment 2's tip from its own bellows, in a feedback loop
    sub = lin[["s2_tip_x", "s2_tip_y", "s2_tip_z"], [f"u_s2_P{i}" for i in range(1, 7)]]
    np.testing.assert_array_equal(sub.C, lin.C[3:6])
    g = fd[:3, 6:]                                    # the static gain, m/Pa
    gain = 2.0 * g.T / np.linalg.norm(g) ** 2         # Pa/m: loop gain about 2
    closed = control.feedback(sub, gain)
    assert np.all(closed.poles().real < 0)
    np.testing.assert_allclose(control.dcgain(closed), np.linalg.solve(np.eye(3) + g @ gain, g), rtol=1e-4,
                               atol=1e-6 * np.abs(g).max())


def test_a_chains_own_payload_is_the_systems_default():
    """The chain file's 0.5 kg tool is part of the model: the python-control system of that chain
    carries it unless told otherwise, so its outputs are the model's (the numpy model with the
    chain's payload), 23 mm away from the unloaded pose."""
    chain = _chain()
    assert chain.params.payload == 0.5
    io = ArmIO(chain, outputs=("tip",))
    assert io.nonlinear_system().params == {"payload": 0.5}
    op = io.operating_point(CHAIN_P)
    np.testing.assert_allclose(op.y, chain.raw(CHAIN_P)["tip"].ravel(), rtol=0, atol=1e-9)
    unloaded = chain.raw(CHAIN_P, payload=0.0)["tip"].ravel()
    assert np.linalg.norm(op.y - unloaded) > 0.02
    lin = io.linearize(CHAIN_P)
    fd = _fd(lambda q: chain.raw(q)["tip"].ravel(), CHAIN_P)
    np.testing.assert_allclose(lin.C[:, :12], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # an explicit payload still wins
    assert ArmIO(chain, outputs=("tip",), payload=0.0).operating_point(CHAIN_P).y == pytest.approx(unloaded,
                                                                                                  abs=1e-9)


def test_linearising_the_bending_angles_at_a_straight_arm_is_refused():
    """alpha and beta have no derivative at a straight arm: the linearisation says so, naming them,
    instead of a StateSpace full of NaN that lqr or step_response would choke on; ``bend`` there is
    the numpy model's derivative."""
    arm = get_model("extensa")
    straight = np.zeros(6)
    with pytest.raises(GeometryError, match=r"outputs alpha, beta have no finite derivative at pressures "
                                            r"\[0\.0, 0\.0, 0\.0, 0\.0, 0\.0, 0\.0\] Pa.*linearise 'bend'"):
        ArmIO(arm, outputs=("alpha", "beta")).linearize(straight)
    # beta beside alpha: its row at a straight arm is finite (a guarded angle of the plane) but
    # meaningless, and it is named too; the pressures are Pa whatever the system's unit
    with pytest.raises(GeometryError, match=r"outputs alpha, beta have no finite derivative at pressures "
                                            r"\[0\.0, 0\.0, 0\.0, 0\.0, 0\.0, 0\.0\] Pa "):
        ArmIO(arm, outputs=("alpha", "beta", "length"), unit="kPa").linearize(straight)
    bent = ArmIO(arm, outputs=("alpha", "beta", "length")).linearize(np.r_[50e3, 0, 0, 0, 0, 0])
    assert np.all(np.isfinite(bent.C)) and np.abs(bent.C[1]).max() > 0
    module = get_model("module")
    with pytest.raises(GeometryError, match="outputs kappa have no finite derivative"):
        ArmIO(module, outputs=("tip", "kappa")).linearize(np.zeros(4))
    lin = ArmIO(arm, outputs=("bend",)).linearize(straight)
    fd = _fd(lambda q: arm.evaluate(q, check_pressures=False).bend, straight, h=10.0)
    np.testing.assert_allclose(lin.C[:, :6], fd, rtol=1e-6, atol=1e-15)
    K, _, _ = control.lqr(lin, np.eye(6), np.eye(6))
    assert np.all(np.isfinite(K))


def test_a_user_payload_that_is_negative_or_not_finite_is_refused_with_its_value():
    arm = get_model("extensa")
    io = ArmIO(arm, outputs=("tip",))
    p = np.full(6, 30e3)
    with pytest.raises(InputError, match=r"payload = -0\.5 kg must be finite and >= 0"):
        io.linearize(p, payload=-0.5)
    with pytest.raises(InputError, match=r"params\['payload'\] = nan kg must be finite and >= 0"):
        io.output(0.0, p, p, {"payload": math.nan})
    with pytest.raises(InputError, match=r"params\['payload'\] = -1\.0 kg"):
        control.input_output_response(io.nonlinear_system(), [0.0, 0.01], np.tile(p[:, None], 2),
                                      X0=p, params={"payload": -1.0})
    with pytest.raises(ParameterError, match=r"'foldable' has no payload term; payload = 0\.3 kg must be 0"):
        ArmIO(get_model("foldable")).operating_point(np.full(3, 20e3), payload=0.3)
    # a payload the model takes is still used, and python-control's finite differences agree
    lin = io.linearize(p, payload=0.9)
    fd = _fd(lambda q: arm.evaluate(q, payload=0.9).tip, p)
    np.testing.assert_allclose(lin.C[:, :6], fd, rtol=1e-6, atol=1e-14)
