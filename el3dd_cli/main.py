"""The ``el3dd`` command line. Only argument parsing, progress display and error reporting live
here; all work is done by ``el3dd_core``."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from el3dd_cli.ui import DEVICE_HELP, console, fail, progress_bar, run_stage

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="el3dd: language-conditioned 3D diffusion policies (EL3DD / 3D Diffuser Actor) on CALVIN and the built-in desk.")


@app.callback()
def _root() -> None:
    """el3dd: language-conditioned 3D diffusion policies on CALVIN and the built-in desk."""


@app.command()
def collect(
    out: Path = typer.Option(..., "--out", help="Output folder (CALVIN split layout)."),
    episodes: int = typer.Option(..., "--episodes", help="Number of recorded chains."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed: same seed, same data."),
    workers: int = typer.Option(1, "--workers", help="Parallel simulator processes."),
    chain_length: int = typer.Option(5, "--chain-length", help="Subtasks per recorded chain (1..5)."),
    subtask_steps: int = typer.Option(360, "--subtask-steps", help="Step budget of each subtask."),
    segment_end: str = typer.Option("success", "--segment-end",
                                    help="success (an annotation ends where the oracle first sees the task done), "
                                         "skill (the expert finishes its skill and the annotation covers it) or "
                                         "motion (past success to the end of the task's motion, blocks pushed 0.16 m)."),
    recoveries: float = typer.Option(0.0, "--recoveries",
                                     help="Fraction (0..1) of grasping subtasks whose expert first misses the grasp by "
                                          "2-5 cm and recovers; only the recovery is annotated."),
    instructions: str = typer.Option("calvin", "--instructions",
                                     help="Annotation sentences: calvin (CALVIN's training sentences) or desk (el3dd's "
                                          "paraphrases); never the sentences evaluate gives."),
) -> None:
    """Record scripted-expert chains on the desk in CALVIN's on-disk layout (resumable)."""
    from el3dd_core.data.collect import CollectConfig, CollectError, check_out_dir, collect as run_collect

    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    try:
        cfg = CollectConfig(episodes=episodes, seed=seed, chain_length=chain_length, subtask_steps=subtask_steps,
                            segment_end=segment_end, recoveries=recoveries, instructions=instructions)
        check_out_dir(out, cfg)
    except CollectError as e:
        fail(str(e))
    with progress_bar() as progress:
        bar = progress.add_task("collect", total=episodes, info="")
        stats = {"frames": 0, "ok": 0, "tried": 0}

        def on_episode(meta: dict) -> None:
            stats["frames"] += meta["end"] - meta["start"] + 1
            stats["ok"] += len(meta["annotations"])
            stats["tried"] += min(len(meta["annotations"]) + 1, len(meta["chain"]))
            progress.update(bar, advance=1, info=f"{stats['frames']} frames, {stats['ok']}/{stats['tried']} subtasks ok")

        summary = run_stage(progress, lambda: run_collect(out, cfg, workers=workers, on_episode=on_episode),
                            (CollectError,), "episodes", out)
    console.print(
        f"collected {summary['episodes']} episodes, {summary['frames']} frames, "
        f"{summary['successful_subtasks']}/{summary['subtasks']} subtasks annotated"
        + (f" ({summary['recoveries']} after a missed grasp)" if cfg.recoveries else "") + f" -> {out}"
    )


@app.command()
def preprocess(
    src: Path = typer.Argument(..., help="A CALVIN split folder (task_*/ or its training|validation/) or a collect output."),
    out: Path = typer.Option(..., "--out", help="Output folder for h5 episodes and meta.json."),
    split: str = typer.Option("training", "--split", help="training or validation (when SRC holds both)."),
    workers: int = typer.Option(1, "--workers", help="Parallel processes."),
    num_poses: int = typer.Option(20, "--num-poses", help="Resampled poses per keypose interval (first dropped)."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip bad segments and report them instead of stopping."),
    targets: str = typer.Option("actions", "--targets",
                                help="Trajectory targets from the commanded 'actions' (executable) or the observed 'states' (3DDA)."),
    keypose_start: str = typer.Option("3dda", "--keypose-start",
                                      help="'3dda': no gap from a segment's start, as 3DDA; 'gap': also no acceleration keypose within 5 frames of it."),
    keypose_rule: str = typer.Option("largest-peaks", "--keypose-rule",
                                     help="Acceleration keyposes: 'largest-peaks' (largest first, 5 frames from every kept one) or '3dda' "
                                          "(3DDA's keypoint_discovery exactly: in time order, 5 frames after the last kept)."),
    gripper_interpolation: str = typer.Option("step", "--gripper-interpolation",
                                              help="Gripper targets between frames: 'step' (0/1) or 'linear' (3DDA: fractional at a change)."),
    rotation_interpolation: str = typer.Option("slerp", "--rotation-interpolation",
                                               help="Rotation targets between frames: 'slerp' or 'euler-spline' (3DDA: a cubic spline per Euler angle)."),
    text_encoders: str = typer.Option("sbert", "--text-encoders", help="Comma list of sbert, clip; or none."),
    sbert_model: str = typer.Option("sentence-transformers/all-mpnet-base-v2", "--sbert-model",
                                    help="Hub name, local path, or 'minilm' (the packaged offline all-MiniLM-L6-v2)."),
    clip_model: str = typer.Option("ViT-B-32", "--clip-model", help="open_clip model name for the CLIP text tokens."),
    clip_weights: str = typer.Option("openai", "--clip-weights", help="open_clip pretrained tag, a local file, or 'random'."),
    feature_cache: str = typer.Option("none", "--feature-cache",
                                      help="Cache a frozen backbone's features per sample: a CLIP ResNet (e.g. RN50), lseg, or none."),
    feature_weights: str = typer.Option("openai", "--feature-weights",
                                        help="Weights of that backbone: open_clip tag or file; for lseg the checkpoint; or 'random'."),
    lseg_size: str = typer.Option("full", "--lseg-size", help="With --feature-cache lseg: full (the checkpoint's) or tiny."),
) -> None:
    """Convert CALVIN-format data into h5 episodes with targets, camera parameters and instruction embeddings."""
    from el3dd_core.data.calvin_split import DataError, read_segments, resolve_split
    from el3dd_core.data.preprocess import PreprocessConfig, preprocess as run_preprocess
    from el3dd_core.encoders.text import ClipTextEncoder, EncoderError, load_sbert

    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    names = [] if text_encoders == "none" else [n.strip() for n in text_encoders.split(",") if n.strip()]
    unknown = [n for n in names if n not in ("sbert", "clip")]
    if unknown:
        fail(f"--text-encoders: unknown encoder(s) {', '.join(unknown)} (choose from sbert, clip, none)")
    try:
        cfg = PreprocessConfig(split=split, num_poses=num_poses, skip_bad=skip_bad, targets=targets,
                               keypose_start=keypose_start, keypose_rule=keypose_rule,
                               gripper_interpolation=gripper_interpolation, rotation_interpolation=rotation_interpolation)
        total = len(read_segments(resolve_split(src, split)))
        encoders = []
        for n in names:  # load first: a missing model must not cost a whole conversion
            if n == "sbert":
                encoders.append(load_sbert(sbert_model))
            else:
                encoders.append(ClipTextEncoder(clip_model, None if clip_weights == "random" else clip_weights))
        trunk = None
        if feature_cache != "none":
            weights = None if feature_weights == "random" else feature_weights
            if feature_cache == "lseg":
                from el3dd_core.encoders.lseg import LSegTrunk

                if weights == "openai":
                    fail("--feature-cache lseg: give the LSeg checkpoint with --feature-weights (or 'random')")
                trunk = LSegTrunk(weights, lseg_size)
            else:
                from el3dd_core.encoders.image import ClipResNetTrunk

                trunk = ClipResNetTrunk(feature_cache, weights)
    except (DataError, EncoderError) as e:
        fail(str(e))
    with progress_bar() as progress:
        bar = progress.add_task("preprocess", total=total, info="")
        counts = {"frames": 0, "bad": 0}

        def on_segment(s: dict) -> None:
            counts["frames"] += s.get("frames", 0)
            counts["bad"] += "bad" in s
            progress.update(bar, advance=1, info=f"{counts['frames']} frames, {counts['bad']} bad")

        meta = run_stage(progress, lambda: run_preprocess(src, out, cfg, workers=workers, on_segment=on_segment,
                                                          text_encoders=tuple(encoders)), (DataError,), "segments", out)
        if trunk is not None:
            from el3dd_core.data.feature_cache import write_feature_cache

            cache_bar = progress.add_task("features", total=meta["segments"], info=trunk.backbone_id)
            levels = trunk.LEVELS if feature_cache == "lseg" else ("res3", "res4", "res5")
            run_stage(progress, lambda: write_feature_cache(out, trunk, levels=levels,
                                                            on_file=lambda _: progress.update(cache_bar, advance=1)),
                      (DataError,), "feature files", out)
    for b in meta["bad_segments"]:
        console.print(f"skipped: {b['problem']}", highlight=False, soft_wrap=True)
    console.print(f"preprocessed {meta['segments']} segments, {meta['frames']} frames -> {out}"
                  + (f" ({len(meta['bad_segments'])} bad skipped)" if meta["bad_segments"] else ""))


@app.command("train-ldm")
def train_ldm(
    data: Path = typer.Argument(..., help="A preprocessed dataset (el3dd preprocess output)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints, final policy, logs."),
    vae: Path = typer.Option(None, "--vae", help="A train-vae folder: diffusion runs in its latent space (EL3DD)."),
    diffusion: str = typer.Option(None, "--diffusion", help="'latent' (default with --vae) or 'action' (3DDA, default without)."),
    components: str = typer.Option("none", "--components", help="Comma list of lseg, sbert; or none."),
    sbert_combine: str = typer.Option("concat", "--sbert-combine",
                                      help="How S-BERT joins the text tokens: concat (broadcast + concatenate) or token."),
    sbert_embedding: str = typer.Option(None, "--sbert-embedding", help="S-BERT embedding name in the dataset (default: the first)."),
    preset_name: str = typer.Option("desk-cpu", "--preset", help="Policy size preset: desk-cpu or 3dda-calvin."),
    steps: int = typer.Option(1000, "--steps"),
    batch_size: int = typer.Option(8, "--batch-size", help="Global batch (split over torchrun processes)."),
    lr: float = typer.Option(3e-4, "--lr", help="Peak learning rate (AdamW)."),
    lr_schedule: str = typer.Option("constant", "--lr-schedule",
                                    help="constant (3DDA) or cosine (to 0 at --steps; pick --steps that fit --max-minutes)."),
    warmup_steps: int = typer.Option(0, "--warmup-steps", help="Linear warmup of the learning rate over this many steps."),
    ema: float = typer.Option(0.0, "--ema", help="EMA decay of the weights; 0 disables."),
    checkpoint_every: int = typer.Option(250, "--checkpoint-every"),
    val_every: int = typer.Option(250, "--val-every"),
    seed: int = typer.Option(0, "--seed"),
    text_embedding: str = typer.Option(None, "--text-embedding", help="Text-token embedding name (default: the first CLIP one)."),
    backbone_weights: str = typer.Option(None, "--backbone-weights",
                                         help="Frozen trunk weights: CLIP tag or file; with lseg the LSeg checkpoint; or random."),
    lseg_size: str = typer.Option("full", "--lseg-size", help="With --components lseg: full (the checkpoint's sizes) or tiny."),
    feature_cache: str = typer.Option(None, "--feature-cache", help="Read the frozen trunk's features from this cache id."),
    max_minutes: float = typer.Option(None, "--max-minutes", help="Wall-clock budget: stop (and write the final policy) after it."),
    observations: str = typer.Option("keyposes", "--observations",
                                     help="Training observations: keyposes (3DDA), frames (every frame, to its next keypose) or mixed (half interval starts, half any frame)."),
    instructions: str = typer.Option("recorded", "--instructions",
                                     help="Sentence of each training draw: recorded (3DDA: the segment's own) or paraphrases "
                                          "(any training sentence of its task, from the dataset's paraphrases.json)."),
    noise_draws: int = typer.Option(1, "--noise-draws",
                                    help="Diffusion steps per observation and training step, from one scene encoding (3DDA: 1)."),
    instruction_noise: float = typer.Option(0.0, "--instruction-noise",
                                            help="Gaussian noise on each training draw's instruction vector, its expected norm "
                                                 "this fraction of the vector's (0: none, 3DDA); robustness to sentences "
                                                 "the policy never heard."),
    compile_mode: str = typer.Option("eager", "--compile",
                                     help="eager, or compiled (torch.compile of the training step: faster per step; "
                                          "the first step compiles, minutes on a CPU without inductor's cache)."),
    proprio: str = typer.Option(None, "--proprio",
                                help="Gripper input: position (3DDA), pose (+ world xyz, rotation, open state) or pose-width "
                                     "(+ the finger width); default: the preset's."),
    backbone: str = typer.Option(None, "--backbone",
                                 help="Image backbone: cnn or patch (trained from scratch), clip_rn50 (frozen CLIP "
                                      "trunk + FPN); lseg comes with --components lseg; default: the preset's."),
    token_stride: int = typer.Option(None, "--token-stride",
                                     help="Pixels per scene token: 8 (3DDA) or 4 (cnn and patch backbones only); default: the preset's."),
    patch_inputs: str = typer.Option(None, "--patch-inputs",
                                     help="What the patch backbone embeds per token: rgb (its pixels) or rgb-xyz (also each "
                                          "pixel's world point relative to the token's); default: the preset's."),
    fps_factor: int = typer.Option(None, "--fps-factor",
                                   help="Farthest point sampling keeps tokens / this (3dda layout: rounded down, "
                                        "as 3DDA; compact: up); default: the preset's."),
    rotary_scale: float = typer.Option(None, "--rotary-scale",
                                       help="Multiply the 3D rotary frequencies by this (3DDA: 1); default: the preset's."),
    value_position: str = typer.Option(None, "--value-position",
                                       help="none (3DDA) or relative (attention also reads where its keys are, "
                                            "relative to the query); default: the preset's."),
    fps_update: str = typer.Option(None, "--fps-update",
                                   help="per-step (3DDA: the FPS scene tokens are updated in every denoising pass) or "
                                        "per-observation (once per observation: faster); default: the preset's."),
    rotation_target: str = typer.Option(None, "--rotation-target",
                                        help="Frame of the planned rotations: relative (3DDA: Euler deltas from the gripper's "
                                             "current orientation), world, or yaw-relative (world roll and pitch, yaw relative to the "
                                             "gripper's); --vae must be trained with the same; default: the preset's."),
    augment: str = typer.Option(None, "--augment", help="none or rescale (3DDA's joint RGB + point-cloud rescale); "
                                                      "default: the preset's (3dda-calvin: rescale, desk-cpu: none)."),
    memory_cache_gb: float = typer.Option(0.0, "--memory-cache-gb",
                                          help="Keep up to this many GB of read training samples in RAM (0: off; --augment rescale rescales a copy at each draw)."),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + "."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its latest checkpoint."),
) -> None:
    """Train a policy: the 3DDA baseline (action diffusion) or EL3DD (latent diffusion, sbert); torchrun for data parallel."""
    from el3dd_core.data.calvin_split import DataError
    from el3dd_core.encoders.text import EncoderError
    from el3dd_core.policy.configuration import preset
    from el3dd_core.training.train_policy import TrainConfig, train, unfinished_schedule
    from el3dd_core.vae.modeling import VAECheckpointError

    diffusion = diffusion or ("latent" if vae is not None else "action")
    if diffusion not in ("action", "latent"):
        fail(f"--diffusion must be 'action' or 'latent', got {diffusion!r}")
    if diffusion == "latent" and vae is None:
        fail("--diffusion latent needs --vae (train one with el3dd train-vae)")
    if diffusion == "action" and vae is not None:
        fail("--vae is for latent diffusion; drop --diffusion action or --vae")
    comps = () if components == "none" else tuple(c.strip() for c in components.split(",") if c.strip())
    if "lseg" in comps and backbone_weights is None:
        fail("--components lseg needs --backbone-weights: the LSeg checkpoint (demo_e200.ckpt) or 'random'")
    try:
        cfg = TrainConfig(preset=preset_name, steps=steps, batch_size=batch_size, lr=lr, lr_schedule=lr_schedule,
                          warmup_steps=warmup_steps, ema_decay=ema,
                          checkpoint_every=checkpoint_every, val_every=val_every, seed=seed, text_embedding=text_embedding,
                          components=comps, sbert_embedding=sbert_embedding, vae=None if vae is None else str(vae),
                          feature_cache=feature_cache, max_minutes=max_minutes, observations=observations,
                          augment=augment, memory_cache_gb=memory_cache_gb, instructions=instructions,
                          noise_draws=noise_draws, instruction_noise=instruction_noise, compile=compile_mode, device=device)
        pcfg = preset(preset_name)
        pcfg.sbert_combine = sbert_combine
        if proprio is not None:
            pcfg.proprio = proprio
        if backbone is not None:
            if backbone == "lseg" or "lseg" in comps:
                raise ValueError(f"--backbone {backbone} with --components {components}: the lseg backbone is the lseg "
                                 "component (give --components lseg and no --backbone)")
            pcfg.backbone = backbone
        if token_stride is not None:
            pcfg.token_stride = token_stride
        if patch_inputs is not None:
            pcfg.patch_inputs = patch_inputs
        if fps_factor is not None:
            pcfg.fps_factor = fps_factor
        if rotary_scale is not None:
            pcfg.rotary_scale = rotary_scale
        if value_position is not None:
            pcfg.value_position = value_position
        if fps_update is not None:
            pcfg.fps_update = fps_update
        if rotation_target is not None:
            pcfg.rotation_target = rotation_target
        if "lseg" in comps:
            pcfg.backbone, pcfg.lseg_size = "lseg", lseg_size
        if backbone_weights is not None:
            pcfg.backbone_weights = backbone_weights
        pcfg.__post_init__()
    except ValueError as e:
        fail(str(e))
    if vae is not None and observations != "keyposes":
        from el3dd_core.training.train_vae import trained_observations

        if trained_observations(vae) == "keyposes":
            console.print(f"note: {vae} was trained on interval starts only, and a policy trained with --observations "
                          f"{observations} also encodes every other frame's trajectory through it; el3dd train-vae "
                          f"--observations {observations} trains one on those (docs/el3dd.md)", style="yellow", soft_wrap=True)
    with progress_bar() as progress:
        bar = progress.add_task("train", total=steps, info="")

        def on_step(step: int, log: dict) -> None:
            info = f"loss {log['loss']:.4f}"
            if "val_pos_mm" in log:
                info += f" | val {log['val_pos_mm']:.1f} mm {log['val_rot_deg']:.1f} deg grip {log['val_gripper_acc']:.2f}"
            progress.update(bar, completed=step, info=info)

        result = run_stage(progress, lambda: train(data, out, cfg, resume=resume, on_step=on_step, policy_config=pcfg),
                           (DataError, EncoderError, VAECheckpointError, ValueError), "checkpoints", out)
    last = result["history"][-1] if result["history"] else {}
    console.print(f"trained {result['step']} steps on {result['device']} -> {out / 'final'}" + (f" (val {last})" if last else ""), soft_wrap=True)
    unfinished = unfinished_schedule(cfg, result["step"])
    if unfinished:
        console.print(f"note: {unfinished}", style="yellow", soft_wrap=True)


@app.command("train-vae")
def train_vae(
    data: Path = typer.Argument(..., help="A preprocessed dataset (el3dd preprocess output)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints and the final VAE."),
    steps: int = typer.Option(4000, "--steps"),
    batch_size: int = typer.Option(64, "--batch-size"),
    lr: float = typer.Option(1e-3, "--lr", help="Peak learning rate (cosine decay to 0)."),
    latent_tokens: int = typer.Option(4, "--latent-tokens", help="Latent tokens per trajectory."),
    latent_dim: int = typer.Option(8, "--latent-dim", help="Dimensions per latent token."),
    width: int = typer.Option(512, "--width", help="Hidden width of the MLP encoder and decoder."),
    layers: int = typer.Option(2, "--layers", help="Hidden layers of the encoder and of the decoder."),
    kl_weight: float = typer.Option(1e-5, "--kl-weight", help="Weight of the KL term."),
    checkpoint_every: int = typer.Option(500, "--checkpoint-every"),
    val_every: int = typer.Option(500, "--val-every"),
    seed: int = typer.Option(0, "--seed"),
    observations: str = typer.Option("keyposes", "--observations",
                                     help="Whose trajectories: keyposes (interval starts), frames or mixed, as the "
                                          "policy's train-ldm --observations."),
    preset_name: str = typer.Option("desk-cpu", "--preset",
                                    help="The policy preset this VAE is for (train-ldm --preset): its rotation frame is the "
                                         "VAE's default one."),
    rotation_target: str = typer.Option(None, "--rotation-target",
                                        help="Frame of the trajectories' rotations: relative (3DDA), world or yaw-relative; the "
                                             "latent policy trained on this VAE needs the same (train-ldm --rotation-target); "
                                             "default: the --preset's (desk-cpu: yaw-relative, 3dda-calvin: relative)."),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + "."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its latest checkpoint."),
) -> None:
    """Train the trajectory VAE (19 poses + gripper states <-> latent) that latent diffusion runs in."""
    from el3dd_core.data.calvin_split import DataError
    from el3dd_core.training.train_vae import VAETrainConfig, train_vae as run_train_vae
    from el3dd_core.vae.configuration import VAEConfig

    from el3dd_core.policy.configuration import preset

    try:
        cfg = VAETrainConfig(steps=steps, batch_size=batch_size, lr=lr, checkpoint_every=checkpoint_every,
                             val_every=val_every, seed=seed, observations=observations, device=device)
        vcfg = VAEConfig(latent_tokens=latent_tokens, latent_dim=latent_dim, width=width, num_layers=layers, kl_weight=kl_weight,
                         rotation_target=rotation_target or preset(preset_name).rotation_target)
    except ValueError as e:
        fail(str(e))
    with progress_bar() as progress:
        bar = progress.add_task("train-vae", total=steps, info="")

        def on_step(step: int, log: dict) -> None:
            info = f"loss {log['loss']:.4f}"
            if "val_pos_mm" in log:
                info += f" | val {log['val_pos_mm']:.2f} mm {log['val_rot_deg']:.2f} deg grip {log['val_gripper_acc']:.3f}"
            progress.update(bar, completed=step, info=info)

        result = run_stage(progress, lambda: run_train_vae(data, out, cfg, vcfg, resume=resume, on_step=on_step),
                           (DataError, ValueError), "checkpoints", out)
    v = result["validation"]
    val = (f"held-out reconstruction {v['val_pos_mm']:.2f} mm, {v['val_rot_deg']:.2f} deg, gripper {100 * v['val_gripper_acc']:.2f}%"
           if v else "no held-out episodes")
    console.print(f"trained {result['step']} steps on {result['device']}, {val}, latent scale {result['scale_factor']:.3f}, "
                  f"{result['rotation_target']} rotations -> {out / 'final'}",
                  soft_wrap=True)


@app.command("export-policy")
def export_policy(
    checkpoint: Path = typer.Argument(..., help="A train-ldm checkpoint (RUN/checkpoints/step_N), or a run folder (its latest)."),
    out: Path = typer.Option(..., "--out", help="The policy folder to write (must not exist)."),
    weights: str = typer.Option("ema", "--weights", help="ema (the weights' moving average, as final_ema) or last (as final)."),
) -> None:
    """A checkpoint's weights as a policy folder for evaluate and visualize --policy."""
    from el3dd_core.training.export_policy import ExportError, export_policy as run_export

    try:
        info = run_export(checkpoint, out, weights)
    except ExportError as e:
        fail(str(e))
    console.print(f"exported the {info['weights']} weights of step {info['step']} ({info['checkpoint']}) -> {out}", soft_wrap=True)


@app.command("import-3dda")
def import_3dda(
    checkpoint: Path = typer.Argument(..., help="A 3D Diffuser Actor checkpoint (.pth, as its training saves it)."),
    out: Path = typer.Option(..., "--out", help="The policy folder to write (must not exist)."),
    statistics: Path = typer.Option(None, "--statistics",
                                    help="CALVIN's statistics.yaml: clip planned positions to its action bounds, "
                                         "as 3DDA's evaluation does."),
    text_weights: str = typer.Option("openai", "--text-weights",
                                     help="CLIP ViT-B/32 text weights for the processor: openai, a local file, or random."),
) -> None:
    """A 3DDA checkpoint as an el3dd policy folder (read with weights_only: no code in the file runs)."""
    from el3dd_core.policy.import_3dda import ImportError3DDA, import_3dda as run_import

    try:
        info = run_import(checkpoint, out, None if text_weights == "random" else text_weights, statistics)
    except ImportError3DDA as e:
        fail(str(e))
    console.print(f"imported {info['keys']} tensors of {checkpoint} ({len(info['ignored'])} unused by 3DDA's forward "
                  f"left out; history {info['history']}) -> {out}", soft_wrap=True)


from el3dd_cli.evaluate import evaluate, merge_eval  # noqa: E402  (commands register below)
from el3dd_cli.demo import demo  # noqa: E402
from el3dd_cli.visualize import visualize  # noqa: E402

app.command("evaluate")(evaluate)
app.command("merge-eval")(merge_eval)
app.command("visualize")(visualize)
app.command("demo")(demo)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
