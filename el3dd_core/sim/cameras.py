"""The geometry of CALVIN's two cameras with pybullet's conventions, shared by the desk and
preprocessing: view matrices, the gripper camera's pose from robot_obs, depth buffers, back-projection.

The cameras themselves (sizes, fields of view, the static pose, the gripper camera's mount on the TCP)
are CALVIN's constants, in ``el3dd_core.calvin_scene`` with the conventions they follow; those that
callers of this module read as ``C.<name>`` are re-exported here. The gripper camera is rigid on the
TCP, so its pose follows from robot_obs alone.
"""

from __future__ import annotations

import numpy as np

from el3dd_core.calvin_scene import (  # noqa: F401  (re-exported for the callers reading C.CAMERAS etc.)
    CAMERAS,
    GRIPPER,
    STATIC,
    STATIC_LOOK_AT,
    STATIC_LOOK_FROM,
    STATIC_T_WORLD_CAM,
    STATIC_UP,
    T_TCP_CAM,
    CameraSpec,
)
from el3dd_core.geometry.rotations import euler_to_matrix


def view_to_pose(view_matrix) -> np.ndarray:
    """pybullet's flat column-major view matrix -> T_world_cam (4x4)."""
    view = np.asarray(view_matrix, dtype=np.float64).reshape(4, 4).T
    return np.linalg.inv(view)


def pose_to_view(T_world_cam: np.ndarray) -> list[float]:
    return list(np.linalg.inv(T_world_cam).T.reshape(-1))


def tcp_pose(tcp_pos, tcp_euler) -> np.ndarray:
    """T_world_tcp from robot_obs[0:3] and the Euler angles robot_obs[3:6] (pybullet convention)."""
    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(np.asarray(tcp_euler, dtype=np.float64))
    T[:3, 3] = tcp_pos
    return T


def gripper_pose(robot_obs) -> np.ndarray:
    """T_world_cam of the gripper camera from a 15-d robot_obs: no simulator needed."""
    return tcp_pose(robot_obs[0:3], robot_obs[3:6]) @ T_TCP_CAM


def zbuffer_to_depth(zbuf: np.ndarray, spec: CameraSpec) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] -> metric z-depth (what CALVIN stores)."""
    return (spec.far * spec.near / (spec.far - (spec.far - spec.near) * zbuf)).astype(np.float32)


def backproject(depth: np.ndarray, spec: CameraSpec, T_world_cam: np.ndarray) -> np.ndarray:
    """Metric depth (H, W) -> world points (H, W, 3) with pybullet's camera conventions."""
    h, w = depth.shape
    f = spec.focal
    u, v = np.meshgrid(np.arange(w), np.arange(h))  # CALVIN's and 3DDA's pixel convention
    x = (u - w / 2.0) * depth / f
    y = -(v - h / 2.0) * depth / f
    pts = np.stack([x, y, -depth, np.ones_like(depth)], axis=-1)
    return (pts @ T_world_cam.T)[..., :3]
