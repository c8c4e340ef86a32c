"""What acts in an evaluation: a trained checkpoint, the scripted expert, or a random/zero policy.

An agent gets ``reset(task, instruction, seed)`` at the start of each subtask (CALVIN resets the
policy per subtask) and then ``act(observe)`` once per env step, where ``observe(cameras)``
returns the current observation with only those cameras rendered. A checkpoint policy asks for
images only when it plans, and executes its plan (absolute poses, gripper +-1) for
``replan_every`` steps before planning again.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from el3dd_core.sim import cameras as C

REFERENCE_AGENTS = ("expert", "random", "zero")
Observe = Callable[[tuple], dict]


class AgentError(ValueError):
    """The policy argument names no usable policy, or one that does not fit the simulator."""


class PolicyAgent:
    """A checkpoint written by ``el3dd train-ldm`` (its ``final``/``final_ema`` folder or the run)."""

    def __init__(self, path: str | Path, env_cameras: tuple[str, ...], replan_every: int | None = None,
                 inference_steps: int | None = None, inference: str = "eager", candidates: int = 1,
                 plan_pace: float | None = None, sampler: str | None = None, device: str = "cpu"):
        from el3dd_core.diffusion.scheduler import SAMPLERS
        from el3dd_core.policy.inference import Policy

        if candidates < 1:
            raise AgentError(f"--candidates must be >= 1, got {candidates}")
        if sampler is not None and sampler not in SAMPLERS:
            raise AgentError(f"--sampler must be one of {', '.join(SAMPLERS)}, got {sampler!r}")
        if sampler == "ddim-zero" and candidates > 1:
            raise AgentError("--sampler ddim-zero draws one deterministic plan per observation: --candidates must be 1")
        self.sampler = sampler
        self.candidates = candidates
        self.path = resolve_policy_path(path)
        self.policy = Policy.from_pretrained(self.path, inference=inference, device=device)
        missing = [c for c in self.policy.cameras if c not in env_cameras]
        if missing:
            raise AgentError(f"{self.path}: trained on camera(s) {', '.join(missing)} that this simulator does not have "
                             f"(it has {', '.join(env_cameras)})")
        self.image_shapes = {c: tuple(s) for c, s in self.policy.processor.get(
            "camera_shapes", {c: (C.CAMERAS[c].height, C.CAMERAS[c].width) for c in self.policy.cameras}).items()}
        horizon = self.policy.model.cfg.num_poses
        if replan_every is not None and not 1 <= replan_every <= horizon:
            raise AgentError(f"--replan-every must be in 1..{horizon} (the policy plans {horizon} poses)")
        self.replan_every = replan_every or horizon
        if plan_pace is not None and not plan_pace > 0:
            raise AgentError(f"--plan-pace must be a positive distance per step in metres, got {plan_pace}")
        self.plan_pace = plan_pace
        self.inference_steps = inference_steps
        self.plans = 0
        self.last_plan = None

    def reset(self, task: str, instruction: str, seed) -> None:
        import torch

        self.instruction = instruction
        self.generator = torch.Generator().manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
        self.plan: list[tuple] = []
        self.history: list[np.ndarray] = []  # robot_obs at this subtask's earlier plans (a policy with history > 1)

    def _check_images(self, obs: dict) -> None:
        for cam, shape in self.image_shapes.items():
            got = tuple(np.asarray(obs["rgb_obs"][f"rgb_{cam}"]).shape[:2])
            if got != shape:
                raise AgentError(f"{self.path}: trained on {cam} images of {shape[0]}x{shape[1]}, "
                                 f"the simulator renders {got[0]}x{got[1]}")

    def act(self, observe: Observe):
        if not self.plan:
            obs = observe(self.policy.cameras)
            if self.plans == 0:
                self._check_images(obs)
            out = self.policy.predict(obs, self.instruction, self.generator, self.inference_steps,
                                      candidates=self.candidates, sampler=self.sampler, history=self.history)
            self.history = (self.history + [np.asarray(obs["robot_obs"], dtype=np.float64)])[-8:]
            self.plans += 1
            self.last_plan = np.concatenate([out["xyz"], out["gripper"][:, None]], axis=1)
            keep = paced_indices(np.asarray(obs["robot_obs"])[:6], out["xyz"][: self.replan_every],
                                 out["euler"][: self.replan_every], self.plan_pace)
            self.plan = [(out["xyz"][i], out["euler"][i], (float(out["gripper"][i]),)) for i in keep]
        return self.plan.pop(0)


RAD_PER_METRE = 0.06 / 0.012  # the desk expert's top speeds: 0.06 rad and 0.012 m per step


def paced_indices(tcp: np.ndarray, xyz: np.ndarray, euler: np.ndarray, pace: float | None) -> list[int]:
    """Which of a plan's P poses to execute, one per env step (``--plan-pace``).

    None: all of them (3DDA). A pace in metres per step: as many evenly spaced poses, the last always
    among them, as the plan's path needs at that speed (and at ``RAD_PER_METRE`` times it in rotation).
    Why: a plan is P poses whether it spans 20 cm or 2 mm, so one pose per step spends P steps on a
    plan to a keypose the demonstrations reached in one or two; on the desk, policies ran out of the
    step budget creeping (docs/desk-quality-log.md, session 17).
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


def resolve_policy_path(path: str | Path) -> Path:
    """A run folder means its ``final`` policy; any folder must hold processor.json + weights."""
    p = Path(path)
    if not p.exists():
        raise AgentError(f"{p}: no such file or folder (give a policy folder or one of {', '.join(REFERENCE_AGENTS)})")
    if not (p / "processor.json").exists() and (p / "final" / "processor.json").exists():
        p = p / "final"
    if not (p / "processor.json").exists() or not (p / "model.safetensors").exists():
        raise AgentError(f"{p}: holds no el3dd policy (expected model.safetensors, config.json and processor.json, "
                         "as written by el3dd train-ldm)")
    try:
        json.loads((p / "processor.json").read_text())
    except json.JSONDecodeError as e:
        raise AgentError(f"{p / 'processor.json'}: not valid JSON ({e})") from None
    return p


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
