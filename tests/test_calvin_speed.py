"""The calvin_env adapter renders only in observe: its observations equal calvin_env's own (CI installs
calvin_env from ../shared/calvin_env; skipped where it is absent)."""

import subprocess
import sys

import numpy as np
import pytest

calvin_env = pytest.importorskip("calvin_env")

from el3dd_core.evaluation.calvin_adapter import CalvinEvalEnv, calvin_action  # noqa: E402
from el3dd_core.evaluation.envs import EnvError  # noqa: E402
from el3dd_core.tasks.symbolic import TASK_NAMES, evaluation_chains, state_to_scene_obs  # noqa: E402

CAMERAS = ("static", "gripper")
PLAN = 19  # a policy observes once per plan of 19 poses


@pytest.fixture(scope="module")
def pair():
    """Two envs of one process: ``lazy`` is stepped by the adapter, ``ref`` by calvin_env's own reset/step."""
    lazy, ref = CalvinEvalEnv(), CalvinEvalEnv()
    yield lazy, ref
    lazy.close()
    ref.close()


def _start():
    state, _ = evaluation_chains(1)[0]
    return state_to_scene_obs(state, CalvinEvalEnv.spots)


def _press_the_button(env):
    """A scripted sequence of relative and absolute actions that presses the LED button (turn_on_led),
    then flails: both gripper states, contacts, a scene change the oracle must see."""
    e = env.env
    button = e.scene.buttons[0]
    at = np.array(e.p.getLinkState(button.uid, button.joint_index, physicsClientId=e.cid)[0])
    orn = CalvinEvalEnv.spots.neutral_robot_obs[3:6]
    return ([np.array([0, 0, -1, 0, 0, 0, -1.0])] * 5 + [(at + [0, 0, 0.08], orn, (-1.0,))] * 25
            + [(at + [0, 0, -0.02], orn, (-1.0,))] * 20 + [(at + [0, 0, 0.1], orn, (1.0,))] * 10
            + [np.array([0.5, -0.3, 0.2, 0.1, 0, -0.2, 1.0])] * 10)


def _assert_same(got, want, images):
    for key in ("robot_obs", "scene_obs"):
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    if images:
        for group in ("rgb_obs", "depth_obs"):
            assert list(got[group]) == list(want[group])
            for key in want[group]:
                assert got[group][key].dtype == want[group][key].dtype
                np.testing.assert_array_equal(got[group][key], want[group][key], err_msg=key)  # bit-identical
    else:
        assert got["rgb_obs"] == {} and got["depth_obs"] == {}


def test_lazy_observation_equals_calvin_envs_step(pair):
    lazy, ref = pair
    robot, scene = _start()
    lazy.reset(robot, scene)
    want = ref.env.reset(robot_obs=robot, scene_obs=scene)  # calvin_env's reset renders every camera
    _assert_same(lazy.observe(CAMERAS), want, images=True)
    start_lazy, start_ref = lazy.task_state(), ref.env.get_info()
    actions = _press_the_button(lazy)
    done = set()
    for i, action in enumerate(actions):
        lazy.step(action)
        want, _, _, info = ref.env.step(calvin_action(action))
        images = i % PLAN == PLAN - 1 or i == len(actions) - 1
        _assert_same(lazy.observe(CAMERAS if images else ()), want, images)
        decided = {t for t in TASK_NAMES if lazy.completed(start_lazy, t)}
        assert decided == ref.oracle.get_task_info_for_set(start_ref, info, set(TASK_NAMES)), i
        done |= decided
    assert done == {"turn_on_led"}  # the oracle said yes as well as no, alike in both


def test_reset_and_step_render_nothing(pair, monkeypatch):
    lazy, _ = pair
    rendered = []
    for cam in lazy.env.cameras:
        monkeypatch.setattr(cam, "render", lambda cam=cam, real=cam.render: rendered.append(cam.name) or real())
    monkeypatch.setattr(lazy.env, "get_obs", lambda: pytest.fail("calvin_env's get_obs renders every camera"))
    lazy.reset(*_start())
    for _ in range(3):
        lazy.step(np.array([0, 0, -1, 0, 0, 0, 1.0]))
    assert lazy.observe(())["robot_obs"].shape == (15,) and rendered == []
    obs = lazy.observe(("gripper",))
    assert rendered == ["gripper"] and list(obs["rgb_obs"]) == ["rgb_gripper"] and list(obs["depth_obs"]) == ["depth_gripper"]
    with pytest.raises(EnvError, match="no camera 'tactile'"):
        lazy.observe(("static", "tactile"))


PRISTINE = """
import sys, numpy as np
import calvin_env.robot.robot as r
import el3dd_core.evaluation.calvin_adapter as a
a._add_base_cylinder = r.Robot.add_base_cylinder  # calvin_env's own, in the process's only client
from el3dd_core.tasks.symbolic import evaluation_chains, state_to_scene_obs
env = a.CalvinEvalEnv()
assert env.env.cid == 0
robot, scene = state_to_scene_obs(evaluation_chains(1)[0][0], a.CalvinEvalEnv.spots)
obs = env.env.reset(robot_obs=robot, scene_obs=scene)
np.savez(sys.argv[1], **obs["rgb_obs"], **obs["depth_obs"])
env.close()
"""


def test_images_equal_calvin_envs_alone_in_its_process(pair, tmp_path):
    """calvin_env puts the robot's pedestal into pybullet client 0; alone in a process (CALVIN's evaluation)
    that is its own. Here several envs share the process: each renders what calvin_env alone renders.
    (Fresh envs: after earlier steps, a reset's settling step leaves the blocks up to ~2.5e-3 rad elsewhere
    than in a fresh env, in calvin_env's own reset as in the adapter's.)"""
    out = tmp_path / "pristine.npz"
    subprocess.run([sys.executable, "-c", PRISTINE, str(out)], check=True, capture_output=True, timeout=300)
    want = np.load(out)
    robot, scene = _start()
    fresh = [CalvinEvalEnv(), CalvinEvalEnv()]
    try:
        assert any(e.env.cid != 0 for e in fresh)  # at least one is not pybullet's client 0
        for env in fresh:
            env.reset(robot, scene)
            obs = env.observe(CAMERAS)
            for key in want.files:
                got = obs["rgb_obs" if key.startswith("rgb") else "depth_obs"][key]
                np.testing.assert_array_equal(got, want[key], err_msg=key)
    finally:
        for env in fresh:
            env.close()
