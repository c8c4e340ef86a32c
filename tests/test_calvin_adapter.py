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

    from el3dd_core.evaluation.results import read_chains
    from el3dd_core.tasks.instructions import evaluation_sentences

    s = evaluate(EvalConfig(policy="random", env="calvin", chains=2, step_budget=30), tmp_path)
    assert s["chains"] == 2 and s["errors"] == 0 and s["env_steps"] >= 60 and s["instructions"] == "calvin"
    calvin = evaluation_sentences("calvin")  # CALVIN's validation sentence, as CALVIN's own evaluation gives it
    for r in read_chains(tmp_path / "chains-0-of-1.jsonl"):
        assert r["instructions"] == "calvin" and all(sub["instruction"] == calvin[sub["task"]] for sub in r["subtasks"])


def test_desk_policy_runs_on_calvin(tiny_policy, tmp_path):
    from el3dd_core.evaluation.runner import EvalConfig, evaluate

    s = evaluate(EvalConfig(policy=str(tiny_policy), env="calvin", chains=1, step_budget=25, inference_steps=2), tmp_path)
    assert s["errors"] == 0 and s["env_steps"] == 25


def _fake_root(tmp_path, conf=True, data=True):
    """A copy of calvin_env's install root with its own conf/ (copied, editable) and data/ (linked)."""
    import shutil

    real = require_calvin_env()
    root = tmp_path / "calvin_env_root"
    root.mkdir()
    if conf:
        shutil.copytree(real / "conf", root / "conf")
    if data:
        (root / "data").symlink_to(real / "data")
    return root


def _evaluate_cli(tmp_path, *args):
    from typer.testing import CliRunner

    from el3dd_cli.main import app

    res = CliRunner().invoke(app, ["evaluate", "random", "--env", "calvin", "--chains", "1", *args,
                                   "--out", str(tmp_path / "out")])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 1 and len(lines) == 1 and "Traceback" not in res.output, res.output
    assert not (tmp_path / "out").exists()
    return lines[0]


@pytest.mark.parametrize("missing", ["conf", "data"])
def test_an_install_without_conf_or_data_is_one_line(tmp_path, monkeypatch, missing):
    import el3dd_core.evaluation.calvin_adapter as adapter

    root = _fake_root(tmp_path, conf=missing != "conf", data=missing != "data")
    monkeypatch.setattr(adapter, "require_calvin_env", lambda: root)
    with pytest.raises(EnvError, match=f"calvin_env's {missing}/ folder"):
        adapter.check_calvin()
    with pytest.raises(EnvError, match=f"calvin_env's {missing}/ folder"):
        CalvinEvalEnv()
    line = _evaluate_cli(tmp_path)
    assert f"{root / missing}: calvin_env's {missing}/ folder" in line


def test_a_config_of_another_scene_is_one_line(tmp_path):
    from omegaconf import OmegaConf

    from el3dd_core.evaluation.calvin_adapter import check_calvin, scene_of_config

    root = require_calvin_env()
    cfg = _load_config(None, root)
    assert scene_of_config(cfg) == "D"
    split = tmp_path / "task_ABC_D" / "training"
    (split / ".hydra").mkdir(parents=True)
    OmegaConf.save(cfg, split / ".hydra" / "merged_config.yaml")
    assert check_calvin(str(split)) == root  # scene D is accepted
    text = (split / ".hydra" / "merged_config.yaml").read_text()
    assert text.count("calvin_table_D/urdf/calvin_table_D.urdf") == 1
    (split / ".hydra" / "merged_config.yaml").write_text(text.replace("calvin_table_D", "calvin_table_A"))
    with pytest.raises(EnvError, match="is a config of scene A; .* scene D"):
        check_calvin(str(split))
    assert "merged_config.yaml: is a config of scene A" in _evaluate_cli(tmp_path, "--calvin-config", str(split))


def test_a_task_the_oracle_does_not_know_is_one_line(tmp_path, monkeypatch, calvin):
    import el3dd_core.evaluation.calvin_adapter as adapter

    state, _ = evaluation_chains(1)[0]
    calvin.reset(*state_to_scene_obs(state, calvin.spots))
    with pytest.raises(EnvError, match="does not know the task 'fly_away'"):
        calvin.completed(calvin.task_state(), "fly_away")
    root = _fake_root(tmp_path)
    tasks = root / "conf" / "tasks" / "new_playtable_tasks.yaml"
    lines = tasks.read_text().splitlines(keepends=True)
    tasks.write_text("".join(ln for ln in lines if not ln.strip().startswith("open_drawer:")))
    monkeypatch.setattr(adapter, "require_calvin_env", lambda: root)
    with pytest.raises(EnvError, match=r"does not know 1 of CALVIN's 34 tasks \(open_drawer\)"):
        adapter.check_calvin()
    assert "task oracle does not know 1 of CALVIN's 34 tasks (open_drawer)" in _evaluate_cli(tmp_path)


def test_building_calvin_env_keeps_its_dependencies_warnings_off_stderr():
    """hydra's migration warnings and gym's notice, once per worker, used to fill the user's terminal."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", "from el3dd_core.evaluation.calvin_adapter import CalvinEvalEnv, check_calvin\n"
                        "check_calvin(None); env = CalvinEvalEnv(); env.close(); print('built')"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "built" in r.stdout, r.stderr[-2000:]
    for noise in ("Warning", "Gym has been unmaintained", "version_base"):
        assert noise not in r.stderr, r.stderr


def test_an_error_while_building_quietly_still_says_what_the_dependencies_said():
    import sys
    import warnings

    from el3dd_core.evaluation.calvin_adapter import _quietly

    with pytest.raises(RuntimeError) as info:
        with _quietly():
            warnings.warn("ignored")
            print("the library's own words", file=sys.stderr)
            raise RuntimeError("failed")
    assert "the library's own words" in "".join(getattr(info.value, "__notes__", []))
