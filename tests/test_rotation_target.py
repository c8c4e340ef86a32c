"""rotation_target "world": plans' rotations in the world frame rather than 3DDA's Euler deltas; the same
targets from preprocess's stored ones and from frames, the VAE and the policy on the same frame, inference
reading either."""

import json

import numpy as np
import pytest
import torch

from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
from el3dd_core.geometry.rotations import euler_to_matrix, matrix_to_6d, wrap_angle
from el3dd_core.geometry.trajectory import plan_euler, rotations_from_relative, rotations_to_world, sample_targets
from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.training.train_policy import TrainConfig, train
from el3dd_core.training.train_vae import VAETrainConfig, load_targets, train_vae
from el3dd_core.vae.configuration import VAEConfig

from conftest import TINY_POLICY

TINY_VAE = dict(width=32, num_layers=1, latent_tokens=2, latent_dim=4)


def _tilted_robot_obs(n=30, seed=0):
    """A gripper that tilts and turns along a segment, as a policy's hand did (roll, pitch off level)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n)[:, None]
    robot = np.zeros((n, 15))
    robot[:, :3] = [0.1, -0.2, 0.5] + t * [0.1, -0.1, -0.15]
    robot[:, 3:6] = [np.pi - 0.2, 0.15, 1.3] + t * [0.25, -0.2, 0.4] + rng.normal(0, 0.01, (n, 3))
    robot[:, 3:6] = wrap_angle(robot[:, 3:6])
    robot[:, 14] = 1.0
    return robot


def test_world_targets_are_the_poses_own_orientation_and_plans_read_both_frames():
    robot = _tilted_robot_obs()
    rel = sample_targets(robot, 3, 25, 20)["trajectory"]
    world = sample_targets(robot, 3, 25, 20, rotation_target="world")["trajectory"]
    np.testing.assert_allclose(rel[:, :3], world[:, :3])  # positions stay relative to the gripper
    np.testing.assert_allclose(rotations_to_world(rel[:, 3:], robot[3, 3:6]), world[:, 3:], atol=1e-9)
    # the last pose's world rotation is the observed one at the interval's end
    np.testing.assert_allclose(world[-1, 3:], matrix_to_6d(euler_to_matrix(robot[25, 3:6])), atol=1e-9)
    from_rel = plan_euler(rel[:, 3:], robot[3, 3:6], "relative")
    from_world = plan_euler(world[:, 3:], robot[3, 3:6], "world")
    np.testing.assert_allclose(euler_to_matrix(from_rel), euler_to_matrix(from_world), atol=1e-9)
    # a world plan does not move with the current orientation; a relative one does
    other = robot[3, 3:6] + [0.1, -0.1, 0.2]
    np.testing.assert_allclose(plan_euler(world[:, 3:], other, "world"), from_world)
    assert not np.allclose(plan_euler(rel[:, 3:], other, "relative"), from_rel)
    with pytest.raises(ValueError, match="rotation target must be one of"):
        sample_targets(robot, 3, 25, 20, rotation_target="absolute")


def test_yaw_relative_targets_are_level_in_the_world_and_turn_with_the_hands_yaw():
    """Roll and pitch are the world's, the yaw the relative one: Rz(-current yaw) times the world rotation."""
    from el3dd_core.geometry.rotations import matrix_to_euler, sixd_to_matrix

    robot = _tilted_robot_obs()
    rel = sample_targets(robot, 3, 25, 20)["trajectory"]
    world = sample_targets(robot, 3, 25, 20, rotation_target="world")["trajectory"]
    hybrid = sample_targets(robot, 3, 25, 20, rotation_target="yaw-relative")["trajectory"]
    np.testing.assert_allclose(hybrid[:, :3], rel[:, :3])
    np.testing.assert_allclose(rotations_from_relative(rel[:, 3:], robot[3, 3:6], "yaw-relative"), hybrid[:, 3:], atol=1e-9)
    yaw = robot[3, 5]
    undo = np.array([[np.cos(-yaw), -np.sin(-yaw), 0], [np.sin(-yaw), np.cos(-yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(sixd_to_matrix(hybrid[:, 3:]), undo @ sixd_to_matrix(world[:, 3:]), atol=1e-9)
    e_h, e_w, e_r = (matrix_to_euler(sixd_to_matrix(t[:, 3:])) for t in (hybrid, world, rel))
    np.testing.assert_allclose(np.cos(e_h[:, :2] - e_w[:, :2]), 1.0, atol=1e-9)  # roll, pitch: the world's
    np.testing.assert_allclose(e_h[:, 2], e_r[:, 2], atol=1e-9)  # yaw: the relative one
    # all three frames plan the same world orientations
    from_rel = plan_euler(rel[:, 3:], robot[3, 3:6], "relative")
    from_hybrid = plan_euler(hybrid[:, 3:], robot[3, 3:6], "yaw-relative")
    np.testing.assert_allclose(euler_to_matrix(from_hybrid), euler_to_matrix(from_rel), atol=1e-9)
    # a hybrid plan follows the hand's yaw, not its tilt
    tilted = robot[3, 3:6] + [0.1, -0.1, 0.0]
    np.testing.assert_allclose(plan_euler(hybrid[:, 3:], tilted, "yaw-relative"), from_hybrid, atol=1e-12)
    turned = plan_euler(hybrid[:, 3:], robot[3, 3:6] + [0, 0, 0.3], "yaw-relative")
    np.testing.assert_allclose(wrap_angle(turned - from_hybrid), np.tile([0, 0, 0.3], (len(turned), 1)), atol=1e-12)
    with pytest.raises(ValueError, match="rotation target must be one of"):
        plan_euler(hybrid[:, 3:], tilted, "absolute")


@pytest.mark.parametrize("frame", ["world", "yaw-relative"])
def test_the_dataset_and_the_vae_draw_the_same_targets(desk_h5, frame):
    """Interval starts come from preprocess's stored (relative) targets, turned; other frames are computed."""
    meta = json.loads((desk_h5 / "meta.json").read_text())
    files = meta["files"][:2]
    traj, opn = load_targets(desk_h5, files, "mixed", meta.get("targets", "states"), rotation_target=frame)
    ds = EpisodeDataset(desk_h5, DatasetConfig(observations="mixed", embeddings=(), rotation_target=frame), files=files)
    rel_ds = EpisodeDataset(desk_h5, DatasetConfig(observations="mixed", embeddings=()), files=files)
    assert len(traj) == len(ds)
    starts = 0
    for i in range(0, len(ds), 7):
        s, r = ds[i], rel_ds[i]
        torch.testing.assert_close(traj[i], s["trajectory"].float(), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(s["trajectory"][:, :3].float(), r["trajectory"][:, :3])
        small = ds.reader.small(ds.index[i][0])
        robot = small["robot_obs"]
        direct = sample_targets(robot, s["frame"], s["next_keypose"], 20, small["actions"],
                                ds.target_source, frame)["trajectory"]
        np.testing.assert_allclose(np.asarray(s["trajectory"])[:, 3:], direct[:, 3:], atol=2e-5)
        starts += int("targets" in small and s["frame"] in small["targets"])
    assert starts > 0  # the stored-target path was exercised
    with pytest.raises(ValueError, match="rotation_target must be one of"):
        DatasetConfig(rotation_target="absolute")


def test_a_world_policy_needs_a_world_vae_and_plans_in_the_world_frame(desk_h5, tmp_path, desk, monkeypatch):
    from el3dd_core.policy.inference import Policy

    kw = dict(steps=3, batch_size=8, checkpoint_every=0, val_every=0, val_fraction=0.0)
    train_vae(desk_h5, tmp_path / "vrel", VAETrainConfig(**kw), VAEConfig(**TINY_VAE))
    train_vae(desk_h5, tmp_path / "vworld", VAETrainConfig(**kw), VAEConfig(**TINY_VAE, rotation_target="world"))
    assert json.loads((tmp_path / "vworld" / "final" / "config.json").read_text())["rotation_target"] == "world"
    cfg = dict(steps=2, batch_size=2, checkpoint_every=0, val_every=0, val_fraction=0.0, seed=0)
    with pytest.raises(ValueError, match="the VAE was trained on relative rotations"):
        train(desk_h5, tmp_path / "bad", TrainConfig(**cfg, vae=str(tmp_path / "vrel")),
              policy_config=PolicyConfig(**TINY_POLICY, rotation_target="world"))
    train(desk_h5, tmp_path / "p", TrainConfig(**cfg, vae=str(tmp_path / "vworld")),
          policy_config=PolicyConfig(**TINY_POLICY, rotation_target="world"))
    policy = Policy.from_pretrained(tmp_path / "p" / "final")
    assert policy.model.cfg.rotation_target == "world"
    level = np.array([np.pi, 0.0, 1.5])
    fixed = torch.from_numpy(matrix_to_6d(euler_to_matrix(np.tile(level, (19, 1)))))[None].float()
    p = policy.model.cfg.num_poses
    monkeypatch.setattr(policy.model, "sample", lambda *a, **k: {"xyz": torch.zeros(1, p, 3), "rotation_6d": fixed,
                                                               "open": torch.ones(1, p)})
    obs = desk.reset(render=("static", "gripper"))
    tilted = dict(obs, robot_obs=np.asarray(obs["robot_obs"], dtype=np.float64).copy())
    tilted["robot_obs"][3:5] += [0.2, -0.15]
    for o in (obs, tilted):  # the plan's orientation is the predicted one, whatever the hand's tilt
        out = policy.predict(o, "open the drawer", torch.Generator().manual_seed(0))
        np.testing.assert_allclose(euler_to_matrix(out["euler"]), euler_to_matrix(np.tile(level, (p, 1))), atol=1e-6)
    with pytest.raises(ValueError, match="rotation_target must be one of"):
        PolicyConfig(rotation_target="absolute")
    with pytest.raises(ValueError, match="train the VAE with the same one"):
        PolicyConfig(**{**TINY_POLICY, "diffusion": "latent", "vae": {**VAEConfig().to_dict(), "rotation_target": "relative"},
                        "rotation_target": "world"})


def test_train_vae_takes_its_frame_from_the_preset_it_is_for(desk_h5, tmp_path):
    """The README's stage commands, train-vae then train-ldm --vae, both on their default preset, agree on
    the frame; --preset 3dda-calvin gives 3DDA's relative one; --set vae.rotation_target overrides either."""
    from typer.testing import CliRunner

    from el3dd_cli.main import app

    tiny = ["--steps", "2", "--set", "vae.width=32", "--batch-size", "8", "--set", "val_every=0", "--set", "checkpoint_every=0"]
    for name, extra, frame in [("d", [], "yaw-relative"), ("c", ["--preset", "3dda-calvin"], "relative"),
                               ("w", ["--preset", "3dda-calvin", "--set", "vae.rotation_target=world"], "world")]:
        res = CliRunner().invoke(app, ["train-vae", str(desk_h5), "--out", str(tmp_path / name), *tiny, *extra])
        assert res.exit_code == 0, res.output
        assert json.loads((tmp_path / name / "final" / "config.json").read_text())["rotation_target"] == frame
        assert f"{frame} rotations" in res.output
    res = CliRunner().invoke(app, ["train-ldm", str(desk_h5), "--out", str(tmp_path / "p"), "--vae", str(tmp_path / "d"),
                                   "--steps", "1", "--set", "val_every=0", "--set", "checkpoint_every=0",
                                   "--batch-size", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "p" / "final" / "config.json").read_text())["rotation_target"] == "yaw-relative"
    res = CliRunner().invoke(app, ["train-vae", str(desk_h5), "--out", str(tmp_path / "x"), "--preset", "huge"])
    assert res.exit_code == 1 and "unknown recipe 'huge'" in res.output and not (tmp_path / "x").exists()
