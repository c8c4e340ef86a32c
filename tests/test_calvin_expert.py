"""The scripted expert and ``el3dd collect`` on calvin_env (CI installs it from ../shared/calvin_env; skipped
where it is absent): the geometry it uses is calvin_env's, it solves the tasks by calvin_env's own oracle, and
collect writes CALVIN's layout from it."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

calvin_env = pytest.importorskip("calvin_env")

from el3dd_core.evaluation.calvin_adapter import CalvinEvalEnv  # noqa: E402
from el3dd_core.evaluation.calvin_world import CALVIN_D  # noqa: E402
from el3dd_core.tasks.symbolic import evaluation_chains, state_to_scene_obs  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from expert_tasks import run_task, trial  # noqa: E402


@pytest.fixture(scope="module")
def calvin():
    env = CalvinEvalEnv()
    state, _ = evaluation_chains(1)[0]
    env.reset(*state_to_scene_obs(state, env.spots))
    yield env
    env.close()


def _first_hit(world, start, end, link):
    import pybullet as p

    hit = p.rayTest(start, end, physicsClientId=world.client)[0]
    assert hit[0] == world.bodies.table and hit[1] == world.bodies.links[link], f"the ray from {start} missed {link}"
    return np.asarray(hit[3])


def test_the_handles_sit_on_calvin_envs_meshes(calvin):
    """Each grasp point, re-measured with ray tests on the installed calvin_env: on (or just above) its bar."""
    world = calvin.expert_world()
    point = {link: world.link_pose(link)[0] + world.link_pose(link)[1] @ np.asarray(h.offset) for link, h in CALVIN_D.handles.items()}
    # The drawer's bar: its front face 1-2 cm before the grasp, its top within 1 cm of it.
    d = point["drawer_link"]
    front = _first_hit(world, [d[0], -0.6, d[2] - 0.02], [d[0], 0.4, d[2] - 0.02], "drawer_link")
    top = _first_hit(world, [d[0], d[1], 0.45], [d[0], d[1], 0.30], "drawer_link")
    assert 0.005 < d[1] - front[1] < 0.025 and -0.006 < d[2] - top[2] < 0.01
    # The door's slanted bar and the switch's bar: each is there, straight below the grasp point, within 2.5 cm.
    for link in ("slide_link", "switch_link"):
        q = point[link]
        below = _first_hit(world, [q[0], q[1], q[2] + 0.1], [q[0], q[1], q[2] - 0.1], link)
        assert abs(below[2] - q[2]) < 0.025, (link, below, q)
    # The button's top.
    b = np.asarray(CALVIN_D.button_top)
    top = _first_hit(world, [b[0], b[1], 0.6], [b[0], b[1], 0.4], "button_link")
    assert abs(top[2] + 0.018 - b[2]) < 0.004


@pytest.mark.parametrize("task", ["open_drawer", "move_slider_right", "turn_on_lightbulb", "turn_off_led",
                                  "lift_pink_block_slider", "place_in_slider", "push_into_drawer", "unstack_block"])
def test_the_expert_solves_tasks_by_calvins_oracle(calvin, task):
    """Trials of the expert-tasks benchmark, judged by calvin_env's own Tasks (set-ups included)."""
    from el3dd_core.tasks.symbolic import TASK_NAMES

    rng = np.random.default_rng([0, list(TASK_NAMES).index(task)])
    assert all(trial(calvin, task, rng) for _ in range(2)), task


def test_the_expert_agent_holds_its_last_pose_once_its_script_ends(calvin):
    from el3dd_core.evaluation.agents import ExpertAgent

    state, _ = evaluation_chains(1)[0]
    calvin.reset(*state_to_scene_obs(dict(state, drawer="closed"), calvin.spots))
    agent = ExpertAgent(calvin)
    agent.reset("open_drawer", "pull the handle to open the drawer", (0, 0, 0))
    actions = [agent.act(calvin.observe) for _ in range(400)]
    for a in actions:  # absolute actions throughout, the last repeated: calvin_env keeps no absolute target
        assert isinstance(a, tuple)
    assert actions[-1] is actions[-2]


def test_collect_on_calvin_writes_calvins_layout_and_resumes(tmp_path):
    from typer.testing import CliRunner

    from el3dd_cli.main import app
    from el3dd_core.data.safe_npy import load_pickled_object

    out = tmp_path / "c"
    args = ["collect", "--out", str(out), "--episodes", "1", "--chain-length", "1", "--seed", "2", "--env", "calvin"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    manifest = json.loads((out / "collect.json").read_text())
    assert manifest["env"] == "calvin" and manifest["instructions"] == "calvin"
    ranges = np.load(out / "ep_start_end_ids.npy")
    assert ranges.shape == (1, 2)
    frame = np.load(out / f"episode_{ranges[0, 0]:07d}.npz")
    assert frame["rgb_static"].shape == (200, 200, 3) and frame["rgb_gripper"].shape == (84, 84, 3)
    assert frame["scene_obs"].shape == (24,) and frame["robot_obs"].shape == (15,)
    assert list(load_pickled_object(out / "scene_info.npy")) == ["calvin_scene_D"]
    ann = load_pickled_object(out / "lang_annotations" / "auto_lang_ann.npy")
    assert len(ann["language"]["ann"]) == 1
    again = CliRunner().invoke(app, args)  # everything is done: nothing is redone
    assert again.exit_code == 0 and "1 episodes" in again.output
    desk = CliRunner().invoke(app, args[:-2])
    assert desk.exit_code == 1 and "collected on --env calvin" in desk.output


def test_evaluate_expert_on_calvin(tmp_path):
    from el3dd_core.evaluation.runner import EvalConfig, evaluate

    r = evaluate(EvalConfig(policy="expert", env="calvin", chains=2), tmp_path / "e")
    assert r["errors"] == 0 and r["success_rates"][0] == 1.0
