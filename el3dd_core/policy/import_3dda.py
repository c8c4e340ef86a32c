"""``el3dd import-3dda``: a 3D Diffuser Actor checkpoint as an el3dd policy folder.

3DDA's training (nickgkan/3d_diffuser_actor, ``main_trajectory_calvin.py``) saves
``{"weight": state_dict, "optimizer": ..., "iter": ..., "best_loss": ...}`` with ``torch.save``;
under DistributedDataParallel (its CALVIN script always) every key starts with ``module.``. The file
is read with ``torch.load(weights_only=True)``, which unpickles tensors and plain containers only, so
no code in it can run.

The mapping is strict: every key is loaded (shape-checked) into the ``layout = "3dda"`` model, whose
parameters carry 3DDA's names, or is on ``IGNORED``: what 3DDA's state dict holds and its forward
never reads. A missing or unknown key is an error that lists it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from el3dd_core.policy.configuration import PolicyConfig, preset

# What 3DDA's state dict holds that its CALVIN forward never computes with.
IGNORED = (
    # CLIP's attention pool: ModifiedResNetFeatures returns the stage outputs before it
    (r"encoder\.backbone\.attnpool\..*", "CLIP's attention pool (never run by 3DDA's trunk)"),
    # the FPN levels other than stride 8: 3DDA builds all five and reads only res3
    (r"encoder\.feature_pyramid\.inner_blocks\.[01]\..*", "FPN laterals of res1/res2 (unread levels)"),
    (r"encoder\.feature_pyramid\.layer_blocks\.[0134]\..*", "FPN outputs other than res3 (unread levels)"),
    (r"encoder\.goal_gripper_embed\.weight", "goal gripper embedding (unused in CALVIN's model)"),
    # the trajectory-language layer is built with a feed-forward it is told not to apply
    (r"prediction_head\.traj_lang_attention\.0\.layers\.0\.(ffn_12|norm_122)\..*",
     "feed-forward of the trajectory-language layer (apply_ffn=False)"),
)

RENAMES = (
    (r"encoder\.backbone\.", "encoder.trunk.visual."),
    (r"encoder\.feature_pyramid\.inner_blocks\.2\.0\.", "encoder.fpn.lateral.res3."),
    (r"encoder\.feature_pyramid\.inner_blocks\.3\.0\.", "encoder.fpn.lateral.res4."),
    (r"encoder\.feature_pyramid\.inner_blocks\.4\.0\.", "encoder.fpn.lateral.res5."),
    (r"encoder\.feature_pyramid\.layer_blocks\.2\.0\.", "encoder.fpn.out."),
    (r"encoder\.instruction_encoder\.", "encoder.text_proj."),
    (r"encoder\.vl_attention\.0\.layers\.", "encoder.vl_layers."),
    (r"encoder\.curr_gripper_embed\.", "denoiser.curr_gripper_embed."),
    (r"encoder\.gripper_context_head\.", "denoiser.gripper_context_head."),
    (r"prediction_head\.traj_lang_attention\.0\.layers\.0\.", "denoiser.traj_lang_attention."),
    (r"prediction_head\.", "denoiser."),
)

# 3DDA's CALVIN processor: what turns an observation and a sentence into its model's inputs.
DDA_CALVIN_PROCESSOR = {
    "cameras": ["static", "gripper"],
    "image_resize": 200,  # the static 200 x 200 and the gripper's 84 x 84, bilinearly, to 200 x 200
    "image_crop": [20, 180],  # rows and columns 20:180 -> 160 x 160
    "text_encoder": "clip-text:openai/clip-vit-base-patch32",  # CLIPTextModel's last_hidden_state
    "text_tokens": 16,  # padded to 16 tokens, no mask
    "text_suffix": ".",  # the sentence with "." appended
    "euler_convention": "XYZ",  # pytorch3d's euler_angles_to_matrix(.., "XYZ") = Rx Ry Rz (see below)
    "quaternion_format": "wxyz",
}


class ImportError3DDA(ValueError):
    """A file that is not a loadable 3DDA checkpoint; the message names the file and the problem."""


def el3dd_key(key: str) -> str | None:
    """The el3dd name of a 3DDA key, or None when it is on ``IGNORED``."""
    if any(re.fullmatch(pattern, key) for pattern, _ in IGNORED):
        return None
    for pattern, repl in RENAMES:
        if re.match(pattern, key):
            return re.sub(pattern, repl, key, count=1)
    return key


def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The state dict of a 3DDA ``.pth`` (``{"weight": ...}`` or a bare state dict), ``module.`` removed."""
    path = Path(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ImportError3DDA(f"{path}: no such file") from None
    except Exception as e:  # noqa: BLE001 - weights_only refuses anything but tensors and containers
        raise ImportError3DDA(f"{path}: not a loadable torch checkpoint ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''})") from None
    state = raw.get("weight", raw) if isinstance(raw, dict) else None
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ImportError3DDA(f"{path}: holds no state dict (3DDA saves one under 'weight')")
    return {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}


def config_from_state(state: dict[str, torch.Tensor], path: str | Path = "checkpoint") -> PolicyConfig:
    """The ``3dda-calvin`` config with the sizes the weights have (width, history, rotation)."""
    need = ("encoder.curr_gripper_embed.weight", "prediction_head.rotation_predictor.2.weight")
    for k in need:
        if k not in state:
            raise ImportError3DDA(f"{path}: not a 3DDA DiffuserActor state dict (no {k})")
    history, dim = state["encoder.curr_gripper_embed.weight"].shape
    rot = state["prediction_head.rotation_predictor.2.weight"].shape[0]
    if rot != 6:
        raise ImportError3DDA(f"{path}: rotation head of size {rot}; el3dd runs 3DDA's 6D rotations only")
    text_dim = state["encoder.instruction_encoder.weight"].shape[1]
    cfg = preset("3dda-calvin")
    return PolicyConfig.from_dict({**cfg.to_dict(), "embedding_dim": int(dim), "history": int(history),
                                   "text_dim": int(text_dim)})


def load_3dda_state(model: torch.nn.Module, state: dict[str, torch.Tensor], path: str | Path = "checkpoint") -> None:
    """Load a 3DDA state dict into a ``layout = "3dda"`` model, strictly."""
    own = model.state_dict()
    mapped, unknown, wrong = {}, [], []
    for k, v in state.items():
        name = el3dd_key(k)
        if name is None:
            continue
        if name not in own:
            unknown.append(k)
        elif own[name].shape != v.shape:
            wrong.append(f"{k} {tuple(v.shape)} (el3dd {tuple(own[name].shape)})")
        else:
            mapped[name] = v.to(own[name].dtype)
    missing = sorted(set(own) - set(mapped))
    problems = []
    if unknown:
        problems.append(f"unknown keys {sorted(unknown)}")
    if missing:
        problems.append(f"missing keys {missing}")
    if wrong:
        problems.append(f"wrong shapes {wrong}")
    if problems:
        raise ImportError3DDA(f"{path}: does not map onto 3DDA's CALVIN model: {'; '.join(problems)}")
    model.load_state_dict(mapped, strict=True)


def import_3dda(ckpt: str | Path, out: str | Path) -> Path:
    """Write the el3dd policy folder of a 3DDA checkpoint; returns its path."""
    from el3dd_core.io import atomic_path
    from el3dd_core.policy.modeling import DiffuserActor

    state = read_checkpoint(ckpt)
    cfg = config_from_state(state, ckpt)
    model = DiffuserActor(cfg, load_backbone_weights=False)
    load_3dda_state(model, state, ckpt)
    out = Path(out)
    model.save_pretrained(out)
    processor = {**DDA_CALVIN_PROCESSOR, "source": "3dda", "checkpoint": Path(ckpt).name}
    with atomic_path(out / "processor_3dda.json") as tmp:
        tmp.write_text(json.dumps(processor, indent=2) + "\n")
    return out
