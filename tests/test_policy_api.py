"""``from el3dd_core import Policy``: a trained policy in a user's own loop, on the evaluation's code path."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from el3dd_core.evaluation.agents import AgentError, PolicyAgent, resolve_policy_path
from el3dd_core.evaluation.envs import DeskEvalEnv
from el3dd_core.tasks.symbolic import evaluation_chains, state_to_scene_obs

DOC = Path(__file__).resolve().parents[1] / "docs" / "policy.md"


def doc_example() -> str:
    """The python block that opens docs/policy.md's "Using a policy in your own loop"."""
    text = DOC.read_text()
    section = text[text.index("## Using a policy in your own loop"):]
    return re.search(r"```python\n(.*?)```", section, re.S)[1]


def test_importing_el3dd_core_does_not_import_torch():
    code = "import sys, el3dd_core; assert 'torch' not in sys.modules; from el3dd_core import Policy; print(Policy.__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "el3dd_core.policy.inference"


def test_the_docs_example_runs_on_the_desk(tiny_policy):
    from el3dd_core.sim.desk_env import DeskEnv

    code = doc_example()
    assert code.count("\n") == 6 and '"runs/el3dd"' in code and "range(360)" in code
    code = code.replace('"runs/el3dd"', repr(str(tiny_policy))).replace("range(360)", "range(21)")
    env = DeskEnv()
    try:
        ns = {"env": env}
        exec(code, ns)
        policy, obs = ns["policy"], ns["obs"]
        assert policy.plans == 2  # 19 poses a plan, one per step: plans at steps 0 and 19
        assert "snapshot" in ns["info"] and obs["rgb_obs"]["rgb_static"].shape == (200, 200, 3)
        xyz, euler, gripper = policy.select_action(obs)
        assert xyz.shape == (3,) and euler.shape == (3,) and gripper.shape == (1,) and gripper[0] in (-1.0, 1.0)
        np.testing.assert_allclose(xyz, policy.last_plan[2, :3])  # the third pose of the second plan
    finally:
        env.close()


def _start(env):
    state, _ = evaluation_chains(1)[0]
    env.reset(*state_to_scene_obs(state, env.spots))


def test_select_action_is_what_el3dd_evaluate_executes(tiny_policy):
    """A user's loop on observation dicts and the evaluation's agent (rendering only to plan) take the
    same actions from the same start and seed."""
    from el3dd_core import Policy

    steps = 12
    env = DeskEvalEnv()
    _start(env)
    agent = PolicyAgent(tiny_policy, env.cameras, inference_steps=2, replan_every=5)
    agent.reset("open_drawer", "open the drawer", (0, 0, 0))
    evaluated = []
    for _ in range(steps):
        evaluated.append(agent.act(env.observe))
        env.step(evaluated[-1])
    _start(env)
    policy = Policy.from_pretrained(tiny_policy, inference_steps=2, replan_every=5)
    policy.reset("open the drawer", seed=(0, 0, 0))
    for k in range(steps):
        action = policy.select_action(env.observe(("static", "gripper")))
        for a, b in zip(action, evaluated[k]):
            np.testing.assert_array_equal(a, b)
        env.step(action)
    env.close()
    assert policy.plans == agent.plans == 3  # steps 0, 5 and 10
    assert len(policy.history) == 1 and policy.pending  # the pose it last planned from; the rest of that plan
    policy.reset("close the drawer")
    assert policy.pending == [] and policy.history == [] and policy.instruction == "close the drawer"


def test_a_run_trained_with_an_ema_means_its_ema_weights(tiny_policy, tmp_path):
    from safetensors.torch import load_file, save_file

    from el3dd_core import Policy

    run = tmp_path / "run"
    shutil.copytree(tiny_policy, run)
    assert not (run / "final_ema").exists()
    assert Policy.from_pretrained(run).path == run / "final"
    shutil.copytree(run / "final", run / "final_ema")
    weights = load_file(str(run / "final_ema" / "model.safetensors"))
    name = next(k for k, v in weights.items() if v.is_floating_point())
    weights[name] = weights[name] + 1.0  # EMA weights that differ from the last ones
    save_file(weights, str(run / "final_ema" / "model.safetensors"))
    cfg = json.loads((run / "train_config.json").read_text())
    assert cfg["train"]["ema_decay"] == 0  # a final_ema the run did not write: not its weights
    assert Policy.from_pretrained(run).path == run / "final"
    cfg["train"]["ema_decay"] = 0.999
    (run / "train_config.json").write_text(json.dumps(cfg))
    policy = Policy.from_pretrained(run)
    assert policy.path == run / "final_ema" and resolve_policy_path(run) == run / "final_ema"
    assert policy.model.state_dict()[name].equal(weights[name])
    assert PolicyAgent(run, DeskEvalEnv.cameras).path == run / "final_ema"  # what el3dd evaluate RUN evaluates
    (run / "train_config.json").unlink()  # no run config: final_ema says the run kept an EMA
    assert Policy.from_pretrained(run).path == run / "final_ema"
    assert Policy.from_pretrained(run / "final").path == run / "final"  # a policy folder is itself


def test_bad_settings_and_observations_are_refused(tiny_policy):
    from el3dd_core import Policy
    from el3dd_core.policy.modeling import CheckpointError

    with pytest.raises(ValueError, match=r"^replan_every must be in 1\.\.19"):
        Policy.from_pretrained(tiny_policy, replan_every=20)
    with pytest.raises(AgentError, match=r"^--replan-every must be in 1\.\.19"):
        PolicyAgent(tiny_policy, DeskEvalEnv.cameras, replan_every=0)
    with pytest.raises(AgentError, match="^--plan-pace must be 'policy', None or a positive"):
        PolicyAgent(tiny_policy, DeskEvalEnv.cameras, plan_pace=0)
    with pytest.raises(AgentError, match="^--sampler ddim-zero draws one deterministic plan .*: --candidates must be 1"):
        PolicyAgent(tiny_policy, DeskEvalEnv.cameras, sampler="ddim-zero", candidates=2)
    with pytest.raises(CheckpointError, match="no such file"):
        Policy.from_pretrained(tiny_policy / "nowhere")
    policy = Policy.from_pretrained(tiny_policy)
    with pytest.raises(RuntimeError, match="reset"):
        policy.select_action({})
    policy.reset("open the drawer", seed=0)
    obs = {"rgb_obs": {"rgb_static": np.zeros((64, 64, 3), np.uint8), "rgb_gripper": np.zeros((84, 84, 3), np.uint8)},
           "depth_obs": {}, "robot_obs": np.zeros(15)}
    with pytest.raises(ValueError, match="trained on static images of 200x200, the simulator renders 64x64"):
        policy.select_action(obs)
    with pytest.raises(ValueError, match="lacks the gripper camera"):
        policy.select_action({**obs, "rgb_obs": {"rgb_static": np.zeros((200, 200, 3), np.uint8)}})
