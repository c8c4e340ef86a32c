"""Shared command-line plumbing: the stderr console, one-line errors, progress bars, Ctrl-C."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True)

DEVICE_HELP = ("auto (a CUDA GPU when torch sees one, else the CPU), cpu, cuda or cuda:N; "
               "under torchrun, auto and cuda mean each process's cuda:LOCAL_RANK")


def progress_bar() -> Progress:
    return Progress(TextColumn("[bold]{task.description}[/]"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                    transient=True)  # the summary line replaces the bars; an error is its own single line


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


def fail(message: str) -> None:
    """One line on stderr, exit status 1: what a user sees for bad input."""
    console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=1)
