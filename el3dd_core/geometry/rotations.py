"""Rotation conventions: the only place el3dd converts between rotation formats.

- Quaternions are **xyzw** everywhere (pybullet's and scipy's order); there is no wxyz in el3dd.
- Euler angles are CALVIN's/pybullet's: extrinsic x-y-z, i.e. ``R = Rz(c) @ Ry(b) @ Rx(a)``,
  which is scipy's lowercase ``"xyz"``.
- 6D rotation = the first two **columns** of the rotation matrix, concatenated ``[R[:, 0], R[:, 1]]``
  (Zhou et al. 2019); back to a matrix by Gram-Schmidt. Works on numpy arrays and torch tensors
  with any leading batch shape.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    e = np.asarray(euler, dtype=np.float64)
    return Rotation.from_euler("xyz", e.reshape(-1, 3)).as_matrix().reshape(e.shape[:-1] + (3, 3))


def matrix_to_euler(matrix: np.ndarray) -> np.ndarray:
    m = np.asarray(matrix, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_euler("xyz").reshape(m.shape[:-2] + (3,))


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(matrix: np.ndarray) -> np.ndarray:
    m = np.asarray(matrix, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat().reshape(m.shape[:-2] + (4,))


def matrix_to_6d(matrix):
    """(..., 3, 3) -> (..., 6): first column, then second column."""
    if isinstance(matrix, np.ndarray):
        return np.concatenate([matrix[..., :, 0], matrix[..., :, 1]], axis=-1)
    import torch

    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def sixd_to_matrix(sixd):
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; the input need not be orthonormal.

    Degenerate inputs (a zero first column, or columns (anti)parallel: a clipped diffusion
    sample can be exactly (-1,-1,-1, 1,1,1)) still give a rotation: the missing direction is
    taken from the world axis least aligned with the first column, instead of amplifying
    rounding noise into a non-orthogonal matrix.
    """
    if isinstance(sixd, np.ndarray):
        a, b = sixd[..., 0:3], sixd[..., 3:6]
        na = np.linalg.norm(a, axis=-1, keepdims=True)
        x = np.where(na > 1e-9, a / np.maximum(na, 1e-300), np.array([1.0, 0.0, 0.0]))
        r = b - np.sum(x * b, axis=-1, keepdims=True) * x
        nr = np.linalg.norm(r, axis=-1, keepdims=True)
        axis = np.eye(3)[np.argmin(np.abs(x), axis=-1)]
        fallback = axis - np.sum(x * axis, axis=-1, keepdims=True) * x
        bad = nr <= 1e-6 * np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-300)
        r = np.where(bad, fallback, r)
        y = r / np.linalg.norm(r, axis=-1, keepdims=True)
        z = np.cross(x, y)
        return np.stack([x, y, z], axis=-1)
    import torch

    a, b = sixd[..., 0:3], sixd[..., 3:6]
    na = a.norm(dim=-1, keepdim=True)
    x = torch.where(na > 1e-9, a / na.clamp_min(1e-30), a.new_tensor([1.0, 0.0, 0.0]))
    r = b - (x * b).sum(-1, keepdim=True) * x
    axis = torch.eye(3, dtype=a.dtype, device=a.device)[x.abs().argmin(-1)]
    fallback = axis - (x * axis).sum(-1, keepdim=True) * x
    bad = r.norm(dim=-1, keepdim=True) <= 1e-6 * b.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    y = torch.nn.functional.normalize(torch.where(bad, fallback, r), dim=-1)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def intrinsic_xyz_to_matrix(euler: np.ndarray) -> np.ndarray:
    """``R = Rx(a) @ Ry(b) @ Rz(c)``: pytorch3d's ``euler_angles_to_matrix(.., "XYZ")``, scipy's
    uppercase "XYZ". 3D Diffuser Actor turns CALVIN's Euler angles (and their differences) into
    rotations this way, not pybullet's way (``euler_to_matrix``); its checkpoints' 6D rotations live
    in this frame (nickgkan/3d_diffuser_actor, ``utils/utils_with_calvin.py:convert_rotation``)."""
    e = np.asarray(euler, dtype=np.float64)
    return Rotation.from_euler("XYZ", e.reshape(-1, 3)).as_matrix().reshape(e.shape[:-1] + (3, 3))


def matrix_to_intrinsic_xyz(matrix: np.ndarray) -> np.ndarray:
    """The inverse of ``intrinsic_xyz_to_matrix`` (the middle angle in [-pi/2, pi/2])."""
    m = np.asarray(matrix, dtype=np.float64)
    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_euler("XYZ").reshape(m.shape[:-2] + (3,))


def euler_to_6d(euler: np.ndarray) -> np.ndarray:
    return matrix_to_6d(euler_to_matrix(euler))


def sixd_to_euler(sixd: np.ndarray) -> np.ndarray:
    return matrix_to_euler(sixd_to_matrix(np.asarray(sixd, dtype=np.float64)))


def wrap_angle(a):
    """Angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rotation_angle_deg(m1: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotation matrices, degrees."""
    rel = np.swapaxes(m1, -1, -2) @ m2
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))
