"""The simulator side of an evaluation: one small interface over the desk and calvin_env.

An ``EvalEnv`` is stepped without rendering; images are rendered only when ``observe`` is asked
for cameras, because rendering costs 25-50x a physics step (calvin_env: ~64 ms for its two cameras
against ~1.6 ms of physics a step, docs/benchmarks.md) and a policy that executes a 19-pose plan
looks only once per plan. ``observe(cameras)`` returns what the simulator's own full observation
would hold at that moment, with only those cameras' images.
"""

from __future__ import annotations

from el3dd_core.evaluation.env_base import EnvError, EvalEnv

__all__ = ["ENV_NAMES", "DeskEvalEnv", "EnvError", "EvalEnv", "check_env", "check_env_args", "make_env"]

ENV_NAMES = ("desk", "calvin")


class DeskEvalEnv:
    """The built-in desk. A fresh pybullet world per chain (0.14 s) makes every chain's result
    independent of which chains a worker ran before, hence of the worker count."""

    name = "desk"
    cameras = ("static", "gripper")

    def __init__(self):
        from el3dd_core.sim import layout as L

        self.spots = L.DESK_SPOTS
        self.sim = None
        self._snapshot = None

    def reset(self, robot_obs, scene_obs) -> None:
        from el3dd_core.sim.desk_env import DeskEnv

        self.close()
        self.sim = DeskEnv(render=())
        self.sim.reset(robot_obs, scene_obs)
        self._snapshot = self.sim.snapshot()

    def step(self, action) -> None:
        _, _, _, info = self.sim.step(action, render=())
        self._snapshot = info["snapshot"]

    def observe(self, cameras: tuple[str, ...] = ()) -> dict:
        return self.sim.get_obs(render=tuple(cameras))

    def task_state(self):
        return self._snapshot

    def expert_world(self):
        """The scripted expert's privileged view: the desk itself."""
        return self.sim

    def completed(self, start, task: str) -> bool:
        from el3dd_core.tasks.oracle import completed_tasks

        return task in completed_tasks(start, self._snapshot, [task])

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None


def check_env_args(name: str, calvin_config: str | None = None) -> None:
    """``--env`` and ``--calvin-config`` as every command takes them, checked without building anything."""
    if name not in ENV_NAMES:
        raise EnvError(f"--env must be {' or '.join(ENV_NAMES)}, got {name!r}")
    if calvin_config is not None and name != "calvin":
        raise EnvError("--calvin-config applies to --env calvin only")


def check_env(name: str, calvin_config: str | None = None) -> None:
    """Fail fast, before any work: the arguments, and for calvin_env its install (conf/, data/, an oracle that
    knows the 34 tasks) and a config of scene D (``calvin_adapter.check_calvin``)."""
    check_env_args(name, calvin_config)
    if name == "calvin":
        from el3dd_core.evaluation.calvin_adapter import check_calvin

        check_calvin(calvin_config)


def make_env(name: str, calvin_config: str | None = None) -> EvalEnv:
    if name == "desk":
        if calvin_config is not None:
            raise EnvError("--calvin-config applies to --env calvin only")
        return DeskEvalEnv()
    if name == "calvin":
        from el3dd_core.evaluation.calvin_adapter import CalvinEvalEnv

        return CalvinEvalEnv(calvin_config)
    raise EnvError(f"unknown env {name!r}; choose from {', '.join(ENV_NAMES)}")
