"""Training throughput (samples/s, forward + backward + AdamW step) at a preset, with the frozen trunk
run on pixels versus its features read from the feature cache. Random weights, synthetic batch.
Reference: 3DDA's own code (nickgkan/3d_diffuser_actor) does forward+backward of 4 samples in ~1.0 s on 2 threads.

    python benchmarks/train_throughput.py --threads 2 --out benchmarks/results/train_throughput.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from el3dd_core.policy.configuration import preset
from el3dd_core.policy.modeling import DiffuserActor
from report import emit


def _batch(cfg, b: int, trunk=None) -> dict:
    s = cfg.image_size
    g = torch.Generator().manual_seed(0)
    batch = {"rgb": torch.rand(b, cfg.num_cameras, 3, s, s, generator=g),
             "pcd": torch.rand(b, cfg.num_cameras, 3, s, s, generator=g) * 0.4,
             "curr_gripper": torch.zeros(b, cfg.history, 10), "text": torch.randn(b, cfg.text_tokens, cfg.text_dim, generator=g),
             "trajectory": torch.randn(b, cfg.num_poses, 9, generator=g) * 0.05,
             "trajectory_open": torch.ones(b, cfg.num_poses, 1)}
    if trunk is not None:  # what the feature cache would hold for these images
        feats = trunk(batch.pop("rgb").flatten(0, 1), ("res3", "res4", "res5"))
        batch["features"] = {k: v.unflatten(0, (b, cfg.num_cameras)) for k, v in feats.items()}
    return batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="3dda-calvin")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = preset(args.preset)
    cfg.backbone_weights = "random"
    torch.manual_seed(0)
    model = DiffuserActor(cfg)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-4)
    report = {"benchmark": "train_throughput", "preset": args.preset, "batch": args.batch, "threads": args.threads}
    modes = {"pixels": None}
    if cfg.backbone == "clip_rn50":
        modes["cached_features"] = model.encoder.trunk
    for name, trunk in modes.items():
        batch = _batch(cfg, args.batch, trunk)
        times = []
        for i in range(args.steps + 1):
            t = time.perf_counter()
            loss = model.compute_loss(batch, "text", torch.Generator().manual_seed(i))["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i:  # the first step warms up
                times.append(time.perf_counter() - t)
        sec = float(np.median(times))
        report[name] = {"seconds_per_step": round(sec, 3), "samples_per_s": round(args.batch / sec, 2)}
    emit(report, args.out)


if __name__ == "__main__":
    main()
