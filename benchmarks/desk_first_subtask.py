"""Where a desk policy's first subtask goes wrong: its closed-loop path against the expert's waypoints.

For the first subtask of each chain that ``el3dd evaluate --chains N`` runs (CALVIN's generator draws
the N chains as one set, so N = 40 are not the first 40 of N = 100), the scripted expert runs from
the chain's initial state and its waypoints are noted (the absolute targets it holds for at least
two steps: the end of every move, and the gripper's open/close holds). Then the policy runs from the
same state with the same seeds as ``el3dd evaluate`` and its TCP path is compared with them:

- ``first_plan_mm``: how far the policy's first plan ends from where the arm starts, beside how far
  the expert's first waypoint is. A policy that plans a few millimetres and then plans again from
  rest creeps; one that learned the first motion moves about as far as the expert.
- ``first_waypoint_min_mm``: the closest the policy's TCP came, in the whole subtask, to the
  expert's first waypoint (above the object, for most tasks).
- ``reached_in_order``: how many of the expert's waypoints the TCP passed within 1, 2 and 4 cm,
  in order.

``--instructions training`` tells the policy each task's first training sentence instead of the
held-out one that ``el3dd evaluate`` gives (CALVIN's protocol): the difference is how much of the
failure is understanding a new sentence rather than doing the task.

    python benchmarks/desk_first_subtask.py --policy runs/desk_quality/el3dd/final_ema --chains 40 \\
        --out benchmarks/results/desk_first_subtask.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from report import emit

THRESHOLDS_M = (0.01, 0.02, 0.04)


def rollout(env, agent, state: dict, task: str, instruction: str, seed: tuple, budget: int) -> dict:
    """One subtask from a chain's initial state: the commanded actions, the TCP after every step,
    and each plan's last pose (for a policy)."""
    from el3dd_core.tasks.symbolic import state_to_scene_obs

    robot_obs, scene_obs = state_to_scene_obs(state, env.spots)
    env.reset(robot_obs, scene_obs)
    agent.reset(task, instruction, seed)
    start = env.task_state()
    tcp0 = env.sim.robot_obs()[:3].copy()
    tcp, actions, plan_ends = [], [], []
    done = False
    for _ in range(budget):
        plans = getattr(agent, "plans", 0)
        a = agent.act(env.observe)
        if getattr(agent, "plans", 0) != plans:
            plan_ends.append(agent.last_plan[-1, :3].copy())
        actions.append(np.concatenate([np.ravel(np.asarray(x, float)) for x in a]) if isinstance(a, tuple) else np.asarray(a, float))
        env.step(a)
        tcp.append(env.sim.robot_obs()[:3].copy())
        if env.completed(start, task):
            done = True
            break
    return {"success": done, "tcp0": tcp0, "tcp": np.array(tcp), "actions": np.array(actions), "plan_ends": plan_ends}


def waypoints(actions: np.ndarray) -> list[np.ndarray]:
    """Absolute targets the expert holds for two steps or more (each hold counted once)."""
    out = []
    for t in range(1, len(actions)):
        held = np.allclose(actions[t, :3], actions[t - 1, :3])
        new = t < 2 or not np.allclose(actions[t - 1, :3], actions[t - 2, :3])
        if held and new:
            out.append(actions[t, :3].copy())
    return out


def reached_in_order(tcp: np.ndarray, wps: list[np.ndarray], thr: float) -> int:
    t0 = 0
    for n, w in enumerate(wps):
        hit = np.nonzero(np.linalg.norm(tcp[t0:] - w, axis=1) < thr)[0]
        if len(hit) == 0:
            return n
        t0 += int(hit[0])
    return len(wps)


def summarize(rows: list[dict]) -> dict:
    """Counts and medians over the subtasks' rows (distances in mm)."""

    def median(key):
        v = [r[key] for r in rows if r[key] is not None]
        return round(float(np.median(v)), 1) if v else None

    first = np.array([r["first_waypoint_min_mm"] for r in rows if r["first_waypoint_min_mm"] is not None])
    return {
        "chains": len(rows), "policy_success": sum(r["policy_success"] for r in rows),
        "expert_success": sum(r["expert_success"] for r in rows),
        "median_first_plan_mm": median("first_plan_mm"),
        "median_expert_first_waypoint_mm": median("expert_first_waypoint_mm"),
        "median_first_waypoint_min_mm": median("first_waypoint_min_mm"),
        "first_waypoint_within": {f"{int(1000 * t)}mm": round(float(np.mean(first < 1000 * t)), 3) if len(first) else None
                                  for t in THRESHOLDS_M},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, required=True, help="A policy folder (e.g. RUN/final_ema).")
    ap.add_argument("--chains", type=int, default=40, help="The first subtask of the first N protocol chains.")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--instructions", default="held-out", choices=("held-out", "training"),
                    help="held-out: the evaluation sentences (el3dd evaluate's); training: each task's first training sentence.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    import torch

    from el3dd_core.evaluation.agents import ExpertAgent, PolicyAgent
    from el3dd_core.evaluation.envs import DeskEvalEnv
    from el3dd_core.evaluation.runner import cached_chains
    from el3dd_core.tasks.instructions import EVAL_INSTRUCTIONS, TRAIN_INSTRUCTIONS

    torch.set_num_threads(args.threads)
    sentences = EVAL_INSTRUCTIONS if args.instructions == "held-out" else {t: v[0] for t, v in TRAIN_INSTRUCTIONS.items()}
    env = DeskEvalEnv()
    policy = PolicyAgent(args.policy, env.cameras)
    expert = ExpertAgent(env)
    rows = []
    t0 = time.perf_counter()
    try:
        for k, (state, chain) in enumerate(cached_chains(args.chains)):
            task, seed = chain[0], (0, k, 0)  # the seeds el3dd evaluate gives chain k's first subtask
            ex = rollout(env, expert, state, task, sentences[task], seed, 360)
            wps = waypoints(ex["actions"])
            po = rollout(env, policy, state, task, sentences[task], seed, 360)
            dist = [float(np.linalg.norm(po["tcp"] - w, axis=1).min()) for w in wps]
            rows.append({
                "chain": k, "task": task, "expert_success": ex["success"], "policy_success": po["success"],
                "waypoints": len(wps),
                "expert_first_waypoint_mm": round(1000 * float(np.linalg.norm(wps[0] - ex["tcp0"])), 1) if wps else None,
                "first_plan_mm": round(1000 * float(np.linalg.norm(po["plan_ends"][0] - po["tcp0"])), 1),
                "first_waypoint_min_mm": round(1000 * dist[0], 1) if wps else None,
                "reached_in_order": {f"{int(1000 * t)}mm": reached_in_order(po["tcp"], wps, t) for t in THRESHOLDS_M},
            })
            print(rows[-1], flush=True)
    finally:
        env.close()

    report = {"benchmark": "desk_first_subtask", "policy": str(args.policy), "instructions": args.instructions,
              **summarize(rows),
              "seconds": round(time.perf_counter() - t0, 1), "rows": rows}
    emit(report, args.out)


if __name__ == "__main__":
    main()
