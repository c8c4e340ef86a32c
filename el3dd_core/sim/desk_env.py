"""The desk environment, with calvin_env's interface: reset(robot_obs, scene_obs), step(action).

Control runs at 30 Hz with ``substeps`` physics steps each (default 4 of 1/120 s). Actions are CALVIN's: a 7-array is
relative (xyz and Euler deltas scaled by 0.02 m and 0.05 rad, then gripper +-1); a tuple
``((x, y, z), (ex, ey, ez), (g,))`` is an absolute TCP pose. Images are rendered only for the
cameras a call asks for, so physics-only steps cost about a millisecond.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import pybullet as pb

from el3dd_core.calvin_scene import CAMERAS, STATIC_T_WORLD_CAM
from el3dd_core.sim import cameras as C
from el3dd_core.sim import layout as L
from el3dd_core.sim.expert_geometry import DESK
from el3dd_core.sim.scene import ARM_JOINTS, FINGER_JOINTS, TCP_LINK, build_desk
from el3dd_core.sim.snapshot import Snapshot, take_snapshot

CONTROL_HZ = 30
# Physics substeps per control step. calvin_env runs 8 x 1/240 s; the desk's boxes and friction
# grasps are as reliable at 4 x 1/120 s (the expert benchmark shows it) and step twice as fast.
SUBSTEPS = 4
REL_POS_SCALE = 0.02
REL_ORN_SCALE = 0.05
GRIPPER_OPEN_WIDTH = 0.08
ARM_FORCE = 200.0
FINGER_FORCE = 40.0
BLOCK_NAMES = ("red", "blue", "pink")  # scene_obs block order (CALVIN scene D)


class ActionError(ValueError):
    """An action of the wrong shape or with values outside CALVIN's ranges."""


class DeskEnv:
    """CALVIN-compatible pybullet desk. ``render`` picks the cameras each observation renders."""

    def __init__(self, render: Iterable[str] = ("static", "gripper"), gui: bool = False, substeps: int = SUBSTEPS):
        if not 1 <= int(substeps) <= 32:
            raise ValueError(f"substeps must be in 1..32, got {substeps}")
        self.substeps = int(substeps)
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        self.bodies = build_desk(self.client, time_step=1.0 / (CONTROL_HZ * self.substeps))
        self.render_cameras = self._check_cameras(render)
        self._lower = np.array([pb.getJointInfo(self.bodies.robot, j, physicsClientId=self.client)[8] for j in ARM_JOINTS])
        self._upper = np.array([pb.getJointInfo(self.bodies.robot, j, physicsClientId=self.client)[9] for j in ARM_JOINTS])
        self._joint_ids = {name: self.bodies.links[name] for name in ("slide_link", "drawer_link", "button_link", "switch_link")}
        self.led = 0
        self.lightbulb = 0
        self._button_was_pressed = False
        self.target_pos = np.zeros(3)
        self.target_euler = np.zeros(3)
        self.gripper_action = 1.0
        self.reset()

    # ----------------------------------------------------------------- set-up
    @staticmethod
    def _check_cameras(render: Iterable[str]) -> tuple[str, ...]:
        names = tuple(render)
        for n in names:
            if n not in CAMERAS:
                raise ValueError(f"unknown camera {n!r}; the desk has {sorted(CAMERAS)}")
        return names

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ----------------------------------------------------------------- state I/O
    def reset(self, robot_obs=None, scene_obs=None, render: Iterable[str] | None = None) -> dict:
        """Put the desk into the given state (CALVIN's neutral robot and default scene when None)."""
        if robot_obs is None:
            robot_obs = np.array(L.DESK_SPOTS.neutral_robot_obs)
        if scene_obs is None:
            scene_obs = self.default_scene_obs()
        robot_obs = self._vector(robot_obs, 15, "robot_obs")
        scene_obs = self._vector(scene_obs, 24, "scene_obs")
        c, r = self.client, self.bodies.robot
        for j, q in zip(ARM_JOINTS, robot_obs[7:14]):
            pb.resetJointState(r, j, float(q), physicsClientId=c)
        half = float(np.clip(robot_obs[6], 0.0, GRIPPER_OPEN_WIDTH)) / 2.0
        for j in FINGER_JOINTS:
            pb.resetJointState(r, j, half, physicsClientId=c)
        self.gripper_action = 1.0 if robot_obs[14] >= 0 else -1.0
        t = self.bodies.table
        values = {"slide_link": scene_obs[0], "drawer_link": scene_obs[1], "button_link": scene_obs[2], "switch_link": scene_obs[3]}
        for name, value in values.items():
            pb.resetJointState(t, self._joint_ids[name], float(value), physicsClientId=c)
        self._hold_joints()
        self.lightbulb = int(round(scene_obs[4]))
        self.led = int(round(scene_obs[5]))
        self._button_was_pressed = self._button_pressed()
        for i, name in enumerate(BLOCK_NAMES):
            pos = scene_obs[6 + 6 * i : 9 + 6 * i]
            quat = pb.getQuaternionFromEuler(tuple(float(a) for a in scene_obs[9 + 6 * i : 12 + 6 * i]))
            pb.resetBasePositionAndOrientation(self.bodies.blocks[name], pos.tolist(), quat, physicsClientId=c)
            pb.resetBaseVelocity(self.bodies.blocks[name], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._update_lights()
        tcp = pb.getLinkState(r, TCP_LINK, computeForwardKinematics=1, physicsClientId=c)
        self.target_pos = np.array(tcp[4])
        self.target_euler = np.array(pb.getEulerFromQuaternion(tcp[5]))
        self._command_arm(self.target_pos, self.target_euler)
        self._command_gripper(self.gripper_action)
        # Two physics ticks fill the contact manifolds the oracle's start snapshot needs:
        # after a teleport the broadphase only pairs the bodies on the tick after.
        for _ in range(2):
            pb.stepSimulation(physicsClientId=c)
        return self.get_obs(render)

    @staticmethod
    def _vector(x, n: int, what: str) -> np.ndarray:
        a = np.asarray(x, dtype=np.float64).reshape(-1)
        if a.shape != (n,):
            raise ValueError(f"{what} must have {n} values, got {a.size}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{what} holds NaN or inf")
        return a

    @staticmethod
    def default_scene_obs() -> np.ndarray:
        s = np.zeros(24)
        for i, spot in enumerate([L.DESK_SPOTS.block_table[0], L.DESK_SPOTS.block_table[1], L.DESK_SPOTS.block_slider_left]):
            s[6 + 6 * i : 9 + 6 * i] = spot
            s[11 + 6 * i] = np.pi / 2
        return s

    def _hold_joints(self) -> None:
        """Furniture joints: velocity motors with small forces act as friction; the button springs back."""
        c, t = self.client, self.bodies.table
        for name, force in (("slide_link", 8.0), ("drawer_link", 8.0), ("switch_link", 3.0)):
            pb.setJointMotorControl2(t, self._joint_ids[name], pb.VELOCITY_CONTROL, targetVelocity=0, force=force, physicsClientId=c)
        pb.setJointMotorControl2(t, self._joint_ids["button_link"], pb.POSITION_CONTROL, targetPosition=0.0, force=3.0, positionGain=0.2, physicsClientId=c)

    geometry = DESK  # where the scripted expert's skills go (sim/expert_geometry.py)

    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and 3x3 rotation of a table link (``bodies.links``), for the expert's handles."""
        pos, quat = pb.getLinkState(self.bodies.table, self.bodies.links[link], computeForwardKinematics=1,
                                    physicsClientId=self.client)[4:6]
        return np.asarray(pos), np.asarray(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)

    def joint_value(self, link: str) -> float:
        return float(pb.getJointState(self.bodies.table, self._joint_ids[link], physicsClientId=self.client)[0])

    def _button_pressed(self) -> bool:
        return self.joint_value("button_link") > 0.5 * (L.BUTTON_RANGE[0] + L.BUTTON_RANGE[1])

    def _update_lights(self) -> None:
        c, t = self.client, self.bodies.table
        pb.changeVisualShape(t, self.bodies.links["led_link"], rgbaColor=L.LED_RGBA[self.led], physicsClientId=c)
        pb.changeVisualShape(t, self.bodies.links["light_link"], rgbaColor=L.LIGHTBULB_RGBA[self.lightbulb], physicsClientId=c)

    def robot_obs(self) -> np.ndarray:
        c, r = self.client, self.bodies.robot
        tcp = pb.getLinkState(r, TCP_LINK, computeForwardKinematics=1, physicsClientId=c)
        joints = [s[0] for s in pb.getJointStates(r, list(ARM_JOINTS) + list(FINGER_JOINTS), physicsClientId=c)]
        width = joints[7] + joints[8]
        return np.concatenate([tcp[4], pb.getEulerFromQuaternion(tcp[5]), [width], joints[:7], [self.gripper_action]])

    def scene_obs(self) -> np.ndarray:
        c = self.client
        out = [self.joint_value(n) for n in ("slide_link", "drawer_link", "button_link", "switch_link")]
        out += [float(self.lightbulb), float(self.led)]
        for name in BLOCK_NAMES:
            pos, quat = pb.getBasePositionAndOrientation(self.bodies.blocks[name], physicsClientId=c)
            out += list(pos) + list(pb.getEulerFromQuaternion(quat))
        return np.asarray(out)

    def camera_poses(self, robot_obs: np.ndarray | None = None) -> dict[str, np.ndarray]:
        robot_obs = self.robot_obs() if robot_obs is None else robot_obs
        return {"static": STATIC_T_WORLD_CAM.copy(), "gripper": C.gripper_pose(robot_obs)}

    def render_camera(self, name: str, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        spec = CAMERAS[name]
        _, _, rgba, zbuf, _ = pb.getCameraImage(
            spec.width, spec.height, viewMatrix=C.pose_to_view(T_world_cam), projectionMatrix=spec.projection_matrix(),
            renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(spec.height, spec.width, 4)[..., :3].copy()
        depth = C.zbuffer_to_depth(np.asarray(zbuf, dtype=np.float32).reshape(spec.height, spec.width), spec)
        return rgb, depth

    def get_obs(self, render: Iterable[str] | None = None) -> dict:
        """CALVIN's observation dict plus ``cameras``: intrinsics and T_world_cam of every camera."""
        cams = self.render_cameras if render is None else self._check_cameras(render)
        robot_obs = self.robot_obs()
        poses = self.camera_poses(robot_obs)
        rgb_obs, depth_obs = {}, {}
        for name in cams:
            rgb, depth = self.render_camera(name, poses[name])
            rgb_obs[f"rgb_{name}"] = rgb
            depth_obs[f"depth_{name}"] = depth
        cameras = {
            n: {"intrinsics": CAMERAS[n].intrinsics, "T_world_cam": poses[n], "width": CAMERAS[n].width,
                "height": CAMERAS[n].height, "fov": CAMERAS[n].fov_deg, "near": CAMERAS[n].near, "far": CAMERAS[n].far}
            for n in CAMERAS
        }
        return {"rgb_obs": rgb_obs, "depth_obs": depth_obs, "robot_obs": robot_obs, "scene_obs": self.scene_obs(), "cameras": cameras}

    def snapshot(self) -> Snapshot:
        """Everything the task oracle needs (joint and light states, block poses, contacts)."""
        return take_snapshot(self)

    # ----------------------------------------------------------------- control
    def parse_action(self, action) -> tuple[np.ndarray, np.ndarray, float]:
        """CALVIN action -> absolute (target xyz, target Euler, gripper +-1)."""
        if isinstance(action, (tuple, list)) and len(action) == 3 and not np.isscalar(action[0]):
            pos = np.asarray(action[0], dtype=np.float64).reshape(-1)
            orn = np.asarray(action[1], dtype=np.float64).reshape(-1)
            grip = np.asarray(action[2], dtype=np.float64).reshape(-1)
            if pos.shape != (3,) or orn.shape not in ((3,), (4,)) or grip.shape != (1,):
                raise ActionError("absolute action must be ((x, y, z), (ex, ey, ez) or quaternion xyzw, (gripper,))")
            if orn.shape == (4,):
                orn = np.asarray(pb.getEulerFromQuaternion(orn.tolist()))
            g = float(grip[0])
        else:
            a = np.asarray(action, dtype=np.float64)
            if a.shape != (7,):
                raise ActionError(f"relative action must have shape (7,), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ActionError("action holds NaN or inf")
            if np.any(np.abs(a[:6]) > 1.0 + 1e-6):
                raise ActionError("relative action values must lie in [-1, 1] (CALVIN's rel_actions scaling)")
            pos = self.target_pos + a[:3] * REL_POS_SCALE
            orn = self.target_euler + a[3:6] * REL_ORN_SCALE
            g = float(a[6])
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(orn))):
            raise ActionError("action holds NaN or inf")
        if g not in (-1.0, 1.0):
            raise ActionError(f"gripper action must be -1 (close) or 1 (open), got {g}")
        return pos, orn, g

    def _command_arm(self, pos: np.ndarray, euler: np.ndarray) -> None:
        c, r = self.client, self.bodies.robot
        quat = pb.getQuaternionFromEuler(tuple(float(a) for a in euler))
        rest = list(L.ROBOT_INITIAL_JOINTS) + [0.04, 0.04]
        lower = list(self._lower) + [0.0, 0.0]
        upper = list(self._upper) + [0.04, 0.04]
        q = pb.calculateInverseKinematics(
            r, TCP_LINK, pos.tolist(), quat, lowerLimits=lower, upperLimits=upper,
            jointRanges=[u - l for l, u in zip(lower, upper)], restPoses=rest, maxNumIterations=30,
            residualThreshold=1e-5, physicsClientId=c,
        )
        pb.setJointMotorControlArray(r, list(ARM_JOINTS), pb.POSITION_CONTROL, targetPositions=list(q[:7]),
                                     forces=[ARM_FORCE] * 7, physicsClientId=c)

    def _command_gripper(self, g: float) -> None:
        target = GRIPPER_OPEN_WIDTH / 2 if g > 0 else 0.0
        pb.setJointMotorControlArray(self.bodies.robot, list(FINGER_JOINTS), pb.POSITION_CONTROL,
                                     targetPositions=[target, target], forces=[FINGER_FORCE] * 2, physicsClientId=self.client)

    def step(self, action, render: Iterable[str] | None = None) -> tuple[dict, float, bool, dict]:
        """One 30 Hz control step; returns calvin_env's ``(obs, 0, False, info)``.

        ``render`` overrides the constructor's camera list for this step (``()`` renders nothing).
        ``info["snapshot"]`` is what the task oracle reads.
        """
        pos, euler, g = self.parse_action(action)
        self.target_pos, self.target_euler, self.gripper_action = pos, euler, g
        self._command_arm(pos, euler)
        self._command_gripper(g)
        for _ in range(self.substeps):
            pb.stepSimulation(physicsClientId=self.client)
        self._update_switches()
        obs = self.get_obs(render)
        return obs, 0.0, False, {"snapshot": self.snapshot()}

    def _update_switches(self) -> None:
        pressed = self._button_pressed()
        changed = False
        if pressed and not self._button_was_pressed:
            self.led = 1 - self.led
            changed = True
        self._button_was_pressed = pressed
        bulb = int(self.joint_value("switch_link") > 0.5 * (L.SWITCH_RANGE[0] + L.SWITCH_RANGE[1]))
        if bulb != self.lightbulb:
            self.lightbulb = bulb
            changed = True
        if changed:
            self._update_lights()
