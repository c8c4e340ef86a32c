"""CALVIN's two cameras with pybullet's conventions (calvin_env's ``conf/cameras``), shared by the desk
and preprocessing.

Conventions: vertical field of view, ``f = H / (2 tan(fov/2))``, principal point at the image
centre, OpenGL camera frame (looks along -z, y up). ``T_world_cam`` maps camera-frame points to
the world. The gripper camera is rigid on the TCP, so its pose follows from robot_obs alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from el3dd_core.geometry.rotations import euler_to_matrix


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
        import pybullet as pb  # rendering only: the geometry below needs no simulator

        return pb.computeProjectionMatrixFOV(self.fov_deg, self.width / self.height, self.near, self.far)


STATIC = CameraSpec("static", 200, 200, 10.0, 0.01, 10.0)
GRIPPER = CameraSpec("gripper", 84, 84, 75.0, 0.01, 2.0)
CAMERAS = {"static": STATIC, "gripper": GRIPPER}

STATIC_LOOK_FROM = (2.871459009488717, -2.166602199425597, 2.555159848480571)
STATIC_LOOK_AT = (-0.026242351159453392, -0.0302329882979393, 0.3920000493526459)
STATIC_UP = (0.4041403970338857, 0.22629790978217404, 0.8862616969685161)


def _orthonormal(rot: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(rot)
    return u @ vt


# The gripper camera relative to the TCP (OpenGL camera frame), measured on calvin_env.
T_TCP_CAM = np.eye(4)
T_TCP_CAM[:3, :3] = _orthonormal(
    np.array([[-0.0008, 0.96356, -0.2675], [1.0, 0.00077, -0.00021], [0.0, -0.2675, -0.96356]])
)
T_TCP_CAM[:3, 3] = (-0.1, 0.0, -0.14)


def view_to_pose(view_matrix) -> np.ndarray:
    """pybullet's flat column-major view matrix -> T_world_cam (4x4)."""
    view = np.asarray(view_matrix, dtype=np.float64).reshape(4, 4).T
    return np.linalg.inv(view)


def pose_to_view(T_world_cam: np.ndarray) -> list[float]:
    return list(np.linalg.inv(T_world_cam).T.reshape(-1))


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


def static_pose() -> np.ndarray:
    return look_at_pose(STATIC_LOOK_FROM, STATIC_LOOK_AT, STATIC_UP)


STATIC_T_WORLD_CAM = static_pose()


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
