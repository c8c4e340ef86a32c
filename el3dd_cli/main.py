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
    env: str = typer.Option("desk", "--env", help="desk (built in) or calvin (calvin_env, installed)."),
    calvin_config: str = typer.Option(None, "--calvin-config",
                                      help="--env calvin: a CALVIN split folder or hydra yaml (default: calvin_env's own config)."),
) -> None:
    """Record scripted-expert chains on the desk or on calvin_env in CALVIN's on-disk layout (resumable)."""
    from el3dd_core.data.collect import CollectConfig, CollectError, check_out_dir, collect as run_collect
    from el3dd_core.evaluation.envs import EnvError, check_env

    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    try:
        cfg = CollectConfig(episodes=episodes, seed=seed, chain_length=chain_length, subtask_steps=subtask_steps,
                            segment_end=segment_end, recoveries=recoveries, instructions=instructions, env=env,
                            calvin_config=calvin_config)
        check_env(cfg.env, cfg.calvin_config)  # before minutes of work: calvin_env installed, scene D
        check_out_dir(out, cfg)
    except (CollectError, EnvError) as e:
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
                                    help="Hub name, local path, 'mpnet' (the paper's all-mpnet-base-v2 from its registry wheels, offline) or 'minilm' (the packaged offline all-MiniLM-L6-v2); a comma list stores one embedding per model."),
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
    from el3dd_core.encoders.build import feature_trunk, text_encoder_names, text_encoders as build_text_encoders
    from el3dd_core.encoders.text import EncoderError

    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    try:
        text_encoder_names(text_encoders)
        cfg = PreprocessConfig(split=split, num_poses=num_poses, skip_bad=skip_bad, targets=targets,
                               keypose_start=keypose_start, keypose_rule=keypose_rule,
                               gripper_interpolation=gripper_interpolation, rotation_interpolation=rotation_interpolation)
        total = len(read_segments(resolve_split(src, split)))
        encoders = build_text_encoders(text_encoders, sbert_model, clip_model, clip_weights)
        trunk, levels = feature_trunk(feature_cache, feature_weights, lseg_size)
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
                                                          text_encoders=encoders), (DataError,), "segments", out)
        if trunk is not None:
            from el3dd_core.data.feature_cache import write_feature_cache

            cache_bar = progress.add_task("features", total=meta["segments"], info=trunk.backbone_id)
            run_stage(progress, lambda: write_feature_cache(out, trunk, levels=levels,
                                                            on_file=lambda _: progress.update(cache_bar, advance=1)),
                      (DataError,), "feature files", out)
    for b in meta["bad_segments"]:
        console.print(f"skipped: {b['problem']}", highlight=False, soft_wrap=True)
    console.print(f"preprocessed {meta['segments']} segments, {meta['frames']} frames -> {out}"
                  + (f" ({len(meta['bad_segments'])} bad skipped)" if meta["bad_segments"] else ""))


SET_HELP = ("Override a recipe field: --set lr=6e-4, --set policy.proprio=pose (repeatable; docs/policy.md lists the "
            "fields). An unknown field or value is an error.")


@app.command("train-ldm")
def train_ldm(
    data: Path = typer.Argument(..., help="A preprocessed dataset (el3dd preprocess output)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints, final policy, logs."),
    preset_name: str = typer.Option("desk-cpu", "--preset",
                                    help="The recipe: desk-cpu (the desk hour on 2 cores) or 3dda-calvin (3DDA's CALVIN recipe)."),
    vae: Path = typer.Option(None, "--vae", help="A train-vae folder: diffusion runs in its latent space (EL3DD); without: action diffusion (3DDA)."),
    components: str = typer.Option("none", "--components", help="Comma list of lseg, sbert; or none."),
    backbone_weights: str = typer.Option(None, "--backbone-weights",
                                         help="Frozen trunk weights: CLIP tag or file; with lseg the LSeg checkpoint; or random."),
    feature_cache: str = typer.Option(None, "--feature-cache", help="Read the frozen trunk's features from this cache id (el3dd preprocess --feature-cache)."),
    steps: int = typer.Option(None, "--steps", help="Training steps (default: the recipe's; desk-cpu: until --max-minutes)."),
    max_minutes: float = typer.Option(None, "--max-minutes",
                                      help="Wall-clock budget: stop and write the final policy after it (default: the recipe's; desk-cpu: 60)."),
    batch_size: int = typer.Option(None, "--batch-size", help="Global batch, split over torchrun processes (default: the recipe's)."),
    seed: int = typer.Option(0, "--seed", help="Initial weights, batch order and noises."),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + "."),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP),
    config_file: Path = typer.Option(None, "--config", help="A JSON file of overrides, as --set (--set wins)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its latest checkpoint."),
) -> None:
    """Train a policy with a recipe: the 3DDA baseline (action diffusion) or EL3DD (--vae: latent diffusion; --components sbert); torchrun for data parallel."""
    from el3dd_core.data.calvin_split import DataError
    from el3dd_core.encoders.text import EncoderError
    from el3dd_core.recipes import collect_overrides, train_ldm_configs
    from el3dd_core.training.train_policy import train, unfinished_schedule
    from el3dd_core.vae.modeling import VAECheckpointError

    try:
        cfg, pcfg = train_ldm_configs(preset_name, vae=vae, components=components, backbone_weights=backbone_weights,
                                      feature_cache=feature_cache, overrides=collect_overrides(sets, config_file),
                                      steps=steps, max_minutes=max_minutes, batch_size=batch_size, seed=seed, device=device)
    except ValueError as e:
        fail(str(e))
    observations = cfg.observations
    if vae is not None and observations != "keyposes":
        from el3dd_core.training.train_vae import trained_observations

        if trained_observations(vae) == "keyposes":
            console.print(f"note: {vae} was trained on interval starts only, and a policy trained with observations "
                          f"{observations} also encodes every other frame's trajectory through it; el3dd train-vae "
                          f"--set observations={observations} trains one on those (docs/el3dd.md)", style="yellow", soft_wrap=True)
    with progress_bar() as progress:
        bar = progress.add_task("train", total=cfg.steps if cfg.max_minutes is None or steps is not None else None, info="")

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


@app.command("recipe")
def show_recipe(
    name: str = typer.Argument("desk-cpu", help="desk-cpu or 3dda-calvin."),
) -> None:
    """Print a recipe's every field (training, policy, VAE) as JSON: the names --set takes."""
    import json
    from dataclasses import asdict

    from el3dd_core.recipes import recipe

    try:
        r = recipe(name)
        out = {"training": asdict(r.train_config()), "policy": asdict(r.policy_config()),
               "vae_training": asdict(r.vae_train_config()), "vae": asdict(r.vae_config())}
    except ValueError as e:
        fail(str(e))
    console.print_json(json.dumps(out))


@app.command("train-vae")
def train_vae(
    data: Path = typer.Argument(..., help="A preprocessed dataset (el3dd preprocess output)."),
    out: Path = typer.Option(..., "--out", help="Run folder: checkpoints and the final VAE."),
    preset_name: str = typer.Option("desk-cpu", "--preset",
                                    help="The recipe this VAE is for (train-ldm --preset): its trajectories and rotation frame."),
    steps: int = typer.Option(None, "--steps", help="Training steps (default: the recipe's, 4000)."),
    batch_size: int = typer.Option(None, "--batch-size", help="Trajectories per step (default: the recipe's, 64)."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + "."),
    sets: list[str] = typer.Option([], "--set", help="Override a recipe field: --set lr=1e-3, --set vae.latent_dim=16, "
                                                     "--set observations=keyposes (repeatable)."),
    config_file: Path = typer.Option(None, "--config", help="A JSON file of overrides, as --set (--set wins)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its latest checkpoint."),
) -> None:
    """Train the trajectory VAE (19 poses + gripper states <-> latent) that latent diffusion runs in."""
    from el3dd_core.data.calvin_split import DataError
    from el3dd_core.recipes import collect_overrides, train_vae_configs
    from el3dd_core.training.train_vae import train_vae as run_train_vae

    try:
        cfg, vcfg = train_vae_configs(preset_name, collect_overrides(sets, config_file), steps=steps,
                                      batch_size=batch_size, seed=seed, device=device)
    except ValueError as e:
        fail(str(e))
    with progress_bar() as progress:
        bar = progress.add_task("train-vae", total=cfg.steps, info="")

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
