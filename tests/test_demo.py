"""el3dd demo end to end, shrunk: every stage runs, the outputs exist, a second run resumes."""

import json

import pytest

from el3dd_core.demo import DemoConfig, run_demo, started_lr


@pytest.mark.slow
def test_demo_runs_every_stage_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path / "cache"))
    cfg = DemoConfig(minutes=1, workers=2, chains=2, step_budget=20, episodes=2, train_minutes=0.1, vae_steps=50,
                     chain_length=1)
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
    # the desk recipe that held over two seeds reaches the stages: paced execution, mixed observations,
    # eight noise draws, the FPS tokens once per observation (the desk-cpu preset)
    assert json.loads((tmp_path / "demo" / "eval" / "eval_config.json").read_text())["plan_pace"] == 0.012
    trained = json.loads((tmp_path / "demo" / "policy" / "train_config.json").read_text())["train"]
    assert trained["observations"] == "mixed" and trained["noise_draws"] == 8 and trained["lr"] == 6e-4
    saved = json.loads((tmp_path / "demo" / "policy" / "final" / "config.json").read_text())
    assert saved["fps_update"] == "per-observation"
    # the desk-cpu preset's level-hand frame, in the VAE and in the policy that plans through it
    assert saved["rotation_target"] == "yaw-relative" == saved["vae"]["rotation_target"]
    assert json.loads((tmp_path / "demo" / "vae" / "final" / "config.json").read_text())["rotation_target"] == "yaw-relative"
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
    with pytest.raises(ValueError, match="ema_decay"):
        DemoConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="plan_pace"):
        DemoConfig(plan_pace=0.0)
    with pytest.raises(ValueError, match="lr"):
        DemoConfig(lr=0.0)
    assert DemoConfig(plan_pace=None).plan_pace is None  # every pose, one per step (3DDA)
    with pytest.raises(ValueError, match="observations must be one of"):
        DemoConfig(observations="keypose")
    with pytest.raises(ValueError, match="noise_draws"):
        DemoConfig(noise_draws=0)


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


def test_a_resumed_demo_policy_keeps_the_rate_it_started_with(tmp_path):
    assert started_lr(tmp_path / "policy", 6e-4) == 6e-4  # nothing started: the demo's rate
    (tmp_path / "policy").mkdir()
    (tmp_path / "policy" / "train_config.json").write_text(json.dumps({"train": {"lr": 3e-4}}))
    assert started_lr(tmp_path / "policy", 6e-4) == 3e-4  # begun before the rate changed: finishes at 3e-4
    (tmp_path / "policy" / "train_config.json").write_text("{not json")
    with pytest.raises(ValueError, match="train_config.json: not a train-ldm run config"):
        started_lr(tmp_path / "policy", 6e-4)  # one line naming the file, not a traceback


def test_a_demo_collected_before_the_instruction_sets_resumes_with_the_desks(tmp_path):
    from el3dd_core.demo import _instruction_set

    raw = tmp_path / "raw"
    assert _instruction_set(raw) == "calvin"  # a new demo: CALVIN's sentences, to collect and to evaluate
    raw.mkdir()
    (raw / "collect.json").write_text(json.dumps({"format": "el3dd-collect/1", "seed": 0}))
    assert _instruction_set(raw) == "desk"
    (raw / "collect.json").write_text(json.dumps({"format": "el3dd-collect/1", "seed": 0, "instructions": "calvin"}))
    assert _instruction_set(raw) == "calvin"
