"""The steps of one policy training run: its data, model and optimizer, resumption, the step loop, the
final policies; and what those steps share (learning rate, EMA, batch slices, validation).

``train_policy`` holds the run's options (``TrainConfig``) and its public entry (``train``), which
calls ``run_training`` here; this module imports ``TrainConfig`` for type hints only, so the two do
not import each other. Every step keeps the order of the draws described in ``train_policy``: a
resumed run continues bit-exactly.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from el3dd_core.data.calvin_split import DataError
from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
from el3dd_core.devices import to_device
from el3dd_core.geometry.rotations import rotation_angle_deg, sixd_to_matrix
from el3dd_core.io import write_json
from el3dd_core.policy.configuration import PolicyConfig, preset
from el3dd_core.policy.modeling import DiffuserActor
from el3dd_core.training.checkpoint import load_optimizer, make_optimizer, resume_point, save_checkpoint

if TYPE_CHECKING:
    from el3dd_core.training.config import TrainConfig


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of the update that step ``step`` (0-based) makes."""
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    if cfg.lr_schedule == "constant":
        return cfg.lr * warm
    progress = min(1.0, max(0.0, (step - cfg.warmup_steps) / (cfg.steps - cfg.warmup_steps)))
    return cfg.lr * warm * 0.5 * (1.0 + math.cos(math.pi * progress))


def ema_decay_at(decay: float, step: int) -> float:
    """The EMA's decay at optimizer step ``step`` (0-based): ``min(decay, (1 + step) / (10 + step))``.

    Why the warmup: the average starts from the random initial weights, and a constant 0.999 would
    still give them 0.999**764 = 47 % of the weight after 764 steps (a 12-minute run at batch 32).
    The ramp forgets them within a few steps; from step 9 / (1 - decay) on it is ``decay`` itself.
    """
    return min(decay, (1 + step) / (10 + step))


def _camera_shapes(h5_path: Path, cameras) -> dict:
    """Image height x width per camera as trained: evaluation refuses a simulator rendering others."""
    import h5py

    with h5py.File(h5_path, "r") as h:
        return {c: list(h[f"rgb_{c}"].shape[1:3]) for c in cameras}


def split_files(files: list[str], val_fraction: float) -> tuple[list[str], list[str]]:
    """Held-out episodes: every k-th file (deterministic, whole episodes never straddle the split)."""
    if val_fraction <= 0 or len(files) < 2:
        return list(files), []
    k = min(max(2, int(round(1 / val_fraction))), len(files))  # at least one held-out episode
    val = [f for i, f in enumerate(sorted(files)) if i % k == k - 1]
    return [f for f in files if f not in val], val


def update_ema(ema: list[torch.Tensor], weights: list[torch.Tensor], decay: float) -> None:
    """``ema = decay * ema + (1 - decay) * weights``, in place, for every tensor in one foreach kernel.

    Why not a loop of ``mul_``/``add_``: that is two kernels per tensor; for a desk-cpu policy's ~200
    tensors on one CPU thread it took 1.3-2.5 ms a step against 0.3-0.5 ms (measured on the desk-cpu policy),
    under 1 % of a ~140 ms step: small, but free."""
    with torch.no_grad():
        torch._foreach_lerp_(ema, weights, 1 - decay)


def rank_slices(rank: int, per_rank: int, noise_draws: int) -> tuple[slice, slice]:
    """This rank's slice of the global batch's observations, and of its noise rows (``noise_draws``
    per observation, observation-major: see ``DiffuserActor.draw_noise``)."""
    return (slice(rank * per_rank, (rank + 1) * per_rank),
            slice(rank * per_rank * noise_draws, (rank + 1) * per_rank * noise_draws))


def _collate(ds: EpisodeDataset, idx) -> dict:
    return torch.utils.data.default_collate([ds[int(i)] for i in idx])


def add_instruction_noise(batch: dict, keys, scale: float, stream: tuple[int, int], rows: slice, global_rows: int) -> None:
    """Perturb each text vector (each token's, for token features) of ``batch`` in place by Gaussian
    noise of expected norm ``scale`` times its own norm (``TrainConfig.instruction_noise``).

    The noise is drawn for the whole global batch from ``stream`` (seed, step) and this rank's
    ``rows`` kept, so every world size trains on the same perturbed batch. A key named twice (the
    sbert component reading the policy's own text embedding) is perturbed once."""
    g = torch.Generator().manual_seed(int(np.random.SeedSequence([*stream, 2]).generate_state(1)[0]))
    for key in sorted({k for k in keys if k is not None}):
        x = batch[key]
        noise = torch.randn((global_rows, *x.shape[1:]), generator=g)[rows].to(x.dtype)
        batch[key] = x + noise * (scale * x.norm(dim=-1, keepdim=True) / x.shape[-1] ** 0.5)


@torch.no_grad()
def validate(model: DiffuserActor, ds: EpisodeDataset, text_key: str, n: int, seed: int,
             sbert_key: str | None = None) -> dict:
    """Denoised-trajectory errors on held-out samples: position (mm), rotation (deg), gripper accuracy."""
    if len(ds) == 0:
        return {}
    idx = np.random.default_rng(seed).permutation(len(ds))[:n]
    batch = to_device(_collate(ds, idx), model.device)
    model.eval()
    inputs = model.prepare_inputs(batch["pcd"], batch["curr_gripper"], batch[text_key], batch.get(f"{text_key}_mask"),
                                  batch.get("rgb"), batch.get("features"), batch[sbert_key] if sbert_key else None)
    pred = to_device(model.sample(inputs, torch.Generator().manual_seed(seed)), torch.device("cpu"))
    batch = to_device(batch, torch.device("cpu"))
    model.train()
    pos_mm = (pred["xyz"] - batch["trajectory"][..., :3]).norm(dim=-1).mean().item() * 1000
    rot = rotation_angle_deg(sixd_to_matrix(pred["rotation_6d"].double()).numpy(),
                             sixd_to_matrix(batch["trajectory"][..., 3:].double()).numpy()).mean()
    acc = ((pred["open"] > 0.5) == (batch["trajectory_open"][..., 0] > 0.5)).float().mean().item()  # targets may be fractional
    return {"val_pos_mm": round(pos_mm, 2), "val_rot_deg": round(float(rot), 2), "val_gripper_acc": round(acc, 4)}


# What a resumed run must share with its start: the samples it draws and how it learns from them. Why:
# changing one would continue the weights under other rules, and --resume promises the uninterrupted run.
# steps, max_minutes, checkpoint/validation cadence and the memory cache may change.
RESUME_FIXED_FIELDS = ("observations", "instructions", "noise_draws", "instruction_noise", "augment", "batch_size", "seed", "val_fraction", "components", "vae",
                       "text_embedding", "sbert_embedding", "feature_cache", "lr", "lr_schedule", "warmup_steps",
                       "weight_decay", "ema_decay")


def started_options(path: Path) -> dict:
    """The training options a run's ``train_config.json`` was started with. A file that is not one
    (hand-edited, or from another tool) is a one-line ``ValueError`` naming it, not a KeyError."""
    try:
        options = json.loads(Path(path).read_text())["train"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a train-ldm run config ({type(e).__name__}: {e})") from None
    if not isinstance(options, dict):
        raise ValueError(f"{path}: not a train-ldm run config ('train' is not an object)")
    return options



@dataclass
class RunData:
    """What the data step hands the others: the datasets, the text keys a batch is read by, and the
    processor that inference needs to turn an observation + sentence into model inputs as training did."""

    meta: dict
    text: str
    text_key: str
    sbert: str | None
    sbert_key: str | None
    dcfg: DatasetConfig
    processor: dict
    train_ds: EpisodeDataset
    val_ds: EpisodeDataset


def prepare_data(data: Path, cfg: TrainConfig, pcfg: PolicyConfig) -> RunData:
    """Read ``meta.json``, choose the text embeddings, split the episodes and build both datasets."""
    meta_path = data / "meta.json"
    if not meta_path.exists():
        raise DataError(f"{data}: not a preprocessed el3dd dataset (no meta.json); run el3dd preprocess first")
    meta = json.loads(meta_path.read_text())
    names = meta.get("embeddings", [])
    clip_names = [n for n in names if n.startswith("clip")]
    text = cfg.text_embedding or (clip_names or names or [None])[0]
    if text is None or text not in names:
        raise DataError(f"{data}: no instruction embedding {text!r} (have: {', '.join(names) or 'none'}); "
                        f"preprocess with --text-encoders")
    text_key = f"text_{text}"
    embeddings = (text,)
    sbert = None
    if "sbert" in cfg.components:
        sbert_names = [n for n in names if n.startswith("sbert")]
        # Default: an S-BERT embedding other than the text tokens' where the dataset has one (MiniLM tokens
        # beside all-mpnet-base-v2: --sbert-model minilm,mpnet), since S-BERT joined with itself adds nothing.
        others = [n for n in sbert_names if n != text]
        sbert = cfg.sbert_embedding or (others or sbert_names or [None])[0]
        if sbert is None or sbert not in sbert_names:
            raise DataError(f"{data}: the sbert component needs an S-BERT embedding (have: {', '.join(names) or 'none'}); "
                            "preprocess with --text-encoders sbert,clip")
        embeddings = (text, sbert) if sbert != text else (text,)
    sbert_key = f"text_{sbert}" if sbert else None
    train_files, val_files = split_files(meta["files"], cfg.val_fraction)
    dcfg = DatasetConfig(embeddings=embeddings, augment=cfg.augment, feature_cache=cfg.feature_cache,
                         observations=cfg.observations, memory_cache_gb=cfg.memory_cache_gb,
                         instructions=cfg.instructions, model_image_size=pcfg.image_size,
                         rotation_target=pcfg.rotation_target, euler_convention=pcfg.euler_convention,
                         history=pcfg.history)
    from el3dd_core.data.embeddings import read_encoder_spec

    # What inference needs to turn an observation + sentence into model inputs as training did.
    processor = {"text_embedding": text, "text_encoder": read_encoder_spec(data / "embeddings" / f"{text}.h5"),
                 "cameras": list(dcfg.cameras), "resize": dcfg.resize, "crop": list(dcfg.crop),
                 "camera_shapes": _camera_shapes(data / meta["files"][0], dcfg.cameras)}
    if sbert:
        processor.update(sbert_embedding=sbert, sbert_encoder=read_encoder_spec(data / "embeddings" / f"{sbert}.h5"))
    stats = meta.get("action_stats", {})
    if cfg.clip_actions and len(stats.get("min", [])) >= 3:
        # 3DDA clips planned positions to the bounds of the data's commanded positions at evaluation.
        processor["action_bounds"] = {"min": stats["min"][:3], "max": stats["max"][:3]}
    train_ds = EpisodeDataset(data, dcfg, files=train_files, seed=cfg.seed)
    val_ds = EpisodeDataset(data, DatasetConfig(embeddings=embeddings, feature_cache=cfg.feature_cache,
                                                model_image_size=pcfg.image_size, rotation_target=pcfg.rotation_target,
                                                euler_convention=pcfg.euler_convention, history=pcfg.history),
                           files=val_files)
    if len(train_ds) == 0:
        raise DataError(f"{data}: no training samples")
    return RunData(meta, text, text_key, sbert, sbert_key, dcfg, processor, train_ds, val_ds)


def build_model(data: Path, cfg: TrainConfig, pcfg: PolicyConfig, d: RunData, device: torch.device) -> DiffuserActor:
    """Complete ``pcfg`` from the data (text sizes, position bounds, the VAE's latent space) and build the
    policy on ``device`` from the seed, refusing a feature cache this policy cannot read."""
    if ("lseg" in cfg.components) != (pcfg.backbone == "lseg"):
        raise ValueError("the lseg component is the lseg backbone: give both or neither "
                         f"(components {list(cfg.components)}, backbone {pcfg.backbone!r})")
    first = d.train_ds[0]
    pcfg.text_dim = int(first[d.text_key].shape[-1])
    pcfg.sbert_dim = int(first[d.sbert_key].shape[-1]) if d.sbert_key else 0
    if d.sbert_key and first[d.sbert_key].dim() != 1:
        raise DataError(f"{data}: embedding {d.sbert!r} is not a pooled sentence vector")
    pcfg.position_bounds = (tuple(d.meta["position_bounds"]["min"]), tuple(d.meta["position_bounds"]["max"]))
    vae = None
    if cfg.vae is not None:
        from el3dd_core.vae.modeling import TrajectoryVAE

        vae = TrajectoryVAE.from_pretrained(cfg.vae)
        if vae.cfg.num_poses != pcfg.num_poses:
            raise ValueError(f"{cfg.vae}: the VAE encodes {vae.cfg.num_poses} poses, the data has {pcfg.num_poses}")
        if vae.cfg.rotation_target != pcfg.rotation_target:
            raise ValueError(f"{cfg.vae}: the VAE was trained on {vae.cfg.rotation_target} rotations, the policy's "
                             f"rotation_target is {pcfg.rotation_target}; pass --set policy.rotation_target={vae.cfg.rotation_target}, or a VAE "
                             f"trained with train-vae --set vae.rotation_target={pcfg.rotation_target}")
        pcfg.diffusion, pcfg.vae = "latent", vae.cfg.to_dict()
    torch.manual_seed(cfg.seed)
    model = DiffuserActor(pcfg)
    if vae is not None:
        model.vae.load_state_dict(vae.state_dict())
    model.to(device)
    trunk = getattr(model.encoder, "trunk", None)
    dcfg = d.dcfg
    if cfg.feature_cache and (trunk is None or trunk.backbone_id != cfg.feature_cache):
        raise ValueError(f"{data}: the feature cache {cfg.feature_cache!r} is not of this policy's frozen backbone "
                         f"({trunk.backbone_id if trunk is not None else pcfg.backbone + ', which trains from pixels'})")
    if cfg.feature_cache and dcfg.crop[1] - dcfg.crop[0] != pcfg.image_size:
        raise ValueError(f"the feature cache holds features of {dcfg.crop[1] - dcfg.crop[0]} px images, but the policy "
                         f"sees {pcfg.image_size} px: inference would see another token grid; use image_size "
                         f"{dcfg.crop[1] - dcfg.crop[0]} or no cache")
    return model


def build_optimizer(model: DiffuserActor, cfg: TrainConfig) -> tuple[torch.optim.Optimizer, dict | None]:
    """AdamW over the trainable weights, and the EMA of those weights (None when ``ema_decay`` is 0)."""
    exempt = cfg.weight_decay_exempt
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    opt = make_optimizer(named if exempt != "none" else [p for _, p in named], cfg.lr, cfg.weight_decay, exempt)
    ema = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad} if cfg.ema_decay else None
    return opt, ema


def resume_or_start(data: Path, run: Path, ckpt: Path | None, cfg: TrainConfig, pcfg: PolicyConfig, text: str,
                    model: DiffuserActor, opt, ema: dict | None, device: torch.device,
                    rank: int) -> tuple[int, list, dict | None]:
    """-> (first step, history, EMA). With a checkpoint: refuse other options than the run started with,
    then load the weights, optimizer, EMA and step. Without: rank 0 records the run's options."""
    run_cfg_path = run / "train_config.json"
    start, history = 0, []
    if ckpt is not None:
        from safetensors.torch import load_file

        if run_cfg_path.exists():
            started = {"instructions": "recorded", "noise_draws": 1, "instruction_noise": 0.0,  # runs started before these fields
                       **started_options(run_cfg_path)}
            now = json.loads(json.dumps(asdict(cfg)))
            changed = [f"{k}: {started.get(k)!r} != {now[k]!r}" for k in RESUME_FIXED_FIELDS if started.get(k, now[k]) != now[k]]
            if changed:
                raise ValueError(f"{run_cfg_path}: this run was started with other training options ({'; '.join(changed)}); "
                                 "resume with the options it was started with, or train into a new --out")
        raw = json.loads((ckpt / "config.json").read_text())
        raw.pop("architecture", None)
        saved = PolicyConfig.from_dict(raw)
        # plan_pace only says how plans are executed: a run started before the field resumes with today's
        differ = [d for d in saved.differences(pcfg) if not d.startswith("plan_pace:")]
        if differ:  # e.g. a run started before a default changed
            raise ValueError(f"{ckpt}: this run was trained with another policy config "
                             f"({'; '.join(differ)}); resume with the options it was started with")
        model.load_state_dict(load_file(str(ckpt / "model.safetensors")), strict=True)
        load_optimizer(opt, model, ckpt)
        if ema is not None and (ckpt / "ema.safetensors").exists():
            saved_ema = load_file(str(ckpt / "ema.safetensors"), device=str(device))
            if saved_ema.keys() != ema.keys():
                raise ValueError(f"{ckpt / 'ema.safetensors'}: its tensors are not this policy's trainable weights "
                                 f"({len(saved_ema)} saved, {len(ema)} trainable); resume with the options it was started with")
            ema = saved_ema
        state = json.loads((ckpt / "trainer_state.json").read_text())
        start, history = int(state["step"]), state.get("history", [])
    elif rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        write_json(run_cfg_path, {"train": asdict(cfg), "data": str(data.resolve()), "text_embedding": text})
    return start, history, ema


def wrap_model(model: DiffuserActor, cfg: TrainConfig, device: torch.device, world: int):
    """The module the loss runs through: ``model`` under DistributedDataParallel and/or torch.compile.
    Validation and the saved policy use ``model`` itself, uncompiled."""
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if cfg.compile == "compiled":
        if world > 1:  # one graph, the all-reduce after it: dynamo's per-bucket graph splitting made a
            # compiled step of two CPU processes cost twice one process's (measured on the desk, 2 cores)
            from torch._dynamo import config as dynamo_config

            dynamo_config.optimize_ddp = False
        net = torch.compile(net, dynamic=False)
    return net


def run_steps(cfg: TrainConfig, d: RunData, model: DiffuserActor, net, opt, ema: dict | None, start: int,
              history: list, checkpoint: Callable[[int], None], on_step: Callable[[int, dict], None] | None,
              device: torch.device, rank: int, world: int) -> int:
    """Train from step ``start`` until ``cfg.steps`` or the clock's budget; -> the step reached. Step ``k``'s
    batch and noise come from a generator seeded by ``(seed, k)``; validation appends to ``history``."""
    train_ds, text_key, sbert_key = d.train_ds, d.text_key, d.sbert_key
    per_rank = cfg.batch_size // world
    if ema is not None:
        named = dict(model.named_parameters())
        ema_tensors = list(ema.values())
        ema_weights = [named[n].detach() for n in ema]
    step = start
    model.train()
    deadline = None if cfg.max_minutes is None else time.monotonic() + 60 * cfg.max_minutes

    def out_of_time() -> bool:
        if deadline is None:
            return False
        late = torch.tensor([float(time.monotonic() >= deadline)], device=device)  # NCCL reduces GPU tensors only
        if world > 1:  # every rank stops at the same step
            import torch.distributed as dist

            dist.all_reduce(late, op=dist.ReduceOp.MAX)
        return bool(late.item())

    try:
        while step < cfg.steps and not out_of_time():
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
            idx = torch.randint(0, len(train_ds), (cfg.batch_size,), generator=g)
            t, e_pos, e_rot = model.draw_noise(cfg.batch_size, g, cfg.noise_draws)
            sl, nsl = rank_slices(rank, per_rank, cfg.noise_draws)
            train_ds.augment_round = step
            batch = _collate(train_ds, idx[sl])
            if cfg.instruction_noise:
                add_instruction_noise(batch, (text_key, sbert_key), cfg.instruction_noise, (cfg.seed, step), sl, cfg.batch_size)
            batch = to_device(batch, device)
            # Dropout (3DDA's language layers) draws from torch's global generator: seeded from (seed, step,
            # rank), so a resumed run draws the masks the uninterrupted one drew. Each data-parallel process
            # draws its own, so with dropout a torchrun run equals one process in distribution, not bit for bit.
            torch.manual_seed(int(np.random.SeedSequence([cfg.seed, step, rank, 3]).generate_state(1)[0]))
            out = net(batch, text_key, to_device((t[nsl], e_pos[nsl], e_rot[nsl]), device), sbert_key)
            opt.zero_grad(set_to_none=True)
            out["loss"].backward()
            for group in opt.param_groups:
                group["lr"] = learning_rate(cfg, step)
            opt.step()
            if ema is not None:
                update_ema(ema_tensors, ema_weights, ema_decay_at(cfg.ema_decay, step))
            step += 1
            log = {k: round(float(v.detach()), 5) for k, v in out.items()}
            log["lr"] = learning_rate(cfg, step - 1)
            if cfg.val_every and (step % cfg.val_every == 0 or step == cfg.steps) and rank == 0:
                log.update(validate(model, d.val_ds, text_key, cfg.val_samples, cfg.seed, sbert_key))
                history.append({"step": step, **log})
            if on_step and rank == 0:
                on_step(step, log)
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
                checkpoint(step)
    except KeyboardInterrupt:
        checkpoint(step)
        raise
    return step


def write_final(run: Path, model: DiffuserActor, ema: dict | None, processor: dict) -> None:
    """``final/``: the trained policy with its processor; ``final_ema/``: the EMA weights as a second,
    directly loadable policy."""
    model.save_pretrained(run / "final")
    write_json(run / "final" / "processor.json", processor)
    if ema is not None:
        from copy import deepcopy

        from el3dd_core.training.export_policy import load_ema_into

        averaged = deepcopy(model)
        unfit = load_ema_into(averaged, ema)  # its keys were checked against the model when the run started or resumed
        if unfit:
            raise RuntimeError(f"the EMA holds tensors the model has not: {unfit[:3]}")
        averaged.save_pretrained(run / "final_ema")
        write_json(run / "final_ema" / "processor.json", processor)


def run_training(data: Path, run: Path, cfg: TrainConfig, resume: bool, on_step: Callable[[int, dict], None] | None,
                 policy_config: PolicyConfig | None, device: torch.device, rank: int, world: int) -> dict:
    """One process's share of a training run, step by step (``train_policy.train`` sets up the processes)."""
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {world} processes")
    pcfg = policy_config or preset(cfg.preset)
    d = prepare_data(data, cfg, pcfg)
    ckpt = resume_point(run, resume)
    model = build_model(data, cfg, pcfg, d, device)
    opt, ema = build_optimizer(model, cfg)
    start, history, ema = resume_or_start(data, run, ckpt, cfg, pcfg, d.text, model, opt, ema, device, rank)
    net = wrap_model(model, cfg, device, world)

    def checkpoint(step: int) -> None:
        if rank == 0:
            save_checkpoint(run, step, model, opt, ema, {"history": history, "world_size": world}, d.processor)

    step = run_steps(cfg, d, model, net, opt, ema, start, history, checkpoint, on_step, device, rank, world)
    checkpoint(step)
    if rank == 0:
        write_final(run, model, ema, d.processor)
    return {"step": step, "history": history, "run": str(run), "device": str(device)}
