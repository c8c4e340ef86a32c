"""benchmarks/desk_handover.py: each task from the state the expert's set-up leaves, for the policy and the expert."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its siblings
    return importlib.import_module("desk_handover")


def test_trials_are_drawn_once_and_set_up_where_the_task_needs_it(bench):
    jobs = bench.plan_trials(["stack_block", "open_drawer"], 3, seed=0)
    assert [(j["task"], j["trial"]) for j in jobs] == [("stack_block", t) for t in range(3)] + [("open_drawer", t) for t in range(3)]
    assert all(len(j["prefix"]) == 1 and j["prefix"][0].startswith("lift_") and j["prefix"][0].endswith("_block_table")
               for j in jobs[:3])
    assert all(j["prefix"] == [] for j in jobs[3:])
    assert jobs == bench.plan_trials(["stack_block", "open_drawer"], 3, seed=0)
    assert jobs != bench.plan_trials(["stack_block", "open_drawer"], 3, seed=1)
    # the same draws as desk_expert.py's trials of the same task index and seed
    import numpy as np

    rng = np.random.default_rng([0, 0])
    robot_obs, scene_obs, prefix = bench.start_state("stack_block", rng)
    assert jobs[0]["prefix"] == prefix and np.allclose(jobs[0]["scene_obs"], scene_obs)


def test_a_set_up_task_is_handed_over_in_the_same_state_twice(tiny_policy, tmp_path):
    out = tmp_path / "handover.json"
    done = subprocess.run([sys.executable, str(BENCHMARKS / "desk_handover.py"), "--policy", str(tiny_policy / "final"),
                           "--tasks", "stack_block,turn_on_led", "--trials", "1", "--workers", "2", "--plan-pace", "0.012",
                           "--step-budget", "12", "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    r = json.loads(out.read_text())
    assert [(row["task"], row["trial"]) for row in r["rows"]] == [("stack_block", 0), ("turn_on_led", 0)]
    assert r["trials"] == 2 and r["expert_success"] == 2  # the expert stacks the block its own lift picked up
    for row in r["rows"]:
        assert row["setup_failed"] is False and row["handover_mm"] == 0.0 and row["waypoints"] > 0
        run = row["runs"]["held-out"]
        assert run["steps"] <= 12 and run["plans"] >= 1
    assert r["per_task"]["stack_block"]["n"] == 1 and r["per_task"]["stack_block"]["setup_failed"] == 0


def test_an_unknown_task_is_one_line(tiny_policy):
    done = subprocess.run([sys.executable, str(BENCHMARKS / "desk_handover.py"), "--policy", str(tiny_policy / "final"),
                           "--tasks", "stack_block,juggle"], capture_output=True, text=True)
    assert done.returncode == 2 and "'juggle' is not a task" in done.stderr and "Traceback" not in done.stderr
