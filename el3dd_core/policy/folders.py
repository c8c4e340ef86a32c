"""Which folder holds the policy a path names: a policy folder itself, or a ``train-ldm`` run's
``final_ema`` or ``final``. Shared by ``Policy.from_pretrained`` and ``el3dd evaluate``."""

from __future__ import annotations

import json
from pathlib import Path



class CheckpointError(ValueError):
    """A checkpoint folder that cannot be loaded (into this architecture); the message says why."""


def policy_folder(path: str | Path) -> Path:
    """The policy folder ``path`` names: a folder holding processor.json + weights, or a ``train-ldm``
    run folder, meaning its EMA weights (``final_ema``) when the run trained with an EMA, else ``final``.

    A run trained with an EMA: ``final_ema`` holds a policy and the run's ``train_config.json`` (when it
    has a readable one) gives a nonzero ``ema_decay``, so a ``final_ema`` left from an earlier run in the
    folder is not taken for this run's weights."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: no such file or folder")
    if not (p / "processor.json").exists():
        if (p / "final_ema" / "processor.json").exists() and _trained_with_ema(p):
            p = p / "final_ema"
        elif (p / "final" / "processor.json").exists():
            p = p / "final"
    if not (p / "processor.json").exists() or not (p / "model.safetensors").exists():
        raise CheckpointError(f"{p}: holds no el3dd policy (expected model.safetensors, config.json and processor.json, "
                         "as written by el3dd train-ldm)")
    try:
        json.loads((p / "processor.json").read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{p / 'processor.json'}: not valid JSON ({e})") from None
    return p


def _trained_with_ema(run: Path) -> bool:
    try:
        return bool(json.loads((run / "train_config.json").read_text())["train"]["ema_decay"])
    except (OSError, ValueError, KeyError, TypeError):  # no readable run config: final_ema says it
        return True
