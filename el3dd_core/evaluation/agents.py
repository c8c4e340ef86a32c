"""What acts in an evaluation: a trained checkpoint, the scripted expert, or a random/zero policy.

An agent gets ``reset(task, instruction, seed)`` at the start of each subtask (CALVIN resets the
policy per subtask) and then ``act(observe)`` once per env step, where ``observe(cameras)``
returns the current observation with only those cameras rendered. A checkpoint policy asks for
images only when it plans, and executes its plan (absolute poses, gripper +-1) for
``replan_every`` steps before planning again.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Callable

import numpy as np

REFERENCE_AGENTS = ("expert", "random", "zero")
Observe = Callable[[tuple], dict]


class AgentError(ValueError):
    """The policy argument names no usable policy, or one that does not fit the simulator."""


class PolicyAgent:
    """A checkpoint written by ``el3dd train-ldm`` (a policy folder or the run, ``policy_folder``).

    The planning, pacing, re-planning and pose history are ``el3dd_core.policy.inference.Policy``'s
    ``reset``/``select_action``, the loop a user's own code runs; this agent adds the simulator's
    camera check and renders images only when the policy plans."""

    def __init__(self, path: str | Path, env_cameras: tuple[str, ...], replan_every: int | None = None,
                 inference_steps: int | None = None, inference: str = "eager", candidates: int = 1,
                 plan_pace: float | None = None, sampler: str | None = None, device: str = "cpu"):
        from el3dd_core.policy.inference import Policy
        from el3dd_core.policy.modeling import CheckpointError

        self.path = resolve_policy_path(path)
        try:
            self.policy = Policy.from_pretrained(self.path, inference=inference, device=device,
                                                 inference_steps=inference_steps, candidates=candidates, sampler=sampler,
                                                 replan_every=replan_every, plan_pace=plan_pace)
        except CheckpointError:
            raise
        except ValueError as e:  # a setting out of range: name it as the evaluation's option
            raise AgentError(_as_option(str(e))) from None
        missing = [c for c in self.policy.cameras if c not in env_cameras]
        if missing:
            raise AgentError(f"{self.path}: trained on camera(s) {', '.join(missing)} that this simulator does not have "
                             f"(it has {', '.join(env_cameras)})")

    @property
    def plans(self) -> int:
        """Plans made since loading."""
        return self.policy.plans

    @property
    def last_plan(self):
        """The latest plan's world xyz and gripper, (P, 4)."""
        return self.policy.last_plan

    @property
    def replan_every(self) -> int:
        return self.policy.replan_every

    @property
    def plan_pace(self) -> float | None:
        return self.policy.plan_pace

    def reset(self, task: str, instruction: str, seed) -> None:
        self.policy.reset(instruction, seed)

    def act(self, observe: Observe):
        return self.policy.select_action(observe)


_OPTIONS = ("replan_every", "plan_pace", "candidates", "sampler", "inference_steps")


def _as_option(message: str) -> str:
    """``Policy``'s message about a parameter, worded with ``el3dd evaluate``'s option (``--plan-pace``)."""
    return re.sub(rf"\b({'|'.join(_OPTIONS)})\b(?= must| ddim-zero)", lambda m: "--" + m[1].replace("_", "-"), message)


RAD_PER_METRE = 0.06 / 0.012  # the desk expert's top speeds: 0.06 rad and 0.012 m per step


def paced_indices(tcp: np.ndarray, xyz: np.ndarray, euler: np.ndarray, pace: float | None) -> list[int]:
    """Which of a plan's P poses to execute, one per env step (``--plan-pace``).

    None: all of them (3DDA). A pace in metres per step: as many evenly spaced poses, the last always
    among them, as the plan's path needs at that speed (and at ``RAD_PER_METRE`` times it in rotation).
    Why: a plan is P poses whether it spans 20 cm or 2 mm, so one pose per step spends P steps on a
    plan to a keypose the demonstrations reached in one or two; on the desk, policies ran out of the
    step budget creeping (docs/desk-quality-log.md).
    """
    n = len(xyz)
    if pace is None or n == 0:
        return list(range(n))
    from scipy.spatial.transform import Rotation

    pos = np.concatenate([tcp[None, :3], xyz], 0)
    length = float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())
    rots = Rotation.from_euler("xyz", np.concatenate([tcp[None, 3:6], euler], 0))
    angle = float((rots[1:] * rots[:-1].inv()).magnitude().sum())
    k = int(min(n, max(1, np.ceil(length / pace), np.ceil(angle / (pace * RAD_PER_METRE)))))
    return [int(round(i)) - 1 for i in np.linspace(n / k, n, k)]


class ExpertAgent:
    """The privileged scripted expert (desk only): the upper bound of the protocol."""

    def __init__(self, env):
        if getattr(env, "name", None) != "desk":
            raise AgentError("the scripted expert reads the desk's privileged state; it runs on --env desk only")
        self.env = env

    def reset(self, task: str, instruction: str, seed) -> None:
        from el3dd_core.sim.expert import Expert

        self.expert = Expert(self.env.sim)
        self.expert._gripper = self.env.sim.gripper_action
        self.actions = self.expert.actions(task)
        self.last = None

    def act(self, observe: Observe):
        try:
            self.last = next(self.actions)
        except StopIteration:  # script finished without success: hold still
            if self.last is None:
                self.last = np.array([0, 0, 0, 0, 0, 0, self.env.sim.gripper_action])
        except RuntimeError as e:  # the script found no way to do the task in this state
            raise RuntimeError(f"expert: {e}") from None
        return self.last


class RandomAgent:
    """Uniform relative actions in CALVIN's [-1, 1] scaling, gripper flipped at random: a lower bound."""

    def reset(self, task: str, instruction: str, seed) -> None:
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))

    def act(self, observe: Observe):
        a = self.rng.uniform(-1, 1, 7)
        a[6] = 1.0 if a[6] >= 0 else -1.0
        return a


class ZeroAgent:
    """Holds still with the gripper open: what the oracle grants a policy that does nothing."""

    def reset(self, task: str, instruction: str, seed) -> None:
        pass

    def act(self, observe: Observe):
        return np.array([0, 0, 0, 0, 0, 0, 1.0])


def policy_folder(path: str | Path) -> Path:
    """The policy folder ``path`` names: a folder holding processor.json + weights, or a ``train-ldm``
    run folder, meaning its EMA weights (``final_ema``) when the run trained with an EMA, else ``final``.

    A run trained with an EMA: ``final_ema`` holds a policy and the run's ``train_config.json`` (when it
    has a readable one) gives a nonzero ``ema_decay``, so a ``final_ema`` left from an earlier run in the
    folder is not taken for this run's weights."""
    p = Path(path)
    if not p.exists():
        raise AgentError(f"{p}: no such file or folder")
    if not (p / "processor.json").exists():
        if (p / "final_ema" / "processor.json").exists() and _trained_with_ema(p):
            p = p / "final_ema"
        elif (p / "final" / "processor.json").exists():
            p = p / "final"
    if not (p / "processor.json").exists() or not (p / "model.safetensors").exists():
        raise AgentError(f"{p}: holds no el3dd policy (expected model.safetensors, config.json and processor.json, "
                         "as written by el3dd train-ldm)")
    try:
        json.loads((p / "processor.json").read_text())
    except json.JSONDecodeError as e:
        raise AgentError(f"{p / 'processor.json'}: not valid JSON ({e})") from None
    return p


def _trained_with_ema(run: Path) -> bool:
    try:
        return bool(json.loads((run / "train_config.json").read_text())["train"]["ema_decay"])
    except (OSError, ValueError, KeyError, TypeError):  # no readable run config: final_ema says it
        return True


def resolve_policy_path(path: str | Path) -> Path:
    """``policy_folder`` for ``el3dd evaluate``'s policy argument, which may also name a reference agent."""
    if not Path(path).exists():
        raise AgentError(f"{path}: no such file or folder (give a policy folder or one of {', '.join(REFERENCE_AGENTS)})")
    return policy_folder(path)


def make_agent(spec: str, env, replan_every: int | None = None, inference_steps: int | None = None,
               inference: str = "eager", candidates: int = 1, plan_pace: float | None = None,
               sampler: str | None = None, device: str = "cpu"):
    """``spec``: expert | random | zero | a policy folder (run on ``device``)."""
    if spec == "expert":
        return ExpertAgent(env)
    if spec == "random":
        return RandomAgent()
    if spec == "zero":
        return ZeroAgent()
    return PolicyAgent(spec, env.cameras, replan_every, inference_steps, inference, candidates, plan_pace, sampler, device)
