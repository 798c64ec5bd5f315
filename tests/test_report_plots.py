"""The report's figures: one mission-time span for every time plot (the plant logs go on
through the landing), plain tick labels (no offset) on near-constant signals, dashed references
drawn above the measured lines, no overlapping snapshot labels in Fig. 8."""
import numpy as np
from matplotlib.figure import Figure

from blf_companion.runlog import PLANT_COLUMNS, load_run, plant_log_path
from blf_companion.tools import report
from test_report import make_run, times, write_log

TRACK_S, LANDING_S = 20.0, 8.0


def run_with_a_landing(tmp_path):
    """Two vehicles 1.732 m apart (± 1e-5 m), tracked for 20 s; the plant logs 8 s more."""
    t = times(TRACK_S)
    wobble = 1e-5 * np.sin(t)
    vehicles = {1: (t, {"x_m": 0.0, "xd_m": 0.0, "roll_d_rad": 0.001, "u1_n": 14.4},
                    {"roll_rad": 0.001}),
                2: (t, {"x_m": 1.732 + wobble, "xd_m": 1.732, "roll_d_rad": 0.001, "u1_n": 14.4},
                    {"roll_rad": 0.001})}
    run_dir = make_run(tmp_path / "run", vehicles, duration_s=TRACK_S)
    landing = times(TRACK_S + LANDING_S)
    for vid in vehicles:                       # the landing: large torques after the mission
        write_log(plant_log_path(run_dir, vid), PLANT_COLUMNS, landing,
                  {"roll_rad": np.where(landing > TRACK_S, 0.3, 0.001), "tau_x_nm": np.where(landing > TRACK_S, 2.0, 0.0)})
    return load_run(run_dir)


def rendered(run, render, size=(8, 6)):
    fig = Figure(figsize=size, layout="constrained")
    render(run, fig)
    return fig


def test_time_plots_share_the_mission_span_and_ignore_the_landing(tmp_path):
    run = run_with_a_landing(tmp_path)
    spans = set()
    for render in (report._plot_distances, report._plot_attitude, report._plot_position_errors,
                   report._plot_inputs, report._plot_error_norm):
        fig = rendered(run, render)
        for ax in fig.axes:
            spans.add(tuple(round(x, 6) for x in ax.get_xlim()))
            for line in ax.get_lines():
                x = np.asarray(line.get_xdata(), dtype=float)
                assert x.size == 0 or x.max() <= TRACK_S + 1e-9          # nothing of the landing drawn
    assert spans == {(0.0, TRACK_S)}
    roll = rendered(run, report._plot_attitude).axes[0]
    assert roll.get_ylim()[1] < 0.3                                       # the landing's 0.3 rad left out


def test_no_offset_tick_labels_and_references_above_the_actual_lines(tmp_path):
    run = run_with_a_landing(tmp_path)
    for render in (report._plot_distances, report._plot_attitude):
        fig = Figure(figsize=(8, 6), layout="constrained")
        render(run, fig)
        fig.savefig(tmp_path / "fig.png")                 # lays the tick labels out
        for ax in fig.axes:
            assert ax.yaxis.get_major_formatter().get_offset() == ""
            low, high = ax.get_ylim()
            assert high - low >= report.MIN_Y_SPAN - 1e-12
            dashed = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
            solid = [line for line in ax.get_lines() if line.get_linestyle() == "-"]
            assert dashed and solid
            assert min(line.get_zorder() for line in dashed) > max(line.get_zorder() for line in solid)


def test_formation_snapshot_times_in_the_title_not_beside_the_snapshots(tmp_path):
    run = run_with_a_landing(tmp_path)
    fig = rendered(run, report._plot_formation, (11, 6))
    assert all(not ax.texts for ax in fig.axes)
    assert "snapshots at t = 0.0, 5.0, 10.0, 15.0, 20.0 s" in fig.axes[0].get_title()
