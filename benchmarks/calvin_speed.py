"""calvin_env evaluation speed: rendering every step (CALVIN's loop) against rendering only when a policy observes.

In one run, interleaved round by round, medians over the rounds:

* env steps/s of (1) calvin_env's own ``step``, which renders both cameras every step, as CALVIN's
  evaluation loop does; (2) physics only (the adapter's ``step``, nothing rendered); (3) the adapter
  rendering the two cameras a policy reads once per 19 steps (one plan), which is what
  ``el3dd evaluate --env calvin`` does;
* chains per hour of a policy-like loop (uniform random relative actions, both cameras observed at
  every 19th step of a subtask; CALVIN's step budget), at W = 1 and W = 2 worker processes, on
  CALVIN's loop and on the adapter. The chains are CALVIN's first evaluation chains; a random agent
  fails the first subtask, so a chain is one full step budget (the slowest case);
* with ``--policy-chains`` > 0, ``el3dd evaluate``'s own code path (``runner.evaluate``, W = 2) with a
  random-weight desk-cpu policy, on the adapter and on CALVIN's loop: env steps/s per worker as the CLI
  prints it (env steps over the chains' seconds, which include each worker's first plan loading the text
  encoder), the same over the chains that did not load it (the faster half), and the wall-clock time.

    python benchmarks/calvin_speed.py --repeats 3 --out benchmarks/results/calvin_speed.json
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from el3dd_core.evaluation.calvin_adapter import CalvinEvalEnv, calvin_action
from el3dd_core.evaluation.rollout import run_chain
from el3dd_core.tasks.instructions import evaluation_sentences
from el3dd_core.tasks.symbolic import evaluation_chains, state_to_scene_obs
from report import emit

CAMERAS = ("static", "gripper")
PLAN = 19  # 3DDA's and el3dd's plan length: a policy observes once per 19 executed poses


class CalvinLoop(CalvinEvalEnv):
    """CALVIN's evaluation loop: calvin_env's own reset and step, each rendering every camera; observe
    hands back the observation the last of them rendered."""

    def reset(self, robot_obs, scene_obs) -> None:
        self._obs = self.env.reset(robot_obs=np.asarray(robot_obs), scene_obs=np.asarray(scene_obs))
        self._info = self.env.get_info()

    def step(self, action) -> None:
        self._obs, _, _, self._info = self.env.step(calvin_action(action))

    def observe(self, cameras=()) -> dict:
        return self._obs


class PlanLikeAgent:
    """Random relative actions in CALVIN's scaling; reads both cameras at a subtask's first step and every
    ``every`` steps after it, as a policy that plans ``every`` poses at a time."""

    def __init__(self, every: int = PLAN):
        self.every = every
        self.observations = 0

    def reset(self, task, instruction, seed) -> None:
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))
        self.k = 0

    def act(self, observe):
        if self.k % self.every == 0:
            obs = observe(CAMERAS)
            assert obs["rgb_obs"]["rgb_static"].shape == (200, 200, 3)
            self.observations += 1
        self.k += 1
        a = self.rng.uniform(-1, 1, 7)
        a[6] = 1.0 if a[6] >= 0 else -1.0
        return a


def random_actions(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        a = rng.uniform(-1, 1, 7)
        a[6] = 1.0 if a[6] >= 0 else -1.0
        out.append(a)
    return out


def step_rates(steps: int) -> dict[str, float]:
    """One round of (1)-(3) on one env, the same actions from the same start: env steps/s of each."""
    env = CalvinEvalEnv()
    robot, scene = state_to_scene_obs(evaluation_chains(1)[0][0], env.spots)
    actions = random_actions(steps)
    rates = {}
    try:
        env.env.reset(robot_obs=robot, scene_obs=scene)
        t = time.perf_counter()
        for a in actions:
            env.env.step(a)  # calvin_env's own: renders both cameras
        rates["calvin_loop_render_every_step"] = steps / (time.perf_counter() - t)
        env.reset(robot, scene)
        t = time.perf_counter()
        for a in actions:
            env.step(a)
        rates["physics_only"] = steps / (time.perf_counter() - t)
        env.reset(robot, scene)
        t = time.perf_counter()
        for i, a in enumerate(actions):
            if i % PLAN == 0:
                env.observe(CAMERAS)
            env.step(a)
        rates["adapter_render_once_per_plan"] = steps / (time.perf_counter() - t)
    finally:
        env.close()
    return rates


def _chain_worker(lazy: bool, chains, budget: int, barrier, queue) -> None:
    env = CalvinEvalEnv() if lazy else CalvinLoop()
    agent = PlanLikeAgent()
    sentences = evaluation_sentences()
    barrier.wait()  # the workers start their chains together, after building their envs
    t0, steps = time.perf_counter(), 0
    for index, (state, chain) in chains:
        r = run_chain(env, agent, index, state, chain, sentences, budget)
        assert r["error"] is None, r["error"]
        steps += r["env_steps"]
    queue.put((steps, time.perf_counter() - t0, agent.observations))
    env.close()


def chain_round(lazy: bool, workers: int, chains_per_worker: int, budget: int) -> dict:
    """``workers`` processes (fork), each running its share of CALVIN's first chains with PlanLikeAgent."""
    ctx = mp.get_context("fork")
    chains = list(enumerate(evaluation_chains(workers * chains_per_worker)))
    barrier, queue = ctx.Barrier(workers), ctx.Queue()
    procs = [ctx.Process(target=_chain_worker, args=(lazy, chains[w::workers], budget, barrier, queue))
             for w in range(workers)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=3600) for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode != 0:
            raise RuntimeError(f"a chain worker exited with {p.exitcode}")
    wall = max(sec for _, sec, _ in results)
    return {"env_steps": sum(s for s, _, _ in results), "observations": sum(o for _, _, o in results),
            "seconds": wall, "chains_per_hour": 3600 * len(chains) / wall,
            "env_steps_per_s_per_worker": statistics.median(s / sec for s, sec, _ in results)}


def policy_round(lazy: bool, policy: Path, chains: int, budget: int, out: Path) -> dict:
    """``runner.evaluate`` at W = 2 (what ``el3dd evaluate`` runs), its workers building the adapter or,
    with make_env swapped before the pool forks, CALVIN's loop."""
    from el3dd_core.evaluation import envs
    from el3dd_core.evaluation.runner import EvalConfig, evaluate

    make_env = envs.make_env
    if not lazy:
        envs.make_env = lambda name, calvin_config=None: CalvinLoop(calvin_config)
    try:
        t = time.perf_counter()
        s = evaluate(EvalConfig(policy=str(policy), env="calvin", chains=chains, step_budget=budget), out, workers=2)
        wall = time.perf_counter() - t
    finally:
        envs.make_env = make_env
    assert s["errors"] == 0, s
    from el3dd_core.evaluation.results import read_chains

    per_chain = sorted(r["env_steps"] / r["seconds"] for r in read_chains(out / "chains-0-of-1.jsonl"))
    return {"env_steps": s["env_steps"], "chain_seconds": s["chain_seconds"], "wall_seconds": wall,
            "env_steps_per_s_per_worker": s["env_steps"] / s["chain_seconds"], "chains_per_hour_wall": 3600 * chains / wall,
            # a worker's first chain also loads the text encoder (its first plan); the fastest half did not
            "per_chain_env_steps_per_s": per_chain,
            "later_chains_env_steps_per_s": statistics.median(per_chain[len(per_chain) // 2:])}


def _median(rounds: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in rounds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="Rounds of the step rates and of the chain loops.")
    ap.add_argument("--steps", type=int, default=6 * PLAN, help="Env steps per step-rate measurement.")
    ap.add_argument("--step-budget", type=int, default=360, help="Env steps per subtask (CALVIN: 360).")
    ap.add_argument("--chains-per-worker", type=int, default=1)
    ap.add_argument("--policy-chains", type=int, default=4, help="Chains of the desk-cpu policy run (0: skip it).")
    ap.add_argument("--policy-repeats", type=int, default=1)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    os.environ.setdefault("EL3DD_CACHE", str(tmp / "cache"))
    evaluation_chains(2 * args.chains_per_worker)  # draw the chains once, outside every timing
    load = [os.getloadavg()]
    t_all = time.perf_counter()
    steps, chains = [], {k: [] for k in ("calvin_loop_w1", "adapter_w1", "calvin_loop_w2", "adapter_w2")}
    for _ in range(args.repeats):  # interleaved, so the machine's other load hits every variant alike
        steps.append(step_rates(args.steps))
        for name, rounds in chains.items():
            rounds.append(chain_round(name.startswith("adapter"), int(name[-1]), args.chains_per_worker, args.step_budget))
    load.append(os.getloadavg())
    rates = {k: round(statistics.median(r[k] for r in steps), 1) for k in steps[0]}
    report = {
        "what": "calvin_env (scene D, static 200x200 and gripper 84x84 cameras, CPU TinyRenderer, 8 x 1/240 s substeps "
                "a step): CALVIN's loop renders every step; the adapter renders the policy's cameras once per plan",
        "plan_length": PLAN, "repeats": args.repeats, "steps_per_round": args.steps, "step_budget": args.step_budget,
        "cores": os.cpu_count(),
        "env_steps_per_s": {**rates, "all_rounds": [{k: round(v, 1) for k, v in r.items()} for r in steps]},
        "ms_per_step": {k: round(1000 / v, 2) for k, v in rates.items()},
        "speedup_vs_calvin_loop": {k: round(rates[k] / rates["calvin_loop_render_every_step"], 1)
                                   for k in ("physics_only", "adapter_render_once_per_plan")},
        "chain_loop": {"agent": f"uniform random relative actions, both cameras observed every {PLAN} steps",
                       "chains_per_worker": args.chains_per_worker},
    }
    for name, rounds in chains.items():
        report["chain_loop"][name] = {
            "chains_per_hour": round(_median(rounds, "chains_per_hour"), 1),
            "env_steps_per_s_per_worker": round(_median(rounds, "env_steps_per_s_per_worker"), 1),
            "env_steps": rounds[0]["env_steps"], "observations": rounds[0]["observations"],
            "seconds_all": [round(r["seconds"], 2) for r in rounds]}
    for w in ("w1", "w2"):
        report["chain_loop"][f"speedup_{w}"] = round(report["chain_loop"][f"adapter_{w}"]["chains_per_hour"]
                                                     / report["chain_loop"][f"calvin_loop_{w}"]["chains_per_hour"], 1)
    if args.policy_chains > 0:
        from eval_throughput import random_desk_cpu_policy

        policy = random_desk_cpu_policy(tmp / "policy")
        runs = {"adapter_w2": [], "calvin_loop_w2": []}
        for r in range(args.policy_repeats):
            for name, rounds in runs.items():
                rounds.append(policy_round(name.startswith("adapter"), policy, args.policy_chains, args.step_budget,
                                           tmp / f"{name}-{r}"))
        report["policy_eval"] = {"policy": "random-weight desk-cpu (its inference costs what a trained one's does)",
                                 "workers": 2, "chains": args.policy_chains, "repeats": args.policy_repeats}
        for name, rounds in runs.items():
            report["policy_eval"][name] = {
                "env_steps_per_s_per_worker": round(_median(rounds, "env_steps_per_s_per_worker"), 1),
                "wall_seconds": round(_median(rounds, "wall_seconds"), 1),
                "chains_per_hour_wall": round(_median(rounds, "chains_per_hour_wall"), 1),
                "later_chains_env_steps_per_s": round(_median(rounds, "later_chains_env_steps_per_s"), 1),
                "env_steps": rounds[0]["env_steps"],
                "all": [{k: [round(y, 1) for y in v] if isinstance(v, list) else round(v, 2) for k, v in x.items()}
                        for x in rounds]}
        for key in ("env_steps_per_s_per_worker", "later_chains_env_steps_per_s"):
            report["policy_eval"][f"speedup_{key}"] = round(report["policy_eval"]["adapter_w2"][key]
                                                           / report["policy_eval"]["calvin_loop_w2"][key], 1)
        load.append(os.getloadavg())
    report["loadavg_1_5_15"] = [[round(x, 2) for x in la] for la in load]  # start, after the rounds, at the end
    report["total_seconds"] = round(time.perf_counter() - t_all, 1)
    emit(report, args.out)


if __name__ == "__main__":
    main()
