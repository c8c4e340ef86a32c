"""Scripted-expert success rate per task on the desk (target >= 95% on every task).

Each trial starts from a random CALVIN start state where the task applies (block yaws redrawn);
tasks that need a held block (place_*, stack_block) or a stack (unstack_block) first run the
expert's own lift / stack, and only trials whose set-up succeeded are counted.

    python benchmarks/desk_expert.py --trials 20 --out benchmarks/results/desk_expert.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from el3dd_core.sim import layout as L
from el3dd_core.sim.desk_env import DeskEnv
from report import emit
from el3dd_core.sim.expert import Expert
from el3dd_core.tasks.symbolic import TASK_NAMES, initial_states, next_states, state_to_scene_obs

SETUP = {"place_in_slider": ["lift_{c}_block_table"], "place_in_drawer": ["lift_{c}_block_table"],
         "stack_block": ["lift_{c}_block_table"], "unstack_block": ["lift_{c}_block_table", "stack_block"],
         **{f"lift_{c}_block_drawer": ["lift_{c}_block_table", "place_in_drawer"] for c in ("red", "blue", "pink")}}


def start_state(task: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[str]]:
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
    robot_obs, scene_obs = state_to_scene_obs(state, L.DESK_SPOTS)
    for i in range(3):
        scene_obs[11 + 6 * i] = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
    return robot_obs, scene_obs, prefix


def trial(env: DeskEnv, task: str, rng: np.random.Generator) -> bool | None:
    """True/False for the task; None when the set-up before it failed."""
    robot_obs, scene_obs, prefix = start_state(task, rng)
    env.reset(robot_obs, scene_obs)
    expert = Expert(env)
    for t in prefix:
        if not expert.run(t)[0]:
            return None
    return expert.run(task)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", default="all", help="comma-separated task names or 'all'")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    tasks = TASK_NAMES if args.tasks == "all" else tuple(args.tasks.split(","))
    env = DeskEnv(render=())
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
    below = sorted(t for t, r in results.items() if r["rate"] is None or r["rate"] < 0.95)
    report = {"benchmark": "desk_expert", "trials_per_task": args.trials, "seed": args.seed, "tasks": results,
              "overall_rate": sum(r["success"] for r in results.values()) / max(1, sum(r["trials"] for r in results.values())),
              "below_95": below, "seconds": round(time.time() - t0, 1)}
    emit(report, args.out)


if __name__ == "__main__":
    main()
