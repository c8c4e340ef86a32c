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

def dda_calvin_processor(text_weights: str | None = "openai", action_bounds: dict | None = None) -> dict:
    """3DDA's CALVIN processor: what turns an observation and a sentence into its model's inputs.

    Both cameras at 200 x 200 (the gripper's 84 x 84 bilinearly upsized), cropped to rows and columns
    20:180; the sentence with "." appended through CLIP's ViT-B/32 text tower (the weights of
    transformers' ``openai/clip-vit-base-patch32``), per-token ``last_hidden_state``, padded with the
    end-of-text token to 16 tokens, all attended to (``ClipTextEncoder(tokens="3dda")``)."""
    proc = {"cameras": ["static", "gripper"], "resize": 200, "crop": [20, 180],
            "text_encoder": {"kind": "clip", "model": "ViT-B-32", "weights": text_weights, "tokens": "3dda"}}
    if action_bounds is not None:
        proc["action_bounds"] = action_bounds
    return proc


def read_action_bounds(path: str | Path) -> dict:
    """xyz clipping bounds from a CALVIN ``statistics.yaml`` (``act_min_bound`` / ``act_max_bound``),
    as 3DDA's evaluation reads them (``--calvin_gripper_loc_bounds``)."""
    import yaml

    path = Path(path)
    try:
        stats = yaml.safe_load(path.read_text())
        lo, hi = [float(v) for v in stats["act_min_bound"][:3]], [float(v) for v in stats["act_max_bound"][:3]]
    except FileNotFoundError:
        raise ImportError3DDA(f"{path}: no such file") from None
    except (yaml.YAMLError, KeyError, TypeError, ValueError, IndexError) as e:
        raise ImportError3DDA(f"{path}: not a CALVIN statistics.yaml with act_min_bound/act_max_bound "
                              f"({type(e).__name__})") from None
    if len(lo) != 3 or len(hi) != 3 or any(a > b for a, b in zip(lo, hi)):
        raise ImportError3DDA(f"{path}: act_min_bound/act_max_bound do not give 3 increasing xyz bounds")
    return {"min": lo, "max": hi}


class ImportError3DDA(ValueError):
    """A file that is not a loadable 3DDA checkpoint; the message names the file and the problem."""


def el3dd_key(key: str) -> str | None:
    """The el3dd name of a 3DDA key, or None when it is on ``IGNORED``."""
    if any(re.fullmatch(pattern, key) for pattern, _ in IGNORED):
        return None
    for pattern, repl in RENAMES:
        if re.match(pattern, key):
            key = re.sub(pattern, repl, key, count=1)
            break
    return key.replace(".adaln.modulation.", ".adaln.proj.")  # el3dd's AdaLN (layers.AdaLN) names it proj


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
    if rot != 6:  # quaternion heads (rotation_parametrization "quat") are not 3DDA's CALVIN model
        raise ImportError3DDA(f"{path}: rotation head of size {rot}; el3dd runs 3DDA's 6D rotations only")
    text_dim = state["encoder.instruction_encoder.weight"].shape[1]
    cfg = preset("3dda-calvin")
    # 3DDA pads its sentences to 16 tokens and never cuts a longer one: no limit here either.
    return PolicyConfig.from_dict({**cfg.to_dict(), "embedding_dim": int(dim), "history": int(history),
                                   "text_dim": int(text_dim), "text_tokens": 77})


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


def import_3dda(ckpt: str | Path, out: str | Path, text_weights: str | None = "openai",
                statistics: str | Path | None = None) -> dict:
    """Write the el3dd policy folder of a 3DDA checkpoint (``out`` must not exist); returns a summary.

    ``text_weights``: the CLIP text tower's weights for the processor ("openai", a local open_clip
    checkpoint, or None for random ones). ``statistics``: a CALVIN ``statistics.yaml`` whose action
    bounds clip the planned positions at evaluation, as 3DDA's evaluation does."""
    from el3dd_core.io import atomic_path
    from el3dd_core.policy.modeling import DiffuserActor

    out = Path(out)
    if out.exists():
        raise ImportError3DDA(f"{out}: already exists; choose a new folder for the imported policy")
    bounds = read_action_bounds(statistics) if statistics is not None else None
    state = read_checkpoint(ckpt)
    cfg = config_from_state(state, ckpt)
    model = DiffuserActor(cfg, load_backbone_weights=False)
    load_3dda_state(model, state, ckpt)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    model.save_pretrained(tmp)
    with atomic_path(tmp / "processor.json") as f:
        f.write_text(json.dumps(dda_calvin_processor(text_weights, bounds), indent=2) + "\n")
    info = {"source": "3dda", "checkpoint": str(ckpt), "history": cfg.history, "embedding_dim": cfg.embedding_dim,
            "keys": len(state), "ignored": sorted(k for k in state if el3dd_key(k) is None)}
    with atomic_path(tmp / "import.json") as f:
        f.write_text(json.dumps(info, indent=2) + "\n")
    tmp.rename(out)
    return info
