"""Trained VAEs' reconstruction of interval-start trajectories against those of the other frames.

A policy trained with ``--observations frames`` or ``mixed`` encodes the trajectory from every frame
to its next keypose through the VAE; this shows how well each VAE reconstructs those (held-out and
training episodes, mean-latent reconstructions, the metrics of ``el3dd train-vae``).

    python benchmarks/vae_frames.py --data data/desk-h5 --vae runs/vae runs/vae-mixed --out benchmarks/results/vae_frames.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from el3dd_core.training.train_policy import split_files
from el3dd_core.training.train_vae import load_targets, reconstruction_errors
from el3dd_core.vae.modeling import TrajectoryVAE
from report import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="A preprocessed dataset.")
    ap.add_argument("--vae", type=Path, nargs="+", required=True, help="VAE folders (train-vae --out, or their final/).")
    ap.add_argument("--train-episodes", type=int, default=60, help="Training episodes to score (the first N).")
    ap.add_argument("--val-fraction", type=float, default=0.1, help="As the VAEs were trained with.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    meta = json.loads((args.data / "meta.json").read_text())
    source = meta.get("targets", "states")
    train, val = split_files(meta["files"], args.val_fraction)
    report = {"benchmark": "vae_frames", "data": str(args.data), "vaes": {}}
    splits = {"train": train[: args.train_episodes], "held_out": val}
    for path in args.vae:
        vae = TrajectoryVAE.from_pretrained(path)
        rows = {}
        for split, files in splits.items():
            starts = load_targets(args.data, files)
            frames = load_targets(args.data, files, "frames", source)  # interval starts included, once each
            is_start = _start_rows(frames[0], starts[0])
            rows[f"{split}/interval_starts"] = {"n": len(starts[0]), **reconstruction_errors(vae, *starts)}
            others = tuple(x[~is_start] for x in frames)
            rows[f"{split}/other_frames"] = {"n": len(others[0]), **reconstruction_errors(vae, *others)}
        report["vaes"][str(path)] = rows
    emit(report, args.out)


def _start_rows(frames: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Which rows of the frames' targets are interval starts (the same arrays, so exact matches)."""
    keys = {row.numpy().tobytes() for row in starts.flatten(1)}
    return torch.tensor([row.numpy().tobytes() in keys for row in frames.flatten(1)], dtype=torch.bool)


if __name__ == "__main__":
    main()
