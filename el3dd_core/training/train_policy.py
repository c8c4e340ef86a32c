"""Training the action-space policy (3DDA, the baseline of the EL3DD ablation).

Determinism and resumption: the batch of step ``k`` (sample indices, diffusion steps and noise)
is drawn from a generator seeded by ``(seed, k)`` alone, so a run resumed from the checkpoint of
step ``k`` continues bit-exactly. Under torchrun each rank builds its slice of the same global
batch, DistributedDataParallel averages the gradients, and rank 0 writes the checkpoints, so W
processes give the weights of one process with the same global batch.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch

from el3dd_core.devices import resolve_device
from el3dd_core.policy.configuration import PolicyConfig

# The run's steps and what they share; re-exported here, where callers and tests import them from.
from el3dd_core.training.loop import (  # noqa: F401
    RESUME_FIXED_FIELDS,
    _camera_shapes,
    _collate,
    add_instruction_noise,
    ema_decay_at,
    learning_rate,
    rank_slices,
    run_training,
    split_files,
    started_options,
    update_ema,
    validate,
)

from el3dd_core.training.config import COMPILE_MODES, TrainConfig  # noqa: F401


def unfinished_schedule(cfg: TrainConfig, step: int) -> str | None:
    """A one-line note when training stopped (by ``max_minutes``) at ``step`` before a cosine schedule
    reached 0, else None. Why: the cosine's horizon is ``steps``, not the clock, so a budgeted run with
    too many steps ends at a rate the schedule never meant to stop at (measured on the desk: with the desk
    recipe's step count, a slower machine would have stopped at 2.8e-4 of a 1.2e-3 peak)."""
    if cfg.lr_schedule != "cosine" or step >= cfg.steps:
        return None
    return (f"the clock stopped the cosine schedule at step {step} of {cfg.steps}, at rate "
            f"{learning_rate(cfg, max(0, step - 1)):.3g} (peak {cfg.lr:.3g}), not 0: give --steps what "
            f"--max-minutes trains on this machine for the rate to decay")


def _dist(device: torch.device) -> tuple[int, int, bool]:
    """(rank, world size, whether this call started the process group) under torchrun, else (0, 1, False).
    NCCL for GPUs, gloo for CPU processes: the backend follows the device the run computes on, not whether
    the machine has a GPU."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        started = not dist.is_initialized()
        if started:
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        return dist.get_rank(), dist.get_world_size(), started
    return 0, 1, False


def train(data: str | Path, run: str | Path, cfg: TrainConfig, resume: bool = False,
          on_step: Callable[[int, dict], None] | None = None, policy_config: PolicyConfig | None = None) -> dict:
    """Train a policy on ``data`` into the run folder ``run`` (one process, or each of torchrun's).

    Under torchrun every process returns only once rank 0 has written the final weights, and a process
    group this call started is destroyed before it returns or raises. Why: a process that left with its
    gloo group alive while rank 0 was still saving could die at interpreter exit with SIGABRT (seen once in
    CI), failing a run whose weights were fine."""
    device = resolve_device(cfg.device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    rank, world, started_group = _dist(device)
    try:
        result = run_training(Path(data), Path(run), cfg, resume, on_step, policy_config, device, rank, world)
        if world > 1:
            import torch.distributed as dist

            dist.barrier()  # rank 0 has written final/ and final_ema/
        return result
    finally:
        if started_group:
            import torch.distributed as dist

            dist.destroy_process_group()
