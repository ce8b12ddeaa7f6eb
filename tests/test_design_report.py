"""What a designer reads from a study (issue 17 item 6): active limits, the best design per
integer combination, what rules designs out, the command line's outputs and messages,
the plot's data; checked against independent runs and the CSV, not against the report's
own numbers."""
import csv
import io
import json
import math

import numpy as np
import pytest
from _design_helpers import assert_same_rows

from design import study_path
from design.optimiser import run_study
from design.study import load_study, parse_study
from softctl.io import read_toml


def lab_variant(**changes):
    """The shipped lab study without its closed-loop scores (tested on their own, and
    seconds per design), with ``changes`` applied per section."""
    d = read_toml(study_path("lab_six_or_eight"))
    assert "closed_loop" in d
    d.pop("closed_loop")
    for section, table in changes.items():
        d[section] = {**d.get(section, {}), **table}
    return parse_study(d, "lab_variant")


@pytest.fixture(scope="module")
def lab():
    """The shipped lab study (six or eight bellows, >= 90 deg, largest payload)."""
    return run_study(lab_variant(), workers=1)


def test_lab_answer_is_each_combination_run_alone(lab):
    """The best design per combination equals the optimum of a study of that
    combination alone, and the overall optimum is the better of the two."""
    per = {e["combination"]["n_bellows"]: e for e in lab.best_per_combination()}
    assert set(per) == {6, 8}
    for n in (6, 8):
        alone = run_study(lab_variant(variables={"n_bellows": n}), workers=1)
        best = alone.rows[alone.chosen]
        got = lab.rows[per[n]["id"]]
        assert got["payload_capacity"] == pytest.approx(best["payload_capacity"], rel=1e-6)
        assert got["max_bending"] >= math.pi / 2 * (1 - 1e-9) and got["mass"] <= 1.5 + 1e-9
    chosen = lab.rows[lab.chosen]
    assert chosen["payload_capacity"] == max(lab.rows[per[n]["id"]]["payload_capacity"] for n in (6, 8))


def test_active_limits_are_the_ones_that_bind(lab):
    """A limit reported active at the optimum binds: relaxing it improves the payload;
    relaxing an inactive one (the mass) changes nothing."""
    act = [a["limit"] for a in lab.active(lab.chosen)]
    assert any(a.startswith("max_bending >=") for a in act)
    assert not any(a.startswith("mass") for a in act)
    row = lab.rows[lab.chosen]
    for name in lab.study.problem().margins:          # reported iff the margin is ~0
        assert (name in act) == (abs(row[name]) <= 1e-7), name
    base = row["payload_capacity"]
    looser_bend = run_study(lab_variant(constraints={"max_bending": {"min": "85 deg"}}), workers=1)
    assert looser_bend.rows[looser_bend.chosen]["payload_capacity"] > base * 1.01
    looser_mass = run_study(lab_variant(constraints={"mass": {"max": "2 kg"}}), workers=1)
    assert looser_mass.rows[looser_mass.chosen]["payload_capacity"] == pytest.approx(base, rel=1e-6)


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


SMALL = "\n".join(['[study]', 'name = "small"', 'model = "extensa"', '[variables]',
                   'n_bellows = { values = [6, 8] }', 'radius = { min = 0.08, max = 0.16, grid = 7 }',
                   'area = { min = 1.5e-3, max = 3.0e-3, grid = 4 }', '[objectives]',
                   'max_bending = "max"', 'payload_capacity = "max"', '[optimiser]',
                   'epsilon_points = 6']) + "\n"


def test_cli_json_csv_and_plots_agree(tmp_path, capsys):
    from design.metrics import ExtensaDesign
    from softctl.cli.main import main

    study = write(tmp_path, SMALL)
    out, plot = tmp_path / "r.csv", tmp_path / "p.png"
    with pytest.raises(SystemExit) as ei:
        main(["design", "run", str(study), "--out", str(out), "--plot", str(plot), "--json"])
    assert ei.value.code == 0
    cap = capsys.readouterr()
    assert cap.err == ""            # not a terminal: no progress bar
    lines = cap.out.strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == doc["evaluated"]
    assert sum(r["pareto"] == "true" for r in rows) == len(doc["pareto"])
    assert {r["source"] for r in rows} == {"sample", "nlp"}
    assert {"grid", "anchor", "epsilon", "polish"} <= {r["stage"] for r in rows}
    # the chosen design's figures are the model's for its variables
    ch = doc["chosen"]
    m = ExtensaDesign(ExtensaDesign.default_params()).numeric(
        {"n_bellows": ch["n_bellows"]}, {"radius": ch["radius"], "area": ch["area"],
                                         "rest_length": 0.25, "stiffness": 1900.0})
    for k in ("max_bending", "payload_capacity", "mass", "bellows_length_max"):
        assert ch[k] == pytest.approx(float(m[k][0]), rel=1e-9), k
    # the Pareto set printed is the non-dominated set of the CSV's feasible rows
    from design.pareto import non_dominated

    F = np.array([(float(r["max_bending"]), float(r["payload_capacity"])) for r in rows
                  if r["feasible"] == "true"])
    assert non_dominated(-F).sum() == len(doc["pareto"])
    assert {e["combination"]["n_bellows"] for e in doc["per_combination"]} == {6, 8}
    assert plot.exists() and (tmp_path / "p_workspace.png").exists()


def test_pareto_plot_shows_the_front_and_labels(tmp_path):
    study = load_study(write(tmp_path, SMALL))
    res = run_study(study, workers=1)
    fig = res.plot()
    ax = fig.axes[0]
    front = [ln for ln in ax.get_lines() if ln.get_label().startswith("Pareto front")][0]
    par = res.pareto_rows()
    np.testing.assert_allclose(front.get_xdata(), [math.degrees(r["max_bending"]) for r in par], rtol=1e-12)
    np.testing.assert_allclose(front.get_ydata(), [r["payload_capacity"] for r in par], rtol=1e-12)
    texts = [t.get_text() for t in ax.texts]
    assert texts and all(t.startswith("n_bellows=") for t in texts)
    chosen = [ln for ln in ax.get_lines() if ln.get_label().startswith("chosen design")][0]
    assert f"n_bellows={res.rows[res.chosen]['n_bellows']}" in chosen.get_label()
    assert ax.get_xlabel() == "max_bending [deg]"


def test_nothing_feasible_says_what_rules_designs_out(tmp_path, capsys):
    """A mass limit no design meets: exit 1, no plot written, and the counts per limit
    are those of the CSV."""
    from softctl.cli.main import main

    study = write(tmp_path, SMALL + "[constraints]\nmass = { max = 0.2 }\n")
    out, plot = tmp_path / "r.csv", tmp_path / "p.png"
    with pytest.raises(SystemExit) as ei:
        main(["design", "run", str(study), "--out", str(out), "--plot", str(plot)])
    assert ei.value.code == 1
    text = capsys.readouterr().out
    assert "0 feasible" in text and "no feasible design" in text
    rows = list(csv.DictReader(out.open()))
    heavy = sum(float(r["mass"]) > 0.2 for r in rows)
    assert f"mass <= 0.2 kg: rules out {heavy} " in text
    assert "written: " + str(out) in text
    assert not plot.exists() and "p.png" not in text and "p_workspace" not in text


def test_one_objective_writes_no_pareto_plot_and_says_so(tmp_path, capsys):
    from softctl.cli.main import main

    study = write(tmp_path, SMALL.replace('max_bending = "max"\n', ""))
    plot = tmp_path / "p.png"
    with pytest.raises(SystemExit) as ei:
        main(["design", "run", str(study), "--plot", str(plot), "--workers", "1"])
    assert ei.value.code == 0
    cap = capsys.readouterr()
    text = cap.out
    assert not plot.exists() and (tmp_path / "p_workspace.png").exists()
    assert f"written: {tmp_path / 'p_workspace.png'}" in text and f"written: {plot}\n" not in text
    assert cap.err == ("softctl: warning: --plot has no effect: study 'small' has one objective, so there is "
                       "no Pareto front to plot (the chosen design's workspace is still written)\n")


def test_progress_bar_only_on_a_terminal(tmp_path, capsys):
    """The study's bar is the shared one (softctl.progress): nothing on a redirected stderr."""
    from softctl.cli.main import main

    with pytest.raises(SystemExit) as ei:
        main(["design", "run", str(write(tmp_path, SMALL)), "--workers", "1"])
    assert ei.value.code == 0
    assert capsys.readouterr().err == ""                 # captured stderr is not a terminal


def test_cli_errors_exit_2_with_one_line(tmp_path, capsys):
    from softctl.cli.main import main

    study = write(tmp_path, SMALL)
    bad = write(tmp_path, '[study]\nname = "t"\nmodel = "extensa"\n[objectives]\nmax_bending = "max"\n'
                          '[variables]\nn_bellows = [6, 8]\n', "bad.toml")
    for argv, words in ((["design", "run", str(bad)], ["{ values = [6, 8] }"]),
                        (["design", "run", str(study), "--executor", "cloud"], ["cloud", "'local', 'dask'"]),
                        (["design", "run", str(tmp_path / "missing.toml")], ["missing.toml"])):
        with pytest.raises(SystemExit) as ei:
            main(argv)
        assert ei.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("softctl: error: ") and err.count("\n") == 1
        assert all(w in err for w in words), err


def test_local_process_pool_matches_in_process(tmp_path):
    study = load_study(write(tmp_path, SMALL))
    a = run_study(study, workers=1)
    b = run_study(study, workers=2)
    assert "process pool" in b.executor
    assert [r["id"] for r in a.rows] == [r["id"] for r in b.rows]
    assert_same_rows(a.rows, b.rows)
