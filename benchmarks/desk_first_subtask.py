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
- ``first_miss_20mm``: the first of those waypoints the TCP did not pass within 2 cm in order, and
  the offset (policy minus expert, mm) where it came closest: a knob missed 5 cm short in y reads
  differently from a block missed 2 cm beside it. ``per_task`` gathers these over a task's failures.

``--instructions held-out,training`` runs the policy twice from each state with the same seeds, told
the held-out sentence that ``el3dd evaluate`` gives and each task's first desk training sentence: the
difference is how much of the failure is understanding a new sentence rather than doing the task.
The held-out sentences are those of ``--eval-instructions``, as ``el3dd evaluate --instructions``:
CALVIN's validation sentences (the default) or el3dd's held-out desk sentences. ``--plan-pace``,
``--seed`` and ``--eval-instructions`` are ``el3dd evaluate``'s, so with the same ones the held-out
run's successes are that evaluation's first subtasks.

    python benchmarks/desk_first_subtask.py --policy runs/desk_quality/el3dd/final_ema --chains 100 \\
        --plan-pace 0.012 --workers 2 --instructions held-out,training --out desk_first_subtask.json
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
    return run_subtask(env, agent, task, instruction, seed, budget)


def run_subtask(env, agent, task: str, instruction: str, seed: tuple, budget: int) -> dict:
    """One subtask from wherever ``env`` is now, until the oracle sees it done or ``budget`` steps."""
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
    miss = first_miss(tcp, wps, thr)
    return len(wps) if miss is None else miss["waypoint"]


def first_miss(tcp: np.ndarray, wps: list[np.ndarray], thr: float) -> dict | None:
    """The first of the expert's waypoints the TCP did not pass within ``thr`` in order: its index and
    where the TCP came closest to it after the waypoints before it (policy minus expert, mm). None when
    all were reached. The offset says how a miss misses: short of a knob, beside a block, too high."""
    t0 = 0
    for n, w in enumerate(wps):
        d = np.linalg.norm(tcp[t0:] - w, axis=1)
        hit = np.nonzero(d < thr)[0]
        if len(hit) == 0:
            if len(d) == 0:
                return {"waypoint": n, "offset_mm": None, "distance_mm": None}
            j = int(np.argmin(d))
            off = 1000 * (tcp[t0 + j] - w)
            return {"waypoint": n, "offset_mm": [round(float(v), 1) for v in off], "distance_mm": round(1000 * float(d[j]), 1)}
        t0 += int(hit[0])
    return None


def diagnose(ex: dict, po: dict) -> dict:
    """The policy's rollout against the expert's, from the same state (distances in mm)."""
    wps = waypoints(ex["actions"])
    dist = [float(np.linalg.norm(po["tcp"] - w, axis=1).min()) for w in wps]
    return {
        "policy_success": po["success"],
        "steps": len(po["tcp"]),
        "plans": len(po["plan_ends"]),
        "first_plan_mm": round(1000 * float(np.linalg.norm(po["plan_ends"][0] - po["tcp0"])), 1) if po["plan_ends"] else None,
        "first_waypoint_min_mm": round(1000 * dist[0], 1) if wps else None,
        "reached_in_order": {f"{int(1000 * t)}mm": reached_in_order(po["tcp"], wps, t) for t in THRESHOLDS_M},
        "first_miss_20mm": first_miss(po["tcp"], wps, 0.02),
    }


def summarize(rows: list[dict]) -> dict:
    """Counts and medians over the subtasks' rows (distances in mm)."""

    def median(key):
        v = [r[key] for r in rows if r.get(key) is not None]
        return round(float(np.median(v)), 1) if v else None

    first = np.array([r["first_waypoint_min_mm"] for r in rows if r.get("first_waypoint_min_mm") is not None])
    return {
        "chains": len(rows), "policy_success": sum(r["policy_success"] for r in rows),
        "expert_success": sum(r["expert_success"] for r in rows),
        "median_first_plan_mm": median("first_plan_mm"),
        "median_expert_first_waypoint_mm": median("expert_first_waypoint_mm"),
        "median_first_waypoint_min_mm": median("first_waypoint_min_mm"),
        "first_waypoint_within": {f"{int(1000 * t)}mm": round(float(np.mean(first < 1000 * t)), 3) if len(first) else None
                                  for t in THRESHOLDS_M},
    }


def per_task(rows: list[dict], variants: list[str]) -> dict:
    """Per task: successes under each sentence set, and for the failures under the first set which
    waypoint was missed first and by how much (median offset, mm; policy minus expert)."""
    out = {}
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        entry = {"n": len(mine), "expert_success": sum(r["expert_success"] for r in mine)}
        for v in variants:
            entry[f"success_{v}"] = sum(r["runs"][v]["policy_success"] for r in mine)
        misses = [r["runs"][variants[0]]["first_miss_20mm"] for r in mine if not r["runs"][variants[0]]["policy_success"]]
        misses = [m for m in misses if m is not None and m["offset_mm"] is not None]
        if misses:
            entry["failures_first_missed_waypoint"] = sorted(m["waypoint"] for m in misses)
            entry["failures_median_offset_mm"] = [round(float(v), 1) for v in np.median([m["offset_mm"] for m in misses], 0)]
        out[task] = entry
    return out


SENTENCES = ("held-out", "training")


def _shard(args) -> list[dict]:
    """Worker ``i`` of ``n`` takes chains i, i + n, ... (each worker loads its own simulator and policy)."""
    policy_dir, chains, shard, n, threads, variants, plan_pace, seed, budget, eval_instructions = args
    import torch

    from el3dd_core.evaluation.agents import ExpertAgent, PolicyAgent
    from el3dd_core.evaluation.envs import DeskEvalEnv
    from el3dd_core.evaluation.runner import cached_chains
    from el3dd_core.tasks.instructions import TRAIN_INSTRUCTIONS, evaluation_sentences

    torch.set_num_threads(threads)
    held_out = evaluation_sentences(eval_instructions)
    sentences = {"held-out": held_out, "training": {t: v[0] for t, v in TRAIN_INSTRUCTIONS.items()}}
    env = DeskEvalEnv()
    policy = PolicyAgent(policy_dir, env.cameras, plan_pace=plan_pace)
    expert = ExpertAgent(env)
    rows = []
    try:
        for k, (state, chain) in enumerate(cached_chains(chains)):
            if k % n != shard:
                continue
            task, key = chain[0], (seed, k, 0)  # the seeds el3dd evaluate --seed gives chain k's first subtask
            ex = rollout(env, expert, state, task, held_out[task], key, 360)  # the expert's full budget
            wps = waypoints(ex["actions"])
            row = {"chain": k, "task": task, "expert_success": ex["success"], "waypoints": len(wps),
                   "expert_first_waypoint_mm": round(1000 * float(np.linalg.norm(wps[0] - ex["tcp0"])), 1) if wps else None,
                   "runs": {}}
            for v in variants:
                row["runs"][v] = diagnose(ex, rollout(env, policy, state, task, sentences[v][task], key, budget))
            row.update({k2: row["runs"][variants[0]][k2] for k2 in ("policy_success", "first_plan_mm", "first_waypoint_min_mm")})
            print(row, flush=True)
            rows.append(row)
    finally:
        env.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, required=True, help="A policy folder (e.g. RUN/final_ema).")
    ap.add_argument("--chains", type=int, default=40, help="The first subtask of the first N protocol chains.")
    ap.add_argument("--threads", type=int, default=1, help="Threads per worker.")
    ap.add_argument("--workers", type=int, default=1, help="Processes, each with its own simulator and policy.")
    ap.add_argument("--instructions", default="held-out",
                    help="Comma list of held-out (the evaluation sentences, el3dd evaluate's) and training (each task's "
                         "first training sentence); each runs the policy once more from the same state and seeds, and "
                         "the first one fills the summary.")
    ap.add_argument("--plan-pace", type=float, default=None, help="As el3dd evaluate --plan-pace (the benchmark's: 0.012).")
    ap.add_argument("--seed", type=int, default=0, help="As el3dd evaluate --seed.")
    ap.add_argument("--eval-instructions", choices=("calvin", "desk"), default="calvin",
                    help="The evaluation sentences, as el3dd evaluate --instructions: calvin (CALVIN's validation "
                         "sentences, its default) or desk (el3dd's held-out desk sentences).")
    ap.add_argument("--step-budget", type=int, default=360, help="The policy's env steps (CALVIN's 360).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    variants = [v.strip() for v in args.instructions.split(",") if v.strip()]
    bad = [v for v in variants if v not in SENTENCES]
    if not variants or bad or len(set(variants)) != len(variants):
        ap.error(f"--instructions: a comma list of {' and '.join(SENTENCES)}, got {args.instructions!r}")
    if args.workers < 1 or args.step_budget < 1:
        ap.error(f"--workers and --step-budget must be >= 1, got {args.workers} and {args.step_budget}")
    from el3dd_core.evaluation.agents import AgentError, resolve_policy_path
    from el3dd_core.evaluation.runner import cached_chains

    try:
        resolve_policy_path(args.policy)
    except AgentError as e:
        raise SystemExit(f"error: {e}") from None
    cached_chains(args.chains)  # drawn once here, not by every worker
    t0 = time.perf_counter()
    jobs = [(str(args.policy), args.chains, i, args.workers, args.threads, variants, args.plan_pace, args.seed, args.step_budget,
             args.eval_instructions) for i in range(args.workers)]
    if args.workers == 1:
        parts = [_shard(jobs[0])]
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            parts = pool.map(_shard, jobs)
    rows = sorted((r for part in parts for r in part), key=lambda r: r["chain"])
    report = {"benchmark": "desk_first_subtask", "policy": str(args.policy), "instructions": variants[0],
              "eval_instructions": args.eval_instructions,
              "plan_pace": args.plan_pace, "seed": args.seed, "step_budget": args.step_budget, **summarize(rows),
              "success_by_instructions": {v: sum(r["runs"][v]["policy_success"] for r in rows) for v in variants},
              "per_task": per_task(rows, variants),
              "seconds": round(time.perf_counter() - t0, 1), "rows": rows}
    emit(report, args.out)


if __name__ == "__main__":
    main()
