"""Shared by the benchmark scripts: print a JSON report and optionally save it; find a policy's run."""

from __future__ import annotations

import json
from pathlib import Path


def emit(report: dict, out: Path | None) -> None:
    text = json.dumps(report, indent=2)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    print(text)


def run_of(policy: Path) -> Path:
    """The training run a policy folder belongs to: RUN for RUN/final(_ema), RUN for RUN/checkpoints/step_N."""
    return policy.parent if (policy.parent / "train_config.json").exists() else policy.parent.parent
