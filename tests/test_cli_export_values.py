"""Values the CLI refuses instead of silently changing them: ``export c --knots`` out of order
or repeated, an ``export c --dead-time`` the horizon cannot see past, an ``n_bellows`` without
a bound; and what ``softctl models`` says ``export c`` writes for a chain.

Every refusal is checked before any tree is written (nothing is built here)."""
from __future__ import annotations

import pytest

from softctl.cli.export import _check_dead_time
from softctl.errors import GeometryError, LimitError
from softctl.models.extensa import MAX_BELLOWS, BellowsArmParams

from _cli import run


def _one_line_error(code, err):
    assert code == 2, err
    assert err.startswith("softctl: error:"), err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("knots, a, b", [("0,5,3,19", 3, 5), ("0,2,2,19", 2, 2), ("19,0", 0, 19)])
def test_export_knots_not_strictly_increasing_are_refused_not_sorted(capsys, tmp_path, knots, a, b):
    out = tmp_path / "ec"
    code, stdout, err = run(capsys, "export", "c", "extensa", "--out", str(out), "--knots", knots)
    err = _one_line_error(code, err)
    assert f"--knots {knots}:" in err and "strictly increasing step indices" in err
    assert f"{a} follows {b}" in err
    assert stdout == "" and not out.exists()


def test_export_dead_time_past_the_horizon_is_refused(capsys, tmp_path):
    out = tmp_path / "ec7"
    code, stdout, err = run(capsys, "export", "c", "extensa", "--horizon", "10", "--dead-time", "10",
                            "--out", str(out))
    err = _one_line_error(code, err)
    assert "--dead-time 10 s" in err and "10000 steps" in err and "--horizon 10" in err
    assert "dead steps < horizon" in err and "0.01 s" in err
    assert stdout == "" and not out.exists()


def test_export_dead_time_of_exactly_the_horizon_is_refused(capsys, tmp_path):
    # 10 ms at 1 kHz: the first command reaches the predicted pressures at step 11 of 10
    code, _, err = run(capsys, "export", "c", "extensa", "--horizon", "10", "--dead-time", "0.01",
                       "--out", str(tmp_path / "c"))
    err = _one_line_error(code, err)
    assert "--dead-time 0.01 s is 10 steps at 1000 Hz" in err and "--horizon 10" in err


def test_dead_time_bound_is_the_predictions_whole_steps():
    assert _check_dead_time(0.0, 1000.0, 2) == 0
    assert _check_dead_time(0.009, 1000.0, 10) == 9
    assert _check_dead_time(0.0095, 1000.0, 10) == 9       # floor, as the prediction counts it
    assert _check_dead_time(0.09, 100.0, 10) == 9
    for dead_time, rate, horizon in [(0.01, 1000.0, 10), (0.1, 100.0, 10), (10.0, 1000.0, 2000)]:
        with pytest.raises(LimitError, match=f"--dead-time {dead_time:g} s .* --horizon {horizon}"):
            _check_dead_time(dead_time, rate, horizon)


def test_n_bellows_above_the_limit_is_one_short_line(capsys):
    code, stdout, err = run(capsys, "pose", "extensa", "--pressures", "0,0,0,0,0,0", "--param",
                            "n_bellows=1000000")
    err = _one_line_error(code, err)
    assert "n_bellows = 1000000" in err and f"limit {MAX_BELLOWS}" in err
    assert len(err) < 300 and "P7" not in err
    assert stdout == ""


def test_n_bellows_limit():
    assert MAX_BELLOWS == 64
    assert BellowsArmParams(n_bellows=MAX_BELLOWS).n_bellows == MAX_BELLOWS
    with pytest.raises(GeometryError, match=r"n_bellows = 65 is above the limit 64"):
        BellowsArmParams(n_bellows=MAX_BELLOWS + 1)


def test_n_bellows_at_the_limit_lists_at_most_the_limit_of_labels(capsys):
    code, _, err = run(capsys, "pose", "extensa", "--pressures", "0,0,0,0,0,0", "--param",
                       f"n_bellows={MAX_BELLOWS}")
    err = _one_line_error(code, err)
    assert f"P{MAX_BELLOWS})" in err and len(err) < 600


def test_models_listing_says_export_c_writes_a_chains_ekf_in_c(capsys):
    code, out, err = run(capsys, "models")
    assert code in (0, None), err
    line = next(x for x in out.splitlines() if "--chain FILE also in:" in x)
    assert "EKF stays in Python" not in out
    assert "export c (the MPC step over every pressure; with --ekf also the payload EKF step in C" in line


def test_library_refuses_unsorted_knots_and_a_dead_time_past_the_horizon():
    """The same rules in the library (MPCSettings, the knot matrix), so API users and
    ``softctl track`` get them too."""
    from softctl.control.mpc import MPCSettings
    from softctl.control.prediction import knot_matrix
    from softctl.errors import InputError, ParameterError

    with pytest.raises(InputError, match=r"knots \[0, 5, 3, 9\] must be strictly increasing step indices; 3 follows 5"):
        knot_matrix(10, [0, 5, 3, 9])
    with pytest.raises(InputError, match="2 follows 2"):
        knot_matrix(10, [0, 2, 2, 9])
    assert knot_matrix(10, [0, 3, 9])[1].tolist() == [0, 3, 9]
    with pytest.raises(ParameterError, match=r"dead_time = 0.01 s is 10 steps of dt = 0.001 s, not below horizon = 10"):
        MPCSettings(dt=1e-3, horizon=10, dead_time=0.01)
    assert MPCSettings(dt=1e-3, horizon=11, dead_time=0.01).horizon == 11


def test_track_names_the_horizon_that_does_not_reach_past_the_dead_time(capsys):
    code, out, err = run(capsys, "track", "extensa", "--duration", "0.3", "--rate", "1000", "--horizon", "10")
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1 and "Traceback" not in err
    assert lines[0] == ("softctl: error: --horizon 10 at --rate 1000 Hz does not reach past the valves' dead time "
                        "(10 ms = 10 steps): no command would change what it predicts; give --horizon 11 or more")
