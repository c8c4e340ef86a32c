"""DDPM and DDIM noise schedulers, separate from the model (as in diffusers).

Matches diffusers' ``DDPMScheduler`` (variance "fixed_small") and ``DDIMScheduler`` (eta 0 by default,
``set_alpha_to_one``, epsilon taken from the unclipped prediction) with "leading" timestep
spacing, which is what 3DDA uses; ``tests/test_scheduler.py`` checks parity to 1e-6 when diffusers
is installed. 3DDA: 25 training = 25 inference steps; positions ``scaled_linear``, rotations
``squaredcos_cap_v2``; epsilon prediction; samples clipped to [-1, 1].
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from el3dd_core.devices import seeded_randn

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")

# Named latent-diffusion objectives (``--set policy.latent_scheduler=NAME``).
# "sample-cosine", el3dd's default: the denoiser predicts the clean latent on the cosine schedule, whose
#   last step (abar 4e-6) is pure noise, as sampling's start is; measured better than the paper's on the desk.
# "epsilon-linear", the paper's objective ||eps_theta - eps||^2: epsilon prediction needs a last step that
#   is near pure noise but not so near that recovering the latent, (h - sqrt(1 - abar) eps) / sqrt(abar),
#   divides by almost 0: on the cosine schedule sqrt(abar_T) = 0.002 and the samples diverge. A linear beta
#   from 1e-4 to 0.3 over 25 steps ends at abar 0.015 (98.5 % of the variance noise, sqrt(abar) 0.12), and
#   the estimate of the clean latent is clipped to +-4 (4 sd of the unit-variance latents).
NAMED_SCHEDULES = {
    "sample-cosine": dict(beta_schedule="squaredcos_cap_v2", prediction_type="sample", clip_sample_range=None),
    "epsilon-linear": dict(beta_schedule="linear", beta_start=1e-4, beta_end=0.3, prediction_type="epsilon",
                           clip_sample_range=4.0),
}


@dataclass
class SchedulerConfig:
    """kind: "ddpm" (stochastic) or "ddim" (deterministic for eta = 0).
    prediction_type: "epsilon" (the model predicts the noise) or "sample" (the clean sample).
    clip_sample_range: clip the predicted clean sample to +-range; None disables clipping.
    """

    kind: str = "ddpm"
    num_train_timesteps: int = 25
    beta_start: float = 1e-4
    beta_end: float = 0.02
    beta_schedule: str = "scaled_linear"
    prediction_type: str = "epsilon"
    clip_sample_range: float | None = 1.0
    eta: float = 0.0

    @classmethod
    def named(cls, name: str) -> "SchedulerConfig":
        """A named objective and schedule (``NAMED_SCHEDULES``)."""
        if name not in NAMED_SCHEDULES:
            raise ValueError(f"unknown schedule {name!r}; named schedules: {', '.join(NAMED_SCHEDULES)}")
        return cls(**NAMED_SCHEDULES[name])

    def __post_init__(self):
        if self.kind not in ("ddpm", "ddim"):
            raise ValueError(f"kind must be 'ddpm' or 'ddim', got {self.kind!r}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type!r}")
        if self.num_train_timesteps < 1:
            raise ValueError("num_train_timesteps must be >= 1")
        if not 0 < self.beta_start < self.beta_end < 1:
            raise ValueError(f"need 0 < beta_start < beta_end < 1, got {self.beta_start}, {self.beta_end}")
        if self.eta < 0:
            raise ValueError("eta must be >= 0")


def make_betas(cfg: SchedulerConfig) -> torch.Tensor:
    n = cfg.num_train_timesteps
    if cfg.beta_schedule == "linear":
        return torch.linspace(cfg.beta_start, cfg.beta_end, n, dtype=torch.float32)
    if cfg.beta_schedule == "scaled_linear":
        return torch.linspace(cfg.beta_start**0.5, cfg.beta_end**0.5, n, dtype=torch.float32) ** 2

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)]
    return torch.tensor(betas, dtype=torch.float32)


class NoiseScheduler:
    def __init__(self, cfg: SchedulerConfig | None = None, **overrides):
        self.cfg = cfg or SchedulerConfig(**overrides)
        self.betas = make_betas(self.cfg)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)
        self.set_timesteps(self.cfg.num_train_timesteps)

    def to_dict(self) -> dict:
        return asdict(self.cfg)

    def set_timesteps(self, num_inference_steps: int) -> None:
        n_train = self.cfg.num_train_timesteps
        if not 1 <= num_inference_steps <= n_train:
            raise ValueError(f"inference steps must be in 1..{n_train}, got {num_inference_steps}")
        self.num_inference_steps = num_inference_steps
        self.step_ratio = n_train // num_inference_steps
        self.timesteps = torch.arange(0, num_inference_steps).mul(self.step_ratio).flip(0).long()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x_0) for a batch of timesteps ``t`` (B,)."""
        ac = self.alphas_cumprod.to(x0.device, x0.dtype)[t]
        shape = (-1,) + (1,) * (x0.dim() - 1)
        return ac.sqrt().view(shape) * x0 + (1 - ac).sqrt().view(shape) * noise

    def _clip(self, x: torch.Tensor) -> torch.Tensor:
        r = self.cfg.clip_sample_range
        return x if r is None else x.clamp(-r, r)

    def step(self, model_output: torch.Tensor, t: int, sample: torch.Tensor,
             generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """x_t -> x_{t-step_ratio} (one reverse step). ``noise``: the step's standard normal draw, given
        (to replay a recorded run) instead of drawn with ``generator``."""
        t = int(t)
        prev = t - self.step_ratio
        ac = self.alphas_cumprod
        a_t = ac[t]
        a_prev = ac[prev] if prev >= 0 else torch.tensor(1.0)  # 0-d CPU tensors: they combine with any device's
        b_t, b_prev = 1 - a_t, 1 - a_prev
        if self.cfg.prediction_type == "epsilon":
            x0 = (sample - b_t.sqrt() * model_output) / a_t.sqrt()
            eps = model_output
        else:
            x0 = model_output
            eps = (sample - a_t.sqrt() * model_output) / b_t.sqrt()
        x0 = self._clip(x0)
        if self.cfg.kind == "ddpm":
            alpha_t = a_t / a_prev
            beta_t = 1 - alpha_t
            mean = (a_prev.sqrt() * beta_t / b_t) * x0 + (alpha_t.sqrt() * b_prev / b_t) * sample
            if t > 0:
                var = torch.clamp(b_prev / b_t * beta_t, min=1e-20)
                noise = seeded_randn(sample.shape, generator, sample) if noise is None else noise
                mean = mean + var.sqrt() * noise
            return mean
        var = (b_prev / b_t) * (1 - a_t / a_prev)
        std = self.cfg.eta * var.sqrt()
        out = a_prev.sqrt() * x0 + (1 - a_prev - std**2).sqrt() * eps
        if self.cfg.eta > 0:
            noise = seeded_randn(sample.shape, generator, sample) if noise is None else noise
            out = out + std * noise
        return out


SAMPLERS = ("ddpm", "ddim", "ddim-zero")


def inference_scheduler(scheduler: NoiseScheduler, sampler: str | None) -> tuple[NoiseScheduler, float]:
    """The reverse process to sample with, and the scale of its initial noise.

    None: the policy's own scheduler from standard Gaussian noise (what it was trained with; DDPM
    for every preset). "ddpm": DDPM from Gaussian noise. "ddim": DDIM with eta 0 from Gaussian
    noise. "ddim-zero": DDIM with eta 0 from the prior's mean (zero noise): one deterministic
    trajectory per observation. Why offer it: for a deterministic expert the data have one mode, and
    a small policy's sampling spread is its own uncertainty; on a desk policy the zero start cut the
    mean keypose error by a quarter, yet solved fewer chains in closed loop, where a missed attempt
    needs a different retry (docs/policy.md, "Samplers"). The model, its weights and the training
    schedule are the same for all of them.
    """
    if sampler is None:
        return scheduler, 1.0
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {', '.join(SAMPLERS)}, got {sampler!r}")
    kind = "ddpm" if sampler == "ddpm" else "ddim"
    if scheduler.cfg.kind == kind and (kind == "ddpm" or scheduler.cfg.eta == 0):
        return scheduler, 0.0 if sampler == "ddim-zero" else 1.0
    from dataclasses import replace

    out = NoiseScheduler(replace(scheduler.cfg, kind=kind, eta=0.0))
    return out, 0.0 if sampler == "ddim-zero" else 1.0
