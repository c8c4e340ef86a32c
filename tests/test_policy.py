import json

import pytest
import torch
import torch.nn.functional as F

from el3dd_core.policy.configuration import PolicyConfig, preset
from el3dd_core.policy.layers import farthest_point_sampling
from el3dd_core.policy.modeling import CheckpointError, DiffuserActor


LAYOUTS = ["compact", "3dda"]


def _tiny(**kw) -> PolicyConfig:
    base = dict(embedding_dim=24, num_heads=2, backbone="cnn", cnn_width=8, image_size=32, text_dim=16, text_tokens=4,
                num_vl_attn_layers=1, num_proprio_layers=1, num_scene_cross_layers=1, num_self_attn_layers=2,
                num_branch_layers=1, fps_factor=4, layout="compact")
    base.update(kw)
    return PolicyConfig(**base)


def _batch(b=2, size=32, seed=0, shift=0.0):
    g = torch.Generator().manual_seed(seed)
    pcd = torch.rand(b, 2, 3, size, size, generator=g) * 0.4 + torch.tensor([0.0, -0.1, 0.45]).view(1, 1, 3, 1, 1)
    grip = torch.cat([torch.tensor([[0.1, -0.1, 0.6]]).expand(b, 3), torch.zeros(b, 8)], -1)[:, None]  # gripper_state's 11
    traj = torch.randn(b, 19, 9, generator=g) * 0.05
    return {"rgb": torch.rand(b, 2, 3, size, size, generator=g), "pcd": pcd + shift,
            "curr_gripper": grip + torch.cat([torch.full((3,), shift), torch.zeros(8)]),
            "text": torch.randn(b, 6, 16, generator=g), "text_mask": torch.ones(b, 6, dtype=torch.bool),
            "trajectory": traj, "trajectory_open": (torch.rand(b, 19, 1, generator=g) > 0.5).float()}


def _predict(model, batch, seed=0):
    inp = model.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])
    return model.sample(inp, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_shapes_and_loss(layout):
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(layout=layout))
    out = m.compute_loss(_batch(), "text", torch.Generator().manual_seed(0))
    assert set(out) == {"loss", "pos", "rot", "open"} and torch.isfinite(out["loss"])
    pred = _predict(m.eval(), _batch())
    assert pred["xyz"].shape == (2, 19, 3) and pred["rotation_6d"].shape == (2, 19, 6) and pred["open"].shape == (2, 19)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_translating_scene_and_gripper_leaves_prediction_unchanged(layout):
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(layout=layout)).eval()
    a = _predict(m, _batch(shift=0.0))
    b = _predict(m, _batch(shift=0.25))
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_pose_proprio_sees_the_gripper_state(layout):
    """proprio "pose" feeds the gripper's world pose and open state: changing the open state changes
    the plan (with "position" it cannot, the model never sees it)."""
    torch.manual_seed(0)
    for proprio, differs in (("pose", True), ("position", False)):
        m = DiffuserActor(_tiny(proprio=proprio, layout=layout))
        for p in m.parameters():  # AdaLN starts at zero: perturb it so that the signal matters
            p.data.add_(torch.randn_like(p) * 0.05)
        m.eval()
        batch = _batch()
        closed = {**batch, "curr_gripper": batch["curr_gripper"].clone()}
        closed["curr_gripper"][..., 9] = 1.0
        a, b = _predict(m, batch), _predict(m, closed)
        assert (not torch.allclose(a["xyz"], b["xyz"], atol=1e-5)) == differs, proprio


def test_pose_width_proprio_sees_the_finger_width_and_pose_does_not():
    """The 11th gripper-state value (finger width) changes a "pose-width" plan, never a "pose" one:
    "pose" policies trained before the width existed read the same 10 values as before."""
    torch.manual_seed(0)
    for proprio, differs in (("pose-width", True), ("pose", False)):
        m = DiffuserActor(_tiny(proprio=proprio))
        for p in m.parameters():
            p.data.add_(torch.randn_like(p) * 0.05)
        m.eval()
        batch = _batch()
        holding = {**batch, "curr_gripper": batch["curr_gripper"].clone()}
        holding["curr_gripper"][..., 10] = 0.45  # 36 mm between the fingers: a handle
        a, b = _predict(m, batch), _predict(m, holding)
        assert (not torch.allclose(a["xyz"], b["xyz"], atol=1e-5)) == differs, proprio


def test_pose_width_proprio_refuses_a_state_without_the_width():
    m = DiffuserActor(_tiny(proprio="pose-width")).eval()
    batch = _batch()
    batch["curr_gripper"] = batch["curr_gripper"][..., :10]
    with pytest.raises(ValueError, match="'pose-width': it needs 11 gripper-state values"):
        _predict(m, batch)
    with pytest.raises(ValueError, match="proprio must be one of position, pose, pose-width, got 'width'"):
        _tiny(proprio="width")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_save_load_round_trip(tmp_path, layout):
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(layout=layout)).eval()
    m.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["architecture"] == "DiffuserActor"
    m2 = DiffuserActor.from_pretrained(tmp_path / "ckpt")
    a, b = _predict(m, _batch()), _predict(m2, _batch())
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0)


def test_loading_checks_compatibility(tmp_path):
    m = DiffuserActor(_tiny())
    m.save_pretrained(tmp_path / "a")
    with pytest.raises(CheckpointError, match="embedding_dim"):
        DiffuserActor.from_pretrained(tmp_path / "a", expect=_tiny(embedding_dim=48))
    DiffuserActor(_tiny(embedding_dim=48)).save_pretrained(tmp_path / "b")
    (tmp_path / "a" / "model.safetensors").write_bytes((tmp_path / "b" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="does not fit"):
        DiffuserActor.from_pretrained(tmp_path / "a")
    (tmp_path / "a" / "model.safetensors").write_bytes(b"\x80\x04 not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot be read"):
        DiffuserActor.from_pretrained(tmp_path / "a")
    with pytest.raises(CheckpointError, match="not an el3dd checkpoint"):
        DiffuserActor.from_pretrained(tmp_path / "nothing")


def _sample_prediction():
    from el3dd_core.diffusion.scheduler import SchedulerConfig

    return dict(position_scheduler=SchedulerConfig(beta_schedule="scaled_linear", prediction_type="sample"),
                rotation_scheduler=SchedulerConfig(beta_schedule="squaredcos_cap_v2", prediction_type="sample"))


@pytest.mark.parametrize("fps_update,layout", [("per-step", "compact"), ("per-step", "3dda"),
                                               pytest.param("per-observation", "compact", marks=pytest.mark.slow)])
def test_tiny_batch_is_overfit_to_near_zero_loss(fps_update, layout):
    """Two samples, 600 steps: the loss falls to a few % of its start and sampled trajectories
    land within millimetres of the targets (sample prediction, as desk-cpu trains)."""
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(embedding_dim=48, fps_update=fps_update, layout=layout, **_sample_prediction()))
    batch = _batch(b=2)
    batch["trajectory_open"] = torch.tensor([0.0, 1.0]).view(2, 1, 1).expand(2, 19, 1)  # one closes, one opens
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)

    def mean_loss():
        with torch.no_grad():
            return sum(m.compute_loss(batch, "text", torch.Generator().manual_seed(s))["loss"].item() for s in range(5)) / 5

    first = mean_loss()
    for step in range(600):
        loss = m.compute_loss(batch, "text", g)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    final = mean_loss()
    pred = _predict(m.eval(), batch)
    err_mm = (pred["xyz"] - batch["trajectory"][..., :3]).norm(dim=-1).mean().item() * 1000
    # measured: 9.6 -> 0.28 compact; 11.9 -> 0.62 with 3DDA's blocks, whose language layers train with dropout 0.1
    assert final < (0.05 if layout == "compact" else 0.08) * first, (first, final)
    assert err_mm < (5.0 if layout == "compact" else 10.0), err_mm  # measured 3.5 and 6.6 mm; the targets spread ~ 85 mm
    assert ((pred["open"] > 0.5).float() == batch["trajectory_open"][..., 0]).all()


def test_sample_prediction_trains_on_clean_targets():
    """A "sample"-prediction policy is trained to output the trajectory, not the noise (a bug once)."""
    m = DiffuserActor(_tiny(**_sample_prediction()))
    batch = _batch(b=2)
    captured = {}
    real = m.denoiser.forward

    def perfect(noisy, t, ctx, lang, mask=None):
        pos, rot, opn = real(noisy, t, ctx, lang, mask)
        captured["ok"] = True
        return m.normalize_pos(batch["trajectory"][..., :3]), batch["trajectory"][..., 3:], opn

    m.denoiser.forward = perfect
    out = m.compute_loss(batch, "text", torch.Generator().manual_seed(0))
    assert captured and out["pos"].item() < 1e-6 and out["rot"].item() < 1e-6


def test_clip_backbone_with_random_tiny_resnet(tiny_rn_name):
    m = DiffuserActor(_tiny(backbone="clip_rn50", backbone_model=tiny_rn_name, backbone_weights="random"))
    assert not any(p.requires_grad for p in m.encoder.trunk.parameters())
    assert torch.isfinite(m.compute_loss(_batch(), "text")["loss"])


def test_presets_and_bad_config():
    assert preset("3dda-calvin").embedding_dim == 192 and preset("3dda-calvin").tokens_per_camera == 400
    assert preset("desk-cpu").backbone == "patch" and preset("desk-cpu").rotary_scale == 300.0
    assert preset("3dda-calvin").rotary_scale == 1.0 and preset("3dda-calvin").token_stride == 8
    # 3DDA's Euler deltas for the reference sizes; the desk's level hand for desk-cpu
    assert preset("3dda-calvin").rotation_target == "relative" and preset("desk-cpu").rotation_target == "yaw-relative"
    with pytest.raises(ValueError, match="unknown preset"):
        preset("huge")
    with pytest.raises(ValueError, match="divisible"):
        PolicyConfig(embedding_dim=100, num_heads=8)


def test_stride_four_tokens_cover_the_image_four_times_as_densely():
    """token_stride 4: a (size/4)^2 grid per camera, each token at its 4x4 patch's centre (bilinear:
    the mean of the 2x2 central points);
    still translation invariant; refused for the pretrained backbones (they give stride 8)."""
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(token_stride=4)).eval()
    assert m.cfg.tokens_per_camera == 64
    batch = _batch()
    inp = m.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])
    scene, pos, _, _ = m.encoder(inp["rgb"], inp["pcd"], inp["text"], inp["text_mask"])
    assert scene.shape[1] == pos.shape[1] == 2 * 64
    centre = inp["pcd"][0, 0].unfold(1, 4, 4).unfold(2, 4, 4)[..., 1:3, 1:3].mean((-1, -2))  # (3, 8, 8)
    torch.testing.assert_close(pos[0, :64], centre.flatten(1).T, atol=1e-6, rtol=1e-6)
    a, b = _predict(m, _batch(shift=0.0)), _predict(m, _batch(shift=0.25))
    torch.testing.assert_close(a["xyz"], b["xyz"], atol=1e-4, rtol=1e-4)
    assert torch.isfinite(DiffuserActor(_tiny(token_stride=4)).compute_loss(batch, "text")["loss"])
    with pytest.raises(ValueError, match="needs the .cnn. or .patch. backbone"):
        _tiny(backbone="clip_rn50", token_stride=4)
    with pytest.raises(ValueError, match="token_stride must be 4 or 8"):
        _tiny(token_stride=2)


def test_patch_backbone_embeds_each_patch_of_pixels_on_its_own():
    """backbone "patch": one token per stride x stride patch, whose features depend on that patch's
    pixels alone (a ViT stem, no receptive field across patches); translation invariant like the
    rest of the model; trains from pixels only; saves and loads."""
    torch.manual_seed(0)
    for stride, per_camera in ((8, 16), (4, 64)):
        m = DiffuserActor(_tiny(backbone="patch", token_stride=stride)).eval()
        assert m.cfg.tokens_per_camera == per_camera
        rgb = torch.rand(2, 3, 32, 32)
        poked = rgb.clone()
        poked[:, :, :stride, stride : 2 * stride] = 1 - poked[:, :, :stride, stride : 2 * stride]  # row 0, column 1
        a, b = (m.encoder.image_features(x, None) for x in (rgb, poked))
        changed = (a - b).abs().amax(dim=(0, 1)) > 1e-6  # (h, w)
        assert changed[0, 1] and changed.sum() == 1
    m = DiffuserActor(_tiny(backbone="patch")).eval()
    a, b = _predict(m, _batch(shift=0.0)), _predict(m, _batch(shift=0.25))
    torch.testing.assert_close(a["xyz"], b["xyz"], atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="the patch backbone trains from pixels"):
        m.encoder.image_features(None, {"res3": torch.zeros(1)})
    assert torch.isfinite(m.train().compute_loss(_batch(), "text", torch.Generator().manual_seed(0))["loss"])
    with pytest.raises(ValueError, match="backbone must be one of"):
        _tiny(backbone="vit")


def test_patch_backbone_round_trips_through_a_checkpoint(tmp_path):
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(backbone="patch")).eval()
    m.save_pretrained(tmp_path / "p")
    back = DiffuserActor.from_pretrained(tmp_path / "p")
    assert back.cfg.backbone == "patch"
    a, b = _predict(m, _batch()), _predict(back, _batch())
    for k in a:
        torch.testing.assert_close(a[k], b[k])


def test_patch_xyz_embeds_each_pixels_world_offset_from_its_token_in_2cm_units_clipped():
    """patch_inputs "rgb-xyz": the stem's linear map reads the patch's pixels, then each pixel's point
    minus the token's point (the bilinear centre), in metres / 0.02, clipped to +-4, channel-major
    as the pixels."""
    from el3dd_core.policy.scene_encoder import PatchEmbedding

    emb = PatchEmbedding(8, 2, metres_per_unit=(0.5, 0.25, 1.0))
    seen = []
    real = emb.proj.forward

    def capture(x):
        seen.append(x)
        return real(x)

    emb.proj.forward = capture
    rgb = torch.rand(1, 3, 4, 4)
    pcd = torch.zeros(1, 3, 4, 4)
    pcd[0, 0, 0, 1] = 0.02  # x of pixel (0, 1), in token (0, 0): 1 cm at 0.5 m per unit
    pcd[0, 2, 3, 3] = 1.0  # z of pixel (3, 3), in token (1, 1): 1 m at 1 m per unit
    pos = F.interpolate(pcd, size=(2, 2), mode="bilinear", align_corners=False)
    emb(rgb, pcd, pos)
    x = seen[0][0]  # (h, w, 3 s^2 pixels + 3 s^2 offsets)
    assert x.shape == (2, 2, 24)
    torch.testing.assert_close(x[..., :12], F.pixel_unshuffle(rgb * 2 - 1, 2)[0].permute(1, 2, 0))
    off = x[..., 12:].reshape(2, 2, 3, 2, 2)  # (h, w, xyz, dy, dx)
    # the token's point is the mean, 0.005 units: (0.02 - 0.005) * 0.5 m / 0.02 m = 0.375, the others -0.125
    torch.testing.assert_close(off[0, 0, 0], torch.tensor([[-0.125, 0.375], [-0.125, -0.125]]))
    assert off[1, 1, 2, 1, 1] == 4.0  # (1 - 0.25) m / 0.02 m = 37.5 units, clipped
    assert off[1, 1, 2, 0, 0] == -4.0  # (0 - 0.25) m / 0.02 m = -12.5 units, clipped
    assert off[0, 1].abs().max() == 0 and off[1, 0].abs().max() == 0  # flat patches
    with pytest.raises(ValueError, match="embeds the point cloud"):
        emb(rgb)


def test_patch_xyz_features_follow_the_geometry_inside_each_patch_and_round_trip(tmp_path):
    """A pixel's point moved 3 cm changes its own token's features only, and only with "rgb-xyz";
    the policy stays translation invariant and round-trips; "rgb-xyz" is refused off the patch stem."""
    cfg = _tiny(backbone="patch", patch_inputs="rgb-xyz")
    m = _assert_translation_invariant_and_round_trips(cfg, tmp_path / "xyz")
    assert DiffuserActor.from_pretrained(tmp_path / "xyz").cfg.patch_inputs == "rgb-xyz"
    plain = DiffuserActor(_tiny(backbone="patch")).eval()
    inp = m.prepare_inputs(*(_batch()[k] for k in ("pcd", "curr_gripper", "text", "text_mask", "rgb")))
    rgb = inp["rgb"].flatten(0, 1)
    ramp = torch.linspace(-0.3, 0.3, 32)  # a smooth table (normalised units), so that no offset is clipped
    pcd = torch.stack([ramp[None].expand(32, 32), ramp[:, None].expand(32, 32), torch.zeros(32, 32)])[None].repeat(4, 1, 1, 1)
    moved = pcd.clone()
    moved[0, 2, 9, 20] += 0.03 / ((0.184 + 0.216) / 2)  # 3 cm up: pixel (9, 20) is in token (1, 2) at stride 8

    def features(model, points):
        pos = F.interpolate(points, size=(4, 4), mode="bilinear", align_corners=False)
        return model.encoder.image_features(rgb, None, points, pos).detach()

    changed = (features(m, pcd) - features(m, moved)).abs().amax(dim=(0, 1)) > 1e-6  # (h, w)
    assert changed[1, 2] and changed.sum() == 1
    torch.testing.assert_close(features(plain, pcd), features(plain, moved))
    with pytest.raises(ValueError, match="needs the 'patch' backbone"):
        _tiny(backbone="cnn", patch_inputs="rgb-xyz")
    with pytest.raises(ValueError, match="patch_inputs must be one of"):
        _tiny(backbone="patch", patch_inputs="xyz")


def test_rotary_scale_multiplies_the_frequencies_and_keeps_translation_invariance():
    from el3dd_core.policy.layers import RotaryPositionEncoding3D

    xyz = torch.rand(2, 5, 3) * 2 - 1
    for a, b in zip(RotaryPositionEncoding3D(24, 30.0)(xyz), RotaryPositionEncoding3D(24)(30.0 * xyz)):
        torch.testing.assert_close(a, b)
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(rotary_scale=30.0)).eval()
    a, b = _predict(m, _batch(shift=0.0)), _predict(m, _batch(shift=0.25))
    torch.testing.assert_close(a["xyz"], b["xyz"], atol=1e-4, rtol=1e-4)
    torch.manual_seed(0)
    assert not torch.allclose(_predict(DiffuserActor(_tiny()).eval(), _batch())["xyz"], a["xyz"], atol=1e-4)
    with pytest.raises(ValueError, match="rotary_scale must be > 0"):
        _tiny(rotary_scale=0.0)


def test_farthest_point_sampling_spreads_out():
    x = torch.tensor([[[0.0, 0], [0.01, 0], [1, 0], [1.01, 0], [0, 1], [0.5, 0.5]]])
    idx = farthest_point_sampling(x, 3)[0].tolist()
    assert idx[0] == 0 and set(idx) & {2, 3} and 4 in idx


def test_farthest_point_sampling_picks_what_the_direct_distances_pick():
    """The Gram-matrix selection equals the plain loop over (B, N, C) differences, and records no graph."""
    def direct(x, k):
        b, n, _ = x.shape
        idx, dist, last = torch.zeros(b, k, dtype=torch.long), torch.full((b, n), float("inf")), torch.zeros(b, dtype=torch.long)
        for i in range(1, k):
            dist = torch.minimum(dist, (x - x[torch.arange(b), last].unsqueeze(1)).pow(2).sum(-1))
            last = dist.argmax(-1)
            idx[:, i] = last
        return idx

    g = torch.Generator().manual_seed(0)
    for n, c, k in ((288, 96, 72), (50, 8, 50), (7, 3, 20)):
        x = torch.randn(6, n, c, generator=g, requires_grad=True)
        got = farthest_point_sampling(x, k)
        assert torch.equal(got, direct(x.detach(), min(k, n)))
        assert got.shape == (6, min(k, n)) and all(len(set(r.tolist())) == min(k, n) for r in got)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_cached_context_keys_values_change_nothing(layout):
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(layout=layout)).eval()
    batch = _batch()
    inp = m.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])
    with torch.no_grad():
        ctx, lang, mask = m.encode(inp)
        x, t = torch.randn(2, 19, 9), torch.tensor([3, 17])
        cached = m.denoiser(x, t, ctx, lang, mask)
        plain = m.denoiser(x, t, {k: v for k, v in ctx.items() if not k.endswith("_kv")}, lang, mask)
    for a, b in zip(cached, plain):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("branch_layers,value_position", [(1, "none"), (2, "none"), (2, "relative")])
def test_last_branch_layer_computing_only_trajectory_tokens_is_exact(monkeypatch, branch_layers, value_position):
    """The branches' last layer returns only the trajectory tokens (the FPS tokens still serve as
    keys and values): the plan equals the one from running every token through every layer."""
    from el3dd_core.policy.denoiser import TrajectoryDenoiser

    torch.manual_seed(0)
    m = DiffuserActor(_tiny(num_branch_layers=branch_layers, value_position=value_position)).eval()
    for p in m.parameters():  # AdaLN starts at zero: perturb it so that every path matters
        p.data.add_(torch.randn_like(p) * 0.05)
    fast = _predict(m, _batch())

    def every_token(layers, feats, signal, rots, poss, p):
        for layer in layers:
            feats = layer(feats, signal=signal, x_rot=rots, x_pos=poss)
        return feats[:, :p]

    monkeypatch.setattr(TrajectoryDenoiser, "_branch", staticmethod(every_token))
    full = _predict(m, _batch())
    for k in fast:
        torch.testing.assert_close(fast[k], full[k], atol=1e-6, rtol=1e-6)


def test_candidates_return_the_medoid_of_the_samples_of_each_observation():
    from el3dd_core.policy.modeling import repeat_batch

    torch.manual_seed(0)
    m = DiffuserActor(_tiny(inference_steps=5)).eval()
    batch = _batch(b=2)
    inp = m.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])
    k = 5
    every = m.sample(repeat_batch(inp, k), torch.Generator().manual_seed(7))  # the K draws, observation-major
    trace: dict = {}
    best = m.sample(inp, torch.Generator().manual_seed(7), trace=trace, candidates=k)
    assert best["xyz"].shape == (2, 19, 3) and len(trace["steps"][-1][0]) == 2
    picks = []
    for obs in range(2):
        xyz = every["xyz"][obs * k:(obs + 1) * k]
        cost = torch.stack([(xyz - x).norm(dim=-1).mean(-1).sum() for x in xyz])
        chosen = obs * k + int(cost.argmin())
        picks.append(int(cost.argmin()))
        for key in best:
            torch.testing.assert_close(best[key][obs], every[key][chosen])
        torch.testing.assert_close(trace["steps"][-1][0][obs], best["xyz"][obs])  # the trace shows the executed plan
    assert not torch.equal(every["xyz"][0], every["xyz"][1]) and picks != [0, 0]  # not just the first draw
    with pytest.raises(ValueError, match="candidates must be >= 1"):
        m.sample(inp, candidates=0)


def test_value_position_attention_returns_where_its_keys_are_relative_to_the_query():
    """With identical keys (uniform weights) and no rotary terms, plain attention cannot see where the
    keys are; value-position attention returns their mean position minus the query's, per head."""
    from el3dd_core.policy.layers import VALUE_POSITION_SCALE, Attention

    torch.manual_seed(0)
    q, ctx = torch.randn(2, 3, 12), torch.randn(2, 1, 12).expand(2, 5, 12)  # five identical context tokens
    q_pos, k_pos = torch.rand(2, 3, 3), torch.rand(2, 5, 3)
    moved = k_pos.clone()
    moved[:, 0] += 0.3
    plain = Attention(12, 2)
    assert torch.allclose(plain(q, ctx, ctx, q_pos=q_pos, k_pos=k_pos), plain(q, ctx, ctx, q_pos=q_pos, k_pos=moved))
    att = Attention(12, 2, value_position=True)
    for name in ("q", "k", "v"):  # at initialisation it is plain attention: the position inputs weigh zero
        getattr(plain, name).load_state_dict(getattr(att, name).state_dict())
    plain.o.bias.data.copy_(att.o.bias.data)
    plain.o.weight.data.copy_(torch.cat([att.o.weight.data[:, :6], att.o.weight.data[:, 9:15]], 1))
    torch.testing.assert_close(att(q, ctx, ctx, q_pos=q_pos, k_pos=moved), plain(q, ctx, ctx))
    torch.nn.init.normal_(att.o.weight)
    got = att(q, ctx, ctx, q_pos=q_pos, k_pos=k_pos)
    assert not torch.allclose(got, att(q, ctx, ctx, q_pos=q_pos, k_pos=moved), atol=1e-4)
    v = att.v(ctx[:, :1]).reshape(2, 1, 2, 6).expand(2, 3, 2, 6)  # uniform weights over equal values
    rel = ((k_pos.mean(1, keepdim=True) - q_pos) * VALUE_POSITION_SCALE)[:, :, None].expand(2, 3, 2, 3)
    torch.testing.assert_close(got, att.o(torch.cat([v, rel], -1).flatten(2)), atol=1e-5, rtol=1e-5)
    shift = torch.tensor([0.2, -0.1, 0.05])  # translating queries and keys together changes nothing
    torch.testing.assert_close(got, att(q, ctx, ctx, q_pos=q_pos + shift, k_pos=k_pos + shift), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="needs the keys' xyz"):
        att(q, ctx, ctx, q_pos=q_pos)
    with pytest.raises(ValueError, match="value_position must be"):
        _tiny(value_position="absolute")


def test_value_position_attention_learns_to_point_at_a_marked_token():
    """What the option is for: one query must output where the one marked token (of 16 at random
    places) is. Rotary terms alone leave it near guessing; read from the values, it learns the offset."""
    from el3dd_core.policy.layers import Attention, RotaryPositionEncoding3D

    def final_error(value_position: bool) -> float:
        torch.manual_seed(0)
        att, head = Attention(24, 4, value_position), torch.nn.Linear(24, 3)
        rot = RotaryPositionEncoding3D(24, 3.0)
        mark = torch.nn.Parameter(torch.randn(24))
        opt = torch.optim.Adam([*att.parameters(), *head.parameters(), mark], lr=3e-3)
        g = torch.Generator().manual_seed(1)
        for step in range(301):
            pos = torch.rand(64, 16, 3, generator=g) * 2 - 1
            which = torch.randint(0, 16, (64,), generator=g)
            feats = torch.zeros(64, 16, 24)
            feats[torch.arange(64), which] = mark
            q_pos = torch.zeros(64, 1, 3)
            out = head(att(torch.ones(64, 1, 24), feats, feats, rot(q_pos), rot(pos), q_pos=q_pos, k_pos=pos))[:, 0]
            err = (out - pos[torch.arange(64), which]).norm(dim=-1).mean()
            opt.zero_grad()
            err.backward()
            opt.step()
        return float(err.detach())

    pointer, plain = final_error(True), final_error(False)
    assert pointer < 0.1 and plain > 3 * pointer, (pointer, plain)


def _assert_translation_invariant_and_round_trips(cfg: PolicyConfig, path) -> DiffuserActor:
    """A policy with perturbed weights (AdaLN starts at zero: so that every path matters) plans the
    same from a translated scene and gripper, and plans the same again after save/load at ``path``."""
    torch.manual_seed(0)
    m = DiffuserActor(cfg).eval()
    for p in m.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    a, b = _predict(m, _batch(shift=0.0)), _predict(m, _batch(shift=0.25))
    torch.testing.assert_close(a["xyz"], b["xyz"], atol=1e-4, rtol=1e-4)
    m.save_pretrained(path)
    back = DiffuserActor.from_pretrained(path)
    for k, v in _predict(back, _batch()).items():
        torch.testing.assert_close(v, a[k])
    return m


def test_value_position_policies_are_translation_invariant_and_round_trip(tmp_path):
    from el3dd_core.vae.configuration import VAEConfig

    vae = VAEConfig(width=32, num_layers=1, latent_tokens=2, latent_dim=4).to_dict()
    for cfg in (_tiny(value_position="relative"), _tiny(value_position="relative", diffusion="latent", vae=vae)):
        m = _assert_translation_invariant_and_round_trips(cfg, tmp_path / cfg.diffusion)
        assert DiffuserActor.from_pretrained(tmp_path / cfg.diffusion).cfg.value_position == "relative"
        torch.manual_seed(0)
        plain = DiffuserActor(PolicyConfig.from_dict({**cfg.to_dict(), "value_position": "none"}))
        assert sum(p.numel() for p in plain.parameters()) < sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("diffusion,fps_update", [("action", "per-step"), ("latent", "per-step"),
                                                   ("action", "per-observation"), ("latent", "per-observation")])
def test_noise_draws_equal_the_batch_repeated(diffusion, fps_update):
    """K noise draws per observation (one encoder pass) give the loss and gradients of the batch with
    every observation repeated K times under the same noise: the same objective, cheaper."""
    from el3dd_core.vae.configuration import VAEConfig

    vae = VAEConfig(width=32, num_layers=1, latent_tokens=2, latent_dim=4).to_dict() if diffusion == "latent" else None
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(diffusion=diffusion, vae=vae, proprio="pose", fps_update=fps_update))
    for p in m.parameters():  # AdaLN starts at zero: perturb it so that every input matters
        p.data.add_(torch.randn_like(p) * 0.05)
    batch, k = _batch(b=3), 4
    noise = m.draw_noise(3, torch.Generator().manual_seed(1), draws=k)
    assert noise[0].shape[0] == 12
    grads = []
    for b in (batch, {n: v.repeat_interleave(k, 0) for n, v in batch.items()}):
        m.zero_grad()
        loss = m.compute_loss(b, "text", noise=noise)["loss"]
        loss.backward()
        grads.append((loss.detach(), [p.grad.clone() for p in m.parameters() if p.grad is not None]))
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-6, rtol=1e-5)
    assert len(grads[0][1]) == len(grads[1][1]) > 0
    for a, b in zip(grads[0][1], grads[1][1]):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-4)
    # and the draws are not all the same diffusion step: K draws are K different estimates
    assert noise[0].view(3, k).unique(dim=1).shape[1] > 1
    with pytest.raises(ValueError, match="does not fit a batch of 3"):
        m.compute_loss(batch, "text", noise=m.draw_noise(2, torch.Generator().manual_seed(1), draws=2))
    with pytest.raises(ValueError, match="draws must be >= 1"):
        m.draw_noise(3, draws=0)


@pytest.mark.parametrize("diffusion", ["action", "latent"])
def test_samplers_ddim_zero_is_deterministic_and_the_default_is_the_trained_ddpm(diffusion):
    from el3dd_core.diffusion.scheduler import NoiseScheduler, inference_scheduler
    from el3dd_core.vae.configuration import VAEConfig

    vae = VAEConfig(width=32, num_layers=1, latent_tokens=2, latent_dim=4).to_dict() if diffusion == "latent" else None
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(diffusion=diffusion, vae=vae, inference_steps=5)).eval()
    for p in m.parameters():  # AdaLN starts at zero: perturb it so that the noisy input matters
        p.data.add_(torch.randn_like(p) * 0.05)
    batch = _batch(b=2)
    inp = m.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])

    def draw(sampler, seed):
        return m.sample(inp, torch.Generator().manual_seed(seed), sampler=sampler)["xyz"]

    torch.testing.assert_close(draw(None, 3), draw("ddpm", 3))  # the presets train and sample DDPM
    assert not torch.allclose(draw("ddpm", 3), draw("ddpm", 4))
    assert not torch.allclose(draw("ddim", 3), draw("ddim", 4)) and not torch.allclose(draw("ddim", 3), draw("ddpm", 3))
    zero = draw("ddim-zero", 3)
    torch.testing.assert_close(zero, draw("ddim-zero", 4), rtol=0, atol=0)  # no randomness left
    assert not torch.allclose(zero, draw("ddim", 3))
    with pytest.raises(ValueError, match="candidates must be 1"):
        m.sample(inp, sampler="ddim-zero", candidates=2)
    with pytest.raises(ValueError, match="sampler must be one of"):
        m.sample(inp, sampler="euler")
    # the schedule is swapped, not its betas; the model's own scheduler is left as it was
    own = m.latent_scheduler if diffusion == "latent" else m.pos_scheduler
    swapped, scale = inference_scheduler(own, "ddim-zero")
    assert own.cfg.kind == "ddpm" and swapped.cfg.kind == "ddim" and swapped.cfg.eta == 0 and scale == 0.0
    torch.testing.assert_close(swapped.alphas_cumprod, own.alphas_cumprod)
    assert inference_scheduler(own, None) == (own, 1.0)
    assert inference_scheduler(NoiseScheduler(kind="ddim", eta=0.5), "ddim")[0].cfg.eta == 0.0


def _self_attention_calls_on_fps_tokens(m, n_traj):
    """Counts the calls of the denoiser's first self-attention layer whose tokens are not the
    ``n_traj`` trajectory tokens alone, i.e. that carry the FPS tokens."""
    calls = []
    m.denoiser.self_attn[0].register_forward_hook(lambda mod, args, out: calls.append(out.shape[1]))
    return lambda: sum(n != n_traj for n in calls)


@pytest.mark.parametrize("diffusion", ["action", "latent"])
def test_fps_update_per_observation_updates_the_scene_tokens_once_per_prediction(diffusion):
    """"per-step" (3DDA) carries the FPS tokens through self-attention in every denoising pass;
    "per-observation" once per prediction, whatever the step count, and its plans still depend on
    the scene: another scene, another plan."""
    from el3dd_core.vae.configuration import VAEConfig

    vae = VAEConfig(width=32, num_layers=1, latent_tokens=2, latent_dim=4).to_dict() if diffusion == "latent" else None
    n_traj = 2 if diffusion == "latent" else 19  # latent tokens or poses
    for fps_update, expected in (("per-step", 25), ("per-observation", 1)):
        torch.manual_seed(0)
        m = DiffuserActor(_tiny(diffusion=diffusion, vae=vae, fps_update=fps_update)).eval()
        count = _self_attention_calls_on_fps_tokens(m, n_traj)
        _predict(m, _batch())
        assert count() == expected, (fps_update, count())
    for p in m.parameters():  # AdaLN starts at zero: perturb it so that every input matters
        p.data.add_(torch.randn_like(p) * 0.05)
    a, b = _batch(seed=0), _batch(seed=0)
    b["rgb"] = torch.rand(b["rgb"].shape, generator=torch.Generator().manual_seed(5))
    assert not torch.allclose(_predict(m, a)["xyz"], _predict(m, b)["xyz"], atol=1e-4)


def test_fps_update_per_observation_is_translation_invariant_and_round_trips(tmp_path):
    from el3dd_core.vae.configuration import VAEConfig

    vae = VAEConfig(width=32, num_layers=1, latent_tokens=2, latent_dim=4).to_dict()
    for cfg in (_tiny(fps_update="per-observation"), _tiny(fps_update="per-observation", value_position="relative",
                                                           diffusion="latent", vae=vae, num_branch_layers=2)):
        _assert_translation_invariant_and_round_trips(cfg, tmp_path / cfg.diffusion)
        assert DiffuserActor.from_pretrained(tmp_path / cfg.diffusion).cfg.fps_update == "per-observation"
    saved = {k: v for k, v in _tiny().to_dict().items() if k != "fps_update"}  # a config from before the field
    assert PolicyConfig.from_dict(saved).fps_update == "per-step"
    with pytest.raises(ValueError, match="fps_update must be one of 'per-step', 'per-observation'"):
        _tiny(fps_update="once")


def test_3dda_layout_never_mixes_the_samples_of_a_batch():
    """3DDA's own denoiser mixes the language tokens of a batch's samples (above batch size 1);
    el3dd's 3DDA layout gives each sample of a batch what it gives that sample alone."""
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(layout="3dda")).eval()
    for p in m.parameters():  # AdaLN starts at zero: perturb it so that every path matters
        p.data.add_(torch.randn_like(p) * 0.05)
    batch = _batch(b=2)
    inp = m.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])
    x, t = torch.randn(2, 19, 9), torch.tensor([3, 17])
    with torch.no_grad():
        ctx, lang, mask = m.encode(inp)
        both = m.denoiser(x, t, ctx, lang, mask)
        for i in range(2):
            one = {k: v for k, v in inp.items()}
            one = {k: (v[i:i + 1] if isinstance(v, torch.Tensor) else v) for k, v in one.items()}
            c1, l1, m1 = m.encode(one)
            alone = m.denoiser(x[i:i + 1], t[i:i + 1], c1, l1, m1)
            for a, b in zip(both, alone):
                torch.testing.assert_close(a[i:i + 1], b, atol=1e-5, rtol=1e-5)


def test_history_reads_the_last_poses_relative_to_the_current_one():
    """``history`` H: the proprio queries sit at the last H gripper positions, the current (last)
    one is the origin of every relative coordinate; fewer poses than H is refused."""
    torch.manual_seed(0)
    m = DiffuserActor(_tiny(layout="3dda", history=3)).eval()
    for p in m.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    batch = _batch(b=1)
    now = batch["curr_gripper"][:, -1:]
    past = now.clone()
    past[..., 0] -= 0.05
    older = torch.cat([past - 0.0, past, now], 1)
    inp = m.prepare_inputs(batch["pcd"], older, batch["text"], rgb=batch["rgb"])
    torch.testing.assert_close(inp["gripper_history"][0, -1], m.normalize_pos(torch.zeros(3)))
    torch.testing.assert_close(m.unnormalize_pos(inp["gripper_history"][0, 0]), torch.tensor([-0.05, 0.0, 0.0]))
    same = torch.cat([now, now, now], 1)
    a = m.sample(m.prepare_inputs(batch["pcd"], older, batch["text"], rgb=batch["rgb"]), torch.Generator().manual_seed(0))
    b = m.sample(m.prepare_inputs(batch["pcd"], same, batch["text"], rgb=batch["rgb"]), torch.Generator().manual_seed(0))
    assert not torch.allclose(a["xyz"], b["xyz"])  # the past poses are read
    with pytest.raises(ValueError, match="3 gripper poses"):
        m.prepare_inputs(batch["pcd"], now, batch["text"], rgb=batch["rgb"])
    with pytest.raises(ValueError, match="layout '3dda'"):
        _tiny(history=3)


def test_layout_is_validated_and_old_configs_load_as_compact(tmp_path):
    with pytest.raises(ValueError, match="layout must be one of"):
        _tiny(layout="big")
    with pytest.raises(ValueError, match="need layout 'compact'"):
        _tiny(layout="3dda", fps_update="per-observation")
    assert preset("3dda-calvin").layout == "3dda" and preset("desk-cpu").layout == "compact"
    d = _tiny().to_dict()
    del d["layout"]
    assert PolicyConfig.from_dict(d).layout == "compact"


def test_3dda_layout_keeps_n_over_factor_fps_tokens_and_the_compact_one_rounds_up():
    torch.manual_seed(0)
    batch = _batch(b=1)
    for layout, want in (("3dda", 32 // 3), ("compact", -(-32 // 3))):  # 2 cameras x 4 x 4 tokens
        m = DiffuserActor(_tiny(layout=layout, fps_factor=3)).eval()
        inp = m.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch["text"], batch["text_mask"], batch["rgb"])
        with torch.no_grad():
            ctx, _, _ = m.encode(inp)
        assert ctx["scene"].shape[1] == 32 and ctx["fps_pos"].shape[1] == want, layout
