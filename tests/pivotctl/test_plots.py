"""pivotctl.plots: pooling sweep cells over parts, and a grid of error-against-target panels."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from pivotctl.plots import error_grid, pooled_over_parts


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
