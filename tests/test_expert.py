"""The scripted expert solves a sample of tasks through the same step() a policy uses."""

import pytest

from el3dd_core.sim import layout as L
from el3dd_core.sim.expert import Expert
from el3dd_core.tasks.symbolic import initial_states, next_states, state_to_scene_obs

SAMPLE = ["open_drawer", "move_slider_left", "turn_on_led", "turn_on_lightbulb", "lift_red_block_table",
          "push_blue_block_left", "rotate_red_block_right"]


@pytest.mark.parametrize("task", SAMPLE)
def test_expert_solves(desk, task):
    state = next(s for s in initial_states() if len(next_states(s, task)) == 1)
    desk.reset(*state_to_scene_obs(state, L.DESK_SPOTS))
    ok, steps = Expert(desk).run(task, max_steps=360)
    assert ok, f"expert failed {task} after {steps} steps"


def test_expert_chains_lift_then_place(desk):
    state = next(s for s in initial_states() if s["drawer"] == "open" and s["red_block"] == "table")
    desk.reset(*state_to_scene_obs(state, L.DESK_SPOTS))
    expert = Expert(desk)
    assert expert.run("lift_red_block_table")[0]
    assert expert.run("place_in_drawer")[0]


@pytest.mark.parametrize("task", ["open_drawer", "lift_red_block_table"])
def test_expert_recovers_from_a_missed_grasp(desk, task):
    """collect --recoveries: a grasp missed by 2-5 cm closes on nothing (or on an edge), then the recovery does the task."""
    import numpy as np

    from el3dd_core.tasks.oracle import completed_tasks

    state = next(s for s in initial_states() if len(next_states(s, task)) == 1)
    desk.reset(*state_to_scene_obs(state, L.DESK_SPOTS))
    start = desk.snapshot()
    expert = Expert(desk)
    offset = expert.miss_offset(task, np.random.default_rng(0))  # a miss clear of the handle or block
    assert 0.02 <= np.linalg.norm(offset) <= 0.05
    grasp = expert.grasp_target(task)[0]
    for action in expert.missed_grasp(task, offset):
        desk.step(action)
    snap = desk.snapshot()
    assert task not in completed_tasks(start, snap, [task])
    assert desk.robot_obs()[6] < 0.01 and desk.robot_obs()[14] == -1  # closed, nothing between the fingers
    assert np.linalg.norm(desk.robot_obs()[:2] - grasp[:2] - offset) < 0.01
    for steps, action in enumerate(expert.recover(task)):
        desk.step(action)
        if task in completed_tasks(start, desk.snapshot(), [task]):
            break
    else:
        raise AssertionError(f"the expert did not recover {task}")
    assert steps < 300
    assert expert.miss_offset("push_blue_block_left", np.random.default_rng(0)) is None
    knob_misses = [expert.miss_offset("open_drawer", np.random.default_rng(i)) for i in range(50)]
    assert all(m[1] <= 0 for m in knob_misses)  # never into the furniture


def _blocks_on_the_floor(task):
    """A state the chain planner allows ``task`` in, with every block then knocked to the floor (on calvin_env a
    block pushed off the table made collect crash)."""
    state = next(s for s in initial_states() if len(next_states(s, task)) >= 1)
    robot_obs, scene_obs = state_to_scene_obs(state, L.DESK_SPOTS)
    for i in range(3):
        scene_obs[6 + 6 * i + 2] = 0.02
    return robot_obs, scene_obs


def test_the_expert_gives_up_when_the_scene_no_longer_allows_the_task(desk):
    from el3dd_core.sim.expert import ExpertGaveUp

    desk.reset(*_blocks_on_the_floor("push_into_drawer"))
    with pytest.raises(ExpertGaveUp, match="no block rests on the table"):
        list(Expert(desk).actions("push_into_drawer"))


def test_an_evaluated_expert_that_gives_up_holds_still_and_fails_the_subtask():
    import numpy as np

    from el3dd_core.evaluation.agents import ExpertAgent
    from el3dd_core.evaluation.envs import DeskEvalEnv

    env = DeskEvalEnv()
    try:
        env.reset(*_blocks_on_the_floor("push_into_drawer"))
        agent = ExpertAgent(env)
        agent.reset("push_into_drawer", "push the block into the drawer", 0)
        actions = [agent.act(lambda *_: {}) for _ in range(40)]  # leaving upwards, then giving up: no error
        assert next(agent.actions, None) is None  # the script has ended: it gave up within those steps
        assert all(np.allclose(a[0], actions[-1][0]) for a in actions[-5:])
    finally:
        env.close()


def test_collect_ends_a_subtask_the_expert_gives_up_on():
    from el3dd_core.data.collect import _until_given_up
    from el3dd_core.sim.expert import ExpertGaveUp

    def script():
        yield 1
        yield 2
        raise ExpertGaveUp("no block rests on the table")

    assert list(_until_given_up(script())) == [1, 2]
