"""DiffuserActor: 3D Diffuser Actor in action space (the baseline row of the EL3DD ablation).

Processing (normalising positions relative to the gripper, resizing, token truncation) is in
``prepare_inputs``; the module itself sees normalised tensors only. Checkpoints are
``model.safetensors`` + ``config.json`` (``save_pretrained`` / ``from_pretrained``): no pickles.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from el3dd_core.devices import seeded_randn, to_device
from el3dd_core.diffusion.losses import dda_loss
from el3dd_core.diffusion.scheduler import NoiseScheduler, inference_scheduler
from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.policy.dda_denoiser import DDADenoiser
from el3dd_core.policy.folders import CheckpointError
from el3dd_core.policy.denoiser import TrajectoryDenoiser
from el3dd_core.policy.scene_encoder import SceneEncoder


class DiffuserActor(nn.Module):
    def __init__(self, cfg: PolicyConfig, load_backbone_weights: bool = True):
        super().__init__()
        self.cfg = cfg
        self.encoder = SceneEncoder(cfg, load_backbone_weights)
        self.denoiser = DDADenoiser(cfg) if cfg.layout == "3dda" else TrajectoryDenoiser(cfg)
        self.vae = None
        if cfg.diffusion == "latent":  # frozen: trained by train-vae, carried inside this checkpoint
            from el3dd_core.vae.configuration import VAEConfig
            from el3dd_core.vae.modeling import TrajectoryVAE

            self.vae = TrajectoryVAE(VAEConfig.from_dict(cfg.vae)).requires_grad_(False).eval()
        self.pos_scheduler = NoiseScheduler(cfg.position_scheduler)
        if self.vae is not None:  # its own schedule: see PolicyConfig.latent_scheduler
            self.latent_scheduler = NoiseScheduler(cfg.latent_scheduler)
        self.rot_scheduler = NoiseScheduler(cfg.rotation_scheduler)
        lo, hi = cfg.position_bounds
        self.register_buffer("pos_lo", torch.tensor(lo), persistent=False)
        self.register_buffer("pos_hi", torch.tensor(hi), persistent=False)

    @property
    def device(self) -> torch.device:
        return self.pos_lo.device

    # ------------------------------------------------------------ processing
    def normalize_pos(self, x: torch.Tensor) -> torch.Tensor:
        return 2 * (x - self.pos_lo) / (self.pos_hi - self.pos_lo) - 1

    def unnormalize_pos(self, x: torch.Tensor) -> torch.Tensor:
        return (x + 1) / 2 * (self.pos_hi - self.pos_lo) + self.pos_lo

    def train(self, mode: bool = True):
        super().train(mode)
        if self.vae is not None:
            self.vae.eval()  # frozen, always in inference mode
        return self

    def prepare_inputs(self, pcd, curr_gripper, text, text_mask=None, rgb=None, features=None, sbert=None) -> dict:
        """Relative, normalised scene points; images at ``image_size``; at most ``text_tokens`` tokens.

        ``curr_gripper`` (B, H, >= 10): the gripper's state at the last H poses, oldest first, the
        current one last (``geometry.trajectory.gripper_state``): everything is made relative to the
        current one."""
        size = self.cfg.image_size
        if curr_gripper.shape[1] < self.cfg.history:
            raise ValueError(f"this policy reads {self.cfg.history} gripper poses, the input has {curr_gripper.shape[1]}")
        grip = curr_gripper[:, -1, :3]
        if pcd.shape[-1] != size:
            pcd = F.interpolate(pcd.flatten(0, 1), size=(size, size), mode="nearest").unflatten(0, pcd.shape[:2])
            if rgb is not None:
                rgb = F.interpolate(rgb.flatten(0, 1), size=(size, size), mode="bilinear", align_corners=False).unflatten(0, rgb.shape[:2])
        rel = pcd - grip[:, None, :, None, None]
        npcd = self.normalize_pos(rel.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        if text.dim() == 2:
            text = text[:, None]
            text_mask = None
        else:
            text = text[:, : self.cfg.text_tokens]
            text_mask = None if text_mask is None else text_mask[:, : self.cfg.text_tokens].bool()
        return {"rgb": rgb, "features": features, "pcd": npcd, "text": text, "text_mask": text_mask, "sbert": sbert,
                "gripper_pos": self.normalize_pos(torch.zeros_like(grip)),  # the gripper is the origin
                "gripper_history": self.normalize_pos(curr_gripper[:, -self.cfg.history:, :3] - grip[:, None]),
                "gripper_state": curr_gripper[:, -1]}  # world xyz, 6D rotation, open state[, finger width]

    def encode(self, inputs: dict) -> tuple[dict, torch.Tensor, torch.Tensor | None]:
        scene, pos, lang, mask = self.encoder(inputs["rgb"], inputs["pcd"], inputs["text"], inputs["text_mask"],
                                              inputs["features"], inputs.get("sbert"))
        if self.cfg.layout == "3dda":
            ctx = self.denoiser.prepare(scene, pos, inputs["gripper_pos"], lang, inputs.get("gripper_state"), mask,
                                        inputs.get("gripper_history"))
        else:
            ctx = self.denoiser.prepare(scene, pos, inputs["gripper_pos"], lang, inputs.get("gripper_state"), mask)
        return ctx, lang, mask

    # ------------------------------------------------------------ training
    def forward(self, batch: dict, text_key: str, noise: tuple | None = None, sbert_key: str | None = None) -> dict:
        """The training loss (so that DistributedDataParallel sees a forward call)."""
        return self.compute_loss(batch, text_key, noise=noise, sbert_key=sbert_key)

    def draw_noise(self, batch_size: int, generator: torch.Generator | None = None, draws: int = 1) -> tuple:
        """(t, eps_pos, eps_rot) for a batch: drawn outside the loss so that a data-parallel run can
        draw the global batch's noise once and give each rank its slice.

        ``draws`` K > 1 gives each observation K diffusion steps and noises (``batch_size * K`` rows,
        observation-major: rows ``i * K`` to ``i * K + K - 1`` are observation ``i``'s), which
        ``compute_loss`` denoises from one encoding of the observation (see there)."""
        if draws < 1:
            raise ValueError(f"draws must be >= 1, got {draws}")
        batch_size *= draws
        sched = self.latent_scheduler if self.vae is not None else self.pos_scheduler
        t = torch.randint(0, sched.cfg.num_train_timesteps, (batch_size,), generator=generator)
        if self.vae is not None:  # (t, latent noise, an empty rotation slot)
            eps = torch.randn((batch_size, self.cfg.vae["latent_tokens"], self.cfg.vae["latent_dim"]), generator=generator)
            return t, eps, torch.zeros(batch_size, 0)
        eps_pos = torch.randn((batch_size, self.cfg.num_poses, 3), generator=generator)
        eps_rot = torch.randn((batch_size, self.cfg.num_poses, self.cfg.rotation_dim), generator=generator)
        return t, eps_pos, eps_rot

    def compute_loss(self, batch: dict, text_key: str, generator: torch.Generator | None = None,
                     noise: tuple | None = None, sbert_key: str | None = None) -> dict:
        """The loss on one batch of ``EpisodeDataset`` samples: 3DDA's in action space, the paper's
        ``||eps_theta(o, l, c, h_i, i) - eps||^2`` in latent space. ``text_key``/``sbert_key`` name
        the embeddings (the S-BERT one only with the sbert component).

        ``noise`` with K times the batch's rows (``draw_noise(..., draws=K)``) denoises every
        observation at K diffusion steps, from one pass of the scene encoder, and averages the loss
        over all of them. Why: on a CPU the encoder (pixels, point tokens, proprioception, FPS and the
        scene keys and values) is most of a desk step, while the loss of one diffusion step is a
        noisy estimate of the denoiser's error over all of them; K draws buy K estimates for the
        price of the denoiser alone. The expected loss is the same as with K = 1."""
        inputs = self.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch[text_key], batch.get(f"{text_key}_mask"),
                                     batch.get("rgb"), batch.get("features"), batch[sbert_key] if sbert_key else None)
        ctx, lang, mask = self.encode(inputs)
        traj, traj_open = batch["trajectory"], batch["trajectory_open"]
        if noise is None:  # drawn on the CPU, as the training loop draws it, whatever the model's device
            noise = self.draw_noise(traj.shape[0], generator)
        noise = to_device(noise, traj.device)
        k = 1 if noise is None else noise[0].shape[0] // traj.shape[0]
        if noise is not None and noise[0].shape[0] != k * traj.shape[0]:
            raise ValueError(f"noise for {noise[0].shape[0]} rows does not fit a batch of {traj.shape[0]}")
        if k > 1:
            ctx, lang, mask = repeat_batch((ctx, lang, mask), k)
        rep = (lambda x: x.repeat_interleave(k, 0)) if k > 1 else (lambda x: x)  # noqa: E731
        if self.vae is not None:
            t, eps, _ = noise
            with torch.no_grad():
                mean, _ = self.vae.encode(traj, traj_open[..., 0])
            z0 = rep(mean * self.vae.cfg.scale_factor)  # the encoder mean: deterministic targets
            pred, _, _ = self.denoiser(self.latent_scheduler.add_noise(z0, eps, t), t, ctx, lang, mask)
            loss = F.mse_loss(pred, self._target(self.latent_scheduler, eps, z0))
            return {"loss": loss, "latent": loss.detach()}
        pos, rot = rep(self.normalize_pos(traj[..., :3])), rep(traj[..., 3:])
        t, eps_pos, eps_rot = noise
        noisy = torch.cat([self.pos_scheduler.add_noise(pos, eps_pos, t), self.rot_scheduler.add_noise(rot, eps_rot, t)], -1)
        pred_pos, pred_rot, open_logits = self.denoiser(noisy, t, ctx, lang, mask)
        return dda_loss(pred_pos, self._target(self.pos_scheduler, eps_pos, pos), pred_rot,
                        self._target(self.rot_scheduler, eps_rot, rot), open_logits, rep(traj_open))

    @staticmethod
    def _target(scheduler: NoiseScheduler, noise: torch.Tensor, clean: torch.Tensor) -> torch.Tensor:
        """What the denoiser is trained to output: the noise (epsilon prediction) or the clean sample."""
        return noise if scheduler.cfg.prediction_type == "epsilon" else clean

    # ------------------------------------------------------------ inference
    @torch.inference_mode()
    def sample(self, inputs: dict, generator: torch.Generator | None = None, steps: int | None = None,
               trace: dict | None = None, candidates: int = 1, sampler: str | None = None) -> dict:
        """Denoise from noise; returns relative xyz (metres), 6D rotation, open probability.

        ``sampler``: None (the policy's own scheduler, DDPM), "ddpm", "ddim" or "ddim-zero" (DDIM from
        zero initial noise: deterministic); see ``diffusion.scheduler.inference_scheduler``.

        The scene encoder and everything fixed across steps (scene rotary terms, proprio, FPS) run
        once; each step runs the denoiser only. ``trace`` (a dict) receives what a viewer shows:
        ``fps_xyz`` (the scene tokens farthest point sampling kept, relative metres) and
        ``steps``, the relative xyz and open probability after every denoising step.

        ``candidates`` K > 1 draws K trajectories per observation (one batch) and returns the medoid:
        the one with the smallest summed distance to the others. Why: for a deterministic expert the
        spread of a small policy's samples is its own uncertainty, not the data's (45 mm around
        their mean for a desk policy whose error is 79 mm); the medoid drops the outliers and is
        still one sampled trajectory, not an average of different ones (docs/policy.md).
        """
        if candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {candidates}")
        if sampler == "ddim-zero" and candidates > 1:
            raise ValueError("the ddim-zero sampler draws one deterministic plan per observation: candidates must be 1")
        ctx, lang, mask = self.encode(inputs)  # once: the K candidates share the observation
        b = inputs["pcd"].shape[0]
        if candidates == 1:
            return self._sample_encoded(ctx, lang, mask, b, generator, steps, trace, sampler)
        raw = {} if trace is not None else None
        out = self._sample_encoded(*repeat_batch((ctx, lang, mask), candidates), b * candidates, generator, steps, raw,
                                   sampler)
        pick = medoid_pick(out["xyz"], candidates)
        if trace is not None:
            trace["steps"] = [(x[pick], o[pick]) for x, o in raw["steps"]]
            trace["fps_xyz"] = raw["fps_xyz"][pick]
        return {k: v[pick] for k, v in out.items()}

    def _sample_encoded(self, ctx, lang, mask, b, generator, steps, trace, sampler=None, noise=None) -> dict:
        """Denoise ``b`` trajectories (or latents) from an encoded observation.

        ``noise``: an iterator of the standard normal draws to use, in the order they are drawn
        (the initial sample, then each step's position and rotation noise; 3DDA's order), in place of
        ``generator``'s: replays a recorded run (the 3DDA conformance tests)."""
        if self.vae is not None:
            return self._sample_latent(ctx, lang, mask, b, generator, steps, trace, sampler)
        p, r = self.cfg.num_poses, self.cfg.rotation_dim
        steps = steps or self.cfg.inference_steps
        pos_sched, scale = inference_scheduler(self.pos_scheduler, sampler)
        rot_sched, _ = inference_scheduler(self.rot_scheduler, sampler)
        pos_sched.set_timesteps(steps)
        rot_sched.set_timesteps(steps)
        x = (seeded_randn((b, p, 3 + r), generator, self.pos_lo) if noise is None else next(noise)) * scale
        open_logits = None
        for t in pos_sched.timesteps:
            tt = torch.full((b,), int(t), dtype=torch.long, device=x.device)
            eps_pos, eps_rot, open_logits = self.denoiser(x, tt, ctx, lang, mask)
            draws = (None, None) if noise is None or int(t) == 0 else (next(noise), next(noise))
            x = torch.cat([pos_sched.step(eps_pos, int(t), x[..., :3], generator, draws[0]),
                           rot_sched.step(eps_rot, int(t), x[..., 3:], generator, draws[1])], -1)
            if trace is not None:
                trace.setdefault("steps", []).append((self.unnormalize_pos(x[..., :3]), torch.sigmoid(open_logits)[..., 0]))
        if trace is not None:
            trace["fps_xyz"] = self.unnormalize_pos(ctx["fps_pos"])
        return {"xyz": self.unnormalize_pos(x[..., :3]), "rotation_6d": x[..., 3:], "open": torch.sigmoid(open_logits)[..., 0]}

    def _sample_latent(self, ctx, lang, mask, b, generator, steps, trace, sampler=None) -> dict:
        """Denoise a latent, then decode it; the trace gets the decoded trajectory of every step."""
        vcfg = self.vae.cfg
        sched, scale = inference_scheduler(self.latent_scheduler, sampler)
        sched.set_timesteps(steps or self.cfg.inference_steps)
        z = seeded_randn((b, vcfg.latent_tokens, vcfg.latent_dim), generator, self.pos_lo) * scale
        for t in sched.timesteps:
            tt = torch.full((b,), int(t), dtype=torch.long, device=z.device)
            eps, _, _ = self.denoiser(z, tt, ctx, lang, mask)
            z = sched.step(eps, int(t), z, generator)
            if trace is not None:
                dec = self.vae.decode(z / vcfg.scale_factor)
                trace.setdefault("steps", []).append((dec["xyz"], torch.sigmoid(dec["open_logits"])))
        if trace is not None:
            trace["fps_xyz"] = self.unnormalize_pos(ctx["fps_pos"])
        dec = self.vae.decode(z / vcfg.scale_factor)
        return {"xyz": dec["xyz"], "rotation_6d": dec["rotation_6d"], "open": torch.sigmoid(dec["open_logits"])}

    # ------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        from el3dd_core.io import atomic_path

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        with atomic_path(path / "model.safetensors", ".safetensors") as tmp:
            save_file(state, str(tmp), metadata={"format": "pt", "el3dd": "DiffuserActor"})
        with atomic_path(path / "config.json") as tmp:
            tmp.write_text(json.dumps({"architecture": "DiffuserActor", **self.cfg.to_dict()}, indent=2) + "\n")

    @classmethod
    def from_pretrained(cls, path: str | Path, expect: PolicyConfig | None = None,
                        device: str | torch.device = "cpu") -> "DiffuserActor":
        """Load weights and config; safetensors only, so loading never executes code from the file."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = Path(path)
        cfg_path, weights = path / "config.json", path / "model.safetensors"
        if not cfg_path.exists() or not weights.exists():
            raise CheckpointError(f"{path}: not an el3dd checkpoint (needs config.json and model.safetensors)")
        try:
            raw = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{cfg_path}: not valid JSON ({e.msg})") from None
        if raw.pop("architecture", None) != "DiffuserActor":
            raise CheckpointError(f"{cfg_path}: not a DiffuserActor checkpoint")
        try:
            cfg = PolicyConfig.from_dict(raw)
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{cfg_path}: {e}") from None
        if expect is not None and cfg.differences(expect):
            raise CheckpointError(f"{path}: config differs from the expected one: {'; '.join(cfg.differences(expect))}")
        model = cls(cfg, load_backbone_weights=False)
        try:
            state = load_file(str(weights))
        except (SafetensorError, OSError) as e:
            raise CheckpointError(f"{weights}: cannot be read ({e})") from None
        # Checkpoints written before the CLIP trunk dropped its unused attention pool still carry it.
        state = {k: v for k, v in state.items() if not k.startswith("encoder.trunk.visual.attnpool.")}
        own = model.state_dict()
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        wrong = [k for k in own if k in state and own[k].shape != state[k].shape]
        if missing or unexpected or wrong:
            raise CheckpointError(f"{weights}: does not fit the architecture in config.json (missing {missing[:3]}, "
                                  f"unexpected {unexpected[:3]}, wrong shapes {wrong[:3]})")
        model.load_state_dict(state, strict=True)
        return model.to(device).eval()


def medoid_pick(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """xyz (B*K, P, 3), K consecutive candidates per observation -> (B,) flat indices of each group's
    medoid: the candidate with the smallest summed mean-pose distance to the other K - 1."""
    groups = xyz.view(-1, k, *xyz.shape[1:])
    cost = (groups[:, :, None] - groups[:, None]).norm(dim=-1).mean(-1).sum(-1)  # (B, K)
    return torch.arange(groups.shape[0], device=xyz.device) * k + cost.argmin(1)


def repeat_batch(x, k: int):
    """Every tensor of a (nested) input structure repeated ``k`` times along the batch, each in place."""
    if isinstance(x, torch.Tensor):
        return x.repeat_interleave(k, dim=0)
    if isinstance(x, dict):
        return {n: repeat_batch(v, k) for n, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(repeat_batch(v, k) for v in x)
    return x
