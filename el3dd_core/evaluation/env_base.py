"""What every evaluation simulator shares: the ``EvalEnv`` interface and the error it raises.

It sits below both ``envs`` (the desk and ``make_env``) and ``calvin_adapter`` (calvin_env), so
each can import it without importing the other.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from el3dd_core.calvin_scene import SceneSpots


class EnvError(ValueError):
    """The requested simulator cannot be built (unknown name, not installed, bad config)."""


class EvalEnv(Protocol):
    name: str
    spots: SceneSpots
    cameras: tuple[str, ...]

    def reset(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> None: ...

    def step(self, action) -> None: ...

    def observe(self, cameras: tuple[str, ...] = ()) -> dict: ...

    def task_state(self): ...

    def completed(self, start, task: str) -> bool: ...

    def expert_world(self):
        """What the scripted expert reads and steps (``sim/expert.py``): the desk's ``DeskEnv``, calvin_env's
        ``CalvinWorld``."""

    def close(self) -> None: ...
