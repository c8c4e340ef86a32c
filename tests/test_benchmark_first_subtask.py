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


def test_first_miss_names_the_waypoint_and_how_it_was_missed(bench):
    wps = [np.array([0.0, 0.0, 0.5]), np.array([0.0, -0.52, 0.35])]
    # reaches the first waypoint, then comes down 5 cm short of the second in y and 5 cm high
    tcp = np.array([[0.0, 0.0, 0.5], [0.0, -0.3, 0.45], [0.0, -0.47, 0.40], [0.0, -0.45, 0.42]])
    miss = bench.first_miss(tcp, wps, 0.02)
    assert miss["waypoint"] == 1 and miss["distance_mm"] == pytest.approx(70.7, abs=0.1)
    np.testing.assert_allclose(miss["offset_mm"], [0.0, 50.0, 50.0], atol=1e-6)
    assert bench.first_miss(np.vstack([tcp, [[0.0, -0.515, 0.355]]]), wps, 0.02) is None
    # the closest point is searched only after the waypoints before it were passed
    early = np.array([[0.0, -0.52, 0.35], [0.0, 0.0, 0.5], [0.0, -0.2, 0.5]])
    assert bench.first_miss(early, wps, 0.02)["distance_mm"] == pytest.approx(353.4, abs=0.1)  # not 0 at index 0


def test_per_task_counts_each_sentence_set_and_the_failures_offsets(bench):
    def run(ok, off):
        return {"policy_success": ok, "first_miss_20mm": None if ok else {"waypoint": 1, "offset_mm": off, "distance_mm": 1.0}}

    rows = [{"task": "open_drawer", "expert_success": True,
             "runs": {"held-out": run(False, [10.0, 20.0, 0.0]), "training": run(True, None)}},
            {"task": "open_drawer", "expert_success": True,
             "runs": {"held-out": run(False, [30.0, 40.0, 0.0]), "training": run(False, [0.0, 0.0, 0.0])}},
            {"task": "turn_on_led", "expert_success": True,
             "runs": {"held-out": run(True, None), "training": run(True, None)}}]
    t = bench.per_task(rows, ["held-out", "training"])
    assert t["open_drawer"]["success_held-out"] == 0 and t["open_drawer"]["success_training"] == 1
    assert t["open_drawer"]["failures_median_offset_mm"] == [20.0, 30.0, 0.0]
    assert t["open_drawer"]["failures_first_missed_waypoint"] == [1, 1]
    assert t["turn_on_led"] == {"n": 1, "expert_success": 1, "success_held-out": 1, "success_training": 1}


def test_both_sentence_sets_from_the_same_states_on_two_workers(tiny_policy, tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / "first.json"
    done = subprocess.run([sys.executable, str(BENCHMARKS / "desk_first_subtask.py"), "--policy", str(tiny_policy / "final"),
                           "--chains", "2", "--workers", "2", "--instructions", "held-out,training", "--plan-pace", "0.012",
                           "--step-budget", "12", "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert [row["chain"] for row in r["rows"]] == [0, 1] and r["chains"] == 2 and r["expert_success"] == 2
    for row in r["rows"]:
        assert set(row["runs"]) == {"held-out", "training"} and row["waypoints"] > 0
        assert all(run["steps"] <= 12 and run["plans"] >= 1 for run in row["runs"].values())
    assert set(r["success_by_instructions"]) == {"held-out", "training"}
    assert sum(t["n"] for t in r["per_task"].values()) == 2


def test_bad_instructions_are_one_line(tiny_policy, tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(BENCHMARKS / "desk_first_subtask.py"), "--policy", str(tiny_policy / "final"),
                           "--instructions", "held-out,unseen"], capture_output=True, text=True)
    assert done.returncode == 2 and "--instructions: a comma list of held-out and training" in done.stderr
    assert "Traceback" not in done.stderr


def test_not_a_policy_is_one_line(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(BENCHMARKS / "desk_first_subtask.py"), "--policy", str(tmp_path)],
                          capture_output=True, text=True)
    assert done.returncode == 1 and "holds no el3dd policy" in done.stderr and "Traceback" not in done.stderr
