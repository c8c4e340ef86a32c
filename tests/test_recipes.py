"""Named recipes: every tool trains what the recipe says, and overrides are checked field by field."""

import json
import re
from dataclasses import asdict

import pytest
from typer.testing import CliRunner

from el3dd_cli.main import app
from el3dd_core.recipes import RECIPES, collect_overrides, recipe, train_ldm_configs, train_vae_configs

FROM_DATA = {"text_dim", "sbert_dim", "position_bounds", "diffusion", "vae"}  # the training sets these from the data


def _plain(x):
    return json.loads(json.dumps(x))


def test_train_ldm_and_train_vae_with_no_tuning_flags_save_the_recipe(desk_h5, tmp_path):
    """The README's stage commands: train-vae, then train-ldm --vae --components sbert, budgets only."""
    res = CliRunner().invoke(app, ["train-vae", str(desk_h5), "--out", str(tmp_path / "vae"), "--steps", "3"])
    assert res.exit_code == 0, res.output
    saved_vae = json.loads((tmp_path / "vae" / "train_config.json").read_text())
    want_vae = _plain(asdict(recipe("desk-cpu").vae_train_config()))
    assert {k for k in want_vae if saved_vae["train"][k] != want_vae[k]} == {"steps"}
    assert saved_vae["train"]["recipe"] == "desk-cpu" and saved_vae["train"]["observations"] == "mixed"
    vcfg = _plain(asdict(recipe("desk-cpu").vae_config()))
    assert {k for k in vcfg if saved_vae["vae"][k] != vcfg[k]} <= {"position_bounds"}

    res = CliRunner().invoke(app, ["train-ldm", str(desk_h5), "--out", str(tmp_path / "run"), "--vae", str(tmp_path / "vae"),
                                   "--components", "sbert", "--steps", "1"])
    assert res.exit_code == 0, res.output
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())["train"]
    want = _plain(asdict(recipe("desk-cpu").train_config(components=("sbert",), vae=str(tmp_path / "vae"))))
    assert {k for k in want if saved[k] != want[k]} == {"steps"}
    assert (saved["recipe"], saved["lr"], saved["augment"], saved["noise_draws"], saved["max_minutes"]) == \
        ("desk-cpu", 6e-4, "rescale", 8, 60.0)
    config = json.loads((tmp_path / "run" / "final" / "config.json").read_text())
    policy = _plain(asdict(recipe("desk-cpu").policy_config()))
    assert {k for k in policy if config[k] != policy[k]} <= FROM_DATA
    assert config["plan_pace"] == 0.012 and config["diffusion"] == "latent"

    # evaluate RUN follows the run: its EMA weights, at the policy's own pace
    res = CliRunner().invoke(app, ["evaluate", str(tmp_path / "run"), "--chains", "1", "--step-budget", "3",
                                   "--out", str(tmp_path / "eval")])
    assert res.exit_code == 0, res.output
    pinned = json.loads((tmp_path / "eval" / "eval_config.json").read_text())
    assert pinned["plan_pace"] == 0.012 and pinned["policy"].endswith("final_ema")
    res = CliRunner().invoke(app, ["evaluate", str(tmp_path / "run"), "--chains", "1", "--step-budget", "3",
                                   "--plan-pace", "none", "--out", str(tmp_path / "eval-none")])
    assert res.exit_code == 0, res.output
    assert "plan_pace" not in json.loads((tmp_path / "eval-none" / "eval_config.json").read_text())  # one pose per step
    res = CliRunner().invoke(app, ["evaluate", "expert", "--plan-pace", "fast", "--chains", "1"])
    assert res.exit_code == 1 and "--plan-pace must be 'policy', 'none' or a positive distance" in res.output


def test_the_3dda_recipe_is_3ddas_calvin_script():
    cfg = recipe("3dda-calvin").train_config()
    assert (cfg.lr, cfg.weight_decay, cfg.batch_size, cfg.steps) == (3e-4, 5e-3, 180, 600_000)
    assert (cfg.augment, cfg.weight_decay_exempt, cfg.clip_actions, cfg.ema_decay) == ("rescale", "biases", True, 0.0)
    assert (cfg.observations, cfg.instructions, cfg.noise_draws, cfg.max_minutes) == ("keyposes", "recorded", 1, None)
    p = recipe("3dda-calvin").policy_config()
    assert (p.history, p.layout, p.plan_pace) == (3, "3dda", None)
    assert recipe("3dda-calvin").vae_config().rotation_target == "relative"
    assert set(RECIPES) == {"desk-cpu", "3dda-calvin"}
    with pytest.raises(ValueError, match="unknown recipe 'desk'"):
        recipe("desk")


def test_overrides_are_read_by_the_fields_type_and_checked():
    t, p = train_ldm_configs("desk-cpu", overrides={"lr": "1e-3", "max_minutes": "null", "clip_actions": "true",
                                                    "policy.proprio": "position", "policy.plan_pace": "null",
                                                    "policy.latent_scheduler.prediction_type": "epsilon",
                                                    "augment": "none"})
    assert (t.lr, t.max_minutes, t.clip_actions, t.augment) == (1e-3, None, True, "none")
    assert (p.proprio, p.plan_pace, p.latent_scheduler.prediction_type) == ("position", None, "epsilon")
    assert p.latent_scheduler.beta_schedule == "squaredcos_cap_v2"  # the rest of the group stays the recipe's
    for bad, message in [({"lrr": "1"}, "unknown field 'lrr'"), ({"noise_draws": "1.5"}, "noise_draws='1.5': not a valid int"),
                         ({"clip_actions": "yes"}, "not a valid bool"), ({"policy.latent_scheduler": 3}, "a group of fields"),
                         ({"policy.latent_scheduler": "x"}, "policy.latent_scheduler: unknown schedule 'x'"),
                         ({"policy.position_bounds.x": "1"}, "cannot be set: they are the data's action bounds"),
                         ({"policy.proprio.x": "1"}, "has no fields"), ({"components": "sbert"}, "give --components"),
                         ({"policy.sbert_dim": "3"}, "policy.sbert_dim cannot be set"), ({"max_minutes": "0"}, "max_minutes must be positive"),
                         ({"policy.plan_pace": "-1"}, "plan_pace must be a positive")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            train_ldm_configs("desk-cpu", overrides=bad)
    with pytest.raises(ValueError, match="needs --backbone-weights"):
        train_ldm_configs("desk-cpu", components="lseg")
    t, p = train_ldm_configs("desk-cpu", components="lseg,sbert", backbone_weights="random",
                             overrides={"policy.lseg_size": "tiny"})
    assert (p.backbone, p.lseg_size, p.backbone_weights, t.components) == ("lseg", "tiny", "random", ("lseg", "sbert"))
    v, vae = train_vae_configs("3dda-calvin", {"vae.latent_dim": "16", "lr": "2e-3"}, steps=7)
    assert (v.steps, v.lr, v.observations, vae.latent_dim, vae.rotation_target) == (7, 2e-3, "keyposes", 16, "relative")
    with pytest.raises(ValueError, match="vae.scale_factor cannot be set"):
        train_vae_configs("desk-cpu", {"vae.scale_factor": "2"})


def test_a_config_file_sets_fields_and_the_command_line_wins(tmp_path):
    path = tmp_path / "lever.json"
    path.write_text(json.dumps({"lr": 1e-3, "noise_draws": 4, "policy": {"proprio": "pose-width"}, "policy.fps_factor": 2}))
    over = collect_overrides(["lr=2e-3"], path)
    t, p = train_ldm_configs("desk-cpu", overrides=over)
    assert (t.lr, t.noise_draws, p.proprio, p.fps_factor) == (2e-3, 4, "pose-width", 2)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="lever.json: a config file holds one JSON object"):
        collect_overrides([], path)
    path.write_text("{oops")
    with pytest.raises(ValueError, match="lever.json: not a JSON config file"):
        collect_overrides([], path)
    with pytest.raises(ValueError, match="give field=value"):
        collect_overrides(["lr"])


def test_train_ldm_shows_at_most_15_options_and_recipe_prints_every_field():
    res = CliRunner().invoke(app, ["train-ldm", "--help"], env={"COLUMNS": "200"})
    options = set(re.findall(r"(--[a-z][a-z-]+)", res.output))
    assert len(options) <= 15, sorted(options)
    res = CliRunner().invoke(app, ["recipe", "desk-cpu"])
    assert res.exit_code == 0, res.output
    shown = json.loads(res.output)
    assert shown["training"] == _plain(asdict(recipe("desk-cpu").train_config()))
    assert shown["policy"]["plan_pace"] == 0.012 and shown["vae_training"]["observations"] == "mixed"
    res = CliRunner().invoke(app, ["recipe", "huge"])
    assert res.exit_code == 1 and "unknown recipe 'huge'" in res.output


def test_the_papers_epsilon_objective_is_a_named_latent_schedule(desk_h5, tmp_path):
    from el3dd_core.diffusion.scheduler import NoiseScheduler, SchedulerConfig
    from el3dd_core.policy.configuration import PolicyConfig
    from el3dd_core.training.train_policy import train

    _, p = train_ldm_configs("desk-cpu", overrides={"policy.latent_scheduler": "epsilon-linear"})
    s = p.latent_scheduler
    assert (s.prediction_type, s.beta_schedule, s.beta_end, s.clip_sample_range) == ("epsilon", "linear", 0.3, 4.0)
    abar = NoiseScheduler(s).alphas_cumprod
    assert 0.01 < float(abar[-1]) < 0.02  # near pure noise, yet sqrt(abar) 0.12: no division by almost 0
    assert float(NoiseScheduler(SchedulerConfig.named("sample-cosine")).alphas_cumprod[-1]) < 1e-5
    assert SchedulerConfig.named("sample-cosine") == recipe("desk-cpu").policy_config().latent_scheduler  # the default
    with pytest.raises(ValueError, match="policy.latent_scheduler: unknown schedule 'cosine'; named schedules: sample-cosine, epsilon-linear"):
        train_ldm_configs("desk-cpu", overrides={"policy.latent_scheduler": "cosine"})
    # a tiny latent policy trains with it and plans finite poses
    import numpy as np
    import torch

    from el3dd_core.policy.inference import Policy
    from el3dd_core.sim.desk_env import DeskEnv
    from el3dd_core.training.train_vae import VAETrainConfig, train_vae
    from el3dd_core.vae.configuration import VAEConfig
    from conftest import TINY_POLICY

    train_vae(desk_h5, tmp_path / "vae", VAETrainConfig(steps=3, batch_size=8, checkpoint_every=0, val_every=0, val_fraction=0.0),
              VAEConfig(width=32, num_layers=1))
    tcfg = recipe("desk-cpu").train_config(steps=2, batch_size=2, checkpoint_every=0, val_every=0, val_fraction=0.0,
                                           noise_draws=2, memory_cache_gb=0.0, vae=str(tmp_path / "vae"))
    pcfg = PolicyConfig(**{**TINY_POLICY, "latent_scheduler": s})
    out = train(desk_h5, tmp_path / "run", tcfg, policy_config=pcfg)
    assert out["step"] == 2
    policy = Policy.from_pretrained(tmp_path / "run")
    assert policy.model.cfg.latent_scheduler.prediction_type == "epsilon"
    env = DeskEnv(render=("static", "gripper"))
    try:
        plan = policy.predict(env.reset(), "open the drawer", torch.Generator().manual_seed(0))
    finally:
        env.close()
    assert all(np.isfinite(np.asarray(v, dtype=float)).all() for v in plan.values())
