"""One evaluation chain under CALVIN's protocol
(mees/calvin, ``calvin_models/calvin_agent/evaluation/evaluate_policy.py``).

Reset once per chain from the symbolic initial state; for each of the 5 subtasks the agent is
reset with the task's sentence of the evaluation's instruction set (CALVIN's validation sentence by
default, ``el3dd_core.tasks.instructions.evaluation_sentences``) and may take up to ``step_budget`` env steps; the
oracle compares the state at subtask start with the state after every step; the chain stops at
the first failure. A chain's randomness comes only from ``(seed, chain index, subtask)``.
"""

from __future__ import annotations

import time
import traceback
from pathlib import Path

import numpy as np

from el3dd_core.tasks.symbolic import state_to_scene_obs


def run_chain(env, agent, index: int, state: dict, chain: tuple, instructions: dict, step_budget: int,
              seed: int = 0, recorder: "ChainRecorder | None" = None) -> dict:
    """-> the chain's JSONL record: how many subtasks succeeded in a row, and each subtask's steps."""
    record = {"index": index, "initial_state": state, "chain": list(chain), "success": 0, "subtasks": [], "error": None}
    t0 = time.perf_counter()
    env_steps = 0
    try:
        robot_obs, scene_obs = state_to_scene_obs(state, env.spots)
        env.reset(robot_obs, scene_obs)
        if recorder is not None:
            recorder.add(env, agent, -1)
        for k, task in enumerate(chain):
            agent.reset(task, instructions[task], (seed, index, k))
            start = env.task_state()
            pose = [round(float(v), 4) for v in np.asarray(env.observe(())["robot_obs"])[:6]]
            done, steps = False, 0
            while steps < step_budget and not done:
                env.step(agent.act(env.observe))
                steps += 1
                done = env.completed(start, task)
                if recorder is not None:
                    recorder.add(env, agent, k)
            env_steps += steps
            record["subtasks"].append({"task": task, "instruction": instructions[task], "success": done, "steps": steps,
                                       "start_pose": pose})
            if not done:
                break
            record["success"] += 1
    except Exception as e:  # a crash fails this chain only; the reason is kept
        record["error"] = f"{type(e).__name__}: {e}"
        record["traceback"] = traceback.format_exc(limit=4)
    record["env_steps"] = env_steps
    record["seconds"] = round(time.perf_counter() - t0, 3)
    return record


class ChainRecorder:
    """Every step of one chain, both cameras rendered, for ``el3dd visualize`` (h5, see docs/evaluation.md)."""

    CAMERAS = ("static", "gripper")

    def __init__(self):
        self.frames: list[dict] = []
        self.plans: list[tuple[int, np.ndarray]] = []
        self._seen_plans = None  # the agent's plan count when recording began

    def add(self, env, agent, subtask: int) -> None:
        obs = env.observe(self.CAMERAS)
        frame = {"subtask": subtask, "robot_obs": obs["robot_obs"], "scene_obs": obs["scene_obs"]}
        for cam in self.CAMERAS:
            frame[f"rgb_{cam}"] = obs["rgb_obs"][f"rgb_{cam}"]
            frame[f"depth_{cam}"] = obs["depth_obs"][f"depth_{cam}"]
            if "cameras" in obs:
                frame[f"T_world_cam_{cam}"] = obs["cameras"][cam]["T_world_cam"]
                frame[f"intrinsics_{cam}"] = obs["cameras"][cam]["intrinsics"]
        self.frames.append(frame)
        plans = getattr(agent, "plans", 0)
        if self._seen_plans is None:
            self._seen_plans = plans
        elif plans != self._seen_plans and getattr(agent, "last_plan", None) is not None:
            self._seen_plans = plans
            self.plans.append((len(self.frames) - 2, agent.last_plan))  # planned on the previous frame

    def write(self, path: Path, record: dict, instructions: dict, instruction_set: str | None = None) -> None:
        import h5py

        from el3dd_core.io import atomic_path

        with atomic_path(path, ".h5") as tmp, h5py.File(tmp, "w") as h:
            h.attrs["format"] = "el3dd-eval-chain"
            h.attrs["version"] = 1
            h.attrs["chain"] = [str(t) for t in record["chain"]]
            h.attrs["instructions"] = [instructions[t] for t in record["chain"]]
            if instruction_set is not None:
                h.attrs["instruction_set"] = instruction_set
            h.attrs["success"] = record["success"]
            for key in self.frames[0]:
                data = np.stack([np.asarray(f[key]) for f in self.frames])
                opts = {"compression": "gzip", "compression_opts": 4} if key.startswith(("rgb", "depth")) else {}
                h.create_dataset(key, data=data, **opts)
            if self.plans:
                h.create_dataset("plan_frames", data=np.array([f for f, _ in self.plans]))
                h.create_dataset("plans", data=np.stack([p for _, p in self.plans]))
