"""Each task on its own, handed over to the policy in the state the scripted expert leaves it: the
policy's skill at a task apart from what its own earlier subtasks left behind.

In an evaluation chain a later subtask starts wherever the policy's previous one ended: a block
gripped off-centre, the hand tilted, the arm still moving. When a task fails there, two causes read
alike: the policy cannot do the task, or it cannot do it from the states it leaves. This benchmark
separates them. Each trial draws a start state where the task applies (``desk_expert.py``'s draw: block
yaws redrawn, and ``place_*``, ``stack_block``, ``unstack_block`` and ``lift_*_drawer`` set up first by
the expert's own lift, stack or place, run as in an evaluation: until the oracle sees it done). From that
state the expert does the task once, for its waypoints, and the policy once, from the same state rebuilt
the same way (a fresh world and the same set-up actions; ``handover_mm`` checks that the rebuilt hand is
where it was). Then, as ``desk_first_subtask.py`` does for first subtasks: success, and for each failure
the first of the expert's waypoints the TCP missed and by how much. The sentence is the one
``el3dd evaluate`` gives: ``--eval-instructions calvin`` (the default, CALVIN's validation sentence) or
``desk`` (el3dd's held-out desk sentence), as ``el3dd evaluate --instructions``.

    python benchmarks/desk_handover.py --policy RUN/final_ema --tasks stack_block,push_into_drawer \\
        --trials 10 --plan-pace 0.012 --workers 2 --out desk_handover.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from desk_expert import start_state
from desk_first_subtask import diagnose, per_task, run_subtask, waypoints
from report import emit

SETUP_BUDGET = 360  # env steps the expert gets for each set-up task, as a subtask of a chain


def _build(env, expert, robot_obs, scene_obs, prefix: list[str]) -> np.ndarray | None:
    """A fresh world at the start state with the expert's set-up run in it: the hand's pose after it, or
    None when a set-up task was not done within its budget."""
    env.reset(np.asarray(robot_obs), np.asarray(scene_obs))
    for t in prefix:
        try:
            if not run_subtask(env, expert, t, "", (0,), SETUP_BUDGET)["success"]:
                return None
        except RuntimeError:  # the expert's script found no way to do it from here
            return None
    return env.sim.robot_obs()[:6].copy()


def _shard(args) -> list[dict]:
    """Worker ``i`` of ``n`` takes trials i, i + n, ... (each worker loads its own simulator and policy)."""
    policy_dir, jobs, shard, n, threads, plan_pace, budget, eval_instructions = args
    import torch

    from el3dd_core.evaluation.agents import ExpertAgent, PolicyAgent
    from el3dd_core.evaluation.envs import DeskEvalEnv
    from el3dd_core.tasks.instructions import evaluation_sentences

    torch.set_num_threads(threads)
    held_out = evaluation_sentences(eval_instructions)
    env = DeskEvalEnv()
    policy = PolicyAgent(policy_dir, env.cameras, plan_pace=plan_pace)
    expert = ExpertAgent(env)
    rows = []
    try:
        for j, job in enumerate(jobs):
            if j % n != shard:
                continue
            task, key = job["task"], tuple(job["key"])
            row = {"task": task, "trial": job["trial"], "setup": job["prefix"]}
            pose = _build(env, expert, job["robot_obs"], job["scene_obs"], job["prefix"])
            if pose is None:
                rows.append({**row, "setup_failed": True})
                continue
            try:
                ex = run_subtask(env, expert, task, held_out[task], key, SETUP_BUDGET)
            except RuntimeError:  # no expert waypoints to compare with; the policy still runs
                ex = {"success": False, "actions": np.zeros((0, 7))}
            again = _build(env, expert, job["robot_obs"], job["scene_obs"], job["prefix"])
            if again is None:  # the same actions in a fresh world did not repeat the set-up
                rows.append({**row, "setup_failed": True, "setup_repeat": False})
                continue
            po = run_subtask(env, policy, task, held_out[task], key, budget)
            wps = waypoints(ex["actions"])
            row.update({"setup_failed": False, "handover_mm": round(1000 * float(np.linalg.norm(again[:3] - pose[:3])), 3),
                        "expert_success": ex["success"], "waypoints": len(wps), "runs": {"held-out": diagnose(ex, po)}})
            row["policy_success"] = row["runs"]["held-out"]["policy_success"]
            print(row, flush=True)
            rows.append(row)
    finally:
        env.close()
    return rows


def plan_trials(tasks: list[str], trials: int, seed: int) -> list[dict]:
    """The start states of every trial, drawn here once (so the worker count changes nothing): task k's
    trials from ``default_rng([seed, k])`` in turn, as ``desk_expert.py`` draws them."""
    jobs = []
    for k, task in enumerate(tasks):
        rng = np.random.default_rng([seed, k])
        for j in range(trials):
            robot_obs, scene_obs, prefix = start_state(task, rng)
            jobs.append({"task": task, "trial": j, "key": [seed, k, j], "prefix": prefix,
                         "robot_obs": [float(v) for v in robot_obs], "scene_obs": [float(v) for v in scene_obs]})
    return jobs


def summarize(rows: list[dict]) -> dict:
    """Per task: trials counted, set-ups that failed, expert and policy successes, and where failures missed."""
    out = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        mine = [r for r in rows if r["task"] == task]
        done = [r for r in mine if not r["setup_failed"]]
        entry = per_task(done, ["held-out"]).get(task, {"n": 0, "expert_success": 0, "success_held-out": 0})
        entry["setup_failed"] = len(mine) - len(done)
        entry["max_handover_mm"] = max((r["handover_mm"] for r in done), default=None)
        out[task] = entry
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, required=True, help="A policy folder (e.g. RUN/final_ema).")
    ap.add_argument("--tasks", required=True, help="Comma list of desk task names, or 'all'.")
    ap.add_argument("--trials", type=int, default=10, help="Start states per task.")
    ap.add_argument("--seed", type=int, default=0, help="Draws the start states and the policy's sampling noise.")
    ap.add_argument("--threads", type=int, default=1, help="Threads per worker.")
    ap.add_argument("--workers", type=int, default=1, help="Processes, each with its own simulator and policy.")
    ap.add_argument("--plan-pace", type=float, default=None, help="As el3dd evaluate --plan-pace (the benchmark's: 0.012).")
    ap.add_argument("--step-budget", type=int, default=360, help="The policy's env steps (CALVIN's 360).")
    ap.add_argument("--eval-instructions", choices=("calvin", "desk"), default="calvin",
                    help="The evaluation sentences, as el3dd evaluate --instructions: calvin (CALVIN's validation "
                         "sentences, its default) or desk (el3dd's held-out desk sentences).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    from el3dd_core.evaluation.agents import AgentError, resolve_policy_path
    from el3dd_core.tasks.symbolic import TASK_NAMES

    tasks = list(TASK_NAMES) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in TASK_NAMES]
    if not tasks or unknown or len(set(tasks)) != len(tasks):
        ap.error(f"--tasks: a comma list of distinct desk tasks or 'all', got {args.tasks!r}"
                 + (f" ({unknown[0]!r} is not a task)" if unknown else ""))
    if args.trials < 1 or args.workers < 1 or args.step_budget < 1:
        ap.error(f"--trials, --workers and --step-budget must be >= 1, got {args.trials}, {args.workers}, {args.step_budget}")
    try:
        resolve_policy_path(args.policy)
    except AgentError as e:
        raise SystemExit(f"error: {e}") from None
    t0 = time.perf_counter()
    jobs = plan_trials(tasks, args.trials, args.seed)
    work = [(str(args.policy), jobs, i, args.workers, args.threads, args.plan_pace, args.step_budget, args.eval_instructions)
            for i in range(args.workers)]
    if args.workers == 1:
        parts = [_shard(work[0])]
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            parts = pool.map(_shard, work)
    rows = sorted((r for part in parts for r in part), key=lambda r: (tasks.index(r["task"]), r["trial"]))
    counted = [r for r in rows if not r["setup_failed"]]
    report = {"benchmark": "desk_handover", "policy": str(args.policy), "instructions": "held-out",
              "eval_instructions": args.eval_instructions,
              "plan_pace": args.plan_pace, "seed": args.seed, "step_budget": args.step_budget, "trials_per_task": args.trials,
              "policy_success": sum(r["policy_success"] for r in counted), "expert_success": sum(r["expert_success"] for r in counted),
              "trials": len(counted), "per_task": summarize(rows),
              "seconds": round(time.perf_counter() - t0, 1), "rows": rows}
    emit(report, args.out)


if __name__ == "__main__":
    main()
