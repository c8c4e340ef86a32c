"""The desk's state as a ``Snapshot`` (``tasks.state``): read from its pybullet world for the oracle.

Contacts are sets of ``(body_uid, link_index)`` of the *other* body.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from el3dd_core.tasks.state import BlockState, Snapshot

__all__ = ["BlockState", "Snapshot", "take_snapshot"]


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
