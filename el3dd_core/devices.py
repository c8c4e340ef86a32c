"""Which torch device a command computes on: ``--device auto|cpu|cuda|cuda:N``.

"auto" is a CUDA GPU when torch sees one, else the CPU. Under torchrun (``LOCAL_RANK`` set) "auto"
and "cuda" mean this process's own GPU, ``cuda:LOCAL_RANK``, as one process per GPU expects; an
explicit ``cuda:N`` is taken as given. Why one resolver: training, evaluation and the demo must agree,
and a GPU asked for on a machine without one must be a one-line error, not a CPU run that looks fine.

Everything random is drawn on the CPU (``torch.Generator()``) and moved, so a seed gives the same
noise on every device; the arithmetic after it differs between devices in the last bits only.
"""

from __future__ import annotations

import os
import re

import torch

def check_device_name(name: str) -> None:
    """The spelling alone (no GPU query): for config validation on any machine."""
    if name not in ("auto", "cpu", "cuda") and not re.fullmatch(r"cuda:\d+", name):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N; got {name!r}")


def resolve_device(name: str = "auto") -> torch.device:
    check_device_name(name)
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        built = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"device {name!r}: torch {torch.__version__} ({built}) sees no CUDA GPU; use --device cpu or auto")
    index = int(name.split(":")[1]) if ":" in name else int(os.environ.get("LOCAL_RANK", "0"))
    count = torch.cuda.device_count()
    if index >= count:
        raise ValueError(f"device {name!r}: GPU {index} asked for, {count} visible (CUDA_VISIBLE_DEVICES, LOCAL_RANK)")
    return torch.device("cuda", index)


def to_device(x, device: torch.device):
    """Every tensor of a (nested) batch moved to ``device``; on the CPU the same tensors, not copies."""
    if isinstance(x, torch.Tensor):
        return x.to(device)
    if isinstance(x, dict):
        return {k: to_device(v, device) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_device(v, device) for v in x)
    return x


def seeded_randn(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Standard normal noise drawn with ``generator`` on its own device (the CPU for el3dd's seeded
    generators), then put where ``like`` lives, in its dtype."""
    device = generator.device if generator is not None else like.device
    return torch.randn(shape, generator=generator, dtype=like.dtype, device=device).to(like.device)
