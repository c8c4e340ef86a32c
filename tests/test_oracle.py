"""Teleporting one joint, light or block fires exactly the intended task in the oracle."""

import numpy as np
import pytest

from el3dd_core.sim import layout as L
from el3dd_core.tasks.oracle import completed_tasks


def _scene(**changes):
    from el3dd_core.sim.desk_env import DeskEnv

    s = DeskEnv.default_scene_obs()
    for k, v in changes.items():
        s[int(k[1:])] = v
    return s


def _teleport(desk, start_scene, end_scene):
    desk.reset(scene_obs=start_scene)
    start = desk.snapshot()
    desk.reset(scene_obs=end_scene)
    return completed_tasks(start, desk.snapshot())


@pytest.mark.parametrize(
    "start,end,task",
    [
        ({"i0": 0.0}, {"i0": 0.2}, "move_slider_left"),
        ({"i0": 0.28}, {"i0": 0.05}, "move_slider_right"),
        ({"i1": 0.0}, {"i1": 0.2}, "open_drawer"),
        ({"i1": 0.22}, {"i1": 0.0}, "close_drawer"),
        ({"i3": 0.0, "i4": 0}, {"i3": 0.088, "i4": 1}, "turn_on_lightbulb"),
        ({"i3": 0.088, "i4": 1}, {"i3": 0.0, "i4": 0}, "turn_off_lightbulb"),
        ({"i5": 0}, {"i5": 1}, "turn_on_led"),
        ({"i5": 1}, {"i5": 0}, "turn_off_led"),
        ({}, {"i6": 0.05 + 0.12}, "push_red_block_right"),
        ({}, {"i12": 0.23 - 0.12}, "push_blue_block_left"),
        ({}, {"i11": np.pi / 2 + 1.3}, "rotate_red_block_left"),
        ({}, {"i17": np.pi / 2 - 1.3}, "rotate_blue_block_right"),
    ],
)
def test_teleport_fires_exactly_one_task(desk, start, end, task):
    assert _teleport(desk, _scene(**start), _scene(**{**start, **end})) == {task}


def test_nothing_changed_fires_nothing(desk):
    assert _teleport(desk, _scene(), _scene()) == set()


def test_small_moves_stay_below_thresholds(desk):
    assert _teleport(desk, _scene(i1=0.0, i0=0.0), _scene(i1=0.1, i0=0.1, i6=0.12)) == set()


def test_stack_and_unstack(desk):
    base = _scene()
    stacked = base.copy()
    stacked[12:15] = [0.05, -0.12, 0.50]  # blue on red
    assert _teleport(desk, base, stacked) == {"stack_block"}
    assert _teleport(desk, stacked, base) == {"unstack_block"}


def test_block_in_drawer_is_push_into_drawer(desk):
    start = _scene(i1=0.22)
    start[18:21] = L.DESK_SPOTS.block_slider_right  # the other two blocks must not be on the table
    start[12:15] = L.DESK_SPOTS.block_slider_left
    end = start.copy()
    end[6:9] = [L.DRAWER_ORIGIN[0], L.DRAWER_ORIGIN[1] - 0.22 - 0.05, 0.32]
    assert _teleport(desk, start, end) == {"push_into_drawer"}


def test_unknown_task_name_is_an_error(desk):
    desk.reset()
    s = desk.snapshot()
    with pytest.raises(ValueError, match="unknown task"):
        completed_tasks(s, s, ["open_the_fridge"])


def test_lift_requires_the_robot_to_hold_the_block(desk):
    start_scene = _scene()
    end_scene = start_scene.copy()
    end_scene[8] += 0.1  # floating without the robot: no lift
    assert not {t for t in _teleport(desk, start_scene, end_scene) if t.startswith("lift")}
