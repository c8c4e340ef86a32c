"""Builds the desk in a pybullet client: the table body (as a generated URDF), the Panda, the blocks.

The table is written as URDF text from the boxes of ``layout.py`` because URDF is the one
format where pybullet gives named links and joints with limits; it is generated into a
temporary file at start-up, so the package carries no asset files besides pybullet_data's Panda.

The Panda is drawn with its collision meshes (3.4k triangles) instead of its visual meshes
(~100k): pybullet's CPU renderer rasterises every triangle, so the visual meshes made a
two-camera frame cost 70 ms instead of 23 ms, and the robot covers few pixels of either camera
(mean RGB change 1.2/255 static, 1.0/255 gripper). Physics is unchanged: it always used the
collision meshes.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import pybullet as pb
import pybullet_data

from el3dd_core.sim import layout as L

PANDA_URDF = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
TCP_LINK = 11  # panda_grasptarget: between the finger pads
HAND_LINK = 8


def panda_urdf() -> str:
    """pybullet_data's Panda URDF with absolute mesh paths and the collision meshes as visuals."""
    root = os.path.join(pybullet_data.getDataPath(), "franka_panda", "meshes")
    with open(PANDA_URDF) as f:
        text = f.read()
    text = text.replace("package://meshes/visual/", "package://meshes/collision/")
    return text.replace("package://meshes/", root + os.sep)


def _boxes_xml(boxes: list[L.Box], name: str) -> str:
    out = []
    for i, b in enumerate(boxes):
        size = " ".join(f"{2 * h:.5f}" for h in b.half)
        xyz = " ".join(f"{c:.5f}" for c in b.center)
        rgba = " ".join(f"{c:.3f}" for c in b.rgba)
        out.append(
            f'<visual><origin xyz="{xyz}"/><geometry><box size="{size}"/></geometry>'
            f'<material name="{name}_{i}"><color rgba="{rgba}"/></material></visual>'
        )
        if b.collide:
            out.append(f'<collision><origin xyz="{xyz}"/><geometry><box size="{size}"/></geometry></collision>')
    return "\n".join(out)


def _link(name: str, boxes: list[L.Box], mass: float = 0.5, extra: str = "") -> str:
    return (
        f'<link name="{name}"><inertial><mass value="{mass}"/>'
        f'<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>'
        f"{_boxes_xml(boxes, name)}{extra}</link>"
    )


def _sphere_link(name: str, rgba) -> str:
    col = " ".join(f"{c:.3f}" for c in rgba)
    return (
        f'<link name="{name}"><inertial><mass value="0.01"/>'
        f'<inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>'
        f'<visual><geometry><sphere radius="0.02"/></geometry><material name="{name}"><color rgba="{col}"/>'
        f"</material></visual></link>"
    )


def _joint(name, kind, child, origin, axis=(1, 0, 0), limits=None) -> str:
    xyz = " ".join(f"{c:.5f}" for c in origin)
    ax = " ".join(f"{c:.7f}" for c in axis)
    lim = f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="100" velocity="1"/>' if limits else ""
    return (
        f'<joint name="{name}" type="{kind}"><parent link="base_link"/><child link="{child}"/>'
        f'<origin xyz="{xyz}"/><axis xyz="{ax}"/>{lim}</joint>'
    )


def table_urdf() -> str:
    """The table body: base, shelf (plank), sliding door, drawer, button, switch, LED, lightbulb."""
    parts = [
        '<?xml version="1.0"?><robot name="desk_table">',
        _link("base_link", L.TABLE_BASE + [L.BUTTON_BASE], mass=0.0),
        _link("plank_link", L.SHELF),
        _link("slide_link", L.DOOR),
        _link("drawer_link", L.DRAWER),
        _link("button_link", L.BUTTON, mass=0.05),
        _link("switch_link", L.SWITCH, mass=0.05),
        _sphere_link("led_link", L.LED_RGBA[0]),
        _sphere_link("light_link", L.LIGHTBULB_RGBA[0]),
        _joint("base__plank", "fixed", "plank_link", (0, 0, 0)),
        _joint("base__slide", "prismatic", "slide_link", L.DOOR_ORIGIN, (-1, 0, 0), L.SLIDER_RANGE),
        _joint("base__drawer", "prismatic", "drawer_link", L.DRAWER_ORIGIN, (0, -1, 0), L.DRAWER_RANGE),
        _joint("base__button", "prismatic", "button_link", L.BUTTON_ORIGIN, (0, 0, -1), L.BUTTON_RANGE),
        _joint("base__switch", "prismatic", "switch_link", L.SWITCH_ORIGIN, L.SWITCH_AXIS, L.SWITCH_RANGE),
        _joint("base__led", "fixed", "led_link", L.LED_POS),
        _joint("base__light", "fixed", "light_link", L.LIGHTBULB_POS),
        "</robot>",
    ]
    return "\n".join(parts)


def block_urdf(color: str) -> str:
    hx, hy, hz = L.BLOCK_HALF_EXTENTS[color]
    rgba = " ".join(f"{c:.3f}" for c in L.BLOCK_RGBA[color])
    size = f"{2 * hx:.4f} {2 * hy:.4f} {2 * hz:.4f}"
    return (
        f'<?xml version="1.0"?><robot name="block_{color}"><link name="base_link">'
        f'<contact><lateral_friction value="1.0"/><rolling_friction value="0.0"/>'
        f'<spinning_friction value="0.001"/></contact>'
        f'<inertial><mass value="{L.BLOCK_MASS}"/><inertia ixx="{1e-4}" ixy="0" ixz="0" iyy="{1e-4}" iyz="0"'
        f' izz="{1e-4}"/></inertial>'
        f'<visual><geometry><box size="{size}"/></geometry><material name="c"><color rgba="{rgba}"/>'
        f"</material></visual>"
        f'<collision><geometry><box size="{size}"/></geometry></collision></link></robot>'
    )


@dataclass
class DeskBodies:
    """pybullet ids of everything in the desk, and the table's links/joints by name."""

    client: int
    robot: int
    table: int
    blocks: dict[str, int]  # "red" -> uid
    links: dict[str, int]  # table link name -> link index (base_link = -1)


def build_desk(client: int, time_step: float = 1.0 / 120.0) -> DeskBodies:
    pb.resetSimulation(physicsClientId=client)
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    pb.setPhysicsEngineParameter(fixedTimeStep=time_step, numSubSteps=1, physicsClientId=client)
    with tempfile.TemporaryDirectory(prefix="el3dd_desk_") as tmp:
        path = os.path.join(tmp, "table.urdf")
        with open(path, "w") as f:
            f.write(table_urdf())
        table = pb.loadURDF(path, useFixedBase=True, physicsClientId=client)
        blocks = {}
        for color in ("red", "blue", "pink"):
            bpath = os.path.join(tmp, f"block_{color}.urdf")
            with open(bpath, "w") as f:
                f.write(block_urdf(color))
            blocks[color] = pb.loadURDF(bpath, [0, 0, 1], physicsClientId=client)
        rpath = os.path.join(tmp, "panda.urdf")
        with open(rpath, "w") as f:
            f.write(panda_urdf())
        robot = pb.loadURDF(rpath, L.ROBOT_BASE_POS, useFixedBase=True, physicsClientId=client)
    for j in FINGER_JOINTS:
        pb.changeDynamics(robot, j, lateralFriction=1.5, spinningFriction=0.01, physicsClientId=client)
    links = {"base_link": -1}
    for j in range(pb.getNumJoints(table, physicsClientId=client)):
        info = pb.getJointInfo(table, j, physicsClientId=client)
        links[info[12].decode()] = j
    return DeskBodies(client=client, robot=robot, table=table, blocks=blocks, links=links)
