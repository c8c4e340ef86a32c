"""What decides the last bits of a policy's arithmetic, recorded beside evaluation results.

Why: a closed loop amplifies rounding. The same desk policy on the same 100 chains and seeds ran
the same course in only 24 of them when torch, MKL and oneDNN were held to AVX2 kernels instead of
AVX-512 (docs/evaluation.md, 'Parallel and distributed'), and one worker's thread count changes the order of its
sums, so a chain's course also depends on the threads per worker. An evaluation repeats
bit for bit only in the same context: the same CPU (its vector instructions), torch build, thread
count and kernel-selection variables. ``evaluate`` stamps each chain with the context's short id,
so a folder resumed or merged across machines says which chains ran where.
"""

from __future__ import annotations

import hashlib
import json
import os
from importlib import metadata
from pathlib import Path

# Environment variables that choose which kernels MKL, oneDNN and torch's own vector code run.
KERNEL_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ONEDNN_MAX_CPU_ISA",
                    "DNNL_MAX_CPU_ISA", "ONEDNN_DEFAULT_FPMATH_MODE")


def _cpu() -> dict:
    """Model name and family/model/stepping from /proc/cpuinfo (where there is one)."""
    info: dict = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    keys = {"model name": "cpu", "cpu family": "family", "model": "model", "stepping": "stepping"}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in keys and keys[key] not in info:
            info[keys[key]] = value.strip()
        if not line.strip() and info:  # the first processor's block is enough
            break
    return info


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def numerics_context(device: str = "cpu", threads: int | None = None) -> dict:
    """The context of this process's arithmetic on ``device`` ("cpu" or "cuda[:N]"), with ``id``:
    the first 8 hex digits of a hash of everything else."""
    import torch

    ctx: dict = {"torch": torch.__version__, "numpy": _version("numpy"), "pybullet": _version("pybullet"),
                 "threads": threads if threads is not None else torch.get_num_threads(), **_cpu(),
                 "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    kernels = {k: os.environ[k] for k in KERNEL_VARIABLES if k in os.environ}
    if kernels:
        ctx["kernel_variables"] = kernels
    if device.startswith("cuda"):
        index = int(device.split(":")[1]) if ":" in device else torch.cuda.current_device()
        ctx.update(gpu=torch.cuda.get_device_name(index), cuda=torch.version.cuda,
                   cudnn=torch.backends.cudnn.version(), tf32=torch.backends.cuda.matmul.allow_tf32)
    digest = hashlib.sha256(json.dumps(ctx, sort_keys=True).encode()).hexdigest()
    return {"id": digest[:8], **ctx}
