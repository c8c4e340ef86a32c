"""Where a desk-cpu EL3DD training step's time goes, on a real preprocessed dataset: reading the
batch (from disk, and from the memory cache) and the step itself (forward, backward, AdamW), per
sample, at several batch sizes, for each image backbone (``--backbones cnn,patch``) and count of
noise draws per observation (``--noise-draws 1,2,4``: ``train-ldm --noise-draws``). Random
weights (the cost does not depend on them), one thread by default: the desk quality benchmark
trains two policies at once, one thread each.

    python benchmarks/desk_train_step.py --data data/desk-h5 --batches 8,32 --backbones cnn,patch \
        --out benchmarks/results/desk_train_step_backbones.json

    python benchmarks/desk_train_step.py --data data/desk-h5 --batches 8 --backbones patch --noise-draws 1,2,4 \
        --out benchmarks/results/desk_train_step_noise_draws.json

A variant with K noise draws is reported under ``"patch"`` (K = 1) or ``"patch/draws=K"``; its
``step_ms_per_sample`` is per observation (each with K diffusion steps). ``--compile eager,compiled``
also times each variant through ``torch.compile`` (``train-ldm --compile compiled``), reported with
``"/compiled"`` appended; its compile happens in the untimed first round. ``--fps-updates
per-step,per-observation`` times both ``fps_update`` settings (``"/fps=per-observation"`` appended).
``--token-strides 8,4`` and ``--fps-factors 4,16`` time scene tokens of 8 or 4 pixels and the share of them
that farthest point sampling keeps (``"/stride=4"``, ``"/fps_factor=16"`` appended where not the preset's).
``--patch-inputs rgb,rgb-xyz`` times the patch stem with and without the pixels' points (``"/patch=rgb-xyz"``).

    python benchmarks/desk_train_step.py --data data/desk-h5 --batches 8 --backbones patch --noise-draws 4 \
        --threads 2 --compile eager,compiled --out benchmarks/results/desk_train_step_compile.json

Samples are read as ``train-ldm`` reads them, resized to the policy's input size in the dataset (older
versions resized them in the step). The optimizer is el3dd's (fused AdamW, ``make_optimizer``).

``ema_update_ms`` times one update of the weights' moving average (``train-ldm --ema``, once per step)
over the first variant's trainable tensors: a loop of ``mul_``/``add_`` per tensor against el3dd's one
foreach kernel (``update_ema``).

The memory-cache rows read the same samples twice and time the second pass, so they show a
cache that holds the whole set; the disk rows first open every file and read its small arrays,
as a long run has done after its first few thousand samples.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
from el3dd_core.policy.configuration import FPS_UPDATES, PATCH_INPUTS, preset
from el3dd_core.policy.modeling import DiffuserActor
from el3dd_core.training.checkpoint import make_optimizer
from el3dd_core.training.train_policy import COMPILE_MODES, _collate, split_files, update_ema
from el3dd_core.vae.configuration import VAEConfig
from report import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="A preprocessed desk dataset with an S-BERT embedding.")
    ap.add_argument("--batches", default="8,32", help="Comma list of batch sizes.")
    ap.add_argument("--repeats", type=int, default=7, help="Timed steps per batch size (median reported).")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--backbones", default="cnn,patch", help="Comma list of desk-cpu image backbones to time.")
    ap.add_argument("--noise-draws", default="1", help="Comma list of noise draws per observation.")
    ap.add_argument("--compile", default="eager", help="Comma list of eager, compiled.")
    ap.add_argument("--fps-updates", default="per-step", help="Comma list of per-step, per-observation (fps_update).")
    ap.add_argument("--token-strides", default=None, help="Comma list of 4, 8 (token_stride; default: the preset's).")
    ap.add_argument("--fps-factors", default=None, help="Comma list of fps_factor values (default: the preset's).")
    ap.add_argument("--patch-inputs", default=None, help="Comma list of rgb, rgb-xyz (patch_inputs; default: the preset's).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    meta = json.loads((args.data / "meta.json").read_text())
    sbert = next((n for n in meta["embeddings"] if n.startswith("sbert")), None)
    if sbert is None:
        raise SystemExit(f"{args.data}: no S-BERT embedding (preprocess with --sbert-model)")
    files = split_files(meta["files"], 0.1)[0]
    size = preset("desk-cpu").image_size
    disk = EpisodeDataset(args.data, DatasetConfig(embeddings=(sbert,), model_image_size=size), files=files)
    ram = EpisodeDataset(args.data, DatasetConfig(embeddings=(sbert,), memory_cache_gb=64, model_image_size=size), files=files)
    key = f"text_{sbert}"
    draws = [int(k) for k in args.noise_draws.split(",")]
    modes = args.compile.split(",")
    if any(m not in COMPILE_MODES for m in modes):
        raise SystemExit(f"--compile {args.compile!r}: give any of {', '.join(COMPILE_MODES)}")
    updates = args.fps_updates.split(",")
    if any(u not in FPS_UPDATES for u in updates):
        raise SystemExit(f"--fps-updates {args.fps_updates!r}: give any of {', '.join(FPS_UPDATES)}")
    base = preset("desk-cpu")
    inputs = args.patch_inputs.split(",") if args.patch_inputs else [base.patch_inputs]
    if any(i not in PATCH_INPUTS for i in inputs):
        raise SystemExit(f"--patch-inputs {args.patch_inputs!r}: give any of {', '.join(PATCH_INPUTS)}")
    try:
        strides = [int(x) for x in args.token_strides.split(",")] if args.token_strides else [base.token_stride]
        factors = [int(x) for x in args.fps_factors.split(",")] if args.fps_factors else [base.fps_factor]
    except ValueError:
        raise SystemExit(f"--token-strides {args.token_strides!r} / --fps-factors {args.fps_factors!r}: give integers") from None
    if any(s not in (4, 8) for s in strides) or any(f < 1 for f in factors):
        raise SystemExit(f"--token-strides {args.token_strides!r} / --fps-factors {args.fps_factors!r}: "
                         "strides are 4 or 8, factors 1 or more")
    variants = {(name if k == 1 else f"{name}/draws={k}") + ("/compiled" if m == "compiled" else "")
                + ("" if u == "per-step" else f"/fps={u}") + ("" if s == base.token_stride else f"/stride={s}")
                + ("" if f == base.fps_factor else f"/fps_factor={f}")
                + ("" if i == base.patch_inputs else f"/patch={i}"): (name, k, m, u, s, f, i)
                for name in args.backbones.split(",") for k in draws for m in modes for u in updates
                for s in strides for f in factors for i in inputs if name == "patch" or i == "rgb"}
    backbones = list(variants)
    models, opts, nets = {}, {}, {}
    for name in backbones:  # the same batches time every variant, interleaved: a fair same-run comparison
        cfg = preset("desk-cpu")
        cfg.backbone, cfg.fps_update = variants[name][0], variants[name][3]
        cfg.token_stride, cfg.fps_factor, cfg.patch_inputs = variants[name][4], variants[name][5], variants[name][6]
        cfg.text_dim = cfg.sbert_dim = int(disk[0][key].shape[-1])
        cfg.position_bounds = (tuple(meta["position_bounds"]["min"]), tuple(meta["position_bounds"]["max"]))
        cfg.diffusion, cfg.vae = "latent", VAEConfig(num_poses=cfg.num_poses).to_dict()
        cfg.__post_init__()
        torch.manual_seed(0)
        models[name] = DiffuserActor(cfg).train()
        nets[name] = torch.compile(models[name], dynamic=False) if variants[name][2] == "compiled" else models[name]
        opts[name] = make_optimizer([p for p in models[name].parameters() if p.requires_grad], 3e-4, 5e-3)
    for fi in range(len(disk.files)):  # open every file once, as a long run has
        disk._file(fi)
    g = torch.Generator().manual_seed(0)
    report = {"benchmark": "desk_train_step", "data": str(args.data), "threads": args.threads, "compile": modes,
              "fps_updates": updates, "token_strides": strides, "fps_factors": factors, "patch_inputs": inputs,
              "preset": "desk-cpu", "diffusion": "latent + sbert", "samples": len(disk), "backbones": {}}
    for b in (int(x) for x in args.batches.split(",")):
        load_disk, load_ram, step = [], [], {name: [] for name in backbones}
        for r in range(args.repeats + 1):
            idx = torch.randint(0, len(disk), (b,), generator=g)
            t = time.perf_counter()
            batch = _collate(disk, idx)
            t_disk = time.perf_counter() - t
            _collate(ram, idx)  # fills the cache
            t = time.perf_counter()
            _collate(ram, idx)
            t_ram = time.perf_counter() - t
            noise = {k: models[backbones[0]].draw_noise(b, g, k) for k in draws}
            for name in backbones:
                t = time.perf_counter()
                out = nets[name](batch, key, noise[variants[name][1]], key)
                opts[name].zero_grad(set_to_none=True)
                out["loss"].backward()
                opts[name].step()
                if r:  # the first round warms up
                    step[name].append(time.perf_counter() - t)
            if r:
                load_disk.append(t_disk), load_ram.append(t_ram)
        ms = lambda xs: round(1000 * float(np.median(xs)) / b, 2)  # noqa: E731
        for name in backbones:
            row = {"load_disk_ms_per_sample": ms(load_disk), "load_memory_ms_per_sample": ms(load_ram),
                   "step_ms_per_sample": ms(step[name])}
            for src in ("disk", "memory"):
                per_sample = row[f"load_{src}_ms_per_sample"] + row["step_ms_per_sample"]
                row[f"samples_per_s_{src}"] = round(1000 / per_sample, 1)
            report["backbones"].setdefault(name, {})[str(b)] = row
    weights = [p.detach() for p in models[backbones[0]].parameters() if p.requires_grad]
    ema = [w.clone() for w in weights]

    def per_tensor():
        with torch.no_grad():
            for e, w in zip(ema, weights):
                e.mul_(0.9997).add_(w, alpha=1 - 0.9997)

    timed = {}
    for label, fn in (("per_tensor", per_tensor), ("foreach", lambda: update_ema(ema, weights, 0.9997))):
        fn()
        rounds = []
        for _ in range(max(args.repeats, 5)):
            t = time.perf_counter()
            for _ in range(20):
                fn()
            rounds.append((time.perf_counter() - t) / 20)
        timed[label] = round(1000 * float(np.median(rounds)), 3)
    report["ema_update_ms"] = {"tensors": len(weights), **timed}  # train-ldm --ema: once per step
    emit(report, args.out)


if __name__ == "__main__":
    main()
