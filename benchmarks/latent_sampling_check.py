"""Does a latent policy generate from pure noise, or only from a start that holds the answer?

On held-out samples of a preprocessed dataset, a latent (EL3DD) policy's trajectories are decoded
four ways: the VAE's reconstruction of the true latent (the ceiling), the zero latent, sampling
from pure noise (what inference does), and sampling from the noise level the latent schedule's
training ends at, ``sqrt(abar_T) z0 + sqrt(1 - abar_T) eps`` (this start uses the true latent).
A large gap between the last two means training never covered the noise sampling starts from
(as with 3DDA's scaled_linear schedule, abar_T = 0.83). Staying still and keeping the gripper
state are printed for scale.

    python benchmarks/latent_sampling_check.py --policy RUN/final --data DATA --out benchmarks/results/latent_sampling_check.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
from el3dd_core.policy.modeling import DiffuserActor
from el3dd_core.training.train_policy import _collate, split_files
from report import emit, run_of


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, required=True, help="A latent policy folder (RUN/final or a checkpoint).")
    ap.add_argument("--data", type=Path, required=True, help="The dataset it was trained on (held-out episodes are used).")
    ap.add_argument("--samples", type=int, default=48)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    m = DiffuserActor.from_pretrained(args.policy).eval()
    if m.vae is None:
        raise SystemExit(f"{args.policy}: not a latent policy")
    run = run_of(args.policy)
    text = json.loads((run / "train_config.json").read_text())["text_embedding"]
    meta = json.loads((args.data / "meta.json").read_text())
    sbert = next((n for n in meta["embeddings"] if n.startswith("sbert")), None) if m.cfg.sbert_dim else None
    _, val = split_files(meta["files"], 0.1)
    ds = EpisodeDataset(args.data, DatasetConfig(embeddings=tuple({text, sbert} - {None}), rotation_target=m.cfg.rotation_target), files=val)
    b = _collate(ds, np.random.default_rng(0).permutation(len(ds))[: args.samples])
    sched, sf = m.latent_scheduler, m.vae.cfg.scale_factor
    rows = {}
    with torch.inference_mode():
        inp = m.prepare_inputs(b["pcd"], b["curr_gripper"], b[f"text_{text}"], b.get(f"text_{text}_mask"), b.get("rgb"),
                               None, b[f"text_{sbert}"] if sbert else None)
        ctx, lang, mask = m.encode(inp)
        mean, _ = m.vae.encode(b["trajectory"], b["trajectory_open"][..., 0])
        z0 = mean * sf

        def score(name: str, z: torch.Tensor) -> None:
            dec = m.vae.decode(z / sf)
            err = (dec["xyz"] - b["trajectory"][..., :3]).norm(dim=-1).mean(-1) * 1000
            acc = ((torch.sigmoid(dec["open_logits"]) > 0.5).float() == b["trajectory_open"][..., 0]).float().mean()
            rows[name] = {"pos_mm_mean": round(err.mean().item(), 1), "pos_mm_median": round(err.median().item(), 1),
                          "gripper_acc": round(acc.item(), 3)}

        score("vae_reconstruction", z0)
        score("zero_latent", torch.zeros_like(z0))
        sched.set_timesteps(m.cfg.inference_steps)
        abar = sched.alphas_cumprod[int(sched.timesteps[0])]
        g = torch.Generator().manual_seed(0)
        for name in ("from_pure_noise", "from_training_terminal_noise"):
            n = torch.randn(z0.shape, generator=g)
            z = n if name == "from_pure_noise" else abar.sqrt() * z0 + (1 - abar).sqrt() * n
            for t in sched.timesteps:
                eps, _, _ = m.denoiser(z, torch.full((z.shape[0],), int(t), dtype=torch.long), ctx, lang, mask)
                z = sched.step(eps, int(t), z, g)
            score(name, z)
    still = b["trajectory"][..., :3].norm(dim=-1).mean(-1) * 1000
    keep = (b["trajectory_open"][..., 0] == b["curr_gripper"][:, 0, 9:10]).float().mean()
    emit({"benchmark": "latent_sampling_check", "policy": str(args.policy), "samples": len(still),
          "latent_schedule": m.latent_scheduler.cfg.beta_schedule, "alpha_bar_first_step": round(float(abar), 4),
          **rows, "stay_still_mm_mean": round(still.mean().item(), 1), "keep_gripper_acc": round(keep.item(), 3)}, args.out)


if __name__ == "__main__":
    main()
