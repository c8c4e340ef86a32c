"""A simulator-independent state snapshot: what CALVIN's task oracle reads, in plain data.

Contacts are sets of ``(body_uid, link_index)`` of the *other* body. The same structure is built
from the desk and (by the calvin adapter) from calvin_env's info dict, so one oracle serves both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as pb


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


def _contacts(client: int, uid: int) -> set:
    return {(c[2], c[4]) for c in pb.getContactPoints(bodyA=uid, physicsClientId=client) if c[2] != uid}


def take_snapshot(env) -> Snapshot:
    c, bodies = env.client, env.bodies
    blocks = {}
    for name, uid in bodies.blocks.items():
        pos, quat = pb.getBasePositionAndOrientation(uid, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(uid, physicsClientId=c)
        blocks[name] = BlockState(uid, np.array(pos), np.array(quat), np.array(lin), np.array(ang), _contacts(c, uid))
    return Snapshot(
        robot_uid=bodies.robot,
        robot_contacts=_contacts(c, bodies.robot),
        table_uid=bodies.table,
        table_links={k: bodies.links[k] for k in ("base_link", "plank_link", "drawer_link")},
        blocks=blocks,
        joints={
            "slider": env.joint_value("slide_link"),
            "drawer": env.joint_value("drawer_link"),
            "button": env.joint_value("button_link"),
            "switch": env.joint_value("switch_link"),
        },
        lights={"led": env.led, "lightbulb": env.lightbulb},
    )
