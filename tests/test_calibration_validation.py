"""Calibration's safeguards, each against something independent: standard errors against the
closed-form long-run variance of an AR(1) process, the payload estimate against eq. 21, the
split against its definition, the significance rule against its false-positive rate; and the
command-line rules (refusals, NaN/empty/inf cells, implausible fits, files never clobbered)."""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from _cli import run as _run
from softctl.calibration import (RunLog, calibrate, excitation, fit_correction, pressure_modes, read_log,
                                 split_blocks, validate)
from softctl.calibration import stats
from softctl.errors import FileFormatError
from softctl.models.extensa import GRAVITY, BellowsArm, BellowsArmParams, bellows_angles, equilibrium
from test_calibration import OFFSETS, write_log


def _log(P, length=None, bend=None, payload=None):
    measured = {}
    if length is not None:
        measured["length"] = np.asarray(length, float)
    if bend is not None:
        measured["alpha"] = np.hypot(bend[:, 0], bend[:, 1])
        measured["beta"] = np.arctan2(bend[:, 1], bend[:, 0])
    return RunLog(pressures=np.asarray(P, float), pressure_source="measured",
                  payload=np.zeros(len(P)) if payload is None else np.asarray(payload, float), measured=measured)


# -- statistics ----------------------------------------------------------------------------

@pytest.mark.parametrize("rho", [0.0, 0.9])
def test_hac_standard_error_of_a_mean_matches_the_ar1_long_run_variance(rho):
    """The mean of an AR(1) series x_t = rho x_{t-1} + u_t has standard error
    sigma_u / (1 - rho) / sqrt(n) (long-run variance); the textbook iid formula gives
    sigma_u / sqrt(1 - rho^2) / sqrt(n), too small by sqrt((1 + rho) / (1 - rho))."""
    n, reps = 4000, 40
    ratios = []
    for seed in range(reps):
        rng = np.random.default_rng(seed)
        u = rng.standard_normal(n)
        x = np.empty(n)
        x[0] = u[0] / math.sqrt(1 - rho ** 2)
        for t in range(1, n):
            x[t] = rho * x[t - 1] + u[t]
        _, se, _, _ = stats.linear_fit(np.ones((n, 1)), x, np.zeros(n, int))
        ratios.append(se[0] / (1 / (1 - rho) / math.sqrt(n)))
    assert np.median(ratios) == pytest.approx(1.0, abs=0.15)


def test_significance_thresholds_are_bonferroni_normal_quantiles():
    # standard normal table: Phi^-1(1 - 0.01/6) = 2.935, Phi^-1(1 - 0.01/42) = 3.494
    assert stats.critical_t(3) == pytest.approx(2.935, abs=2e-3)
    assert stats.critical_t(21) == pytest.approx(3.494, abs=2e-3)
    # chi-square table: 99 % quantile with 2 degrees of freedom = 9.210 (one test)
    assert stats.critical_chi2(2, 1) == pytest.approx(9.210, abs=2e-3)


def test_pressure_patterns_are_orthonormal_and_begin_with_the_model_force_sums():
    for p in (BellowsArmParams(), BellowsArmParams(angle_offset=0.3), BellowsArmParams(n_bellows=8)):
        m = BellowsArm(p)
        names, B = pressure_modes(m)
        n = p.n_bellows
        assert names[:3] == ["mean", "cos1", "sin1"] and len(names) == n
        np.testing.assert_allclose(B.T @ B, np.eye(n), atol=1e-12)
        th = bellows_angles(p)
        phi = np.stack([np.ones(n), np.cos(th), np.sin(th)], axis=1)       # Phi_p, Phi_c, Phi_s (eq. 18)
        proj = B[:, :3] @ B[:, :3].T
        np.testing.assert_allclose(proj @ phi, phi, atol=1e-12)
        # the nominal model does not see the higher patterns
        raw = BellowsArm(p).raw(np.stack([50e3 + 30e3 * B[:, j] for j in range(3, n)]))
        ref = BellowsArm(p).raw(np.full(n, 50e3))
        np.testing.assert_allclose(raw["length"], ref["length"][0], atol=1e-12)
        np.testing.assert_allclose(raw["bend"], np.broadcast_to(ref["bend"], raw["bend"].shape), atol=1e-12)


def test_collinear_patterns_are_not_all_excited():
    """Six bellows all following one sine (different phases): every pattern has a large std, but the
    pressures span two directions, so only two patterns count as excited."""
    t = np.arange(0, 20, 0.02)
    ph = np.random.default_rng(1).uniform(0, 2 * np.pi, 6)
    P = 50e3 + 80e3 * np.sin(2 * np.pi * 0.1 * t[:, None] + ph)
    rep = excitation(BellowsArm(), _log(P, length=np.zeros(len(t))))
    assert all(m["std"] > rep.threshold for m in rep.modes)
    assert len(rep.excited) == 2 and rep.rank == 2
    assert any("only together with other patterns" in s for s in rep.missing)


def test_correction_keeps_the_true_term_and_drops_noise():
    """Truth: a 2 mm length offset plus a cos2 gain (a per-bellows difference); noise 0.5 mm iid."""
    m = BellowsArm()
    names, B = pressure_modes(m)
    kept_noise = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        P = rng.uniform(-60e3, 160e3, (400, 6))
        z = (P - P.mean(axis=0)) @ B / 1e5                                  # bar
        true = 2e-3 + 1.5e-3 * z[:, names.index("cos2")]
        L = m.raw(P)["length"] + true + 0.5e-3 * rng.standard_normal(400)
        c = fit_correction(m, _log(P, length=L))
        assert c.terms["length"] == ["offset", "cos2"], (seed, c.terms)
        pure = fit_correction(m, _log(P, length=m.raw(P)["length"] + 0.5e-3 * rng.standard_normal(400)))
        kept_noise += bool(pure.terms["length"])
    # family-wise 1 %: over 20 pure-noise logs, a kept term is rare
    assert kept_noise <= 2


# -- split and validation -------------------------------------------------------------------

def test_split_holds_out_blocks_two_and_five_of_every_group():
    P = np.zeros((660, 6))
    payload = np.r_[np.zeros(600), np.full(60, 2.0)]
    log = _log(P, length=np.zeros(660), payload=payload)
    fit_rows, held = split_blocks(log)
    np.testing.assert_array_equal(held, np.r_[100:200, 400:500, 610:620, 640:650])
    np.testing.assert_array_equal(np.sort(np.r_[fit_rows, held]), np.arange(660))
    short = _log(np.zeros((11, 6)), length=np.zeros(11))
    assert len(split_blocks(short)[1]) == 0


def test_payload_estimate_matches_eq_21_and_a_worse_payload_fails_validation():
    """Approximate payload model (eq. 21): l' - l = m g cos(alpha) / (N k), so from exact data the
    estimate is the known weight; area and spring rate both 15 % low (the same unloaded pose, eq. 18)
    make it 15 % low and fail validation."""
    from softctl.calibration.validation import payload_estimate

    m = BellowsArm()
    rng = np.random.default_rng(3)
    P = rng.uniform(-30e3, 120e3, (200, 6))
    known = 0.9
    raw = m.raw(P, payload=known, payload_model="approx")
    log = _log(P, length=raw["length"], payload=np.full(200, known))
    est, se = payload_estimate(m, log, {"length": 1e3}, payload_model="approx")
    assert est == pytest.approx(known, abs=1e-4)
    p = m.params
    free = m.raw(P)["length"]
    by_hand = np.mean((raw["length"] - free) * p.n_bellows * p.stiffness / (GRAVITY * np.cos(m.raw(P)["alpha"])))
    assert by_hand == pytest.approx(known, rel=1e-9)
    soft = BellowsArm(p.replace(area=0.85 * p.area, stiffness=0.85 * p.stiffness))
    np.testing.assert_allclose(soft.raw(P)["length"], free, rtol=1e-12)
    rep = validate(m, soft, log, {"length": 1e3}, payload_model="approx")
    (pay,) = rep.payload
    assert pay["calibrated"] == pytest.approx(0.85 * known, rel=0.02) and pay["worse"] and not rep.passed
    assert any("payload estimate" in r for r in rep.reasons())


def test_calibration_worse_on_the_held_out_log_is_refused(tmp_path, capsys):
    """Fitted on a rig with per-bellows offsets, validated on a log of the nominal arm: worse there
    than the nominal model, so --out is refused (exit 1, one line); --force writes it and says so."""
    train = write_log(tmp_path / "offsets.csv", payloads=(0.0,), offsets=OFFSETS, n=300)
    held = tmp_path / "nominal.csv"
    _nominal_log(held)
    out = tmp_path / "arm.toml"
    code, stdout, err = _run(capsys, "calibrate", "extensa", str(train), "--correction", "--validate", str(held),
                             "--out", str(out), "--json")
    d = json.loads(stdout.strip().splitlines()[-1])
    assert code == 1 and not out.exists() and d["written"] is None and not d["accepted"]
    assert err.count("\n") == 1 and err.startswith(f"softctl: error: calibration not written to {out}: held-out")
    assert "worse than the nominal model" in err and "--force" in err
    assert d["validation"]["source"] == str(held) and "length" in d["validation"]["worse"]
    code, stdout, err = _run(capsys, "calibrate", "extensa", str(train), "--correction", "--validate", str(held),
                             "--out", str(out), "--force")
    assert code == 0 and out.exists() and "WRITTEN DESPITE" in out.read_text()
    assert err.startswith("softctl: warning:") and "written despite" in err


def _nominal_log(path, n=200, seed=9):
    """A log of the nominal arm (the model's defaults), length only."""
    rng = np.random.default_rng(seed)
    P = rng.uniform(-60e3, 160e3, (n, 6))
    L = equilibrium(BellowsArmParams(), P)["length"] + 0.3e-3 * rng.standard_normal(n)
    path.write_text("P1,P2,P3,P4,P5,P6,length\n" + "\n".join(",".join(repr(float(v)) for v in [*p, ln]) for p, ln in zip(P, L)))
    return path


# -- implausible and failed fits (issue 12 item 4) ----------------------------------------------

def test_a_fit_six_times_off_with_tight_errors_is_flagged_and_refused(tmp_path, capsys):
    """A known-payload log of an arm with six times the start value's area (small pressures, so
    the arm stays in range): the fit finds it with a standard error of about 10 %, and the
    result is flagged as implausible and refused for --out (written only with --force)."""
    import test_calibration as tc

    saved = tc.TRUE
    tc.TRUE = saved.replace(area=6 * 2.8e-3, stiffness=1900.0, rest_length=0.25)
    try:
        path = write_log(tmp_path / "six.csv", payloads=(0.0, 2.0), n=400, seed=2, imu=False)
    finally:
        tc.TRUE = saved
    out = tmp_path / "arm.toml"
    code, stdout, err = _run(capsys, "calibrate", "extensa", str(path), "--fit", "A,k,l0", "--out", str(out),
                             "--json")
    d = json.loads(stdout.strip().splitlines()[-1])
    est = {p["name"]: p for p in d["params"]}
    assert est["area"]["estimate"] / 2.8e-3 == pytest.approx(6, rel=0.3)
    assert est["area"]["std_error"] < 0.2 * est["area"]["estimate"]        # ~10 %: it looks confident
    assert code == 1 and not out.exists()
    assert any("area" in f and "times its start value" in f for f in d["flags"])
    assert "times its start value" in err and err.count("\n") == 1
    assert len(d["correlation"]) == 3 and d["condition"] > 1
    code, _, err = _run(capsys, "calibrate", "extensa", str(path), "--fit", "A,k,l0", "--out", str(out), "--force")
    assert code == 0 and out.exists() and "WRITTEN DESPITE" in out.read_text()


def test_singular_and_non_finite_fits_are_one_line_errors(tmp_path, capsys):
    unloaded = write_log(tmp_path / "unloaded.csv", payloads=(0.0,))
    code, _, err = _run(capsys, "calibrate", "extensa", str(unloaded), "--fit", "gravity")
    assert code == 2 and err.count("\n") == 1 and "gravity has no effect" in err and "known payload" in err
    text = unloaded.read_text().splitlines()
    cells = text[3].split(",")
    cells[text[0].split(",").index("P3")] = "1e300"
    bad = tmp_path / "huge.csv"
    bad.write_text("\n".join(text[:3] + [",".join(cells)] + text[4:]) + "\n")
    code, _, err = _run(capsys, "calibrate", "extensa", str(bad))
    col = text[0].split(",").index("P3") + 1
    assert code == 2 and err.count("\n") == 1
    assert f"line 4, column {col} (P3): 1e+300 Pa is not a plausible pressure" in err


def test_nan_cells_warn_empty_cells_are_counted_inf_is_refused(tmp_path, capsys):
    """Decision (softctl.calibration.log): empty = no value, skipped and counted; NaN = skipped with a
    warning naming the first line and column; inf = an error naming its place."""
    path = write_log(tmp_path / "run.csv", n=260)
    text = path.read_text().splitlines()
    j = text[0].split(",").index("length")

    def with_cell(rows, value):
        out = list(text)
        for r in rows:
            cells = out[r].split(",")
            cells[j] = value
            out[r] = ",".join(cells)
        return "\n".join(out) + "\n"

    empty, nan, inf = tmp_path / "empty.csv", tmp_path / "nan.csv", tmp_path / "inf.csv"
    empty.write_text(with_cell([5, 6, 7], ""))
    nan.write_text(with_cell([9, 12], "nan"))
    inf.write_text(with_cell([20], "inf"))
    code, out, err = _run(capsys, "calibrate", "extensa", str(empty), "--json")
    d = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and err == "" and d["skipped_rows"] == {"empty": 3, "nan": 0} and d["samples"] == 257
    code, out, err = _run(capsys, "calibrate", "extensa", str(nan), "--json")
    d = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and d["skipped_rows"]["nan"] == 2 and d["samples"] == 258
    assert err.count("\n") == 1 and err.startswith("softctl: warning: 2 rows with NaN")
    assert f"line 10, column {j + 1} (length)" in err
    code, _, err = _run(capsys, "calibrate", "extensa", str(inf))
    assert code == 2 and err.count("\n") == 1 and f"line 21, column {j + 1} (length): 'inf' is not finite" in err


# -- files ------------------------------------------------------------------------------------

def test_out_never_clobbers_and_carries_the_wiring_table_over(tmp_path, capsys):
    path = write_log(tmp_path / "run.csv")
    code, _, err = _run(capsys, "calibrate", "extensa", str(path), "--out", str(path))
    assert code == 2 and "it is an input of this command" in err
    params = tmp_path / "bench.toml"
    params.write_text('model = "extensa"\n\n[params]\nradius = 0.11\n\n[wiring]\n'
                      'channel_map = [3, 4, 1, 2, 6, 5]   # tubing\ndriver_channels = 8\n')
    out = tmp_path / "arm.toml"
    code, _, err = _run(capsys, "calibrate", "extensa", str(path), "--params", str(params), "--out", str(out))
    assert code == 0, err
    from softctl.hardware.wiring import load_wiring
    from softctl.params import load_params

    w = load_wiring(out)
    assert w.channels == (2, 3, 0, 1, 5, 4) and w.driver_channels == 8
    assert load_params(out, BellowsArmParams(), "extensa").rest_length != 0.25
    code, _, err = _run(capsys, "calibrate", "extensa", str(path), "--params", str(params), "--out", str(out))
    assert code == 2 and "exists" in err and "--force" in err
    link = tmp_path / "link.toml"
    os.symlink(out, link)
    code, _, err = _run(capsys, "calibrate", "extensa", str(path), "--out", str(link), "--force")
    assert code == 2 and "symbolic link" in err


def test_logs_in_parquet_and_several_logs_read_like_csv(tmp_path, capsys):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    a = write_log(tmp_path / "a.csv", seed=1, payloads=(0.0,))
    b = write_log(tmp_path / "b.csv", seed=2, payloads=(0.0,))
    pq.write_table(pacsv.read_csv(str(a)), str(tmp_path / "a.parquet"))
    m = BellowsArm()
    np.testing.assert_array_equal(read_log(tmp_path / "a.parquet", m).pressures, read_log(a, m).pressures)
    results = []
    for args in (["calibrate", "extensa", str(tmp_path / "a.parquet"), str(b)],
                 ["calibrate", "fit", "extensa", str(a), str(b)]):
        code, out, err = _run(capsys, *args, "--json")
        assert code == 0, err
        d = json.loads(out.strip().splitlines()[-1])
        # two logs, each its own group: 6 blocks of ~42 rows, blocks 2 and 5 held out
        assert d["samples"] == 500 and d["validation"]["samples"] == 2 * 82
        assert d["fit_samples"] + d["validation"]["samples"] == 500
        results.append([p["estimate"] for p in d["params"]])
    assert results[0] == results[1]


def test_a_text_cell_in_a_parquet_log_is_named_by_row(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    t = pa.table({f"P{i}": [1.0, 2.0, 3.0] for i in range(1, 7)} | {"length": ["0.3", "x", "0.3"]})
    pq.write_table(t, str(tmp_path / "bad.parquet"))
    with pytest.raises(FileFormatError, match=r"row 2, column 7 \(length\): 'x' is not a number"):
        read_log(tmp_path / "bad.parquet", BellowsArm())
