"""A simulator-independent state snapshot: what CALVIN's task oracle reads, in plain data.

Contacts are sets of ``(body_uid, link_index)`` of the *other* body. The same structure is built
from the desk and (by the calvin adapter) from calvin_env's info dict, so one oracle serves both.

It lives beside the oracle, not in ``sim``, so that ``tasks`` never imports the simulator:
``sim.snapshot`` fills it from the desk's pybullet world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class BlockState:
    uid: int
    pos: np.ndarray
    quat_xyzw: np.ndarray
    lin_vel: np.ndarray
    ang_vel: np.ndarray
    contacts: set = field(default_factory=set)


@dataclass
class Snapshot:
    robot_uid: int
    robot_contacts: set  # (uid, link) the robot touches, itself excluded
    table_uid: int
    table_links: dict  # "base_link" | "plank_link" | "drawer_link" -> link index
    blocks: dict  # "red" | "blue" | "pink" -> BlockState
    joints: dict  # "slider" | "drawer" | "button" | "switch" -> joint value
    lights: dict  # "led" | "lightbulb" -> 0/1
