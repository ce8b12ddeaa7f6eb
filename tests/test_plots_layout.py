"""The plots a lab looks at first, checked on their matplotlib Figure objects (no image
comparison): every text inside the canvas and clear of every other text, legends outside the
data (or inside the figure), one colour per pressure channel, the payload band at >= 0 kg, the
tip path in the plane it spans, sensors one unit per axis with the azimuth unwrapped, 3-D
tick labels apart.

Each figure is drawn once on the Agg canvas, at its default size; the texts are measured where
they were drawn (a recording ``Text.draw``), which is also right for 3-D axes, whose tick labels
move between draws.
"""
import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.legend import Legend  # noqa: E402
from matplotlib.text import Text  # noqa: E402

import softctl.io  # noqa: E402
from softctl.control.tracking import TrackingResult  # noqa: E402
from softctl.workspace import Workspace  # noqa: E402

#: pixels by which two boxes may touch (rounding of the text layout)
SLACK = 0.5


def draw(fig):
    """Draw ``fig`` on an Agg canvas (a figure ``plot()`` closed has lost its own); returns
    ``[(text, window extent at draw time)]`` of every visible, non-empty text drawn."""
    drawn = []
    original = Text.draw

    def recording(self, renderer):
        original(self, renderer)
        if self.get_visible() and self.get_text().strip():
            drawn.append((self, self.get_window_extent(renderer)))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Text, "draw", recording)
        FigureCanvasAgg(fig).draw()
    return drawn


def _drawn_fixture(res):
    """A fixture's body: ``res``, the figure its ``plot`` writes and what was drawn on it; the
    figure is closed once the tests that use it are done."""
    fig = saved_figure(res.plot)
    drawn = draw(fig)
    yield res, fig, drawn
    plt.close(fig)


def saved_figure(plot):
    """The figure ``plot(path)`` would write, captured instead of written."""
    figures = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(softctl.io, "save_figure", lambda fig, path: figures.append(fig) or path)
        plot("/nonexistent/plot.png")
    (fig,) = figures
    return fig


def shrunk(box, by=SLACK):
    return box.padded(-by)


def outside_canvas(fig, drawn):
    """Texts not wholly inside the figure's canvas."""
    w, h = fig.bbox.width, fig.bbox.height
    return [t.get_text() for t, b in drawn if b.x0 < -SLACK or b.y0 < -SLACK or b.x1 > w + SLACK or b.y1 > h + SLACK]


def legends(fig):
    return [leg for leg in fig.findobj(Legend) if leg.get_visible()]


def overlapping_texts(fig, drawn):
    """Pairs of texts that overlap, and texts under a legend they are not part of."""
    pairs = [(a.get_text(), b.get_text()) for k, (a, ba) in enumerate(drawn) for b, bb in drawn[k + 1:]
             if shrunk(ba).overlaps(shrunk(bb))]
    for leg in legends(fig):
        own = {id(t) for t in leg.get_texts()} | {id(leg.get_title())}
        box = shrunk(leg.get_window_extent())
        pairs += [("legend " + "/".join(x.get_text() for x in leg.get_texts()), t.get_text())
                  for t, b in drawn if id(t) not in own and box.overlaps(b)]
    return pairs


def legends_over_data(fig):
    """Legends that cover part of an axes' data area."""
    out = []
    for leg in legends(fig):
        box = shrunk(leg.get_window_extent())
        for ax in fig.axes:
            if box.overlaps(ax.get_window_extent()):
                out.append(([t.get_text() for t in leg.get_texts()], ax.get_ylabel()))
    return out


def axes_named(fig, start):
    return [ax for ax in fig.axes if ax.get_ylabel().startswith(start)]


def legend_labels(fig):
    return [[t.get_text() for t in leg.get_texts()] for leg in legends(fig)]


def unit_of(label):
    """The unit in brackets of an axis label ("[mm]"), or None."""
    m = re.search(r"\[([^\]]+)\]", label)
    return m.group(1) if m else None



# --- softctl track --plot: TrackingResult.plot ------------------------------------------------

LONG_LABEL = ("chain rti /home/lab/experiments/2026-12-15/a_session_folder_with_a_long_name/trajectories/"
              "planar_circle_in_the_x-z_plane_of_the_base_slow_version_three_final.csv")


def planar_run(n=12):
    """A tracking result shaped like a chain run: 12 channels (s1.P1 .. s2.P6) near their upper
    bound (200 kPa), a circle in the x-z plane (y = 0) that the tip joins from 300 mm away in y,
    a payload estimate held at 0 kg part of the time with a 0.2 kg wide 2-sigma band, a long
    run name."""
    t = np.arange(0.0, 6.0 + 1e-9, 0.02)
    w = 2 * np.pi / 6.0
    ref = np.stack([0.3 + 0.1 * np.cos(w * t), 0 * t, 0.5 + 0.1 * np.sin(w * t)], axis=1)
    tip = ref + 0.002 * np.stack([np.sin(3 * w * t), 0.2 * np.cos(w * t), np.cos(2 * w * t)], axis=1)
    tip[:15, 1] += np.linspace(0.3, 0.0, 15)       # a start 300 mm out of the plane: not the path's plane
    k = np.arange(n)
    commands = 190e3 - 5e3 * k[None, :] * (0.5 + 0.5 * np.cos(w * t[:, None] + k[None, :]))
    return TrackingResult(
        t=t, ref=ref, tip=tip, commands=commands, solve_time=2e-4 * (1 + 0.5 * np.sin(5 * t)),
        fallbacks=0, steps=t.size, constraint_violations=0, lo=np.full(n, -100e3), hi=np.full(n, 200e3),
        label=LONG_LABEL, payload_est=np.maximum(0.0, 0.3 * np.sin(w * t)), payload_std=np.full(t.size, 0.1),
        input_names=[f"s{1 + i // 6}.P{1 + i % 6}" for i in range(n)])


@pytest.fixture(scope="module")
def track():
    res = planar_run()
    yield from _drawn_fixture(res)


def test_track_plot_title_wraps_inside_the_figure(track):
    _, fig, drawn = track
    title = fig.get_suptitle()
    assert "RMS tip error" in title and "fallbacks" in title
    assert title.count("\n") <= 1                       # two lines at most for the run's line
    assert outside_canvas(fig, drawn) == []
    assert overlapping_texts(fig, drawn) == []
    # a long run name is shortened, not dropped: its head and its file name's end remain
    assert title.startswith("chain rti /home/lab") and "final.csv" in title


def test_track_plot_payload_band_at_zero_and_its_legend_above_the_band(track):
    _, fig, _ = track
    (payload,) = axes_named(fig, "payload")
    assert unit_of(payload.get_ylabel()) == "kg"
    (band,) = [c for c in payload.collections if isinstance(c, PolyCollection)]
    y = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
    assert y.min() >= 0.0 and y.max() == pytest.approx(0.3 + 0.2, abs=1e-3)
    assert payload.get_ylim()[0] >= 0.0
    # the solve-time legend names the payload estimate and its band too, and no axes covers it
    (timing,) = [labels for labels in legend_labels(fig) if "solve time" in labels]
    assert {"dt", "2-sigma band"} <= set(timing) and any(s.startswith("payload estimate") for s in timing)
    assert [over for over in legends_over_data(fig) if "solve time" in over[0]] == []


def test_track_plot_twelve_channels_distinct_and_their_legend_off_the_traces(track):
    res, fig, _ = track
    (ax,) = axes_named(fig, "command")
    lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
    names = res.input_names
    assert set(names) <= set(lines)
    colours = [to_rgba(lines[nm].get_color()) for nm in names]
    assert len(set(colours)) == len(names)                  # s1.P2 and s2.P6 no longer both orange
    for k, nm in enumerate(names):
        np.testing.assert_allclose(lines[nm].get_ydata(), res.commands[:, k] / 1e3)
    # every channel in the pressure legend, which lies outside the traces near 200 kPa
    (channels,) = [labels for labels in legend_labels(fig) if "s1.P1" in labels]
    assert set(names) <= set(channels)
    assert [over for over in legends_over_data(fig) if "s1.P1" in over[0]] == []


def test_track_plot_tip_error_in_the_legend_and_path_in_its_plane(track):
    res, fig, drawn = track
    (tip_t,) = [labels for labels in legend_labels(fig) if "x" in labels]
    assert {"y", "z"} <= set(tip_t) and any("tip error" in s for s in tip_t)
    assert [over for over in legends_over_data(fig) if "x" in over[0]] == []
    (err_ax,) = axes_named(fig, "tip error")
    assert unit_of(err_ax.get_ylabel()) == "mm"
    # the path panel shows x-z (the circle's plane), not the degenerate x-y
    (path_ax,) = [ax for ax in fig.axes if ax.get_title()]
    assert (path_ax.get_xlabel(), path_ax.get_ylabel()) == ("x [mm]", "z [mm]")
    assert "x-z" in path_ax.get_title()
    by_label = {ln.get_label(): ln.get_xydata() for ln in path_ax.get_lines()}
    np.testing.assert_allclose(by_label["reference"], res.ref[:, [0, 2]] * 1e3)
    np.testing.assert_allclose(by_label["tip"], res.tip[:, [0, 2]] * 1e3)
    # its title centred over its axes
    (title_box,) = [b for t, b in drawn if t is path_ax.title]
    box = path_ax.get_window_extent()
    assert abs((title_box.x0 + title_box.x1) / 2 - (box.x0 + box.x1) / 2) < 1.0
    # every axis labelled with a unit (the right-hand axes share their panel's x)
    assert all(unit_of(ax.get_ylabel()) for ax in fig.axes)
    xlabels = [ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()]
    assert len(xlabels) == 4 and all(unit_of(s) for s in xlabels)


# --- softctl workspace --plot: Workspace.plot ---------------------------------------------------

def tick_label_boxes(axis, drawn):
    """``[(text, window extent)]`` of ``axis``'s major tick labels where they were drawn."""
    own = {id(t.label1) for t in axis.majorTicks}
    return [(t.get_text(), b) for t, b in drawn if id(t) in own]


def crowded(boxes, gap=1.0):
    """Pairs of boxes closer than ``gap`` pixels."""
    return [(a, b) for k, (a, ba) in enumerate(boxes) for b, bb in boxes[k + 1:]
            if ba.padded(gap / 2).overlaps(bb.padded(gap / 2))]


@pytest.fixture(scope="module")
def workspace():
    """Tips over +-1 m in x (the "-1000-750-500-250" ticks), +-0.5 m in y, 0..0.8 m in z."""
    tips = np.random.default_rng(7).uniform([-1.0, -0.5, 0.0], [1.0, 0.5, 0.8], size=(400, 3))
    ws = Workspace("chain", np.zeros((400, 12)), tips)
    fig = ws.plot(None, overlay_xy=np.array([[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0]]), overlay_label="rated region")
    drawn = draw(fig)
    yield ws, fig, drawn
    plt.close(fig)


def test_workspace_plot_keeps_its_legend_inside_the_figure(workspace):
    ws, fig, drawn = workspace
    (leg,) = legends(fig)
    assert [t.get_text() for t in leg.get_texts()] == ["sampled tips", "rated region"]
    b = leg.get_window_extent()
    assert b.x0 >= 0 and b.y0 >= 0 and b.x1 <= fig.bbox.width and b.y1 <= fig.bbox.height
    assert outside_canvas(fig, drawn) == []
    assert overlapping_texts(fig, drawn) == []
    # the projection still shows exactly the tips, in mm
    np.testing.assert_allclose(np.asarray(fig.axes[1].collections[0].get_offsets()), ws.tips[:, :2] * 1e3)


def test_workspace_plot_3d_tick_labels_do_not_run_together(workspace):
    _, fig, drawn = workspace
    ax3 = fig.axes[0]
    assert [ax3.get_xlabel(), ax3.get_ylabel(), ax3.get_zlabel()] == ["x [mm]", "y [mm]", "z [mm]"]
    for axis in (ax3.xaxis, ax3.yaxis, ax3.zaxis):
        boxes = tick_label_boxes(axis, drawn)
        assert len(boxes) >= 2
        assert crowded(boxes) == []
        # the axis label clear of its tick labels
        (label,) = [b for t, b in drawn if t is axis.label]
        assert [s for s, b in boxes if shrunk(b).overlaps(label)] == []


# --- softctl pose manipulator --plot: ManipulatorPose.plot --------------------------------------

def test_manipulator_pose_plot_3d_ticks_apart_and_right_panel_titled_with_a_legend():
    from softctl.models import multidof as md

    P = np.array([np.zeros(8), [0, 0, 0, 8e3, 8e3, 0, 0, 9e3], [10e3, 10e3, 0, 0, 0, 0, 0, 0],
                  [0, 0, 0, 0, 0, 0, 0, 10e3]])
    labels = ["rest", "bent", "m1.ch1+ch2", "gripper closed"]
    fig = md.Manipulator().evaluate(P).plot(None, labels=labels)
    try:
        drawn = draw(fig)
        ax3, xz, yz = fig.axes
        for axis in (ax3.xaxis, ax3.yaxis, ax3.zaxis):
            boxes = tick_label_boxes(axis, drawn)
            assert len(boxes) >= 2
            assert crowded(boxes) == []
        assert "x-z" in xz.get_title() and "y-z" in yz.get_title()
        assert [t.get_text() for t in xz.get_legend().get_texts()] == labels
        # the right panel's legend is a key to its marks
        assert [t.get_text() for t in yz.get_legend().get_texts()] == ["backbone", "section ends",
                                                                       "gripper fingers (sketch)"]
        assert outside_canvas(fig, drawn) == []
        assert overlapping_texts(fig, drawn) == []
    finally:
        plt.close(fig)


# --- the run loop's plot: RunResult.plot ------------------------------------------------------

class PairStep:
    """Bellows 2+3 at 120 kPa, then 3+4 from 0.4 s: the bending direction beta crosses 2 pi."""

    info = {}

    def make_step(self, x):
        u = np.zeros(6)
        u[[1, 2] if x.t < 0.4 else [2, 3]] = 120e3
        return u


@pytest.fixture(scope="module")
def run_plot(tmp_path_factory):
    from softctl.hardware import build_plant
    from softctl.interfaces import PassThrough
    from softctl.loop import run_loop

    plant = build_plant("sim", {"seed": 1}, ["sim-length", "sim-imu"], rate=100)
    res = run_loop(plant, PairStep(), PassThrough(), steps=90, log=tmp_path_factory.mktemp("run") / "run.csv")
    yield from _drawn_fixture(res)


def test_run_plot_one_unit_per_sensor_axis_and_beta_unwrapped(run_plot):
    res, fig, drawn = run_plot
    beta = res.load_log()["sens_beta"]
    assert np.nanmax(np.abs(np.diff(beta))) > np.pi            # the log's beta does wrap at 2 pi
    lines = {ln.get_label().split(" (")[0]: (ax, ln) for ax in fig.axes for ln in ax.get_lines()}
    ax_len, _ = lines["length"]
    ax_beta, beta_line = lines["beta"]
    assert ax_len is not ax_beta                                # m and rad on separate axes
    assert lines["alpha"][0] is ax_beta
    assert all(unit_of(ax.get_ylabel()) for ax in fig.axes)
    turn = {"deg": 360.0, "rad": 2 * np.pi}[unit_of(ax_beta.get_ylabel())]
    y = np.asarray(beta_line.get_ydata(), float)
    assert np.nanmax(np.abs(np.diff(y))) < turn / 4          # no vertical jump
    # the plotted azimuth is the logged one, up to whole turns
    k = (y - np.asarray(beta) * turn / (2 * np.pi)) / turn
    ok = np.isfinite(k)
    assert ok.sum() > 80
    np.testing.assert_allclose(k[ok], np.round(k[ok]), atol=1e-9)
    assert outside_canvas(fig, drawn) == []
    assert overlapping_texts(fig, drawn) == []


def test_run_plot_legend_entries_all_have_a_line(run_plot):
    _, fig, _ = run_plot
    for ax in fig.axes:
        leg = ax.get_legend()
        shown = {t.get_text() for t in leg.get_texts()} if leg else set()
        for ln in ax.get_lines():
            if ln.get_label() in shown:
                assert np.any(np.isfinite(np.asarray(ln.get_ydata(), float))), ln.get_label()
    (timing,) = [set(labels) for labels in legend_labels(fig) if "compute" in labels]
    # PassThrough has no solver: no "solve" entry, with no line
    assert "dt" in timing and "solve" not in timing
