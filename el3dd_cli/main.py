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
    columns = [TextColumn("[bold]collect[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=console, transient=False) as progress:
        bar = progress.add_task("collect", total=episodes, info="")
        stats = {"frames": 0, "ok": 0, "tried": 0}

        def on_episode(meta: dict) -> None:
            stats["frames"] += meta["end"] - meta["start"] + 1
            stats["ok"] += len(meta["annotations"])
            stats["tried"] += min(len(meta["annotations"]) + 1, len(meta["chain"]))
            progress.update(bar, advance=1, info=f"{stats['frames']} frames, {stats['ok']}/{stats['tried']} subtasks ok")

        try:
            summary = run_collect(out, cfg, workers=workers, on_episode=on_episode)
        except CollectError as e:
            progress.stop()
            fail(str(e))
        except KeyboardInterrupt:
            progress.stop()
            console.print(f"interrupted: finished episodes are kept; run the same command again to resume ({out})")
            raise typer.Exit(code=130)
    console.print(
        f"collected {summary['episodes']} episodes, {summary['frames']} frames, "
        f"{summary['successful_subtasks']}/{summary['subtasks']} subtasks annotated -> {out}"
    )


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
