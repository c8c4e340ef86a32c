"""What acts in an evaluation: a trained checkpoint, the scripted expert, or a random/zero policy.

An agent gets ``reset(task, instruction, seed)`` at the start of each subtask (CALVIN resets the
policy per subtask) and then ``act(observe)`` once per env step, where ``observe(cameras)``
returns the current observation with only those cameras rendered. A checkpoint policy asks for
images only when it plans, and executes its plan (absolute poses, gripper +-1) for
``replan_every`` steps before planning again.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import numpy as np

from el3dd_core.policy.folders import CheckpointError, policy_folder
from el3dd_core.policy.pacing import RAD_PER_METRE, paced_indices  # noqa: F401  (the agents' pacing)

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
                 plan_pace: float | str | None = "policy", sampler: str | None = None, device: str = "cpu"):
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


class ExpertAgent:
    """The privileged scripted expert: the upper bound of the protocol, on the desk and on calvin_env."""

    def __init__(self, env):
        if not hasattr(env, "expert_world"):
            raise AgentError(f"the scripted expert reads a simulator's privileged state, which {getattr(env, 'name', env)!r} "
                             "does not offer")
        self.env = env

    def reset(self, task: str, instruction: str, seed) -> None:
        from el3dd_core.sim.expert import Expert

        world = self.env.expert_world()
        self.world = world
        self.expert = Expert(world)
        self.expert._gripper = world.gripper_action
        self.actions = self.expert.actions(task)
        self.last = None

    def act(self, observe: Observe):
        from el3dd_core.sim.expert import ExpertGaveUp

        try:
            self.last = next(self.actions)
        except (StopIteration, ExpertGaveUp):  # script finished without success, or the scene does not allow it: hold still
            self.actions = iter(())
            if self.last is None:
                w = self.world  # hold the commanded pose (a relative zero would be relative to another target on calvin_env)
                self.last = (np.array(w.target_pos), np.array(w.target_euler), (w.gripper_action,))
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


def resolve_policy_path(path: str | Path) -> Path:
    """``policy_folder`` for ``el3dd evaluate``'s policy argument, which may also name a reference agent."""
    if not Path(path).exists():
        raise AgentError(f"{path}: no such file or folder (give a policy folder or one of {', '.join(REFERENCE_AGENTS)})")
    try:
        return policy_folder(path)
    except CheckpointError as e:
        raise AgentError(str(e)) from None


def make_agent(spec: str, env, replan_every: int | None = None, inference_steps: int | None = None,
               inference: str = "eager", candidates: int = 1, plan_pace: float | str | None = "policy",
               sampler: str | None = None, device: str = "cpu"):
    """``spec``: expert | random | zero | a policy folder (run on ``device``)."""
    if spec == "expert":
        return ExpertAgent(env)
    if spec == "random":
        return RandomAgent()
    if spec == "zero":
        return ZeroAgent()
    return PolicyAgent(spec, env.cameras, replan_every, inference_steps, inference, candidates, plan_pace, sampler, device)
