"""The Pareto plot: with three or more objectives the Pareto designs are no curve in the
first two (no line through them) and the plot names the objectives it does not show; the
legend never covers the designs (it sits below the axes); each run of the front is still
labelled with its integer combination."""
import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402

from design.optimiser import run_study  # noqa: E402
from design.study import parse_study  # noqa: E402


def _run(objectives):
    study = parse_study({
        "study": {"name": "pl", "model": "extensa"},
        "variables": {"n_bellows": {"values": [3, 4]}, "radius": {"min": 0.06, "max": 0.12},
                      "area": {"min": 1.0e-3, "max": 3.0e-3}},
        "objectives": objectives,
        "optimiser": {"sampling": "sobol", "samples": 16, "seed": 0, "epsilon_points": 3, "refine": 0}})
    return run_study(study, workers=1)


@pytest.fixture(scope="module")
def three():
    return _run({"max_bending": "max", "payload_capacity": "max", "mass": "min"})


@pytest.fixture(scope="module")
def two():
    return _run({"max_bending": "max", "payload_capacity": "max"})


def _front_artist(fig):
    ax = fig.axes[0]
    lines = [ln for ln in ax.get_lines() if ln.get_label().startswith(("Pareto front", "Pareto set"))]
    assert len(lines) == 1
    return ax, lines[0]


def test_three_objectives_draw_the_pareto_set_as_markers_and_name_the_third(three):
    import matplotlib.pyplot as plt

    fig = three.plot()
    ax, front = _front_artist(fig)
    assert front.get_linestyle() in ("None", "none", "")
    assert len(front.get_xdata()) == len(three.pareto)
    assert "mass min" in front.get_label()
    assert "3 objectives" in ax.get_title()
    plt.close(fig)


def test_two_objectives_keep_the_front_line_and_the_combination_labels(two):
    import matplotlib.pyplot as plt

    fig = two.plot()
    ax, front = _front_artist(fig)
    assert front.get_linestyle() == "-"
    labels = [t.get_text() for t in ax.texts]
    assert labels and all(t.startswith("n_bellows=") for t in labels)
    assert {int(r["n_bellows"]) for r in two.pareto_rows()} == {int(t.split("=")[1]) for t in labels}
    plt.close(fig)


def test_the_legend_lies_outside_the_axes_and_is_in_the_saved_file(two, tmp_path):
    import matplotlib.pyplot as plt
    from PIL import Image

    fig = two.plot()
    ax = fig.axes[0]
    fig.canvas.draw()
    leg = ax.get_legend().get_window_extent()
    box = ax.get_window_extent()
    assert leg.y1 < box.y0           # below the plotting area: no design hidden under it
    plt.close(fig)
    path = tmp_path / "p.png"
    two.plot(path)
    w, h = Image.open(path).size
    assert h > w * 0.9               # the saved figure is not cropped to the axes


def test_a_fully_fixed_design_has_no_empty_parentheses_in_the_legend_or_the_title():
    import matplotlib.pyplot as plt

    # Table 1 of paper 000: a = 0.1 m, N = 16, L_full = 0.442 m; nothing free
    study = parse_study({"study": {"name": "t1", "model": "foldable"},
                         "variables": {"n_slices": 16, "radius": 0.1 / 3 ** 0.5, "arm_length": 0.442},
                         "objectives": {"lateral_reach": "max", "stowed_length": "min"},
                         "optimiser": {"epsilon_points": 2, "refine": 0}})
    res = run_study(study, workers=1)
    fig = res.plot()
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "chosen design" in labels and not any("()" in t for t in labels)
    plt.close(fig)
    ws = res.plot_workspace()
    assert ws._suptitle.get_text() == "t1: chosen design"
    plt.close(ws)
