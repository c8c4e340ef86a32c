"""``el3dd export-policy``: a training checkpoint's weights, last or averaged, as a policy folder that
``el3dd evaluate`` and ``el3dd visualize --policy`` load.

Why: train-ldm writes a loadable policy only at the end of a run (``final``, and ``final_ema`` with
``ema_decay``). An intermediate checkpoint, or a run stopped before its end, holds the same weights in
``RUN/checkpoints/step_N`` but not the processor (what turns an observation and a sentence into the
model's inputs). Which checkpoint closes the loop best is a question a user asks (the last weights of a
desk hour jump from one checkpoint to the next: docs/policy.md, 'Training'), and it needs this.

The folder written is what train-ldm writes for ``final``/``final_ema``: ``config.json``,
``model.safetensors`` (the EMA's values in place of the trainable weights for ``--weights ema``),
``processor.json``, plus ``export.json`` saying where it came from. Everything is read from
safetensors and JSON, so an untrusted checkpoint executes no code.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

WEIGHTS = ("ema", "last")


class ExportError(ValueError):
    """A checkpoint that cannot be exported; the message names the file and the problem."""


def checkpoint_folder(path: Path) -> Path:
    """``path`` itself when it is a checkpoint (``step_N``), else a run folder's latest checkpoint."""
    from el3dd_core.training.checkpoint import latest_checkpoint

    if (path / "trainer_state.json").exists():
        return path
    if (path / "checkpoints").is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise ExportError(f"{path / 'checkpoints'}: holds no complete checkpoint")
        return latest
    if not path.exists():
        raise ExportError(f"{path}: no such folder")
    raise ExportError(f"{path}: neither a train-ldm checkpoint (RUN/checkpoints/step_N) nor a run folder")


def find_processor(ckpt: Path) -> dict:
    """The checkpoint's own ``processor.json`` (written since this command exists), else the run's
    (``final`` or ``final_ema``: train-ldm fixes the processor when a run starts, so it is the same)."""
    run = ckpt.parent.parent
    for p in (ckpt / "processor.json", run / "final" / "processor.json", run / "final_ema" / "processor.json"):
        if p.exists():
            try:
                return json.loads(p.read_text())
            except json.JSONDecodeError as e:
                raise ExportError(f"{p}: not valid JSON ({e.msg})") from None
    raise ExportError(f"{ckpt}: has no processor.json, and neither has {run / 'final'}; checkpoints written before "
                      "el3dd export-policy existed get it when their run finishes (resume it with train-ldm --resume)")


def load_ema_into(model, ema: dict) -> list[str]:
    """Copy the moving average's values onto ``model``'s parameters of the same names, as train-ldm does for
    ``final_ema``; -> the names that fit no parameter (nothing is copied then)."""
    import torch

    params = dict(model.named_parameters())
    wrong = sorted(k for k, v in ema.items() if k not in params or params[k].shape != v.shape)
    if not wrong:
        with torch.no_grad():
            for k, v in ema.items():
                params[k].copy_(v)
    return wrong


def export_policy(checkpoint: str | Path, out: str | Path, weights: str = "ema") -> dict:
    """Write ``out`` from ``checkpoint`` (a step folder or a run, its latest); -> what ``export.json`` says."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from el3dd_core.io import write_json
    from el3dd_core.policy.modeling import CheckpointError, DiffuserActor

    if weights not in WEIGHTS:
        raise ExportError(f"--weights must be one of {', '.join(WEIGHTS)}, got {weights!r}")
    ckpt, out = checkpoint_folder(Path(checkpoint)), Path(out)
    if out.exists():
        raise ExportError(f"{out}: already exists; choose another --out")
    processor = find_processor(ckpt)
    try:
        step = json.loads((ckpt / "trainer_state.json").read_text()).get("step")
    except (json.JSONDecodeError, AttributeError) as e:
        raise ExportError(f"{ckpt / 'trainer_state.json'}: not a trainer state ({e})") from None
    try:
        model = DiffuserActor.from_pretrained(ckpt)
    except CheckpointError as e:
        raise ExportError(str(e)) from None
    if weights == "ema":
        ema_file = ckpt / "ema.safetensors"
        if not ema_file.exists():
            raise ExportError(f"{ckpt}: has no ema.safetensors (the run was trained without the EMA, ema_decay 0); use --weights last")
        try:
            ema = load_file(str(ema_file))
        except (SafetensorError, OSError) as e:
            raise ExportError(f"{ema_file}: cannot be read ({e})") from None
        wrong = load_ema_into(model, ema)
        if wrong:
            raise ExportError(f"{ema_file}: does not fit the checkpoint's model (unknown or misshapen: {wrong[:3]})")
    tmp = out.with_name(f".{out.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        model.save_pretrained(tmp)
        write_json(tmp / "processor.json", processor)
        info = {"checkpoint": str(ckpt.resolve()), "step": step, "weights": weights}
        write_json(tmp / "export.json", info)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {**info, "out": str(out)}
