"""EL3DD's components on this machine: inference latency of latent versus action-space diffusion
at the same config and step count, and the training-step cost of each component.

Random weights, synthetic batches (the cost does not depend on the weights). The latent model
uses a default-size trajectory VAE (4 x 8 latent); the lseg rows use the tiny LSeg (the full one
costs 9-10 s per 384^2 image on a 2-core CPU, and is meant to run through the feature cache).

    python benchmarks/components_cost.py --preset desk-cpu --out benchmarks/results/components_cost_desk-cpu.json
    python benchmarks/components_cost.py --preset 3dda-calvin --out benchmarks/results/components_cost_3dda-calvin.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from el3dd_core.policy.configuration import preset
from el3dd_core.policy.modeling import DiffuserActor
from el3dd_core.vae.configuration import VAEConfig
from report import emit


def _model(name: str, diffusion: str, components: tuple[str, ...]) -> DiffuserActor:
    cfg = preset(name)
    if cfg.backbone == "clip_rn50":
        cfg.backbone_weights = "random"
    if "sbert" in components:
        cfg.sbert_dim = 768
    if "lseg" in components:
        cfg.backbone, cfg.lseg_size, cfg.backbone_weights = "lseg", "tiny", "random"
    if diffusion == "latent":
        cfg.diffusion, cfg.vae = "latent", VAEConfig().to_dict()
    cfg.__post_init__()
    torch.manual_seed(0)
    return DiffuserActor(cfg)


def _batch(model: DiffuserActor, b: int) -> dict:
    cfg = model.cfg
    s = 160 if cfg.image_size == 160 else 200  # what the dataset delivers before the model resizes
    g = torch.Generator().manual_seed(0)
    batch = {"rgb": torch.rand(b, cfg.num_cameras, 3, s, s, generator=g), "pcd": torch.rand(b, cfg.num_cameras, 3, s, s, generator=g) * 0.4,
             "curr_gripper": torch.zeros(b, cfg.history, 10), "text": torch.randn(b, cfg.text_tokens, cfg.text_dim, generator=g),
             "trajectory": torch.cat([torch.randn(b, cfg.num_poses, 3, generator=g) * 0.05,
                                      torch.tensor([1.0, 0, 0, 0, 1, 0]).expand(b, cfg.num_poses, 6)], -1),
             "trajectory_open": torch.ones(b, cfg.num_poses, 1)}
    if cfg.sbert_dim:
        batch["sbert"] = torch.randn(b, cfg.sbert_dim, generator=g)
    return batch


def _median(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="desk-cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8, help="training batch")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    report = {"benchmark": "components_cost", "preset": args.preset, "threads": args.threads, "inference": {}, "training": {}}
    for diffusion in ("action", "latent"):  # inference, batch 1, the preset's steps
        m = _model(args.preset, diffusion, ()).eval()
        b = _batch(m, 1)
        inputs = m.prepare_inputs(b["pcd"], b["curr_gripper"], b["text"], None, b["rgb"])
        with torch.inference_mode():
            ctx, lang, mask = m.encode(inputs)
            x = (torch.randn(1, m.cfg.vae["latent_tokens"], m.cfg.vae["latent_dim"]) if diffusion == "latent"
                 else torch.randn(1, m.cfg.num_poses, 9))
            t = torch.zeros(1, dtype=torch.long)
            full = _median(lambda: m.sample(inputs), args.repeats)
            step = _median(lambda: m.denoiser(x, t, ctx, lang, mask), args.repeats * 4)
            enc = _median(lambda: m.encode(inputs), args.repeats)
        report["inference"][diffusion] = {"full_ms": round(full * 1000, 1), "step_ms": round(step * 1000, 2),
                                          "encoder_ms": round(enc * 1000, 1), "steps": m.cfg.inference_steps,
                                          "denoised_tokens": x.shape[1]}
    rows = [("action", ()), ("action", ("sbert",)), ("action", ("lseg",)), ("action", ("lseg", "sbert")),
            ("latent", ()), ("latent", ("lseg", "sbert"))]
    steps, models = {}, {}
    for diffusion, comps in rows:  # training step: forward + backward + AdamW
        m = _model(args.preset, diffusion, comps).train()
        opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-4)
        batch = _batch(m, args.batch)

        def step(m=m, opt=opt, batch=batch, comps=comps):
            out = m.compute_loss(batch, "text", torch.Generator().manual_seed(0), sbert_key="sbert" if "sbert" in comps else None)
            opt.zero_grad()
            out["loss"].backward()
            opt.step()

        name = "+".join((diffusion,) + comps)
        steps[name], models[name] = step, m
        step()  # warm-up
    times = {name: [] for name in steps}
    for _ in range(args.repeats):  # interleaved rounds: machine noise hits every row alike
        for name, step in steps.items():
            t = time.perf_counter()
            step()
            times[name].append(time.perf_counter() - t)
    for name, ts in times.items():
        sec = statistics.median(ts)
        report["training"][name] = {"step_ms": round(sec * 1000, 1), "samples_per_s": round(args.batch / sec, 1),
                                    "trainable_params_m": round(sum(p.numel() for p in models[name].parameters() if p.requires_grad) / 1e6, 3)}
    base = report["training"]["action"]["step_ms"]
    for row in report["training"].values():
        row["relative_to_baseline"] = round(row["step_ms"] / base, 2)
    emit(report, args.out)


if __name__ == "__main__":
    main()
