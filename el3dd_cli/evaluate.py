"""``el3dd evaluate`` and ``el3dd merge-eval``: argument parsing and the results table."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from rich.table import Table

from el3dd_cli.ui import DEVICE_HELP, console, fail, progress_bar, run_stage


def _parse_shard(shard: str | None) -> tuple[int, int]:
    if shard is None:  # under torchrun each rank takes its own shard
        rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
        return rank, world
    try:
        i, n = (int(x) for x in shard.split("/"))
    except ValueError:
        fail(f"--shard must look like i/n (e.g. 0/4), got {shard!r}")
    return i, n


def _parse_record(record: str) -> tuple[int, ...]:
    if not record:
        return ()
    try:
        return tuple(int(x) for x in record.split(",") if x.strip())
    except ValueError:
        fail(f"--record must be a comma list of chain indices, got {record!r}")


def instructions_note(summary: dict) -> str:
    """Which sentences the subtasks were told: ``--instructions NAME (what they are)``."""
    from el3dd_core.tasks.instructions import INSTRUCTION_SET_NAMES

    name = summary.get("instructions") or summary["config"].get("instructions", "desk")
    return f"--instructions {name} ({INSTRUCTION_SET_NAMES.get(name, 'unknown')})"


def results_table(summary: dict) -> Table:
    """The paper's table: success rate of 1..5 tasks in a row and the average length."""
    cfg = summary["config"]
    note = instructions_note(summary)
    table = Table(title=f"{cfg['policy']} on {cfg['env']}: {summary['chains']} chains, "
                        f"{cfg['step_budget']} steps per subtask\n{note}", min_width=len(note) + 2)
    for k in range(1, 6):
        table.add_column(f"{k}", justify="right")
    table.add_column("Avg. Len.", justify="right", style="bold")
    table.add_row(*[f"{100 * r:.1f}%" for r in summary["success_rates"]], f"{summary['avg_len']:.2f}")
    return table


def protocol_note(summary: dict) -> str:
    """The protocol the numbers were measured under, as one line."""
    proto = summary.get("protocol") or {}
    n, of = proto.get("chains", summary["chains"]), proto.get("protocol_chains")
    chains = f"{n} of CALVIN's first {of} chains" if of not in (None, n) else f"CALVIN's first {n} chains"
    if "shard" in proto:
        chains += f" (shard {proto['shard'][0]}/{proto['shard'][1]})"
    env = proto.get("env", "?") + (f" ({proto['calvin_config']})" if proto.get("calvin_config") else "")
    return (f"protocol: --env {env}, {chains}, {proto.get('step_budget', '?')} steps per subtask, "
            f"{instructions_note(summary)}, --seed {proto.get('seed', '?')}")


def intervals_note(summary: dict) -> str | None:
    """The 95 % intervals of avg len and success@1 and how they were computed (None without chains)."""
    iv = summary.get("intervals") or {}
    if not iv.get("avg_len") or not iv.get("success_1"):
        return None
    (a, b), (c, d) = iv["avg_len"], iv["success_1"]
    return (f"95 % intervals over chains: avg len {summary['avg_len']:.2f} [{a:.2f}, {b:.2f}] (bootstrap), "
            f"success@1 {100 * summary['success_rates'][0]:.1f}% [{100 * c:.1f}%, {100 * d:.1f}%] (Wilson)")


def print_summary(summary: dict) -> None:
    """The results table, the protocol and the intervals under it, and a numerics note if any."""
    console.print(results_table(summary))
    console.print(protocol_note(summary), highlight=False, soft_wrap=True, markup=False)
    if note := intervals_note(summary):
        console.print(note, highlight=False, soft_wrap=True, markup=False)
    if note := numerics_note(summary):
        console.print(note, highlight=False, soft_wrap=True)


def numerics_note(summary: dict) -> str | None:
    """A line when the chains ran in more than one numerics context (a resume or merge across machines)."""
    contexts = summary.get("numerics", {})
    if len(contexts) < 2:
        return None
    parts = ", ".join(f"{k} ({c['chains']} chains{': ' + c['cpu'] if 'cpu' in c else ''}, "
                      f"{c.get('threads', '?')} threads)" for k, c in contexts.items())
    return (f"note: these chains ran in {len(contexts)} numerics contexts: {parts}. A learned policy's chains repeat "
            "bit for bit only in one context (CPU instructions, torch build, threads per worker); see results.json.")


def task_table(summary: dict) -> Table:
    table = Table(title="per task")
    table.add_column("task")
    table.add_column("success", justify="right")
    for task, c in sorted(summary["per_task"].items()):
        table.add_row(task, f"{c['success']}/{c['total']}")
    return table


def evaluate(
    policy: str = typer.Argument(..., help="A policy folder, a train-ldm run (its final_ema/ when it trained with an EMA, else final/), "
                                                 "or expert | random | zero."),
    env: str = typer.Option("desk", "--env", help="desk (built in) or calvin (needs calvin_env installed)."),
    calvin_config: str = typer.Option(None, "--calvin-config",
                                      help="--env calvin: a CALVIN split folder with .hydra/merged_config.yaml (default: calvin_env's conf)."),
    chains: int = typer.Option(1000, "--chains", help="CALVIN's protocol chains (1000 is the benchmark)."),
    workers: int = typer.Option(1, "--workers", help="Parallel simulator processes."),
    step_budget: int = typer.Option(360, "--step-budget", help="Env steps per subtask (CALVIN: 360; 3DDA's code: 1140)."),
    replan_every: int = typer.Option(None, "--replan-every", help="Execute K poses of a plan before re-planning (default: all)."),
    plan_pace: str = typer.Option("policy", "--plan-pace",
                                  help="Execute a plan at this many metres per env step, as many of its poses as its path "
                                       "needs; policy: the policy's own (desk-cpu: 0.012); none: every pose, one per step, as 3DDA."),
    inference_steps: int = typer.Option(None, "--inference-steps", help="Denoising steps (default: the policy's)."),
    candidates: int = typer.Option(1, "--candidates",
                                   help="Plans sampled per planning step (one batch); the medoid is executed (default 1: 3DDA)."),
    sampler: str = typer.Option(None, "--sampler",
                                help="ddpm, ddim, or ddim-zero (DDIM from zero noise: one deterministic plan per "
                                     "observation); default: the policy's own scheduler (DDPM)."),
    inference: str = typer.Option("eager", "--inference",
                                  help="eager, or compiled (torch.compile the denoiser: ~30 s per worker, then 1.25-1.4x faster steps)."),
    device: str = typer.Option("auto", "--device", help=DEVICE_HELP + "."),
    instructions: str = typer.Option("calvin", "--instructions",
                                     help="The sentence each subtask is told: calvin (CALVIN's validation sentence of the "
                                          "task, as CALVIN's evaluation gives it) or desk (el3dd's held-out desk sentence)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the policy's sampling noise: chain i's subtask k draws from "
                                               "(seed, i, k). The chains and their start states stay CALVIN's."),
    shard: str = typer.Option(None, "--shard", help="i/n: evaluate every n-th chain from i (default under torchrun: RANK/WORLD_SIZE)."),
    record: str = typer.Option("", "--record", help="Comma list of chain indices to record for el3dd visualize."),
    out: Path = typer.Option(None, "--out", help="Results folder (default: POLICY/eval-ENV, or eval/POLICY-ENV)."),
    per_task: bool = typer.Option(False, "--per-task", help="Also print per-task success counts."),
) -> None:
    """Run CALVIN's long-horizon protocol: chains of 5 instructions, the average successful length."""
    from el3dd_core.evaluation.agents import AgentError
    from el3dd_core.evaluation.envs import EnvError
    from el3dd_core.evaluation.results import ResultsError
    from el3dd_core.evaluation.runner import EvalConfig, check_agent, evaluate as run_evaluate

    if workers < 1:
        fail(f"--workers must be >= 1, got {workers}")
    from el3dd_core.policy.pacing import parse_plan_pace

    try:
        cfg = EvalConfig(policy=policy, env=env, calvin_config=calvin_config, chains=chains, step_budget=step_budget,
                         replan_every=replan_every, inference_steps=inference_steps, candidates=candidates,
                         inference=inference, seed=seed, plan_pace=parse_plan_pace(plan_pace), sampler=sampler, device=device,
                         instructions=instructions, shard=_parse_shard(shard), record=_parse_record(record))
        check_agent(cfg)
    except (ValueError, EnvError, AgentError) as e:
        fail(str(e))
    if out is None:
        out = (Path(policy) / f"eval-{env}") if Path(policy).is_dir() else Path("eval") / f"{policy}-{env}"
    with progress_bar() as progress:
        # CALVIN's generator needs ~45 s for 1000 chains the first time (then ~/.cache/el3dd): say so meanwhile.
        bar = progress.add_task("evaluate", total=None, info=f"drawing CALVIN's {chains} chains (cached after the first time)")
        lengths: list[int] = []

        def on_start(total: int, resumed: int) -> None:
            progress.update(bar, total=total, info=f"{resumed} resumed" if resumed else "")

        def on_chain(result: dict, extra: dict) -> None:
            lengths.append(result["success"])
            if result.get("error") and not extra.get("resumed"):
                progress.console.print(f"chain {result['index']} failed: {result['error']}", highlight=False, soft_wrap=True)
            progress.update(bar, advance=1, info=f"avg len {sum(lengths) / len(lengths):.2f}")

        summary = run_stage(progress, lambda: run_evaluate(cfg, out, workers=workers, on_chain=on_chain, on_start=on_start),
                            (ValueError, EnvError, AgentError, ResultsError), "chains", out)
    print_summary(summary)
    if per_task:
        console.print(task_table(summary))
    i, n = cfg.shard
    where = out / ("results.json" if n == 1 else f"results-{i}-of-{n}.json")
    steps_per_s = summary["env_steps"] / summary["chain_seconds"] if summary["chain_seconds"] else 0.0
    console.print(f"evaluated {summary['chains']} chains (shard {i}/{n}, {instructions_note(summary)}): "
                  f"avg len {summary['avg_len']:.2f}, "
                  f"{summary['errors']} failed with errors, {steps_per_s:.0f} env steps/s per worker -> {where}", soft_wrap=True)


def merge_eval(
    dirs: list[Path] = typer.Argument(..., help="Evaluation folders holding the shards of one evaluation."),
    out: Path = typer.Option(..., "--out", help="Where results.json of the whole evaluation goes."),
) -> None:
    """Merge the shards of one evaluation (--shard i/n runs) into one results.json."""
    from el3dd_core.evaluation.results import ResultsError, merge

    try:
        summary = merge(dirs, out)
    except ResultsError as e:
        fail(str(e))
    print_summary(summary)
    console.print(f"merged {summary['chains']} chains ({instructions_note(summary)}) -> {out / 'results.json'}")
