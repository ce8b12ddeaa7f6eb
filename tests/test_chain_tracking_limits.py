"""Tracking over a chain counts the chain's own (model-provided) limits as constraint violations.

The count is checked against one made here from the run's log with the single ExtenSA model
(a weightless chain's segments are single arms at their own pressures): steps whose
command leaves the pressure box or the MPC's rate bound by more than 1 Pa, or whose true
pressures put a segment outside its length or bending limits.
"""
import csv
import math

import numpy as np
import pytest

from softctl.control.mpc import make_controller
from softctl.control.tracking import run_tracking
from softctl.control.trajectory import load
from softctl.hardware.sim import sim_options
from softctl.models.chain import Chain, ChainParams, Segment
from softctl.models.extensa import BellowsArm, BellowsArmParams

#: segment 1's length limit, m: the circle below takes it between 0.25 and 0.31 m
TIGHT_LENGTH_MAX = 0.304


def _independent_count(log, seg_params, lo, hi, rate_max, n):
    rows = [r for r in csv.DictReader(open(log)) if r["step"]]
    count, prev = 0, None
    for r in rows:
        u = np.array([float(r[f"cmd_{i + 1}"]) for i in range(n)])
        bad = bool(np.any(u < lo - 1.0) or np.any(u > hi + 1.0))
        if prev is not None and np.any(np.abs(u - prev) > rate_max + 1.0):
            bad = True
        prev = u
        p = np.array([float(r[f"true_p_{i + 1}"]) for i in range(n)])
        start = 0
        for sp in seg_params:
            arm = BellowsArm(sp)
            out = arm.raw(p[start:start + sp.n_bellows])
            start += sp.n_bellows
            length, alpha = float(np.ravel(out["length"])[0]), float(np.ravel(out["alpha"])[0])
            bad |= length < sp.length_min - 1e-9 or length > sp.length_max + 1e-9
            bad |= alpha > sp.alpha_max + 1e-9
        count += bad
    return count, len(rows)


def test_chain_tracking_counts_segment_limits_from_the_models_limits(tmp_path):
    tight = BellowsArmParams(length_max=TIGHT_LENGTH_MAX)
    loose = Chain(ChainParams(segments=(Segment("extensa"), Segment("extensa")), gravity=0.0))
    model = Chain(ChainParams(segments=(Segment("extensa", tight), Segment("extensa")), gravity=0.0))
    assert ("s1.length", 0.1, TIGHT_LENGTH_MAX) in model.limits()
    traj = load("circle", loose, duration=2.0)
    mpc = make_controller(loose, "rti", None)       # tracks without the tight limit
    log = tmp_path / "run.csv"
    res = run_tracking(model, traj, rate=50, duration=2.0, options=sim_options(loose), mpc=mpc, log=log,
                       check_workspace=False)
    lo, hi = (np.asarray(v, float) for v in model.pressure_limits())
    expected, steps = _independent_count(log, [tight, BellowsArmParams()], lo, hi, mpc.settings.rate_max,
                                         model.n_inputs)
    assert 0 < expected < steps                     # the limit is broken on part of the run only
    assert res.constraint_violations == expected
    assert res.summary()["constraint_violations"] == expected


def test_same_run_without_the_tight_limit_counts_nothing(tmp_path):
    loose = Chain(ChainParams(segments=(Segment("extensa"), Segment("extensa")), gravity=0.0))
    traj = load("circle", loose, duration=1.0)
    log = tmp_path / "run.csv"
    mpc = make_controller(loose, "rti", None)
    res = run_tracking(loose, traj, rate=50, duration=1.0, options=sim_options(loose), mpc=mpc, log=log,
                       check_workspace=False)
    lo, hi = (np.asarray(v, float) for v in loose.pressure_limits())
    expected, _ = _independent_count(log, [BellowsArmParams(), BellowsArmParams()], lo, hi,
                                     mpc.settings.rate_max, loose.n_inputs)
    assert res.constraint_violations == expected == 0
