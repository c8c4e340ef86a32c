"""Policy inference latency at a preset (default 3dda-calvin), batch 1, random weights, CPU threads as set.

Reports full inference (encoder + N denoising steps) and one denoising step: fp32, bf16
autocast, and fp32 with the denoiser compiled (torch.compile, as ``--inference compiled``), with FLOPs counted by torch's FlopCounterMode and the fraction of a given matmul peak.
Reference on a 2-core CPU: 3DDA's own code (nickgkan/3d_diffuser_actor, CALVIN configuration) takes 790-840 ms full and
24-31 ms per step; fp32 floor ~250 ms / 6.8 ms at ~300 GFLOP/s.

    python benchmarks/policy_latency.py --threads 2 --out benchmarks/results/policy_latency.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from el3dd_core.policy.configuration import preset
from el3dd_core.policy.modeling import DiffuserActor
from report import emit


def _inputs(cfg, b=1):
    s = cfg.image_size
    return {"rgb": torch.rand(b, cfg.num_cameras, 3, s, s), "features": None,
            "pcd": torch.rand(b, cfg.num_cameras, 3, s, s) * 2 - 1, "text": torch.randn(b, cfg.text_tokens, cfg.text_dim),
            "text_mask": None, "gripper_pos": torch.zeros(b, 3), "gripper_history": torch.zeros(b, cfg.history, 3)}


def random_model(name: str):
    """(config, model) of a preset with random weights (no download), seeded, in eval mode."""
    cfg = preset(name)
    if cfg.backbone == "clip_rn50":
        cfg.backbone_weights = "random"
    torch.manual_seed(0)
    return cfg, DiffuserActor(cfg).eval()


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="3dda-calvin")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--peak-gflops", type=float, default=300.0, help="measured fp32 matmul peak "
                    "(torch, 2 threads: about 300 GFLOP/s on 2 cores with AVX-512)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg, model = random_model(args.preset)
    inputs = _inputs(cfg)
    with torch.enable_grad():  # FlopCounterMode's module hooks need autograd (not no_grad or inference mode)
        with FlopCounterMode(display=False) as fc:
            ctx, lang, mask = model.encode(inputs)
        encoder_flops = fc.get_total_flops()
        x = torch.randn(1, cfg.num_poses, 3 + cfg.rotation_dim)
        t = torch.zeros(1, dtype=torch.long)
        with FlopCounterMode(display=False) as fc:
            model.denoiser(x, t, ctx, lang, mask)
        step_flops = fc.get_total_flops()
        full_flops = encoder_flops + cfg.inference_steps * step_flops
    with torch.inference_mode():
        ctx, lang, mask = model.encode(inputs)
        report = {"benchmark": "policy_latency", "preset": args.preset, "threads": args.threads, "batch": 1,
                  "steps": cfg.inference_steps, "gflop_encoder": round(encoder_flops / 1e9, 2), "gflop_full": round(full_flops / 1e9, 2), "gflop_step": round(step_flops / 1e9, 3)}
        for dtype in ("fp32", "bf16"):
            ctxm = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bf16" else torch.autocast("cpu", enabled=False)
            with ctxm:
                model.sample(inputs)  # warm-up
                full = _median_ms(lambda: model.sample(inputs), args.repeats)
                step = _median_ms(lambda: model.denoiser(x, t, ctx, lang, mask), args.repeats * 4)
            report[dtype] = {"full_ms": round(full, 1), "step_ms": round(step, 2),
                             "full_fraction_of_peak": round(full_flops / (full / 1000) / (args.peak_gflops * 1e9), 3),
                             "step_fraction_of_peak": round(step_flops / (step / 1000) / (args.peak_gflops * 1e9), 3)}
        # torch.compile of the denoiser (Policy(inference="compiled")), fp32, after its one-off compile.
        # Eager and compiled alternate round by round, so that the machine's noise hits both alike.
        eager_forward = model.denoiser.forward
        compiled_forward = torch.compile(eager_forward, dynamic=False)
        t0 = time.perf_counter()
        model.denoiser.forward = compiled_forward
        model.sample(inputs)
        compile_s = time.perf_counter() - t0
        rounds = {"eager": ([], []), "compiled": ([], [])}
        for _ in range(args.repeats):
            for name, fwd in (("eager", eager_forward), ("compiled", compiled_forward)):
                model.denoiser.forward = fwd
                rounds[name][0].append(_median_ms(lambda: model.sample(inputs), 1))
                rounds[name][1].append(_median_ms(lambda: model.denoiser(x, t, ctx, lang, mask), 4))
        model.denoiser.forward = eager_forward
        for name, (fulls, steps) in rounds.items():
            full, step = float(np.median(fulls)), float(np.median(steps))
            report[f"fp32_{name}_interleaved"] = {
                "full_ms": round(full, 1), "step_ms": round(step, 2),
                "full_fraction_of_peak": round(full_flops / (full / 1000) / (args.peak_gflops * 1e9), 3),
                "step_fraction_of_peak": round(step_flops / (step / 1000) / (args.peak_gflops * 1e9), 3)}
        report["fp32_compiled_interleaved"]["compile_s"] = round(compile_s, 1)
    emit(report, args.out)


if __name__ == "__main__":
    main()
