"""``el3dd demo``: one command from nothing to a trained, evaluated EL3DD policy on the desk (or calvin_env)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from el3dd_cli.ui import console, fail, progress_bar, run_stage


def demo(
    minutes: float = typer.Option(30.0, "--minutes", help="Time budget of the whole demo (on 2 cores: 30 is the default run)."),
    out: Path = typer.Option(Path("el3dd-demo"), "--out", help="Folder for every stage's output; run again to resume."),
    workers: int = typer.Option(2, "--workers", help="Simulator processes for collect and evaluate."),
    chains: int = typer.Option(20, "--chains", help="CALVIN-protocol chains to evaluate."),
    env: str = typer.Option("desk", "--env", help="desk (built in) or calvin (calvin_env, installed)."),
    calvin_config: str = typer.Option(None, "--calvin-config",
                                      help="--env calvin: a CALVIN split folder or hydra yaml (default: calvin_env's own config)."),
) -> None:
    """Collect, preprocess, train the VAE and the EL3DD policy, evaluate, record: no downloads."""
    from el3dd_core.data.calvin_split import DataError
    from el3dd_core.data.collect import CollectError
    from el3dd_core.demo import DemoConfig, run_demo
    from el3dd_core.encoders.text import EncoderError

    from el3dd_core.evaluation.envs import EnvError, check_env

    try:
        cfg = DemoConfig(minutes=minutes, workers=workers, chains=chains, env=env, calvin_config=calvin_config)
        check_env(cfg.env, cfg.calvin_config)  # before minutes of work: calvin_env installed, scene D
    except (ValueError, EnvError) as e:
        fail(str(e))
    fit = "" if cfg.train_minutes is not None else " (less on a machine slower than the budget assumes)"
    console.print(f"el3dd demo on {cfg.env}: {cfg.episodes} episodes, up to {cfg.max_train_minutes:g} min of training{fit}, "
                  f"{cfg.chains} chains -> {out}")
    with progress_bar() as progress:
        def stage(name: str, total: int | None):
            bar = progress.add_task(name, total=total, info="")
            seen = []

            def tick(n: int = 1, **info) -> None:
                if "avg_len" in info:
                    seen.append(info["avg_len"])
                    text = f"avg len {sum(seen) / len(seen):.2f}"
                elif "loss" in info:
                    text = f"loss {info['loss']:.4f}"
                else:
                    text = ""
                progress.update(bar, advance=n, info=text)

            return tick

        summary = run_stage(progress, lambda: run_demo(out, cfg, stage, lambda line: progress.console.print(line, soft_wrap=True)),
                            (DataError, CollectError, EncoderError, ValueError), "stages", out)
    from el3dd_cli.evaluate import results_table

    console.print(results_table(json.loads((out / "eval" / "results.json").read_text())))
    console.print(f"demo done -> {out} (results: {out / 'eval' / 'results.json'}, recording: {summary['recording']})")
