"""el3dd demo end to end, shrunk: every stage runs, the outputs exist, a second run resumes."""

import json
from dataclasses import asdict

import pytest

from el3dd_core.demo import DemoConfig, run_demo, started_training
from el3dd_core.recipes import recipe


@pytest.mark.slow
def test_demo_runs_every_stage_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path / "cache"))
    cfg = DemoConfig(minutes=1, workers=2, chains=2, step_budget=20, episodes=2, train_minutes=0.1, vae_steps=50,
                     chain_length=1)  # budgets only: no tuning
    stages, notes = [], []

    def stage(name, total):
        stages.append(name)
        return lambda n=1, **info: None

    s = run_demo(tmp_path / "demo", cfg, stage, notes.append)
    assert stages == ["collect", "preprocess", "train-vae", "train-ldm", "evaluate", "visualize"]
    assert any("packaged all-MiniLM-L6-v2" in n or "the paper's" in n for n in notes)
    assert (tmp_path / "demo" / "chain_0000.rrd").exists() and s["results"]["chains"] == 2
    assert s["policy"] == str(tmp_path / "demo" / "policy" / "final_ema")  # the EMA weights are evaluated
    results = json.loads((tmp_path / "demo" / "eval" / "results.json").read_text())
    # the recipe reaches every stage: what the demo saved is the desk-cpu recipe's, but for the time budget
    assert json.loads((tmp_path / "demo" / "eval" / "eval_config.json").read_text())["plan_pace"] == 0.012
    trained = json.loads((tmp_path / "demo" / "policy" / "train_config.json").read_text())["train"]
    want = json.loads(json.dumps(asdict(recipe("desk-cpu").train_config(components=("sbert",), vae=str(tmp_path / "demo" / "vae")))))
    differ = {k for k in want if trained[k] != want[k]}
    assert differ == {"max_minutes"}, differ  # the budget's share, 0.1 minutes here
    assert trained["augment"] == "rescale" and trained["recipe"] == "desk-cpu"
    saved = json.loads((tmp_path / "demo" / "policy" / "final" / "config.json").read_text())
    policy = json.loads(json.dumps(asdict(recipe("desk-cpu").policy_config())))
    from_data = {"text_dim", "sbert_dim", "position_bounds", "diffusion", "vae"}
    assert {k for k in policy if saved[k] != policy[k]} <= from_data
    # the desk-cpu preset's level-hand frame, in the VAE and in the policy that plans through it
    assert saved["rotation_target"] == "yaw-relative" == saved["vae"]["rotation_target"]
    vae_run = json.loads((tmp_path / "demo" / "vae" / "train_config.json").read_text())
    want_vae = json.loads(json.dumps(asdict(recipe("desk-cpu").vae_train_config(steps=50, val_every=0))))
    assert {k for k in want_vae if vae_run["train"][k] != want_vae[k]} == set()
    vae_cfg = json.loads((tmp_path / "demo" / "vae" / "final" / "config.json").read_text())
    want_vcfg = asdict(recipe("desk-cpu").vae_config())
    assert {k for k in want_vcfg if vae_cfg[k] != want_vcfg[k]} <= {"position_bounds", "scale_factor"}
    spent = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert set(spent["stage_seconds"]) == {"collect", "preprocess", "train-vae", "train-ldm", "evaluate", "visualize"}
    assert spent["train_minutes"] == 0.1
    stages.clear()
    again = run_demo(tmp_path / "demo", cfg, stage, notes.append)  # everything is done: nothing is redone
    assert "train-vae" not in stages and "train-ldm" not in stages and "visualize" not in stages
    assert again["results"]["avg_len"] == results["avg_len"]


def test_demo_config_derives_the_budget():
    cfg = DemoConfig(minutes=30)
    assert cfg.episodes == 60 and cfg.train_minutes is None and cfg.max_train_minutes == 15
    # the machine the demo was tuned on: collect 4.5 s per episode, 5.7 minutes before training -> the whole 15 minutes
    assert cfg.training_minutes(5.7 * 60, 4.5) == 15
    # a machine at half the speed: 11.4 minutes spent, 9 s per episode
    # -> 30 - 11.4 - (6 evaluating + 0.5 recording + 0.75 unstaged) = 11.35 minutes
    assert cfg.training_minutes(11.4 * 60, 9.0) == pytest.approx(11.35)
    assert cfg.training_minutes(29 * 60, 9.0) == 1.0  # overspent: a minute, so that there is a policy at all
    assert DemoConfig(minutes=1).training_minutes(0.0, 1.0) == 0.5  # never above half the budget
    assert DemoConfig(minutes=30, train_minutes=3).training_minutes(29 * 60, 9.0) == 3  # fixed: kept
    with pytest.raises(ValueError, match="train_minutes"):
        DemoConfig(train_minutes=0)
    with pytest.raises(ValueError, match="positive"):
        DemoConfig(minutes=0)
    with pytest.raises(ValueError, match="unknown recipe"):
        DemoConfig(recipe="desk")
    with pytest.raises(ValueError, match="vae_steps"):
        DemoConfig(vae_steps=0)


def test_cli_refuses_a_bad_budget(tmp_path):
    from typer.testing import CliRunner

    from el3dd_cli.main import app

    res = CliRunner().invoke(app, ["demo", "--minutes", "0", "--out", str(tmp_path / "d")])
    assert res.exit_code == 1 and "positive" in res.output and "Traceback" not in res.output


def test_an_interrupted_stage_still_counts_against_the_budget(tmp_path):
    from el3dd_core.demo import _timed

    path, summary = tmp_path / "demo.json", {"stage_seconds": {"train-ldm": 60.0}}
    with pytest.raises(KeyboardInterrupt):
        with _timed(summary, "train-ldm", path):
            raise KeyboardInterrupt
    saved = json.loads(path.read_text())["stage_seconds"]["train-ldm"]
    assert 60.0 <= saved < 61.0  # added to what an earlier run had spent, and saved for the resume


def test_a_resumed_demo_policy_keeps_the_options_it_started_with(tmp_path):
    fresh = recipe("desk-cpu").train_config(components=("sbert",), vae="v", max_minutes=3.0)
    assert started_training(tmp_path / "policy", fresh) == fresh  # nothing started: the recipe
    (tmp_path / "policy").mkdir()
    (tmp_path / "policy" / "train_config.json").write_text(json.dumps({"train": {"lr": 3e-4, "batch_size": 8, "augment": "none",
                                                                                   "max_minutes": 15.0, "vae": "elsewhere"}}))
    old = started_training(tmp_path / "policy", fresh)  # begun by an older demo: finishes as it began
    assert (old.lr, old.batch_size, old.augment) == (3e-4, 8, "none")
    assert old.max_minutes == 3.0 and old.vae == "v"  # the budget left and this folder's VAE are today's
    (tmp_path / "policy" / "train_config.json").write_text("{not json")
    with pytest.raises(ValueError, match="train_config.json: not a train-ldm run config"):
        started_training(tmp_path / "policy", fresh)  # one line naming the file, not a traceback


def test_a_demo_collected_before_the_instruction_sets_resumes_with_the_desks(tmp_path):
    from el3dd_core.demo import _instruction_set

    raw = tmp_path / "raw"
    assert _instruction_set(raw) == "calvin"  # a new demo: CALVIN's sentences, to collect and to evaluate
    raw.mkdir()
    (raw / "collect.json").write_text(json.dumps({"format": "el3dd-collect/1", "seed": 0}))
    assert _instruction_set(raw) == "desk"
    (raw / "collect.json").write_text(json.dumps({"format": "el3dd-collect/1", "seed": 0, "instructions": "calvin"}))
    assert _instruction_set(raw) == "calvin"


def test_demo_on_calvin_derives_its_budget_and_refuses_bad_env():
    cfg = DemoConfig(minutes=40, env="calvin")
    assert cfg.episodes == 40 and cfg.max_train_minutes == 20  # one calvin_env episode costs about five desk ones
    with pytest.raises(ValueError, match="--env must be desk or calvin"):
        DemoConfig(env="gazebo")
    with pytest.raises(ValueError, match="--calvin-config applies to --env calvin only"):
        DemoConfig(calvin_config="/data/task_D_D/validation")


def test_demo_on_calvin_without_calvin_env_says_what_to_install(tmp_path, monkeypatch):
    import sys

    from typer.testing import CliRunner

    from el3dd_cli.main import app

    monkeypatch.setitem(sys.modules, "calvin_env", None)  # as on a machine without it
    r = CliRunner().invoke(app, ["demo", "--env", "calvin", "--out", str(tmp_path / "d")])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and "calvin_env is not installed" in lines[0] and "pip install" in lines[0]
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
def test_demo_runs_on_calvin(tmp_path, monkeypatch):
    """Every stage in calvin_env, shrunk: its expert's data, its oracle's evaluation."""
    pytest.importorskip("calvin_env")
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path / "cache"))
    cfg = DemoConfig(minutes=1, workers=1, chains=1, step_budget=20, episodes=1, train_minutes=0.1, vae_steps=20,
                     chain_length=2, env="calvin")
    s = run_demo(tmp_path / "demo", cfg, lambda name, total: (lambda n=1, **info: None), lambda line: None)
    assert s["env"] == "calvin" and s["results"]["chains"] == 1 and (tmp_path / "demo" / "chain_0000.rrd").exists()
    assert json.loads((tmp_path / "demo" / "raw" / "collect.json").read_text())["env"] == "calvin"
    assert json.loads((tmp_path / "demo" / "eval" / "eval_config.json").read_text())["env"] == "calvin"
