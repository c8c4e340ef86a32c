"""The calvin_env adapter, against a real calvin_env install (CI installs it from ../shared/calvin_env; skipped where it is absent)."""

import numpy as np
import pytest

calvin_env = pytest.importorskip("calvin_env")

from el3dd_core.evaluation.calvin_adapter import CalvinEvalEnv, _load_config, require_calvin_env  # noqa: E402
from el3dd_core.evaluation.envs import EnvError  # noqa: E402
from el3dd_core.tasks.symbolic import evaluation_chains, state_to_scene_obs  # noqa: E402


@pytest.fixture(scope="module")
def calvin():
    env = CalvinEvalEnv()
    yield env
    env.close()


def test_observe_renders_only_what_is_asked(calvin):
    state, _ = evaluation_chains(1)[0]
    calvin.reset(*state_to_scene_obs(state, calvin.spots))
    assert calvin.observe(())["rgb_obs"] == {}
    obs = calvin.observe(("static", "gripper"))
    assert obs["rgb_obs"]["rgb_static"].shape == (200, 200, 3) and obs["depth_obs"]["depth_gripper"].shape == (84, 84)
    assert np.allclose(obs["robot_obs"][:3], calvin.spots.neutral_robot_obs[:3], atol=1e-3)


def test_calvins_own_oracle_judges(calvin):
    state, _ = evaluation_chains(1)[0]
    robot, scene = state_to_scene_obs(dict(state, drawer="closed"), calvin.spots)
    calvin.reset(robot, scene)
    start = calvin.task_state()
    assert not calvin.completed(start, "open_drawer")
    scene[1] = 0.22
    calvin.reset(robot, scene)
    assert calvin.completed(start, "open_drawer") and not calvin.completed(start, "close_drawer")


def test_steps_absolute_and_relative_actions(calvin):
    state, _ = evaluation_chains(1)[0]
    calvin.reset(*state_to_scene_obs(state, calvin.spots))
    start = calvin.observe()["robot_obs"][:3].copy()
    for _ in range(20):
        calvin.step(np.array([0, 0, -1, 0, 0, 0, 1.0]))
    assert calvin.observe()["robot_obs"][2] < start[2] - 0.05
    target = start + [0.05, 0, 0]
    for _ in range(30):
        calvin.step((target, calvin.spots.neutral_robot_obs[3:6], (1.0,)))
    assert np.linalg.norm(calvin.observe()["robot_obs"][:3] - target) < 0.02


def test_merged_config_file_is_accepted(tmp_path):
    from omegaconf import OmegaConf

    root = require_calvin_env()
    split = tmp_path / "validation"
    (split / ".hydra").mkdir(parents=True)
    OmegaConf.save(_load_config(None, root), split / ".hydra" / "merged_config.yaml")
    assert "env" in _load_config(str(tmp_path), root)
    (split / ".hydra" / "merged_config.yaml").write_text("just: text\n")
    with pytest.raises(EnvError, match="not a CALVIN dataset config"):
        _load_config(str(split), root)
    with pytest.raises(EnvError, match="no .hydra/merged_config.yaml"):
        _load_config(str(tmp_path / "nowhere"), root)


def test_random_chains_through_the_runner(tmp_path):
    from el3dd_core.evaluation.runner import EvalConfig, evaluate

    s = evaluate(EvalConfig(policy="random", env="calvin", chains=2, step_budget=30), tmp_path)
    assert s["chains"] == 2 and s["errors"] == 0 and s["env_steps"] >= 60


def test_desk_policy_runs_on_calvin(tiny_policy, tmp_path):
    from el3dd_core.evaluation.runner import EvalConfig, evaluate

    s = evaluate(EvalConfig(policy=str(tiny_policy), env="calvin", chains=1, step_budget=25, inference_steps=2), tmp_path)
    assert s["errors"] == 0 and s["env_steps"] == 25
