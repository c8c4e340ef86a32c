"""Quality hour: an EL3DD policy (latent diffusion + sbert) and the 3DDA action-space baseline, both
with the desk-cpu recipe (``el3dd_core.recipes``; ``--set`` tries a lever against it), trained on the
same data for the same wall-clock budget, evaluated on CALVIN-protocol
chains with held-out instructions (`--eval-instructions`: CALVIN's validation sentences by default, as
`el3dd evaluate`); the scripted expert and a random policy as bounds.
Targets: EL3DD trained <= 60 min on 2 cores: success@1 >= 60 %, avg len >= 1.5 over 100 chains.

By default the two policies train at the same time, one thread each, so that both get the same share of
the machine (`--training together`); `--training in-turn` trains each alone on both cores (two threads),
one after the other, which buys each about 1.7x the steps of the same hour. Then each is evaluated with
two workers. `--policies el3dd` trains and evaluates only that one (`--bounds skip`: without the bounds); a later call
with the same `--work` adds the other, since finished runs and evaluations are reused.
`--processes 2` trains each policy data parallel under torchrun (gloo): `--threads` threads per process,
`--batch-size` the global batch, so on 2 cores two processes of one thread each. `--threads 1` with
`--training in-turn` lets two such benchmarks (each its own `--work`, e.g. two variants of EL3DD) train
side by side on a 2-core machine; mind the memory: each trainer process holds about 3.5-5 GB beside its
`--memory-cache-gb`.

`--env calvin` evaluates in calvin_env instead of the desk: on data from `el3dd collect --env calvin` that is
the quality hour on CALVIN's simulator, on desk data it measures how a desk policy transfers.

    python benchmarks/desk_quality.py --data data/desk-h5 --chains 100 --out desk_quality.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from el3dd_core.diffusion.scheduler import SAMPLERS
from el3dd_core.policy.pacing import parse_plan_pace
from el3dd_core.recipes import collect_overrides, recipe, train_ldm_configs, train_vae_configs
from report import emit

RECIPE = "desk-cpu"


def _run_all(cmds: list[list[str]], env: dict) -> None:
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for c in cmds]
    for p, c in zip(procs, cmds):
        _, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"{' '.join(c)} failed:\n{err[-2000:]}")


def chain_successes(folder: Path) -> list[int]:
    """Subtasks solved in each chain, by chain index: what a later run needs to pair its policy with
    this one on the same chains (an exact McNemar test) after the evaluation folders are gone."""
    from el3dd_core.evaluation.results import read_chains

    done = {rec["index"]: rec["success"] for f in sorted(folder.glob("chains-*.jsonl")) for rec in read_chains(f)}
    return [done[i] for i in sorted(done)]


def eval_folder(work: Path, name: str, suffix: str, seed: int = 0) -> Path:
    """Where policy ``name``'s evaluation with ``el3dd evaluate --seed SEED`` goes (seed 0: the folder of
    reports from before --evaluations)."""
    return work / f"eval-{name}{suffix}{f'-seed{seed}' if seed else ''}"


def policy_row(folders: list[Path]) -> dict:
    """One policy's report row from its evaluations with seeds 0..K-1. With K > 1 its numbers are their means
    (what one 100-chain evaluation of this policy gives on average) and ``evaluations`` lists each; its
    ``chain_successes`` stay seed 0's, which `desk_stats.py pair` pairs with other reports."""
    rows = []
    for seed, folder in enumerate(folders):
        r = json.loads((folder / "results.json").read_text())
        rows.append({"eval_seed": seed, "success_rates": [round(x, 3) for x in r["success_rates"]],
                     "avg_len": round(r["avg_len"], 3), "chains": r["chains"], "errors": r["errors"],
                     "chain_successes": chain_successes(folder), "exact": (r["success_rates"], r["avg_len"])})
    if len(rows) == 1:
        return {k: v for k, v in rows[0].items() if k not in ("eval_seed", "exact")}
    k = len(rows)
    rates = [round(sum(r["exact"][0][j] for r in rows) / k, 3) for j in range(len(rows[0]["exact"][0]))]
    return {"success_rates": rates, "avg_len": round(sum(r["exact"][1] for r in rows) / k, 3), "chains": rows[0]["chains"],
            "errors": sum(r["errors"] for r in rows), "chain_successes": rows[0]["chain_successes"],
            "evaluations": [{key: v for key, v in r.items() if key != "exact"} for r in rows]}


def launcher(processes: int) -> list[str]:
    """The el3dd command line, under torchrun (one machine, a free port) for more than one process."""
    if processes == 1:
        return [sys.executable, "-m", "el3dd_cli.main"]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}",
            "-m", "el3dd_cli.main"]


def train_command(args: argparse.Namespace, name: str, el3dd: list[str]) -> list[str]:
    """The train-ldm command of policy ``name`` ("el3dd" or "baseline") under ``args.work``: the
    desk-cpu recipe, with only the budget, the seed and ``--set`` overrides given; resumes a run that has
    started."""
    w = args.work
    extra = ["--vae", str(w / "vae"), "--components", "sbert"] if name == "el3dd" else []
    resume = ["--resume"] if (w / name / "train_config.json").exists() else []
    budget = (["--max-minutes", str(args.minutes)] if args.minutes is not None else []) + \
             (["--steps", str(args.steps)] if args.steps is not None else []) + \
             (["--batch-size", str(args.batch_size)] if args.batch_size is not None else [])
    sets = [a for item in args.set for a in ("--set", item)]
    return (el3dd + ["train-ldm", str(args.data), "--out", str(w / name), "--preset", RECIPE, "--seed", str(args.train_seed)]
            + budget + sets + extra + resume)


def bound_names(args: argparse.Namespace) -> list[str]:
    """The bounds evaluated beside the policies: the scripted expert and uniform random actions, or none."""
    return ["expert", "random"] if args.bounds == "run" else []


def evaluation_commands(args: argparse.Namespace, names: list[str], el3dd: list[str], pace) -> tuple[str, str, list[list[str]]]:
    """The evaluate commands, policies first and then the bounds, each into its own folder under ``args.work``:
    returns the policies' folder suffix, the bounds' suffix and the commands. Folders name what differs from
    the first reports (desk sentences, on the desk): ``-calvin`` for CALVIN's sentences, ``-on-calvin`` for
    calvin_env, and the candidates, pace and sampler when not the policy's own."""
    w = args.work
    told = ("-calvin" if args.eval_instructions == "calvin" else "") + ("-on-calvin" if args.env == "calvin" else "")
    suffix = ((f"-k{args.candidates}" if args.candidates > 1 else "") + (f"-p{args.plan_pace}" if pace != "policy" else "")
              + (f"-{args.sampler}" if args.sampler else "") + told)
    options = (["--plan-pace", args.plan_pace] + (["--sampler", args.sampler] if args.sampler else [])
               + ["--instructions", args.eval_instructions, "--env", args.env])
    cmds = [el3dd + ["evaluate", str(w / name), "--chains", str(args.chains), "--workers", "2",
                     "--candidates", str(args.candidates), "--seed", str(seed),
                     "--out", str(eval_folder(w, name, suffix, seed))] + options
            for name in names for seed in range(args.evaluations)]
    cmds += [el3dd + ["evaluate", ref, "--chains", str(args.bound_chains or args.chains), "--workers", "2",
                      "--instructions", args.eval_instructions, "--env", args.env, "--out", str(w / f"eval-{ref}{told}")]
             for ref in bound_names(args)]
    return suffix, told, cmds


def trained_config(run: Path) -> dict:
    """What a run trained with, as it saved it: its training options and its policy's config."""
    train = json.loads((run / "train_config.json").read_text())["train"]
    policy = json.loads((run / "final" / "config.json").read_text())
    policy.pop("architecture", None)
    policy.pop("vae", None)
    return {"training": train, "policy": policy}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True,
                    help="A preprocessed dataset (the desk's or calvin_env's) with an S-BERT embedding.")
    ap.add_argument("--work", type=Path, default=Path("runs/desk_quality"), help="Runs and evaluations (resumable).")
    ap.add_argument("--minutes", type=float, default=None, help="Training budget of each policy (default: the recipe's, 60).")
    ap.add_argument("--steps", type=int, default=None,
                    help="Step count of each policy (default: the recipe's horizon; the clock stops it first).")
    ap.add_argument("--batch-size", type=int, default=None, help="Global batch of each policy (default: the recipe's, 16).")
    ap.add_argument("--chains", type=int, default=100)
    ap.add_argument("--bound-chains", type=int, default=None, help="Chains for the expert/random bounds (default: --chains).")
    ap.add_argument("--train-seed", type=int, default=0,
                    help="train-ldm --seed of both policies (initial weights, batch order, noises); the evaluation's "
                         "seeds stay CALVIN's, so two seeds of one recipe are paired on the same chains. Why: whole "
                         "tasks are learnt or not from one hour to the next, so a recipe needs two seeds.")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="train-ldm --set of both policies (e.g. lr=1e-3, policy.proprio=pose-width): a lever to try "
                         "against the recipe; the report records what each run trained with.")
    ap.add_argument("--vae-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="train-vae --set of the VAE when --work has none yet (e.g. observations=keyposes).")
    ap.add_argument("--candidates", type=int, default=1,
                    help="Plans sampled per planning step, the medoid executed (el3dd evaluate --candidates); the "
                         "policies' evaluations then go to WORK/eval-NAME-kK, so a second call evaluates the same runs.")
    ap.add_argument("--evaluations", type=int, default=1,
                    help="Evaluate each policy this many times, with el3dd evaluate --seed 0..K-1 (its sampling noise) on "
                         "the same chains; the report's numbers are their means, each is listed. Why: one evaluation "
                         "of a policy varied by about 0.2 avg len with the last bits of its arithmetic.")
    ap.add_argument("--plan-pace", default="policy",
                    help="el3dd evaluate --plan-pace of both policies (default: policy, the recipe's 0.012); another "
                         "value's evaluations go to WORK/eval-NAME-pM.")
    ap.add_argument("--sampler", default=None, choices=SAMPLERS,
                    help="Both policies' reverse process at evaluation (el3dd evaluate --sampler; default: their own, "
                         "DDPM); their evaluations then go to WORK/eval-NAME-SAMPLER.")
    ap.add_argument("--eval-instructions", default="calvin", choices=("calvin", "desk"),
                    help="el3dd evaluate --instructions of every evaluation: calvin (CALVIN's validation sentences) or "
                         "desk (el3dd's held-out desk sentences, what older versions told every evaluation); "
                         "calvin evaluations go to WORK/eval-NAME-calvin, desk ones to WORK/eval-NAME, no suffix.")
    ap.add_argument("--env", default="desk", choices=("desk", "calvin"),
                    help="el3dd evaluate --env of every evaluation: desk (built in) or calvin (calvin_env, installed); "
                         "calvin evaluations go to WORK/eval-NAME...-on-calvin.")
    ap.add_argument("--training", default="together", choices=("together", "in-turn"),
                    help="together: both policies at once, one thread each; in-turn: each alone on two threads, "
                         "one after the other (twice the wall-clock time, each policy the whole machine).")
    ap.add_argument("--threads", type=int, default=None,
                    help="Threads of each training run (default: 1 with --training together, 2 in turn); 1 lets two "
                         "benchmarks with different --work train side by side on a 2-core machine.")
    ap.add_argument("--processes", type=int, default=1,
                    help="Training processes of each policy (torchrun data parallel, gloo; the batch is the global batch).")
    ap.add_argument("--policies", default="el3dd,baseline",
                    help="Comma-separated policies to train and evaluate (el3dd, baseline).")
    ap.add_argument("--bounds", default="run", choices=("run", "skip"),
                    help="run: evaluate the scripted expert and random policy as bounds; skip: leave them out of the "
                         "report (they do not depend on the policies, and cost as much as a policy's evaluation).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    if not names or any(n not in ("el3dd", "baseline") for n in names) or len(set(names)) != len(names):
        ap.error(f"--policies {args.policies!r}: give el3dd and/or baseline, each once")
    if args.evaluations < 1:
        ap.error(f"--evaluations {args.evaluations}: give 1 or more")
    if args.threads is not None and args.threads < 1:
        ap.error(f"--threads {args.threads}: give 1 or more")
    batch = args.batch_size or recipe(RECIPE).training["batch_size"]
    if args.processes < 1 or batch % args.processes:
        ap.error(f"--processes {args.processes}: give 1 or more that divide the batch {batch}")
    if args.env == "calvin":  # before an hour of training, not after it
        from el3dd_core.evaluation.envs import EnvError, check_env
        try:
            check_env("calvin", None)
        except EnvError as e:
            ap.error(f"--env calvin: {e}")
    try:  # the overrides and the pace, checked before anything trains
        train_ldm_configs(RECIPE, overrides=collect_overrides(args.set))
        train_vae_configs(RECIPE, collect_overrides(args.vae_set))
        pace = parse_plan_pace(args.plan_pace)
    except ValueError as e:
        ap.error(str(e))
    el3dd = launcher(1)
    trainer = launcher(args.processes)
    w = args.work
    threads = args.threads or (1 if args.training == "together" else 2)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    t0 = time.time()
    if not (w / "vae" / "final" / "metrics.json").exists():
        resume = ["--resume"] if (w / "vae" / "train_config.json").exists() else []
        _run_all([el3dd + ["train-vae", str(args.data), "--out", str(w / "vae"), "--preset", RECIPE]
                  + [a for item in args.vae_set for a in ("--set", item)] + resume], dict(os.environ))
    train = [train_command(args, name, trainer) for name in ("el3dd", "baseline")
             if name in names and not (w / name / "final" / "model.safetensors").exists()]
    if args.training == "together":
        _run_all(train, env)
    else:
        for cmd in train:
            _run_all([cmd], env)
    trained = time.time()
    suffix, told, cmds = evaluation_commands(args, names, el3dd, pace)
    for cmd in cmds:  # one after the other, two workers each
        _run_all([cmd], dict(os.environ))
    refs = bound_names(args)
    bounds = args.bound_chains or args.chains
    runs = {name: trained_config(w / name) for name in names}
    first = runs[names[0]]["training"]
    report = {"benchmark": "desk_quality", "data": str(args.data), "recipe": RECIPE, "sets": args.set,
              "vae_sets": args.vae_set, "training": args.training, "threads_each": threads, "processes_each": args.processes,
              "train_minutes_each": first.get("max_minutes"), "train_seed": args.train_seed,
              # the levers the desk tables compare, as the runs saved them (desk_stats.py seeds reads these)
              **{k: first.get(k) for k in ("lr", "batch_size", "ema_decay", "observations", "instructions", "noise_draws",
                                           "instruction_noise", "augment", "lr_schedule", "warmup_steps", "compile")},
              "eval_instructions": args.eval_instructions, "env": args.env, "candidates": args.candidates, "plan_pace": args.plan_pace,
              "sampler": args.sampler, "runs": runs,
              "vae": json.loads((w / "vae" / "final" / "metrics.json").read_text()),
              "chains": args.chains, "evaluations": args.evaluations, "bound_chains": bounds if refs else None,
              "seconds": {"train": round(trained - t0), "total": round(time.time() - t0)}, "policies": {}}
    data_meta = json.loads((args.data / "meta.json").read_text())
    report["data_segments"], report["data_frames"] = data_meta["segments"], data_meta["frames"]
    for name in names + refs:
        learned = name in ("el3dd", "baseline")
        row = policy_row([eval_folder(w, name, suffix if learned else told, seed) for seed in range(args.evaluations if learned else 1)])
        hist = w / name / "checkpoints" / "latest"
        if hist.exists():
            state = json.loads((w / name / "checkpoints" / hist.read_text().strip() / "trainer_state.json").read_text())
            row["train_steps"] = state["step"]
            vals = [h for h in state.get("history", []) if "val_pos_mm" in h]
            if vals:
                row["last_validation"] = vals[-1]
        report["policies"][name] = row
    report["targets"] = {"success_at_1": 0.6, "avg_len": 1.5}
    e = report["policies"].get("el3dd")
    report["met"] = None if e is None else e["success_rates"][0] >= 0.6 and e["avg_len"] >= 1.5
    emit(report, args.out)


if __name__ == "__main__":
    main()
