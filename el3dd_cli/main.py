"""The ``el3dd`` command line. Only argument parsing, progress display and error reporting live
here; all work is done by ``el3dd_core``."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="el3dd: language-conditioned 3D diffusion policies (EL3DD / 3D Diffuser Actor) on CALVIN and the built-in desk.")
console = Console(stderr=True)


def progress_bar() -> Progress:
    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console)


def run_stage(progress: Progress, work, errors: tuple, kept: str, out: Path):
    """Run ``work()``; bad input -> one-line error; Ctrl-C -> say what is kept and how to resume."""
    try:
        return work()
    except errors as e:
        progress.stop()
        fail(str(e))
    except KeyboardInterrupt:
        progress.stop()
        console.print(f"interrupted: finished {kept} are kept; run the same command again to resume ({out})")
        raise typer.Exit(code=130)


@app.callback()
def _root() -> None:
    """el3dd: language-conditioned 3D diffusion policies on CALVIN and the built-in desk."""


def fail(message: str) -> None:
    """One line on stderr, exit status 1: what a user sees for bad input."""
    console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=1)


@app.command()
def collect(
    out: Path = typer.Option(..., "--out", help="Output folder (CALVIN split layout)."),
    episodes: int = typer.Option(..., "--episodes", help="Number of recorded chains."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed: same seed, same data."),
    workers: int = typer.Option(1, "--workers", help="Parallel simulator processes."),
    chain_length: int = typer.Option(5, "--chain-length", help="Subtasks per recorded chain (1..5)."),
    subtask_steps: int = typer.Option(360, "--subtask-steps", help="Step budget of each subtask."),
) -> None:
    """Record scripted-expert chains on the desk in CALVIN's on-disk layout (resumable)."""
    from el3dd_core.data.collect import CollectConfig, CollectError, check_out_dir, collect as run_collect

    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    try:
        cfg = CollectConfig(episodes=episodes, seed=seed, chain_length=chain_length, subtask_steps=subtask_steps)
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
        f"{summary['successful_subtasks']}/{summary['subtasks']} subtasks annotated -> {out}"
    )


@app.command()
def preprocess(
    src: Path = typer.Argument(..., help="A CALVIN split folder (task_*/ or its training|validation/) or a collect output."),
    out: Path = typer.Option(..., "--out", help="Output folder for h5 episodes and meta.json."),
    split: str = typer.Option("training", "--split", help="training or validation (when SRC holds both)."),
    workers: int = typer.Option(1, "--workers", help="Parallel processes."),
    num_poses: int = typer.Option(20, "--num-poses", help="Resampled poses per keypose interval (first dropped)."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip bad segments and report them instead of stopping."),
    text_encoders: str = typer.Option("sbert", "--text-encoders", help="Comma list of sbert, clip; or none."),
    sbert_model: str = typer.Option("sentence-transformers/all-mpnet-base-v2", "--sbert-model",
                                    help="Hub name, local path, or 'minilm' (the packaged offline all-MiniLM-L6-v2)."),
    clip_model: str = typer.Option("ViT-B-32", "--clip-model", help="open_clip model name for the CLIP text tokens."),
    clip_weights: str = typer.Option("openai", "--clip-weights", help="open_clip pretrained tag, a local file, or 'random'."),
    feature_cache: str = typer.Option("none", "--feature-cache",
                                      help="Cache a frozen CLIP ResNet's features (e.g. RN50) per sample; 'none' to skip."),
    feature_weights: str = typer.Option("openai", "--feature-weights", help="Weights of that backbone: tag, file or 'random'."),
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
        cfg = PreprocessConfig(split=split, num_poses=num_poses, skip_bad=skip_bad)
        total = len(read_segments(resolve_split(src, split)))
        encoders = []
        for n in names:  # load first: a missing model must not cost a whole conversion
            if n == "sbert":
                encoders.append(load_sbert(sbert_model))
            else:
                encoders.append(ClipTextEncoder(clip_model, None if clip_weights == "random" else clip_weights))
        trunk = None
        if feature_cache != "none":
            from el3dd_core.encoders.image import ClipResNetTrunk

            trunk = ClipResNetTrunk(feature_cache, None if feature_weights == "random" else feature_weights)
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
            run_stage(progress, lambda: write_feature_cache(out, trunk, on_file=lambda _: progress.update(cache_bar, advance=1)),
                      (DataError,), "feature files", out)
    for b in meta["bad_segments"]:
        console.print(f"skipped: {b['problem']}", highlight=False, soft_wrap=True)
    console.print(f"preprocessed {meta['segments']} segments, {meta['frames']} frames -> {out}"
                  + (f" ({len(meta['bad_segments'])} bad skipped)" if meta["bad_segments"] else ""))


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
