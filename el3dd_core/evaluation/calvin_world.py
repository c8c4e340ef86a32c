"""calvin_env as the scripted expert's world: its privileged state, read through pybullet.

The expert (``sim/expert.py``) reads the same few things from every world: the TCP, the commanded
target, the blocks (a ``tasks.state.Snapshot``, built by the desk's own ``take_snapshot`` from this
object's ``client``/``bodies``/``joint_value``/``led``/``lightbulb``), joint values, link poses, and a
geometry (``sim/expert_geometry.py``). ``CalvinWorld`` offers them over a ``CalvinEvalEnv``, so the
evaluation's env (``el3dd evaluate expert --env calvin``) and the collector (``el3dd collect --env
calvin``) drive calvin_env with the expert's script, stepped through the adapter's own ``step``.

``CALVIN_D`` is calvin_env's scene D as the expert needs it, measured once from its meshes
(``calvin_table_D``) with pybullet ray tests and link states; ``tests/test_calvin_expert.py``
measures the handles again on the installed calvin_env. Where it differs from the desk:

* the handles: the drawer's is a 24 cm bar (grasped across, fingers closing along y), the sliding
  door's a slanted bar 5.5 cm in front of the door, the switch a 12 cm bar (grasped across);
* calvin_env's fingers reach 1.7-1.9 cm below its TCP, so the hand meets blocks and the button higher;
* a beam under the cabinet's top (y >= 0.135, z 0.628; the desk's ledge is at 0.77) is in the way of a hand
  low on the shelf and of a block carried at the desk's 0.66 m; the door's top is at 0.685 m, above the room
  under the beam, so blocks reach the shelf in front of the door and then low;
* the drawer comes out from under a table edge at y = -0.18, and its floor is higher.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from el3dd_core.calvin_scene import CALVIN_SPOTS
from el3dd_core.sim.expert_geometry import ExpertGeometry, Handle

BLOCK_COLORS = ("red", "blue", "pink")

CALVIN_D = ExpertGeometry(
    handles={
        "drawer_link": Handle((0.0, 0.058, 0.248), yaw=0.0),
        "slide_link": Handle((0.14, 0.067, 0.0733), yaw=np.pi / 2),  # the top end of its slanted bar
        "switch_link": Handle((0.0, 0.0462, -0.008), yaw=0.0, tilt=0.35),  # on its 12 cm bar
    },
    slider_travel=0.27,
    drawer_travel=0.20,
    switch_travel=0.085,
    button_top=(-0.12, -0.12, 0.487 + 0.018),
    button_press=0.016,
    block_grasp_dz=0.012,
    carry_z=0.58,
    drawer_floor=(0.18, -0.07, 0.36),
    drawer_x_half=0.08,
    drawer_push_end_y=-0.25,
    shelf_spots=(CALVIN_SPOTS.block_slider_left, CALVIN_SPOTS.block_slider_right),
    shelf_x=(-0.27, 0.06),  # the hand reaches 9.5 cm to either side: the cabinet walls are at -0.37 and 0.16
    low_tcp_y_max=0.08,  # the cabinet's top beam starts at y = 0.135, z = 0.628
    shelf_grasp_tilt=np.deg2rad(20.0),
    door_x_at_zero=0.04,
    door_half_width=0.145,
    door_clearance=0.10,
    shelf_entry_y=-0.10,  # in front of the door's handle (y -0.03) with the hand's 4.5 cm
    free_table_spots=tuple((x, y) for x in (0.05, 0.14, 0.23, 0.32, -0.02) for y in (-0.12, -0.06, -0.16)),
)


class CalvinWorld:
    """The expert's reads over a ``CalvinEvalEnv`` (``evaluation/calvin_adapter.py``)."""

    geometry = CALVIN_D

    def __init__(self, env):
        import pybullet as p

        self.adapter = env
        e = env.env
        self.client = e.cid
        table = e.scene.fixed_objects[0]
        links = {"base_link": -1}
        for j in range(p.getNumJoints(table.uid, physicsClientId=self.client)):
            links[p.getJointInfo(table.uid, j, physicsClientId=self.client)[12].decode()] = j
        self.bodies = SimpleNamespace(robot=e.robot.robot_uid, table=table.uid, links=links,
                                      blocks={o.name.removeprefix("block_"): o.uid for o in e.scene.movable_objects})
        missing = [c for c in BLOCK_COLORS if c not in self.bodies.blocks]
        if missing:
            raise ValueError(f"calvin_env's scene has no block {', '.join(missing)}")

    # -- the commanded target: the adapter keeps it, since calvin_env does not for absolute actions --
    @property
    def target_pos(self) -> np.ndarray:
        return self.adapter.target_pos

    @property
    def target_euler(self) -> np.ndarray:
        return self.adapter.target_euler

    @property
    def gripper_action(self) -> float:
        return self.adapter.gripper_action

    def robot_obs(self) -> np.ndarray:
        return np.asarray(self.adapter.env.robot.get_observation()[0])

    def joint_value(self, link: str) -> float:
        import pybullet as p

        return float(p.getJointState(self.bodies.table, self.bodies.links[link], physicsClientId=self.client)[0])

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        import pybullet as p

        pos, quat = p.getLinkState(self.bodies.table, self.bodies.links[link], computeForwardKinematics=1,
                                   physicsClientId=self.client)[4:6]
        return np.asarray(pos), np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)

    def _light(self, name: str) -> int:
        return int(next(light for light in self.adapter.env.scene.lights if light.name == name).get_state())

    @property
    def led(self) -> int:
        return self._light("led")

    @property
    def lightbulb(self) -> int:
        return self._light("lightbulb")

    def snapshot(self):
        from el3dd_core.sim.snapshot import take_snapshot

        return take_snapshot(self)
