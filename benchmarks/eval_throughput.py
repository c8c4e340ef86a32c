"""Evaluation throughput on the desk: chains per hour and env steps/s with a desk-cpu policy,
rendering only when the policy plans (el3dd evaluate) versus rendering both cameras at every
step (what an evaluation built on calvin_env's step() does), at W = 1 and W = 2 workers.

Without --policy a desk-cpu policy with random weights is written to a temporary folder: the
inference cost does not depend on the weights, and since such a policy fails every first
subtask each chain runs the full step budget, so chains/hour here is the slowest case.

    python benchmarks/eval_throughput.py --chains 4 --repeats 3 --out eval_throughput.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from el3dd_core.evaluation.agents import PolicyAgent
from el3dd_core.evaluation.envs import DeskEvalEnv
from el3dd_core.evaluation.rollout import run_chain
from el3dd_core.evaluation.runner import EvalConfig, evaluate
from el3dd_core.tasks.instructions import evaluation_sentences
from el3dd_core.tasks.symbolic import evaluation_chains
from report import emit


class RenderEveryStep(DeskEvalEnv):
    """The baseline: both cameras rendered after every env step, whether or not anyone looks."""

    def step(self, action) -> None:
        super().step(action)
        self.last_obs = self.sim.get_obs(render=("static", "gripper"))


def random_desk_cpu_policy(folder: Path) -> Path:
    from el3dd_core.io import write_json
    from el3dd_core.policy.configuration import preset
    from el3dd_core.policy.modeling import DiffuserActor

    torch.manual_seed(0)
    DiffuserActor(preset("desk-cpu")).save_pretrained(folder)
    write_json(folder / "processor.json", {
        "cameras": ["static", "gripper"], "camera_shapes": {"static": [200, 200], "gripper": [84, 84]},
        "crop": [20, 180], "resize": 200, "text_embedding": "sbert_minilm", "text_encoder": {"kind": "sbert", "model": "minilm"}})
    return folder


def serial(env, policy: Path, chains, budget: int, replan: int | None) -> tuple[float, int]:
    agent = PolicyAgent(policy, env.cameras, replan)
    t0, steps = time.perf_counter(), 0
    for i, (state, chain) in enumerate(chains):
        steps += run_chain(env, agent, i, state, chain, evaluation_sentences(), budget)["env_steps"]
    env.close()
    return time.perf_counter() - t0, steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="A trained policy folder (default: random-weight desk-cpu).")
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--step-budget", type=int, default=360)
    ap.add_argument("--replan-every", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    os.environ.setdefault("EL3DD_CACHE", str(tmp / "cache"))
    policy = Path(args.policy) if args.policy else random_desk_cpu_policy(tmp / "policy")
    chains = evaluation_chains(args.chains)
    torch.set_num_threads(os.cpu_count() or 1)
    runs = {"render_every_step_w1": [], "render_on_plan_w1": [], "render_on_plan_w2": []}
    steps = {}
    for r in range(args.repeats):  # interleaved, so machine noise hits every variant alike
        sec, steps["render_every_step_w1"] = serial(RenderEveryStep(), policy, chains, args.step_budget, args.replan_every)
        runs["render_every_step_w1"].append(sec)
        sec, steps["render_on_plan_w1"] = serial(DeskEvalEnv(), policy, chains, args.step_budget, args.replan_every)
        runs["render_on_plan_w1"].append(sec)
        t0 = time.perf_counter()
        s = evaluate(EvalConfig(policy=str(policy), chains=args.chains, step_budget=args.step_budget,
                                replan_every=args.replan_every), tmp / f"w2-{r}", workers=2)
        runs["render_on_plan_w2"].append(time.perf_counter() - t0)
        steps["render_on_plan_w2"] = s["env_steps"]
    report = {"policy": "random-weight desk-cpu" if not args.policy else str(policy), "chains": args.chains,
              "step_budget": args.step_budget, "replan_every": args.replan_every or "whole plan", "repeats": args.repeats,
              "cpu_count": os.cpu_count(), "variants": {}}
    for name, secs in runs.items():
        med = statistics.median(secs)
        report["variants"][name] = {"seconds_median": round(med, 2), "seconds_all": [round(x, 2) for x in secs],
                                    "env_steps": steps[name], "env_steps_per_s": round(steps[name] / med, 1),
                                    "chains_per_hour": round(3600 * args.chains / med, 1)}
    base = report["variants"]["render_every_step_w1"]["seconds_median"]
    for name in ("render_on_plan_w1", "render_on_plan_w2"):
        report["variants"][name]["speedup_vs_render_every_step"] = round(base / report["variants"][name]["seconds_median"], 2)
    emit(report, args.out)
    json.dumps(report)


if __name__ == "__main__":
    main()
