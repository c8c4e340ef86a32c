"""How fast one denoising step could be with torch's own CPU kernels: each matmul and attention
call of a step, timed alone with warm caches, summed.

Why: the per-step latency target (9 ms at 3dda-calvin) was set as 1.4x a floor computed from the
step's FLOPs and a 2048^3 matmul peak. The step's matmuls are small (19 or 286 rows, width 192)
and its attention has head dim 24, so the kernels run far below that peak. This script records
the step's calls (shapes and strides) with a dispatch mode, re-runs every call in isolation
(median of ``--repeats``), and reports their sum beside the measured step: a step built from
these kernels cannot be faster than the sum, whatever is fused around them.

    python benchmarks/step_kernel_floor.py --threads 2 --out benchmarks/results/step_kernel_floor.json
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from policy_latency import _inputs, _median_ms, random_model
from report import emit

# The ops as a dispatch mode sees them (above their decomposition into addmm / the flash kernel).
KERNELS = {"aten.linear.default": "matmul", "aten.matmul.default": "matmul", "aten.bmm.default": "matmul",
           "aten.scaled_dot_product_attention.default": "attention"}


class _Recorder(TorchDispatchMode):
    """Keeps (op, argument specs) of every kernel call in KERNELS."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func)
        if name in KERNELS:
            spec = tuple(("T", tuple(a.shape), tuple(a.stride())) if isinstance(a, torch.Tensor)
                         else ("V", a) for a in args)
            self.calls.append((name, func, spec, tuple(sorted((kwargs or {}).items()))))
        return func(*args, **(kwargs or {}))


def _materialise(spec):
    out = []
    for kind, *rest in spec:
        if kind == "T":
            shape, stride = rest
            out.append(torch.empty_strided(shape, stride).normal_())
        else:
            out.append(rest[0])
    return out


def _median_us(fn, repeats: int) -> float:
    for _ in range(5):  # warm caches and allocator
        fn()
    return _median_ms(fn, repeats) * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="3dda-calvin")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg, model = random_model(args.preset)
    x = torch.randn(1, cfg.num_poses, 3 + cfg.rotation_dim)
    t = torch.zeros(1, dtype=torch.long)
    with torch.enable_grad():
        ctx, lang, mask = model.encode(_inputs(cfg))
        with FlopCounterMode(display=False) as fc:
            model.denoiser(x, t, ctx, lang, mask)
    with torch.inference_mode():
        ctx, lang, mask = model.encode(_inputs(cfg))
        step_us = _median_us(lambda: model.denoiser(x, t, ctx, lang, mask), args.repeats // 4)
        rec = _Recorder()
        with rec:
            model.denoiser(x, t, ctx, lang, mask)
        counts = Counter((name, spec, kw) for name, _, spec, kw in rec.calls)
        funcs = {name: func for name, func, _, _ in rec.calls}
        rows, total = [], {"matmul": 0.0, "attention": 0.0}
        for (name, spec, kw), n in counts.most_common():
            call_args = _materialise(spec)
            us = _median_us(lambda: funcs[name](*call_args, **dict(kw)), args.repeats)
            total[KERNELS[name]] += us * n
            rows.append({"op": name.split(".")[1], "shapes": ["x".join(map(str, s[1])) for s in spec if s[0] == "T"], "calls": n, "us_each": round(us, 1)})
    floor_ms = (total["matmul"] + total["attention"]) / 1000
    report = {"benchmark": "step_kernel_floor", "preset": args.preset, "threads": args.threads,
              "gflop_step": round(fc.get_total_flops() / 1e9, 3), "step_ms": round(step_us / 1000, 2),
              "kernel_sum_ms": round(floor_ms, 2), "matmul_ms": round(total["matmul"] / 1000, 2),
              "attention_ms": round(total["attention"] / 1000, 2),
              "kernel_calls": sum(counts.values()), "calls": sorted(rows, key=lambda r: -r["us_each"] * r["calls"])}
    emit(report, args.out)


if __name__ == "__main__":
    main()
