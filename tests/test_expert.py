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
