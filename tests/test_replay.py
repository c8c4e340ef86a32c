"""Perfect-plan replay: the training targets, executed as a policy's plans, must solve their tasks."""

import json

import h5py
import numpy as np
import pytest

from el3dd_core.evaluation.envs import DeskEvalEnv
from el3dd_core.evaluation.replay import replay_segment


@pytest.fixture(scope="module")
def env():
    e = DeskEvalEnv()
    yield e
    e.close()


def test_the_datasets_own_targets_solve_their_subtasks(desk_h5, env):
    """Regression: state targets stop one lagged step short of success (the drawer pulled 10 cm of
    the 12 the oracle asks), so a policy that predicted them perfectly still failed; preprocess
    now resamples the commanded actions, and a perfect replay of them solves every segment."""
    meta = json.loads((desk_h5 / "meta.json").read_text())
    assert meta["targets"] == "actions"
    results = [replay_segment(env, desk_h5 / f) for f in meta["files"]]
    assert results and all(r["success"] for r in results), results
    # one pose per env step, 19 per keypose interval, as PolicyAgent executes a plan
    assert all(r["steps"] % 19 == 0 for r in results)


def test_state_targets_fall_short_where_action_targets_succeed(desk_h5, env):
    meta = json.loads((desk_h5 / "meta.json").read_text())
    states = [replay_segment(env, desk_h5 / f, "states")["success"] for f in meta["files"]]
    actions = [replay_segment(env, desk_h5 / f, "actions")["success"] for f in meta["files"]]
    assert sum(actions) > sum(states), (states, actions)


def test_replay_rejects_unknown_options(desk_h5, env):
    f = desk_h5 / json.loads((desk_h5 / "meta.json").read_text())["files"][0]
    with pytest.raises(ValueError, match="source must be"):
        replay_segment(env, f, "commands")
    with pytest.raises(ValueError, match="anchor must be"):
        replay_segment(env, f, anchor="nowhere")


def test_plans_that_stop_short_fail_and_the_length_of_short_is_checked(desk_h5, env):
    f = desk_h5 / json.loads((desk_h5 / "meta.json").read_text())["files"][0]
    assert replay_segment(env, f, shortfall=0.0)["success"]
    assert not replay_segment(env, f, shortfall=0.3)["success"]
    # 30 cm short of every keypose, each plan from where the arm is: no interval of a desk subtask is
    # that long, so the hand holds where it is (and only sags a little), far from where it went
    assert not replay_segment(env, f, anchor="actual", shortfall=0.3)["success"]
    with h5py.File(f, "r") as h:
        start, end = h["robot_obs"][0][:3], h["robot_obs"][-1][:3]
    now = env.observe(())["robot_obs"][:3]
    assert np.linalg.norm(now - start) < 0.05 < np.linalg.norm(end - start)
    with pytest.raises(ValueError, match="shortfall must be >= 0"):
        replay_segment(env, f, shortfall=-0.01)

