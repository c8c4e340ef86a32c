"""What turns a stored frame into a training sample's tensors, and the rescale augmentation.

Each function here is pure: tensors (or arrays) in, new tensors out; the dataset decides when each
runs. The order matters for bit-exactness with inference: every pixel is lifted, the points are
resized (nearest) to the dataset's ``resize`` and cropped, then both images and points are resized
to the policy's input side as ``DiffuserActor.prepare_inputs`` resizes a batch.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from el3dd_core.encoders.image import prepare_rgb


def lift_depth(depth: torch.Tensor, K: torch.Tensor, T_world_cam: torch.Tensor) -> torch.Tensor:
    """(B, H, W) metric depth -> (B, 3, H, W) world points; pybullet/CALVIN camera conventions."""
    b, h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij")
    fx, fy, cx, cy = K[:, 0, 0, None, None], K[:, 1, 1, None, None], K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    x = (u - cx) * depth / fx
    y = -(v - cy) * depth / fy
    cam = torch.stack([x, y, -depth, torch.ones_like(depth)], dim=1).reshape(b, 4, -1)
    return (T_world_cam.to(depth.dtype) @ cam)[:, :3].reshape(b, 3, h, w)


def camera_frame(rgb: np.ndarray | None, depth: np.ndarray, K: torch.Tensor, T_world_cam: torch.Tensor,
                 resize: int, crop: tuple[int, int]) -> tuple[torch.Tensor | None, torch.Tensor]:
    """One camera's stored frame -> (rgb (3, h, w) or None, world points (3, h, w)) at the crop.

    rgb: uint8 (H, W, 3), or None when the sample carries cached features instead. depth: (H, W)
    metric depth. K, T_world_cam: (1, 3, 3) and (1, 4, 4), the frame's intrinsics and camera pose."""
    lo, hi = crop
    rgb = None if rgb is None else prepare_rgb(rgb, resize, (lo, hi))
    depth = torch.from_numpy(depth.astype(np.float32))[None]
    pts = lift_depth(depth, K, T_world_cam)
    if pts.shape[-1] != resize:
        pts = F.interpolate(pts, size=(resize, resize), mode="nearest")
    return rgb, pts[0, :, lo:hi, lo:hi]


def to_model_size(rgb: torch.Tensor | None, pts: torch.Tensor, size: int | None):
    """Images (bilinear) and points (nearest) of shape (n, 3, h, w) at ``size`` (None: as they are),
    as ``DiffuserActor.prepare_inputs`` resizes a batch."""
    if size is None or pts.shape[-1] == size:
        return rgb, pts
    pts = F.interpolate(pts, size=(size, size), mode="nearest")
    if rgb is not None:
        rgb = F.interpolate(rgb, size=(size, size), mode="bilinear", align_corners=False)
    return rgb, pts


def rescale(rgb: torch.Tensor, pts: torch.Tensor, rng: np.random.Generator, scale_range: tuple[float, float]):
    """3DDA's augmentation: the same random rescale of RGB and points (n, 3, h, w), cropped or padded
    back to (h, w). The scale, then the crop's corner, are drawn from ``rng`` in that order.

    It writes new tensors, so the memory cache can hand over its kept frames without a copy."""
    _, _, h, w = rgb.shape
    s = rng.uniform(*scale_range)
    nh, nw = max(8, int(round(h * s))), max(8, int(round(w * s)))
    rgb = F.interpolate(rgb, size=(nh, nw), mode="bilinear", align_corners=False)
    pts = F.interpolate(pts, size=(nh, nw), mode="nearest")
    if s >= 1:
        y, x = int(rng.integers(nh - h + 1)), int(rng.integers(nw - w + 1))
        return rgb[..., y : y + h, x : x + w], pts[..., y : y + h, x : x + w]
    # Reflected, as 3DDA pads: zeros would put a wall of fake points at the world's origin.
    pad = (0, w - nw, 0, h - nh)
    return F.pad(rgb, pad, mode="reflect"), F.pad(pts, pad, mode="reflect")


def intrinsic_relative(traj: np.ndarray) -> np.ndarray:
    """(P, 9) relative targets (xyz, 6D of the wrapped Euler difference under pybullet's convention)
    -> the same difference turned into a rotation by 3DDA's Rx Ry Rz."""
    from el3dd_core.geometry.rotations import intrinsic_xyz_to_matrix, matrix_to_6d, matrix_to_euler, sixd_to_matrix

    delta = matrix_to_euler(sixd_to_matrix(traj[:, 3:]))
    return np.concatenate([traj[:, :3], matrix_to_6d(intrinsic_xyz_to_matrix(delta))], -1)
