"""3DDA's data and evaluation choices as the ``3dda-calvin`` preset trains and evaluates with them:
history poses, its Euler convention, rescale augmentation, no decay on biases, clipped actions."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset, intrinsic_relative
from el3dd_core.geometry.rotations import euler_to_6d, intrinsic_xyz_to_matrix, matrix_to_6d, matrix_to_intrinsic_xyz


def test_intrinsic_targets_turn_the_same_euler_difference_by_rx_ry_rz():
    delta = np.array([[0.3, -0.2, 0.5], [0.01, 0.02, -0.03]])
    stored = np.concatenate([np.zeros((2, 3)), euler_to_6d(delta)], -1)  # as preprocess stores it
    out = intrinsic_relative(stored)
    a, b, c = delta[0]
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(out[0, 3:], matrix_to_6d(Rx @ Ry @ Rz), atol=1e-12)
    np.testing.assert_allclose(matrix_to_intrinsic_xyz(intrinsic_xyz_to_matrix(delta)), delta, atol=1e-12)
    assert np.abs(out[0, 3:] - stored[0, 3:]).max() > 0.05  # the conventions part for large differences
    assert np.abs(out[1, 3:] - stored[1, 3:]).max() < 1e-3  # and agree for small ones


def test_history_poses_are_the_previous_interval_starts_earliest_repeated(desk_h5):
    one = EpisodeDataset(desk_h5, DatasetConfig(embeddings=()))
    three = EpisodeDataset(desk_h5, DatasetConfig(embeddings=(), history=3))
    by_file: dict[int, list[int]] = {}
    for i, (fi, s, _) in enumerate(three.index):
        by_file.setdefault(fi, []).append(i)
    fi, rows = next((f, r) for f, r in by_file.items() if len(r) >= 3)
    robot_rows = [three[i]["curr_gripper"] for i in rows[:3]]
    assert all(r.shape == (3, 11) for r in robot_rows)
    first, second, third = robot_rows
    assert torch.equal(first[0], first[2]) and torch.equal(first[1], first[2])  # at the first start: itself, three times
    assert torch.equal(second[0], first[2]) and torch.equal(second[1], first[2])
    assert torch.equal(third[0], first[2]) and torch.equal(third[1], second[2])
    for i in rows[:3]:
        assert torch.equal(three[i]["curr_gripper"][-1], one[i]["curr_gripper"][0])  # the observed pose is last
    with pytest.raises(ValueError, match="history"):
        DatasetConfig(history=0)


def test_the_3dda_preset_trains_with_its_recipe_and_its_policy_clips_and_reads_history(desk_h5, tmp_path):
    from el3dd_core.policy.configuration import PolicyConfig
    from el3dd_core.policy.inference import Policy
    from el3dd_core.recipes import recipe
    from el3dd_core.training.train_policy import train

    cfg = recipe("3dda-calvin").train_config(steps=2, batch_size=2, checkpoint_every=2, val_every=0, val_fraction=0.0)
    assert (cfg.augment, cfg.weight_decay_exempt, cfg.clip_actions) == ("rescale", "biases", True)
    assert (cfg.lr, cfg.weight_decay, cfg.ema_decay, cfg.noise_draws) == (3e-4, 5e-3, 0.0, 1)  # 3DDA's CALVIN script
    tiny = PolicyConfig(embedding_dim=24, num_heads=2, backbone="cnn", cnn_width=8, image_size=32, text_tokens=1,
                        num_vl_attn_layers=1, num_proprio_layers=1, num_scene_cross_layers=1, num_self_attn_layers=2,
                        num_branch_layers=1, fps_factor=8, inference_steps=3, history=3)
    train(desk_h5, tmp_path / "run", cfg, policy_config=tiny)
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())["train"]
    assert saved["augment"] == "rescale" and saved["weight_decay_exempt"] == "biases"
    proc = json.loads((tmp_path / "run" / "final" / "processor.json").read_text())
    meta = json.loads((desk_h5 / "meta.json").read_text())
    assert proc["action_bounds"] == {"min": meta["action_stats"]["min"][:3], "max": meta["action_stats"]["max"][:3]}
    policy = Policy.from_pretrained(tmp_path / "run" / "final")
    assert policy.model.cfg.history == 3 and policy.model.cfg.euler_convention == "intrinsic-xyz"

    from el3dd_core.sim.desk_env import DeskEnv

    env = DeskEnv(render=("static", "gripper"))
    try:
        obs = env.reset()
        g = torch.Generator().manual_seed(0)
        policy.processor["action_bounds"] = {"min": [0.0, -0.1, 0.55], "max": [0.01, -0.09, 0.56]}
        out = policy.predict(obs, "open the drawer", g)
        assert (out["xyz"] >= [0.0, -0.1, 0.55]).all() and (out["xyz"] <= [0.01, -0.09, 0.56]).all()
        del policy.processor["action_bounds"]
        torch.manual_seed(0)
        with torch.no_grad():  # two steps leave AdaLN near its zero start: perturb it so the signal matters
            for p in policy.model.parameters():
                p.add_(torch.randn_like(p) * 0.05)
        moved = dict(obs, robot_obs=np.asarray(obs["robot_obs"]) + np.r_[0.05, np.zeros(14)])
        a = policy.predict(obs, "open the drawer", torch.Generator().manual_seed(0), history=[obs["robot_obs"]])
        b = policy.predict(obs, "open the drawer", torch.Generator().manual_seed(0), history=[moved["robot_obs"]])
        c = policy.predict(obs, "open the drawer", torch.Generator().manual_seed(0))
        # The earlier plan's pose is read (otherwise the same seed gives the same plan, bit for bit), and a
        # subtask's first plan, with no earlier one, reads the current pose repeated.
        assert not np.array_equal(a["xyz"], b["xyz"]) and np.array_equal(a["xyz"], c["xyz"])
    finally:
        env.close()
