"""``3dda-calvin`` computes what 3D Diffuser Actor's own code computes.

The reference (``shared/reference/3dda_conformance``) holds random weights under 3DDA's key names,
inputs, and the outputs of 3DDA's code (nickgkan/3d_diffuser_actor at 4faf00b) for them, at
``nhist`` 1 and 3. The weights go through the importer, and each stage is fed the stored upstream
tensors, so that float32 rounding upstream cannot flip an FPS pick. The references are the per-sample
batch-1 outputs (``b1_sample{i}.*``): 3DDA's batched denoiser mixes the language of a batch's samples,
which el3dd does not reproduce. Skips where the reference data is absent (a user's checkout).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

FIXTURE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "3dda_conformance"
pytestmark = pytest.mark.skipif(not (FIXTURE / "weights.safetensors").exists(),
                                reason="3DDA conformance data not present (../shared/reference/3dda_conformance)")


def _load(name):
    from safetensors.torch import load_file

    return {k: v.float() if v.is_floating_point() else v for k, v in load_file(str(FIXTURE / name)).items()}


@pytest.fixture(scope="module", params=[1, 3], ids=["nhist1", "nhist3"])
def case(request):
    from el3dd_core.policy.import_3dda import config_from_state, load_3dda_state
    from el3dd_core.policy.modeling import DiffuserActor

    torch.manual_seed(0)
    nhist = request.param
    state = _load("weights.safetensors")
    suffix = "" if nhist == 1 else "_nhist3"
    if nhist == 3:
        state.update(_load("weights_nhist3.safetensors"))
    cfg = config_from_state(state)
    model = DiffuserActor(cfg, load_backbone_weights=False)
    load_3dda_state(model, state)
    model.eval()
    return {"nhist": nhist, "model": model, "inputs": _load(f"inputs{suffix}.safetensors"),
            "out": _load(f"outputs{suffix}.safetensors")}


def _close(a, b, tol, what):
    a, b = a.double(), b.double()
    assert a.shape == b.shape, f"{what}: shape {tuple(a.shape)} != {tuple(b.shape)}"
    err = (a - b).abs().max().item()
    assert err <= tol, f"{what}: max abs difference {err:.3g} > {tol:g}"


def _encoder_inputs(model, inputs, i):
    """Sample ``i`` of the fixture as el3dd's processed inputs (el3dd reads the gripper's xyz here)."""
    grip = inputs["curr_gripper"][i:i + 1]  # (1, nhist, 8): xyz, wxyz, openness
    state = torch.zeros(1, grip.shape[1], 10)
    state[..., :3] = grip[..., :3]
    return model.prepare_inputs(inputs["pcd"][i:i + 1], state, inputs["instruction"][i:i + 1],
                                rgb=inputs["rgb"][i:i + 1])


def _ctx_from_reference(model, out, p):
    """The denoiser's context built from 3DDA's stored encoder outputs for one sample."""
    enc = {k[len(p + "encode."):]: v for k, v in out.items() if k.startswith(p + "encode.")}
    ctx = model.denoiser.context(enc["context_feats"], enc["context"], None, enc["adaln_gripper_feats"],
                                 enc["fps_indices"].long(), enc["instr_feats"])
    return ctx, enc["instr_feats"]


@pytest.mark.parametrize("i", [0, 1])
def test_the_encoder_matches_3dda_within_its_float32_drift(case, i):
    model, out = case["model"], case["out"]
    p = f"b1_sample{i}."
    inputs = _encoder_inputs(model, case["inputs"], i)
    _close(inputs["pcd"], out[p + "model_in.pcd_rel_normalized"], 1e-6, "normalised relative points")
    with torch.no_grad():
        scene, pos, lang, _ = model.encoder(inputs["rgb"], inputs["pcd"], inputs["text"])
        _close(pos, out[p + "encode.context"], 1e-6, "token positions")
        _close(lang, out[p + "encode.instr_feats"], 1e-5, "language tokens")
        _close(scene, out[p + "encode.context_feats"], 2e-4, "scene tokens after the vision-language layers")
        ctx = model.denoiser.prepare(out[p + "encode.context_feats"], out[p + "encode.context"],
                                     inputs["gripper_pos"], out[p + "encode.instr_feats"],
                                     gripper_history=inputs["gripper_history"])
    _close(ctx["proprio_feats"], out[p + "encode.adaln_gripper_feats"], 1e-5, "proprio features")


@pytest.mark.parametrize("i", [0, 1])
def test_fps_picks_3ddas_tokens_on_its_features(case, i):
    from el3dd_core.policy.dda_denoiser import fps_token_count
    from el3dd_core.policy.layers import farthest_point_sampling

    out = case["out"]
    feats = out[f"b1_sample{i}.encode.context_feats"]
    k = fps_token_count(feats.shape[1], case["model"].cfg.fps_factor)
    assert k == 266
    idx = farthest_point_sampling(feats, k)
    assert torch.equal(idx, out[f"b1_sample{i}.encode.fps_indices"].long())
    ctx, _ = _ctx_from_reference(case["model"], out, f"b1_sample{i}.")
    _close(ctx["fps"].transpose(0, 1), out[f"b1_sample{i}.encode.fps_feats"], 0, "FPS features")


@pytest.mark.parametrize("i", [0, 1])
def test_one_denoising_call_matches_3dda(case, i):
    model, out = case["model"], case["out"]
    p = f"b1_sample{i}."
    ctx, lang = _ctx_from_reference(model, out, p)
    with torch.no_grad():
        pos, rot, opn = model.denoiser(out[p + "denoise.trajectory_in"], out[p + "denoise.timestep"].long(), ctx, lang)
    _close(torch.cat([pos, rot, opn], -1), out[p + "denoise.prediction"], 1e-5, "denoiser prediction")


@pytest.mark.parametrize("i", [0, 1])
def test_the_25_sampling_steps_match_3dda_under_its_recorded_noise(case, i):
    from el3dd_core.geometry.rotations import quat_to_matrix, sixd_to_matrix
    from el3dd_core.policy.modeling import repeat_batch

    model, out = case["model"], case["out"]
    p = f"b1_sample{i}."
    ctx, lang = _ctx_from_reference(model, out, p)
    with torch.no_grad():  # each step fed 3DDA's own input: the 25 steps as one batch of 25
        steps = out[p + "infer.timesteps"][:, 0].long()
        many = repeat_batch(ctx, len(steps))
        pos, rot, opn = model.denoiser(out[p + "infer.step_trajectory_in"][:, 0], steps, many, lang.expand(len(steps), -1, -1))
        _close(torch.cat([pos, rot, opn], -1), out[p + "infer.step_prediction"][:, 0], 1e-5, "each step's prediction")
        noise = iter(out[f"{p}infer.noise_{n}"] for n in range(49))
        plan = model._sample_encoded(ctx, lang, None, 1, None, None, None, noise=noise)
    # the whole chain from the recorded noise: positions in metres, 6D, open probability
    _close(model.normalize_pos(plan["xyz"]), out[p + "infer.sampled_trajectory_10d"][..., :3], 1e-5, "plan positions")
    _close(plan["rotation_6d"], out[p + "infer.sampled_trajectory_10d"][..., 3:9], 1e-5, "plan rotations (6D)")
    ref = out[p + "infer.trajectory"]  # relative xyz, wxyz quaternion, open probability
    _close(plan["xyz"], ref[..., :3], 1e-5, "final plan, metres")
    _close(plan["open"], ref[..., 7], 1e-5, "final openness")
    ref_m = torch.from_numpy(quat_to_matrix(ref[..., [4, 5, 6, 3]].double().numpy()))  # wxyz -> xyzw
    _close(sixd_to_matrix(plan["rotation_6d"]), ref_m, 1e-5, "final rotations")


@pytest.mark.parametrize("i", [0, 1])
def test_the_training_loss_matches_3dda(case, i):
    from el3dd_core.geometry.rotations import matrix_to_6d, quat_to_matrix

    model, out, inputs = case["model"], case["out"], case["inputs"]
    p = f"b1_sample{i}."
    gt = inputs["gt_trajectory"][i:i + 1]
    m = torch.from_numpy(quat_to_matrix(gt[..., [4, 5, 6, 3]].double().numpy())).float()  # wxyz -> xyzw
    grip = inputs["curr_gripper"][i:i + 1]
    state = torch.zeros(1, grip.shape[1], 10)
    state[..., :3] = grip[..., :3]
    batch = {"pcd": inputs["pcd"][i:i + 1], "rgb": inputs["rgb"][i:i + 1], "curr_gripper": state,
             "text": inputs["instruction"][i:i + 1], "trajectory": torch.cat([gt[..., :3], matrix_to_6d(m)], -1),
             "trajectory_open": gt[..., 7:8]}
    eps = out[p + "loss.noise"]
    noise = (out[p + "loss.timesteps"].long(), eps[..., :3], eps[..., 3:9])
    with torch.no_grad():
        loss = model.compute_loss(batch, "text", noise=noise)
    terms = out[p + "loss.terms_pos_l1_rot_l1_bce"]
    _close(torch.stack([loss["pos"], loss["rot"], loss["open"]]), terms, 1e-5, "loss terms")
    _close(loss["loss"].reshape(1), out[p + "loss.total"], 1e-5, "total loss")
