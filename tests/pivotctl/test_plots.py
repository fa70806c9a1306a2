"""pivotctl.plots: pooling sweep cells over parts, error-against-target panels (their legends and colours),
and training runs' reward and evaluation-success curves."""

import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from typer.testing import CliRunner

from pivotctl import runs
from pivotctl.cli import app
from pivotctl.commands.plot import figure_name
from pivotctl.plots import (
    error_grid,
    error_rows,
    error_vs_target,
    errors_by_part,
    errors_by_policy,
    pooled_over_parts,
    reward_curves,
    run_label,
    series_label,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def cell(backend, part, target, errors, successes, drops):
    errors = np.asarray(errors, dtype=float)
    return {"backend": backend, "part": part, "target": target, "runs": len(errors),
            "success_rate": float(np.mean(successes)), "drop_rate": float(np.mean(drops)),
            "error_mean": float(errors.mean()), "error_std": float(errors.std())}


def test_pooled_cells_hold_the_statistics_of_all_their_runs():
    runs = {"1": [0.5, -1.0, 2.0], "2": [8.0], "3": [-3.0, 0.2]}
    cells = [cell("mujoco", "1", 10.0, runs["1"], [1, 1, 0], [0, 0, 0]),
             cell("mujoco", "2", 10.0, runs["2"], [0], [1]),
             cell("mujoco", "3", 10.0, runs["3"], [0, 1], [1, 0])]
    (pooled,) = pooled_over_parts(cells)
    every = np.concatenate(list(runs.values()))
    assert pooled["backend"] == "mujoco" and pooled["target"] == 10.0 and pooled["parts"] == ["1", "2", "3"]
    assert pooled["runs"] == 6
    assert pooled["error_mean"] == pytest.approx(every.mean())
    assert pooled["error_std"] == pytest.approx(every.std())
    assert pooled["success_rate"] == pytest.approx(3 / 6) and pooled["drop_rate"] == pytest.approx(2 / 6)


def test_cells_pool_per_backend_and_target_in_the_order_first_seen():
    cells = [cell(b, p, t, [t / 10 + i], [1], [0]) for i, (b, p, t) in enumerate(
        [("mujoco", "1", -20.0), ("mujoco", "1", 20.0), ("pybullet", "1", -20.0),
         ("mujoco", "2", -20.0), ("mujoco", "2", 20.0), ("pybullet", "2", -20.0)])]
    pooled = pooled_over_parts(cells)
    assert [(c["backend"], c["target"], c["runs"]) for c in pooled] == [
        ("mujoco", -20.0, 2), ("mujoco", 20.0, 2), ("pybullet", -20.0, 2)]
    assert pooled[0]["error_mean"] == pytest.approx((-2 + 1) / 2)
    assert pooled[0]["error_std"] == pytest.approx(1.5)


def test_a_single_cell_pools_to_itself():
    one = cell("pybullet", "3", 35.0, [1.0, 1.0, 1.0], [1, 1, 1], [0, 0, 0])
    (pooled,) = pooled_over_parts([one])
    assert pooled["error_std"] == 0.0 and pooled["error_mean"] == 1.0 and pooled["success_rate"] == 1.0


def test_error_grid_fills_rows_of_panels(tmp_path):
    series = {"a": [cell("mujoco", "1", t, [t / 20, 0.0], [1, 0], [0, 1]) for t in (-20.0, 0.0, 20.0)]}
    panels = {f"panel {i}": series for i in range(5)}
    grid = error_grid(panels, tmp_path / "grid.png", "five panels", columns=2)
    one = error_grid({"only": series}, tmp_path / "one.png", "one panel", columns=4)
    height, width = plt.imread(grid).shape[:2]
    assert (height, width) == (3 * plt.imread(one).shape[0], 2 * plt.imread(one).shape[1])  # 3 rows of 2; 1 of 1
    with pytest.raises(ValueError):
        error_grid({}, tmp_path / "none.png", "no panels")


@pytest.fixture
def figures(monkeypatch):
    """The figures the plot functions close after saving, kept open to be read back."""
    close = plt.close
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    yield kept
    for fig in kept:
        close(fig)


def legend_texts(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_legends_give_each_series_its_runs_per_cell_and_success_rate(tmp_path, figures):
    report = {"cells": [cell("mujoco", "1", t, [0.0] * 10, [1] * 10, [0] * 10) for t in (-20.0, 20.0)]
              + [cell("mujoco", "2", -20.0, [1.0] * 4, [1, 1, 1, 0], [0] * 4),
                 cell("mujoco", "2", 20.0, [1.0] * 4, [0, 0, 0, 0], [1] * 4)]}
    error_vs_target(errors_by_part(report), tmp_path / "parts.png", "parts")
    error_rows({"a": errors_by_part(report)}, tmp_path / "rows.png", "rows")
    error_vs_target(errors_by_policy([report], ["policy"], "2"), tmp_path / "policy.png", "policy")
    (parts,), (rows,), (policy,) = (fig.axes for fig in figures)
    expected = ["part 1 (10 runs/cell, 100% success)", "part 2 (4 runs/cell, 38% success)"]  # 3 of 8 runs
    assert set(expected) <= set(legend_texts(parts)) and set(expected) <= set(legend_texts(rows))
    assert "policy (4 runs/cell, 38% success)" in legend_texts(policy)


def test_series_success_weighs_cells_by_their_runs_and_never_rounds_to_all_or_none():
    cells = [cell("mujoco", "1", -20.0, [0.0] * 10, [1] * 10, [0] * 10),
             cell("mujoco", "1", 20.0, [0.0] * 30, [0] * 30, [0] * 30)]
    assert series_label("x", cells) == "x (10-30 runs/cell, 25% success)"
    many = [cell("mujoco", "1", 0.0, [0.0] * 1000, [1] * 999 + [0], [0] * 1000)]
    assert series_label("x", many) == "x (1000 runs/cell, >99% success)"
    few = [cell("mujoco", "1", 0.0, [0.0] * 1000, [1] + [0] * 999, [0] * 1000)]
    assert series_label("x", few) == "x (1000 runs/cell, <1% success)"


def test_no_series_shares_the_colour_of_the_drop_markers_or_the_success_zone(tmp_path, figures):
    report = {"cells": [cell("pybullet", str(p), t, [0.5, -0.5], [1, 0], [0, 1]) for p in range(1, 11)
                        for t in (-20.0, 20.0)]}  # more series than colours: the cycle wraps
    error_vs_target(errors_by_part(report), tmp_path / "parts.png", "ten parts with drops")
    (ax,) = figures[0].axes
    series = {to_rgb(container.lines[0].get_color()) for container in ax.containers}
    (drops,) = [c for c in ax.collections if c.get_label() == "runs with drops"]
    (zone,) = [c for c in ax.collections if c.get_label() == "success zone"]
    assert len(ax.containers) == 10 and len(series) > 4
    assert {tuple(rgba[:3]) for rgba in drops.get_edgecolor()}.isdisjoint(series)
    assert {tuple(rgba[:3]) for rgba in zone.get_facecolor()}.isdisjoint(series)


def fake_run(folder, eval_rows=None, env=None, config=None):
    """A run folder with a run file, an episode log and, given ``eval_rows`` (step, success), an evaluation log."""
    folder.mkdir()
    data = {"format": runs.FORMAT, "env": {"actuator": "position", "part": "1", "scene": {}} | (env or {}),
            "config": config or {}}
    (folder / runs.RUN_FILE).write_text(json.dumps(data))
    steps = np.arange(1, 201) * 50
    (folder / runs.EPISODES).write_text("step,return\n" + "".join(f"{s},{-s / 100}\n" for s in steps))
    if eval_rows is not None:
        (folder / runs.EVALUATIONS).write_text("step,success_rate,drop_rate\n"
                                               + "".join(f"{s},{r},0.0\n" for s, r in eval_rows))
    return folder


def test_reward_curves_show_each_runs_evaluation_success_below_its_reward(tmp_path, figures):
    evaluated = fake_run(tmp_path / "evaluated", eval_rows=[(0, 0.25), (5000, 0.5), (10000, 1.0)])
    fresh = fake_run(tmp_path / "fresh")  # not evaluated yet
    reward_curves([fresh, evaluated], tmp_path / "fig2.png")
    reward_ax, success_ax = figures[0].axes
    assert reward_ax.get_shared_x_axes().joined(reward_ax, success_ax)
    assert success_ax.get_xlabel() == "env steps" and "success" in success_ax.get_ylabel()
    fresh_line, evaluated_line = reward_ax.get_lines()
    (success,) = success_ax.get_lines()
    assert list(success.get_xdata()) == [0, 5000, 10000] and list(success.get_ydata()) == [0.25, 0.5, 1.0]
    assert success.get_color() == evaluated_line.get_color() != fresh_line.get_color()
    assert [t.get_text() for t in figures[0].legends[0].get_texts()] == [run_label(fresh), run_label(evaluated)]


def unsmoothed_on_one_backend(run: dict) -> None:
    run["config"]["train_backends"], run["env"]["smoothing"] = ["mujoco"], None


def nominal_on_one_backend_and_part(run: dict) -> None:
    del run["env"]["scene"]["randomize"]
    run["config"]["train_backends"], run["config"]["eval_parts"] = ["mujoco"], ["1"]


@pytest.mark.parametrize(("example", "change", "folder", "label"), [
    ("policy-position-part1", None, "policy-position-part1", "policy-position-part1 (position, part 1)"),
    ("policy-deploy", None, "policy-deploy", "policy-deploy (position, part 1, eval on parts 1, 2, 3, mujoco+pybullet, "
                                             "randomized, ruckig smoothing)"),
    ("policy-deploy", unsmoothed_on_one_backend, "randomized",
     "randomized (position, part 1, eval on parts 1, 2, 3, randomized)"),
    ("policy-deploy", nominal_on_one_backend_and_part, "smoothed", "smoothed (position, part 1, ruckig smoothing)"),
])
def test_run_labels_name_what_shapes_the_run(tmp_path, example, change, folder, label):
    """The shipped examples' run files, and the deploy example's with some of what shapes it taken away."""
    run = json.loads((EXAMPLES / example / runs.RUN_FILE).read_text())
    if change is not None:
        change(run)
    (tmp_path / folder).mkdir()
    (tmp_path / folder / runs.RUN_FILE).write_text(json.dumps(run))
    assert run_label(tmp_path / folder) == label


def test_a_randomize_table_at_its_nominal_values_is_not_randomized(tmp_path):
    nominal = fake_run(tmp_path / "nominal", env={"actuator": "torque", "part": "2",
                                                  "scene": {"randomize": {"part_mass": [1.0, 1.0], "latency_max": 0}}},
                       config={"eval_parts": ["3"]})
    assert run_label(nominal) == "nominal (torque, part 2, eval on part 3)"
    drawn = fake_run(tmp_path / "drawn", env={"scene": {"randomize": {"latency_max": 1}}}, config={"eval_parts": ["1"]})
    assert run_label(drawn) == "drawn (position, part 1, randomized)"


def test_no_legend_covers_a_panel_its_axis_labels_or_leaves_the_figure(tmp_path, figures):
    report = {"cells": [cell(b, p, t, [t / 10, -t / 20], [1, 0], [0, t > 0]) for b in ("mujoco", "pybullet")
                        for p in ("1", "2", "3") for t in (-40.0, -20.0, 0.0, 20.0, 40.0)]}
    by_part = errors_by_part(report)
    error_vs_target(by_part, tmp_path / "parts.png", "a panel per backend")
    error_vs_target(errors_by_policy([report, report], ["evals/a-policy-with-a-long-name on the held-out cell", "b"],
                                     "1"), tmp_path / "policies.png", "long labels")
    error_rows({"a": by_part, "b": {"mujoco": by_part["mujoco"]}}, tmp_path / "rows.png", "rows")
    error_grid(by_part | {"third": by_part["mujoco"]}, tmp_path / "grid.png", "a grid", columns=2)
    reward_curves([fake_run(tmp_path / "a"), fake_run(tmp_path / "b", eval_rows=[(0, 0.0), (10000, 1.0)])],
                  tmp_path / "fig2.png")
    assert len(figures) == 5
    for fig in figures:
        renderer = fig.canvas.get_renderer()
        shown = [ax for ax in fig.axes if ax.get_visible()]
        taken = [box for ax in shown for box in (ax.get_window_extent(renderer), ax.xaxis.get_tightbbox(renderer),
                                                 ax.yaxis.get_tightbbox(renderer), ax.title.get_window_extent(renderer))
                 if box is not None]
        legends = [*fig.legends, *(ax.get_legend() for ax in shown if ax.get_legend())]
        assert len(legends) in (1, len(shown))  # the figure's own (Fig. 2), or one per panel
        for legend in legends:
            box = legend.get_window_extent(renderer)
            assert not any(box.overlaps(other) for other in taken), fig.texts[0].get_text() if fig.texts else "fig. 2"
            assert fig.bbox.x0 <= box.x0 and box.x1 <= fig.bbox.x1 and fig.bbox.y0 <= box.y0 and box.y1 <= fig.bbox.y1


def test_a_long_series_label_wraps_at_its_spaces_its_runs_and_success_on_a_line_of_their_own():
    cells = [cell("mujoco", "1", 0.0, [0.0] * 4, [1, 1, 1, 0], [0] * 4)]
    assert series_label("policy", cells, 40) == series_label("policy", cells) == "policy (4 runs/cell, 75% success)"
    label = "evals/randomized told the nominal part of the cell"
    *words, stats = series_label(label, cells, 40).splitlines()
    assert stats == "(4 runs/cell, 75% success)" and " ".join(words) == label and max(map(len, words)) <= 40
    path = "evals/" + "x" * 50
    assert series_label(path, cells, 40) == f"{path}\n{stats}"  # a path is never cut


def test_plots_own_figure_in_an_eval_folder_is_named_for_its_part_never_evals():
    names = {figure_name(part) for part in ("1", "2", "all", "a/b", "..")}
    assert names == {"error_vs_target-part1.png", "error_vs_target-part2.png", "error_vs_target-all-parts.png",
                     "error_vs_target-parta_b.png", "error_vs_target-part...png"}
    assert "error_vs_target.png" not in names


def test_plot_says_a_source_does_not_exist_or_is_not_a_folder(tmp_path):
    (tmp_path / "results.json").write_text("{}")
    for source, message in ((tmp_path / "nothere", "does not exist"),
                            (tmp_path / "results.json", "is not a folder: give a run folder or an eval --out folder")):
        result = CliRunner().invoke(app, ["plot", str(source)])
        assert result.exit_code == 2 and result.stderr == f"pivotctl: error: {source} {message}\n"
