"""Typed configuration of the trajectory VAE, saved in ``config.json`` beside its weights."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from el3dd_core.geometry.bounds import DESK_REL_BOUNDS


@dataclass
class VAEConfig:
    """num_poses: poses per trajectory (19 = 3DDA's 20 resampled poses minus the current one).
    latent_tokens x latent_dim: the latent the diffusion model denoises.
    width / num_layers: the MLP encoder and decoder (hidden width, hidden layers each).
    kl_weight: weight of the KL term against the reconstruction (position L1 in normalised units,
        6D L1, gripper BCE), small so the latent stays informative (as latent diffusion does).
    position_bounds: relative xyz bounds (metres) mapped to [-1, 1], from the dataset.
    scale_factor: multiplies latents before diffusion so they have unit variance; computed from
        the training data at the end of ``train-vae`` (1.0 until then).
    rotation_target: the frame of the trajectories' rotations, "relative", "world" or "yaw-relative"
        (``PolicyConfig.rotation_target``; a latent policy's must equal its VAE's).
    """

    num_poses: int = 19
    rotation_dim: int = 6
    latent_tokens: int = 4
    latent_dim: int = 8
    width: int = 512
    num_layers: int = 2
    kl_weight: float = 1e-5
    position_bounds: tuple = DESK_REL_BOUNDS
    scale_factor: float = 1.0
    rotation_target: str = "relative"

    def __post_init__(self):
        self.position_bounds = tuple(tuple(float(v) for v in b) for b in self.position_bounds)
        for name in ("num_poses", "latent_tokens", "latent_dim", "num_layers", "width"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.kl_weight < 0 or self.scale_factor <= 0:
            raise ValueError("kl_weight must be >= 0 and scale_factor > 0")
        from el3dd_core.geometry.trajectory import ROTATION_TARGETS

        if self.rotation_target not in ROTATION_TARGETS:
            raise ValueError(f"rotation_target must be one of {', '.join(ROTATION_TARGETS)}, got {self.rotation_target!r}")
        if self.rotation_dim != 6:
            raise ValueError("rotation_dim must be 6 (the 6D rotation of the trajectory targets)")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "VAEConfig":
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown VAE config field(s): {', '.join(unknown)}")
        return cls(**d)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")
