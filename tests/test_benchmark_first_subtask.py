"""The closed-loop diagnosis of benchmarks/desk_first_subtask.py: waypoints, order and units."""

import importlib
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its sibling ``report``
    return importlib.import_module("desk_first_subtask")


def test_waypoints_are_the_held_targets_each_counted_once(bench):
    a, b = [0.0, 0.0, 0.5], [0.1, 0.0, 0.5]
    moving = [[0.02 * i, 0.0, 0.5] for i in range(1, 5)]
    actions = np.array([a, a, a, *moving, b, b, b, b] + [[*b[:2], 0.4]] * 2)
    actions = np.concatenate([actions, np.ones((len(actions), 4))], 1)
    wps = bench.waypoints(actions)
    np.testing.assert_allclose(np.array(wps), [a, b, [0.1, 0.0, 0.4]])


def test_waypoints_are_reached_in_order_only(bench):
    wps = [np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])]
    back_then_forth = np.array([[1.0, 0, 0], [0.5, 0, 0], [0.005, 0, 0], [0.5, 0, 0]])
    assert bench.reached_in_order(back_then_forth, wps, 0.01) == 1  # the second one came before the first
    assert bench.reached_in_order(np.vstack([back_then_forth, [[0.995, 0, 0]]]), wps, 0.01) == 2


def test_summary_compares_millimetres_with_millimetres(bench):
    rows = [{"first_waypoint_min_mm": d, "first_plan_mm": 100.0, "expert_first_waypoint_mm": 200.0,
             "policy_success": False, "expert_success": True} for d in (5.0, 15.0, 35.0, 80.0)]
    s = bench.summarize(rows)
    assert s["first_waypoint_within"] == {"10mm": 0.25, "20mm": 0.5, "40mm": 0.75}
    assert s["median_first_waypoint_min_mm"] == 25.0 and s["chains"] == 4 and s["expert_success"] == 4
