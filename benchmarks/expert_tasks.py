"""Scripted-expert success rate per task, on the desk or on calvin_env (target: >= 19 of 20 on every task).

Each trial starts from a random CALVIN start state where the task applies (block yaws redrawn);
tasks that need a held block (place_*, stack_block) or a stack (unstack_block) first run the
expert's own lift / stack, and only trials whose set-up succeeded are counted. Success is the
simulator's own oracle (calvin_env's ``Tasks`` on ``--env calvin``), within CALVIN's 360 steps.

    python benchmarks/expert_tasks.py --env desk --trials 20 --out benchmarks/results/expert_tasks_desk.json
    python benchmarks/expert_tasks.py --env calvin --trials 20 --out benchmarks/results/expert_tasks_calvin.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from el3dd_core.evaluation.envs import ENV_NAMES, make_env
from el3dd_core.sim.expert import Expert
from el3dd_core.tasks.symbolic import TASK_NAMES, initial_states, next_states, state_to_scene_obs
from report import emit

MAX_STEPS = 360  # CALVIN's per-subtask budget

SETUP = {"place_in_slider": ["lift_{c}_block_table"], "place_in_drawer": ["lift_{c}_block_table"],
         "stack_block": ["lift_{c}_block_table"], "unstack_block": ["lift_{c}_block_table", "stack_block"],
         **{f"lift_{c}_block_drawer": ["lift_{c}_block_table", "place_in_drawer"] for c in ("red", "blue", "pink")}}


def start_state(task: str, rng: np.random.Generator, spots) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A random CALVIN start state where ``task`` applies after its set-up (block yaws redrawn):
    (robot_obs, scene_obs, the set-up tasks the expert runs first)."""
    setup = SETUP.get(task, [])
    candidates = []
    for s in initial_states():
        state, ok, prefix = s, True, []
        if setup:
            own = [c for c in ("red", "blue", "pink") if f"_{c}_" in task]
            colors = [c for c in (own or ("red", "blue", "pink")) if s[f"{c}_block"] == "table"]
            if not colors:
                continue
            c = colors[int(rng.integers(len(colors)))]
            prefix = [t.format(c=c) for t in setup]
        for t in prefix + [task]:
            nxt = next_states(state, t)
            if len(nxt) != 1:
                ok = False
                break
            state = nxt[0]
        if ok:
            candidates.append((s, prefix))
    state, prefix = candidates[int(rng.integers(len(candidates)))]
    robot_obs, scene_obs = state_to_scene_obs(state, spots)
    for i in range(3):
        scene_obs[11 + 6 * i] = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
    return robot_obs, scene_obs, prefix


def run_task(env, task: str) -> tuple[bool, int]:
    """The expert does ``task`` in ``env`` (an ``EvalEnv``): (done by the oracle, steps)."""
    world = env.expert_world()
    expert = Expert(world)
    expert._gripper = world.gripper_action
    start, steps = env.task_state(), 0
    for action in expert.actions(task):
        env.step(action)
        steps += 1
        if env.completed(start, task):
            return True, steps
        if steps >= MAX_STEPS:
            break
    return False, steps


def trial(env, task: str, rng: np.random.Generator) -> bool | None:
    """True/False for the task; None when the set-up before it failed."""
    robot_obs, scene_obs, prefix = start_state(task, rng, env.spots)
    env.reset(robot_obs, scene_obs)
    for t in prefix:
        if not run_task(env, t)[0]:
            return None
    return run_task(env, task)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", choices=ENV_NAMES, default="desk")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", default="all", help="comma-separated task names or 'all'")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    tasks = TASK_NAMES if args.tasks == "all" else tuple(args.tasks.split(","))
    env = make_env(args.env)
    results, t0 = {}, time.time()
    for k, task in enumerate(tasks):
        rng = np.random.default_rng([args.seed, k])
        wins = setups_failed = 0
        for _ in range(args.trials):
            r = trial(env, task, rng)
            setups_failed += r is None
            wins += bool(r)
        counted = args.trials - setups_failed
        results[task] = {"success": wins, "trials": counted, "setup_failed": setups_failed,
                         "rate": wins / counted if counted else None}
        print(f"{task:28s} {wins:3d}/{counted:<3d} setup-failed {setups_failed}", flush=True)
    env.close()
    below = sorted(t for t, r in results.items() if r["rate"] is None or r["rate"] < 0.95)
    report = {"benchmark": "expert_tasks", "env": args.env, "trials_per_task": args.trials, "seed": args.seed, "tasks": results,
              "overall_rate": sum(r["success"] for r in results.values()) / max(1, sum(r["trials"] for r in results.values())),
              "below_95": below, "seconds": round(time.time() - t0, 1)}
    emit(report, args.out)


if __name__ == "__main__":
    main()
