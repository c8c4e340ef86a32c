"""CALVIN's own scene constants: its two cameras, the gripper camera's mount, the start states' table
spots and the bounds of relative-to-gripper positions, with the types they are written in.

This module imports numpy alone, so that data, policy, sim, tasks and geometry can all read it without
importing each other. The desk's own constants (``sim/layout.py``: ``DESK_SPOTS``;
``geometry/bounds.py``: ``DESK_REL_BOUNDS``) stay beside the desk.

Camera conventions (pybullet's, as CALVIN renders): vertical field of view, ``f = H / (2 tan(fov/2))``,
principal point at the image centre, OpenGL camera frame (looks along -z, y up). ``T_world_cam`` maps
camera-frame points to the world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraSpec:
    name: str
    width: int
    height: int
    fov_deg: float
    near: float
    far: float

    @property
    def focal(self) -> float:
        return self.height / (2.0 * np.tan(np.deg2rad(self.fov_deg) / 2.0))

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix (pixels)."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def projection_matrix(self) -> list[float]:
        import pybullet as pb  # rendering only: the geometry needs no simulator

        return pb.computeProjectionMatrixFOV(self.fov_deg, self.width / self.height, self.near, self.far)


@dataclass(frozen=True)
class SceneSpots:
    """Where the symbolic state puts things, in a scene's own coordinates (the defaults are CALVIN's)."""

    neutral_robot_obs: tuple[float, ...]
    block_table: tuple[tuple[float, float, float], tuple[float, float, float]]
    block_slider_left: tuple[float, float, float]
    block_slider_right: tuple[float, float, float]
    slider_left_value: float = 0.28
    drawer_open_value: float = 0.22
    switch_on_value: float = 0.088
    block_yaw_range: tuple[float, float] = (np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)


# -- cameras: calvin_env's conf/cameras/cameras/{static,gripper}.yaml (fov, near, far, look-at) at the --
# -- sizes CALVIN's datasets were rendered at (their .hydra/merged_config.yaml: 200 and 84 px) ----------

STATIC = CameraSpec("static", 200, 200, 10.0, 0.01, 10.0)  # calvin_env conf/cameras/cameras/static.yaml
GRIPPER = CameraSpec("gripper", 84, 84, 75.0, 0.01, 2.0)  # calvin_env conf/cameras/cameras/gripper.yaml
CAMERAS = {"static": STATIC, "gripper": GRIPPER}

# The static camera's look_from, look_at and up_vector (calvin_env conf/cameras/cameras/static.yaml).
STATIC_LOOK_FROM = (2.871459009488717, -2.166602199425597, 2.555159848480571)
STATIC_LOOK_AT = (-0.026242351159453392, -0.0302329882979393, 0.3920000493526459)
STATIC_UP = (0.4041403970338857, 0.22629790978217404, 0.8862616969685161)


def look_at_pose(eye, target, up) -> np.ndarray:
    """T_world_cam of an OpenGL camera at ``eye`` looking at ``target`` (pybullet's computeViewMatrix)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = s, u, -f, eye
    return T


# The static camera's pose, as calvin_env builds its view matrix from the three vectors above.
STATIC_T_WORLD_CAM = look_at_pose(STATIC_LOOK_FROM, STATIC_LOOK_AT, STATIC_UP)


def _orthonormal(rot: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(rot)
    return u @ vt


# The gripper camera relative to the TCP (OpenGL camera frame), measured on calvin_env (the camera is
# rigid on the TCP, so its pose follows from robot_obs alone: ``sim.cameras.gripper_pose``).
T_TCP_CAM = np.eye(4)
T_TCP_CAM[:3, :3] = _orthonormal(
    np.array([[-0.0008, 0.96356, -0.2675], [1.0, 0.00077, -0.00021], [0.0, -0.2675, -0.96356]])
)
T_TCP_CAM[:3, 3] = (-0.1, 0.0, -0.14)

# -- the evaluation's start states ------------------------------------------------------------------

# Where CALVIN's evaluation puts the robot and the blocks for a symbolic start state (calvin:
# calvin_models/calvin_agent/evaluation/utils.py, get_env_state_for_initial_condition).
CALVIN_SPOTS = SceneSpots(
    neutral_robot_obs=(
        0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
        -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0,
    ),
    block_table=((5.00000896e-02, -1.20000177e-01, 4.59990009e-01), (2.29995412e-01, -1.19995140e-01, 4.59990010e-01)),
    block_slider_left=(-2.40851662e-01, 9.24044687e-02, 4.60990009e-01),
    block_slider_right=(7.03416330e-02, 9.24044687e-02, 4.60990009e-01),
)

# -- trajectory bounds (3DDA's) -----------------------------------------------------------------------

# 3DDA's CALVIN bounds for relative-to-gripper xyz: the union of scenes A-D's, widened by 0.01 m
# (3d_diffuser_actor: tasks/calvin_rel_traj_location_bounds_task_ABC_D.json, get_gripper_loc_bounds).
CALVIN_REL_BOUNDS = ((-0.30205888509750367, -0.2568879818916321, -0.21557966828346253),
                     (0.36127854347229005, 0.3377084231376648, 0.18373555898666383))
