"""Shared by the benchmark scripts: print a JSON report and optionally save it; find a policy's run."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path


def machine() -> dict:
    """What a report's timings were measured on. Machines of the same nominal type differ (a CPU without
    AMX trained the desk policy at a third of the steps per minute of one with AMX), so every report
    says which CPU it ran on."""
    info = {"cpu": platform.processor() or platform.machine(), "logical_cpus": os.cpu_count()}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        if line.startswith("model name"):
            info["cpu"] = line.split(":", 1)[1].strip()
        elif line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            info["amx"] = bool({"amx_bf16", "amx_tile"} & flags)
            info["avx512"] = "avx512f" in flags
            break
    try:
        import torch

        info["torch"] = torch.__version__
        if torch.cuda.is_available():  # train-ldm and evaluate compute there by default (--device auto)
            info["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    except ImportError:
        pass
    return info


def emit(report: dict, out: Path | None) -> None:
    """Print the report (with the machine it ran on) and, given ``out``, write it there atomically."""
    report = {**report, "machine": report.get("machine") or machine()}
    text = json.dumps(report, indent=2)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(out)
    print(text)


def run_of(policy: Path) -> Path:
    """The training run a policy folder belongs to: RUN for RUN/final(_ema), RUN for RUN/checkpoints/step_N."""
    return policy.parent if (policy.parent / "train_config.json").exists() else policy.parent.parent
