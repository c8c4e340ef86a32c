"""TrajectoryVAE: encodes a trajectory (xyz, 6D rotation, gripper per pose) into
``latent_tokens x latent_dim`` Gaussian latents and decodes latents back into the trajectory.

Why an MLP and not a transformer: a 19-pose target is one smooth curve from the gripper to the
next keypose, so the whole trajectory (190 numbers) is a small fixed-size vector. On held-out
desk data an MLP (2 x 512 hidden) reached 2.7 mm / 0.2 deg in 4000 steps and 30 s, where a
3-layer transformer VAE was still at 31 mm after 1000 steps and 200 s (docs/benchmarks.md).
The latent is still a set of tokens for the denoiser. Positions are relative to the current
gripper and normalised to [-1, 1] by the dataset bounds.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from el3dd_core.devices import seeded_randn
from el3dd_core.vae.configuration import VAEConfig


class VAECheckpointError(ValueError):
    pass


def _mlp(n_in: int, width: int, layers: int, n_out: int) -> nn.Sequential:
    mods, c = [], n_in
    for _ in range(layers):
        mods += [nn.Linear(c, width), nn.GELU()]
        c = width
    return nn.Sequential(*mods, nn.Linear(c, n_out))


class TrajectoryVAE(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.cfg = cfg
        self.features = cfg.num_poses * (3 + cfg.rotation_dim + 1)
        z = cfg.latent_tokens * cfg.latent_dim
        self.encoder = _mlp(self.features, cfg.width, cfg.num_layers, 2 * z)
        self.decoder = _mlp(z, cfg.width, cfg.num_layers, self.features)
        lo, hi = cfg.position_bounds
        self.register_buffer("pos_lo", torch.tensor(lo), persistent=False)
        self.register_buffer("pos_hi", torch.tensor(hi), persistent=False)

    def encode(self, trajectory: torch.Tensor, gripper_open: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """trajectory (B, P, 9): relative xyz (m) + 6D; gripper_open (B, P) in [0, 1] (0/1, or fractional
        between frames with linear gripper targets) -> mean, logvar (B, T, D)."""
        xyz = 2 * (trajectory[..., :3] - self.pos_lo) / (self.pos_hi - self.pos_lo) - 1
        x = torch.cat([xyz, trajectory[..., 3:], 2 * gripper_open[..., None] - 1], -1).flatten(1)
        mean, logvar = self.encoder(x).view(x.shape[0], self.cfg.latent_tokens, 2 * self.cfg.latent_dim).chunk(2, dim=-1)
        return mean, logvar.clamp(-30, 20)

    def decode(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """z (B, T, D) unscaled latents -> xyz (m, relative), rotation_6d, open_logits (B, P)."""
        out = self.decoder(z.flatten(1)).view(z.shape[0], self.cfg.num_poses, -1)
        xyz = (out[..., :3] + 1) / 2 * (self.pos_hi - self.pos_lo) + self.pos_lo
        return {"xyz": xyz, "rotation_6d": out[..., 3:9], "open_logits": out[..., 9]}

    def loss(self, trajectory, gripper_open, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        mean, logvar = self.encode(trajectory, gripper_open)
        eps = seeded_randn(mean.shape, generator, mean)
        z = mean + torch.exp(0.5 * logvar) * eps
        rec = self.decode(z)
        span = (self.pos_hi - self.pos_lo) / 2
        pos = F.l1_loss(rec["xyz"] / span, trajectory[..., :3] / span)
        rot = F.l1_loss(rec["rotation_6d"], trajectory[..., 3:])
        grip = F.binary_cross_entropy_with_logits(rec["open_logits"], gripper_open)
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1 - logvar).sum(-1).mean()
        total = 30 * pos + 10 * rot + grip + self.cfg.kl_weight * kl
        return {"loss": total, "pos": pos.detach(), "rot": rot.detach(), "gripper": grip.detach(), "kl": kl.detach()}

    # ------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        from el3dd_core.io import atomic_path

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        with atomic_path(path / "model.safetensors", ".safetensors") as tmp:
            save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, str(tmp),
                      metadata={"format": "pt", "el3dd": "TrajectoryVAE"})
        with atomic_path(path / "config.json") as tmp:
            tmp.write_text(json.dumps({"architecture": "TrajectoryVAE", **self.cfg.to_dict()}, indent=2) + "\n")

    @classmethod
    def from_pretrained(cls, path: str | Path) -> "TrajectoryVAE":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = Path(path)
        if (path / "final" / "config.json").exists() and not (path / "config.json").exists():
            path = path / "final"  # a train-vae run folder
        cfg_path, weights = path / "config.json", path / "model.safetensors"
        if not cfg_path.exists() or not weights.exists():
            raise VAECheckpointError(f"{path}: not a trajectory VAE (needs config.json and model.safetensors; "
                                     "train one with el3dd train-vae)")
        try:
            raw = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as e:
            raise VAECheckpointError(f"{cfg_path}: not valid JSON ({e.msg})") from None
        if raw.pop("architecture", None) != "TrajectoryVAE":
            raise VAECheckpointError(f"{cfg_path}: not a TrajectoryVAE checkpoint")
        try:
            model = cls(VAEConfig.from_dict(raw))
            state = load_file(str(weights))
        except (TypeError, ValueError) as e:
            raise VAECheckpointError(f"{cfg_path}: {e}") from None
        except (SafetensorError, OSError) as e:
            raise VAECheckpointError(f"{weights}: cannot be read ({e})") from None
        own = model.state_dict()
        bad = sorted(set(own) ^ set(state)) + [k for k in own if k in state and own[k].shape != state[k].shape]
        if bad:
            raise VAECheckpointError(f"{weights}: does not fit config.json ({', '.join(bad[:4])})")
        model.load_state_dict(state, strict=True)
        return model.eval()
