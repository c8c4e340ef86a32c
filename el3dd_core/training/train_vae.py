"""``el3dd train-vae``: fit the trajectory VAE on a preprocessed dataset's targets.

The VAE sees only the targets (no images), so the whole target set is read into memory once:
``targets/trajectory`` and ``targets/open`` of the interval starts (``observations="keyposes"``), or
also the trajectory from every other frame to its next keypose, resampled from the segment's states
or actions as the policy's dataset does (``"frames"``, ``"mixed"``): a VAE for a policy trained on
frames must encode their trajectories too, which start mid-motion and are shorter. Held-out
episodes (whole files) give the validation errors:
position (mm), rotation (degrees) and gripper-state accuracy of mean-latent reconstructions.
At the end the latent scale factor (1 / std of the training latents' means) is stored in the
config, as latent diffusion models do, so the diffusion model sees unit-variance latents.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import torch

from el3dd_core.data.calvin_split import DataError
from el3dd_core.devices import check_device_name, resolve_device
from el3dd_core.geometry.rotations import rotation_angle_deg, sixd_to_matrix
from el3dd_core.io import write_json
from el3dd_core.training.checkpoint import load_optimizer, make_optimizer, resume_point, save_checkpoint
from el3dd_core.training.train_policy import split_files
from el3dd_core.vae.configuration import VAEConfig
from el3dd_core.vae.modeling import TrajectoryVAE


@dataclass
class VAETrainConfig:
    """AdamW with a cosine decay of the learning rate from ``lr`` to 0 over ``steps`` (computed
    from the step index, so resuming continues the same schedule). ``device``: as train-ldm's
    (``el3dd_core.devices``); the batches and the noise are drawn on the CPU and moved. ``recipe``: the
    recipe these options came from (``el3dd_core.recipes``), recorded in the run; None when by hand."""

    steps: int = 4000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    checkpoint_every: int = 500
    val_every: int = 500
    val_fraction: float = 0.1
    seed: int = 0
    observations: str = "keyposes"  # whose trajectories: the policy's observations (data.dataset)
    device: str = "auto"
    recipe: str | None = None

    def __post_init__(self):
        check_device_name(self.device)
        from el3dd_core.data.dataset import OBSERVATIONS

        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.observations not in OBSERVATIONS:
            raise ValueError(f"observations must be one of {', '.join(OBSERVATIONS)}, got {self.observations!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError("val_fraction must be in [0, 1)")


def load_targets(data: Path, files: list[str], observations: str = "keyposes",
                 source: str = "states", rotation_target: str = "relative") -> tuple[torch.Tensor, torch.Tensor]:
    """Targets of the interval starts (stored by preprocess) and, for ``frames``/``mixed``, of every
    other frame (computed here), in the policy dataset's order. ``mixed`` weighs them as that dataset
    draws them: each interval start e - s + 1 times (once per frame of its interval, and once as a
    frame), every other frame once. ``rotation_target`` other than "relative": the rotations in that frame
    (preprocess stores relative ones; ``rotations_from_relative`` turns them with the gripper's orientation
    at each start)."""
    from el3dd_core.geometry.trajectory import rotations_from_relative, sample_intervals, sample_targets

    trajs, opens = [], []
    for f in files:
        path = data / f
        try:
            with h5py.File(path, "r") as h:
                traj, opn = h["targets/trajectory"][:], h["targets/open"][:]
                if observations != "keyposes" or rotation_target != "relative":
                    starts = [int(a) for a in h["targets/start"][:]]
                    robot = h["robot_obs"][:]
                if observations != "keyposes":
                    num_poses = int(h["targets"].attrs["num_poses"])
                    src = str(h["targets"].attrs.get("source", source))
                    interpolation = {k: str(h["targets"].attrs.get(k, before)) for k, before in
                                     (("gripper_interpolation", "step"), ("rotation_interpolation", "slerp"))}
                    actions, keys = h["actions"][:], h["keyposes"][:]
        except (OSError, KeyError) as e:
            raise DataError(f"{path}: cannot read targets/trajectory and targets/open ({e})") from None
        if rotation_target != "relative":
            traj = np.concatenate([traj[..., :3], rotations_from_relative(traj[..., 3:], robot[starts, 3:6], rotation_target)],
                                  -1).astype(np.float32)
        if observations == "keyposes":
            trajs.append(traj)
            opens.append(opn)
            continue
        row = {a: j for j, a in enumerate(starts)}
        for s, e in sample_intervals(keys):
            if s not in row:
                raise DataError(f"{path}: targets/start lacks the interval start {s} (preprocess it again)")
            n = e - s + 1 if observations == "mixed" else 1  # as the dataset's index: (e - s) times, then as a frame
            trajs.append(np.repeat(traj[row[s]][None], n, 0))
            opens.append(np.repeat(opn[row[s]][None], n, 0))
            for t in range(s + 1, e):
                tg = sample_targets(robot, t, e, num_poses, actions, src, rotation_target, **interpolation)
                trajs.append(tg["trajectory"][None].astype(np.float32))
                opens.append(tg["open"][None].astype(np.float32))
    if not trajs:
        return torch.zeros(0, 19, 9), torch.zeros(0, 19)
    return torch.from_numpy(np.concatenate(trajs)).float(), torch.from_numpy(np.concatenate(opens)).float()


def trained_observations(vae: str | Path) -> str:
    """The ``observations`` a train-vae folder (the run or its ``final``) was trained on; VAEs
    written before the option existed were trained on interval starts ("keyposes")."""
    path = Path(vae)
    for metrics in (path / "final" / "metrics.json", path / "metrics.json"):
        if metrics.exists():
            try:
                return str(json.loads(metrics.read_text()).get("observations", "keyposes"))
            except json.JSONDecodeError:
                break
    return "keyposes"


@torch.no_grad()
def reconstruction_errors(vae: TrajectoryVAE, traj: torch.Tensor, opn: torch.Tensor) -> dict:
    """Mean-latent reconstruction: mean position error (mm), rotation error (deg), gripper accuracy."""
    if len(traj) == 0:
        return {}
    vae.eval()
    mean, _ = vae.encode(traj.to(vae.pos_lo.device), opn.to(vae.pos_lo.device))
    rec = {k: v.cpu() for k, v in vae.decode(mean).items()}
    traj, opn = traj.cpu(), opn.cpu()
    vae.train()
    pos = (rec["xyz"] - traj[..., :3]).norm(dim=-1)
    rot = rotation_angle_deg(sixd_to_matrix(rec["rotation_6d"].double()).numpy(), sixd_to_matrix(traj[..., 3:].double()).numpy())
    acc = ((rec["open_logits"] > 0) == (opn > 0.5)).float().mean().item()  # targets may be fractional ("linear")
    return {"val_pos_mm": round(pos.mean().item() * 1000, 3), "val_pos_mm_p95": round(float(pos.quantile(0.95)) * 1000, 3),
            "val_rot_deg": round(float(rot.mean()), 3), "val_gripper_acc": round(acc, 5)}


def train_vae(data: str | Path, run: str | Path, cfg: VAETrainConfig, vae_config: VAEConfig | None = None,
              resume: bool = False, on_step: Callable[[int, dict], None] | None = None) -> dict:
    data, run = Path(data), Path(run)
    device = resolve_device(cfg.device)
    meta_path = data / "meta.json"
    if not meta_path.exists():
        raise DataError(f"{data}: not a preprocessed el3dd dataset (no meta.json); run el3dd preprocess first")
    meta = json.loads(meta_path.read_text())
    train_files, val_files = split_files(meta["files"], cfg.val_fraction)
    source = meta.get("targets", "states")
    run_cfg = run / "train_config.json"
    ckpt = resume_point(run, resume)
    vcfg = vae_config or VAEConfig()
    rotation_target = (json.loads((ckpt / "config.json").read_text()).get("rotation_target", "relative")
                       if ckpt is not None else vcfg.rotation_target)
    traj, opn = load_targets(data, train_files, cfg.observations, source, rotation_target)
    val_traj, val_open = load_targets(data, val_files, cfg.observations, source, rotation_target)
    if len(traj) == 0:
        raise DataError(f"{data}: no training targets")
    vcfg.position_bounds = (tuple(meta["position_bounds"]["min"]), tuple(meta["position_bounds"]["max"]))
    vcfg.num_poses = int(traj.shape[1])
    if ckpt is not None:
        saved = json.loads((ckpt / "config.json").read_text())
        saved.pop("architecture")
        vcfg = VAEConfig.from_dict(saved)
    torch.manual_seed(cfg.seed)
    vae = TrajectoryVAE(vcfg).to(device)
    traj, opn = traj.to(device), opn.to(device)
    opt = make_optimizer(vae.parameters(), cfg.lr, cfg.weight_decay)
    start, history = 0, []
    if ckpt is not None:
        from safetensors.torch import load_file

        vae.load_state_dict(load_file(str(ckpt / "model.safetensors")), strict=True)
        load_optimizer(opt, vae, ckpt)
        state = json.loads((ckpt / "trainer_state.json").read_text())
        start, history = int(state["step"]), state.get("history", [])
    else:
        run.mkdir(parents=True, exist_ok=True)
        write_json(run_cfg, {"train": asdict(cfg), "vae": vcfg.to_dict(), "data": str(data.resolve())})

    def checkpoint(step: int) -> None:
        save_checkpoint(run, step, vae, opt, None, {"history": history})

    step = start
    vae.train()
    try:
        while step < cfg.steps:
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
            idx = torch.randint(0, len(traj), (cfg.batch_size,), generator=g)
            idx = idx.to(device)
            out = vae.loss(traj[idx], opn[idx], g)
            for group in opt.param_groups:
                group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
            opt.zero_grad(set_to_none=True)
            out["loss"].backward()
            opt.step()
            step += 1
            log = {k: round(float(v.detach()), 6) for k, v in out.items()}
            if cfg.val_every and (step % cfg.val_every == 0 or step == cfg.steps):
                log.update(reconstruction_errors(vae, val_traj, val_open))
                history.append({"step": step, **log})
            if on_step:
                on_step(step, log)
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
                checkpoint(step)
    except KeyboardInterrupt:
        checkpoint(step)
        raise
    checkpoint(step)
    with torch.no_grad():
        vae.eval()
        mean, _ = vae.encode(traj, opn)
        vae.cfg.scale_factor = float(1.0 / mean.std().clamp_min(1e-6))
    vae.save_pretrained(run / "final")
    final = reconstruction_errors(vae, val_traj, val_open)
    metrics = {"step": step, "observations": cfg.observations, "device": str(device), "validation": final,
               "train_samples": len(traj),
               "val_samples": len(val_traj), "scale_factor": vae.cfg.scale_factor}
    if cfg.observations != "keyposes":  # the interval starts on their own: where the policy is queried
        metrics["validation_interval_starts"] = reconstruction_errors(
            vae, *load_targets(data, val_files, rotation_target=rotation_target))
    write_json(run / "final" / "metrics.json", metrics)
    return {"step": step, "history": history, "validation": final, "run": str(run), "scale_factor": vae.cfg.scale_factor,
            "rotation_target": vae.cfg.rotation_target, "device": str(device)}
