"""Trajectory-VAE reconstruction on held-out desk episodes: position (mm), rotation (deg) and
gripper-state accuracy of mean-latent reconstructions. Targets: <= 5 mm, <= 3 deg, >= 99 %.

    python benchmarks/vae_reconstruction.py --data data/desk-h5 --out vae_reconstruction.json
    python benchmarks/vae_reconstruction.py --episodes 30      # collects and preprocesses a desk dataset first
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from el3dd_core.training.train_vae import VAETrainConfig, train_vae
from el3dd_core.vae.configuration import VAEConfig
from report import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="A preprocessed dataset (default: collect --episodes on the desk).")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--steps", type=int, default=VAETrainConfig.steps)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--seeds", type=int, default=1, help="train this many VAEs (seeds 0..n-1) and report each")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    data = args.data
    if data is None:
        from el3dd_core.data.collect import CollectConfig, collect
        from el3dd_core.data.preprocess import PreprocessConfig, preprocess

        collect(tmp / "raw", CollectConfig(episodes=args.episodes, seed=1), workers=2)
        preprocess(tmp / "raw", tmp / "h5", PreprocessConfig(), workers=2)
        data = tmp / "h5"
    meta = json.loads((data / "meta.json").read_text())
    runs = []
    for seed in range(args.seeds):
        t = time.perf_counter()
        r = train_vae(data, tmp / f"vae{seed}", VAETrainConfig(steps=args.steps, val_every=0, val_fraction=args.val_fraction,
                                                               seed=seed), VAEConfig())
        runs.append({"seed": seed, "seconds": round(time.perf_counter() - t, 1), **r["validation"],
                     "scale_factor": round(r["scale_factor"], 4)})
    v = runs[0]
    emit({"benchmark": "vae_reconstruction", "data": str(data), "segments": meta["segments"], "frames": meta["frames"],
          "steps": args.steps, "vae": VAEConfig().to_dict() | {"position_bounds": "from the data"}, "runs": runs,
          "targets": {"pos_mm": 5, "rot_deg": 3, "gripper_acc": 0.99},
          "met": all(r["val_pos_mm"] <= 5 and r["val_rot_deg"] <= 3 and r["val_gripper_acc"] >= 0.99 for r in runs)
                 and bool(v)}, args.out)


if __name__ == "__main__":
    main()
