"""Training checkpoints: model + optimizer (+ EMA) as safetensors, trainer state as JSON. No pickles.

A checkpoint folder ``RUN/checkpoints/step_%08d/`` is written under a temporary name and renamed,
and ``RUN/checkpoints/latest`` (a text file) names the newest complete one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


DECAY_EXEMPTIONS = ("none", "biases")


def make_optimizer(params, lr: float, weight_decay: float, exempt: str = "none") -> torch.optim.AdamW:
    """AdamW with torch's fused kernel: one pass over all parameters instead of a few per tensor.

    ``exempt``: "none" (every parameter decays) or "biases" (3DDA's rule: a parameter whose name
    contains "bias" gets no weight decay; ``params`` are then (name, tensor) pairs). 3DDA's list also
    names "LayerNorm.weight", which none of its modules is called, so its norms' scales do decay
    (nickgkan/3d_diffuser_actor, ``main_trajectory_calvin.py:get_optimizer``).

    Why: on a desk-cpu policy (0.95M parameters, one thread) the default update took 13.5 ms of a
    ~110 ms step and the fused one 2.3-4.7 ms (docs/policy.md, 'Training'). The update is
    the same AdamW; its rounding differs from the unfused one's in the last bits, so a run resumed
    from a checkpoint written before (whose saved param groups say ``fused: None``) continues unfused,
    as it started."""
    if exempt not in DECAY_EXEMPTIONS:
        raise ValueError(f"weight decay exemption must be one of {', '.join(DECAY_EXEMPTIONS)}, got {exempt!r}")
    if exempt == "biases":
        named = list(params)
        params = [{"params": [p for n, p in named if "bias" not in n]},
                  {"params": [p for n, p in named if "bias" in n], "weight_decay": 0.0}]
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)


def _optimizer_tensors(opt: torch.optim.Optimizer, names: dict[int, str]) -> tuple[dict, dict]:
    tensors, scalars = {}, {}
    state = opt.state_dict()
    for pid, st in state["state"].items():
        name = names[pid]
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{name}::{k}"] = v.detach().cpu().contiguous().clone()
            else:
                scalars[f"{name}::{k}"] = v
    return tensors, {"scalars": scalars, "param_groups": state["param_groups"]}


def save_checkpoint(run: Path, step: int, model: torch.nn.Module, opt: torch.optim.Optimizer,
                    ema: dict[str, torch.Tensor] | None, trainer_state: dict, processor: dict | None = None) -> Path:
    """``processor``: a policy's processor.json, kept in the checkpoint so that ``el3dd export-policy`` can
    make it a loadable policy before the run has finished."""
    ckdir = run / "checkpoints"
    ckdir.mkdir(parents=True, exist_ok=True)
    final = ckdir / f"step_{step:08d}"
    tmp = ckdir / f".step_{step:08d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp)
    tensors, meta = _optimizer_tensors(opt, dict(enumerate(_optimizer_order(opt, model))))
    save_file(tensors, str(tmp / "optimizer.safetensors"))
    if ema is not None:
        save_file({k: v.detach().cpu().contiguous() for k, v in ema.items()}, str(tmp / "ema.safetensors"))
    if processor is not None:
        (tmp / "processor.json").write_text(json.dumps(processor, indent=2, sort_keys=True) + "\n")
    (tmp / "trainer_state.json").write_text(json.dumps({**trainer_state, "optimizer": meta, "step": step}, indent=2))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    latest = ckdir / "latest"
    latest_tmp = ckdir / ".latest.tmp"
    latest_tmp.write_text(final.name + "\n")
    os.replace(latest_tmp, latest)
    return final


def latest_checkpoint(run: Path) -> Path | None:
    f = run / "checkpoints" / "latest"
    if not f.exists():
        return None
    path = run / "checkpoints" / f.read_text().strip()
    return path if path.exists() else None


def resume_point(run: Path, resume: bool) -> Path | None:
    """The checkpoint to continue from (None: start fresh); refuses to overwrite a run or to
    resume one that has no complete checkpoint. Shared by train-ldm and train-vae."""
    started = (run / "train_config.json").exists()
    if started and not resume:
        raise ValueError(f"{run}: already holds a training run; pass --resume to continue it or choose another --out")
    ckpt = latest_checkpoint(run) if resume else None
    if resume and ckpt is None and started:
        raise ValueError(f"{run}: has no complete checkpoint to resume from")
    return ckpt


def _optimizer_order(opt: torch.optim.Optimizer, model: torch.nn.Module) -> list[str]:
    """The names of the optimizer's parameters in its own order (group by group), which its state
    dict's integer ids follow: with several param groups this is not the model's order."""
    names = {id(p): n for n, p in model.named_parameters()}
    return [names[id(p)] for group in opt.param_groups for p in group["params"]]


def load_optimizer(opt: torch.optim.Optimizer, model: torch.nn.Module, ckpt: Path) -> None:
    meta = json.loads((ckpt / "trainer_state.json").read_text())["optimizer"]
    tensors = load_file(str(ckpt / "optimizer.safetensors"))
    trainable = _optimizer_order(opt, model)
    state = {}
    for i, name in enumerate(trainable):
        st = {k.split("::", 1)[1]: v for k, v in tensors.items() if k.split("::", 1)[0] == name}
        st.update({k.split("::", 1)[1]: v for k, v in meta["scalars"].items() if k.split("::", 1)[0] == name})
        if st:
            state[i] = st
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
