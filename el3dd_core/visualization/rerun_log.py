"""Log an ``Episode`` to Rerun: cameras, the fused point cloud, the gripper, trajectories, state
scalars and, with a policy, every denoising step of the plan predicted at each frame.

Timelines: ``frame`` (the episode's frame index) and ``denoise_step`` (0 = pure noise, the last
= the plan). Scrubbing ``denoise_step`` at a fixed frame walks from noise to the plan.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from el3dd_core.data.transforms import lift_depth
from el3dd_core.visualization.sources import CAMERAS, Episode

ROBOT_NAMES = ["tcp_x", "tcp_y", "tcp_z", "tcp_ex", "tcp_ey", "tcp_ez", "gripper_width"] + \
              [f"joint_{i}" for i in range(1, 8)] + ["gripper_action"]
SCENE_NAMES = ["slider", "drawer", "button", "switch", "lightbulb", "led"] + \
              [f"{c}_block_{k}" for c in ("red", "blue", "pink") for k in ("x", "y", "z", "ex", "ey", "ez")]
OPEN_RGB, CLOSED_RGB = (40, 200, 80), (230, 60, 40)


@dataclass
class VisualizeConfig:
    """frames: (start, stop) half-open, None = all. point_stride: keep every n-th pixel per image
    axis for the point cloud (1 = full resolution; 4 keeps 1/16). predict_every: with a policy,
    predict at every n-th frame (each prediction logs all its denoising steps)."""

    frames: tuple[int, int] | None = None
    point_stride: int = 4
    predict_every: int = 1
    seed: int = 0

    def __post_init__(self):
        if self.point_stride < 1 or self.predict_every < 1:
            raise ValueError("point_stride and predict_every must be >= 1")


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D scene"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="world/cameras/static/image", name="static camera"),
                rrb.Spatial2DView(origin="world/cameras/gripper/image", name="gripper camera"),
                rrb.TextDocumentView(origin="instruction", name="instruction"),
            ),
            rrb.Vertical(rrb.TimeSeriesView(origin="robot", name="robot"), rrb.TimeSeriesView(origin="scene", name="scene")),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def _colors(g: np.ndarray) -> np.ndarray:
    return np.where(np.asarray(g)[:, None] > 0.5, np.array(OPEN_RGB), np.array(CLOSED_RGB)).astype(np.uint8)


def _strip(rr, xyz: np.ndarray, g: np.ndarray, radius: float = 0.003):
    segs = np.stack([xyz[:-1], xyz[1:]], axis=1) if len(xyz) > 1 else np.stack([xyz, xyz], axis=1)
    cols = _colors(g[:-1] if len(g) > 1 else g)
    return rr.LineStrips3D(segs, colors=cols, radii=radius)


def _observation(frame: dict, robot_obs: np.ndarray) -> dict:
    return {"rgb_obs": {f"rgb_{c}": frame[f"rgb_{c}"] for c in CAMERAS},
            "depth_obs": {f"depth_{c}": frame[f"depth_{c}"] for c in CAMERAS},
            "robot_obs": robot_obs,
            "cameras": {c: {"intrinsics": frame[f"K_{c}"], "T_world_cam": frame[f"T_{c}"]} for c in CAMERAS}}


def log_episode(rec, ep: Episode, cfg: VisualizeConfig, policy=None, on_frame=None) -> dict:
    """Log frames ``cfg.frames`` of ``ep`` into the recording stream ``rec``; -> counts."""
    import rerun as rr

    start, stop = cfg.frames or (0, ep.num_frames)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    points = predictions = 0
    last_instruction = None
    plans = dict(ep.plans)
    gen = torch.Generator().manual_seed(cfg.seed)
    for t in range(start, stop):
        rec.set_time("frame", sequence=t)
        rec.disable_timeline("denoise_step")
        f = ep.read_frame(t)
        clouds, colors = [], []
        for c in CAMERAS:
            rgb, depth, K, T = f[f"rgb_{c}"], np.asarray(f[f"depth_{c}"], dtype=np.float32), f[f"K_{c}"], f[f"T_{c}"]
            h, w = depth.shape
            rec.log(f"world/cameras/{c}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            rec.log(f"world/cameras/{c}/image", rr.Pinhole(image_from_camera=K, width=w, height=h,
                                                         camera_xyz=rr.ViewCoordinates.RUB, image_plane_distance=0.1))
            rec.log(f"world/cameras/{c}/image/rgb", rr.Image(rgb))
            rec.log(f"world/cameras/{c}/image/depth", rr.DepthImage(depth, meter=1.0))
            pts = lift_depth(torch.from_numpy(depth)[None], torch.from_numpy(np.asarray(K)).float()[None],
                             torch.from_numpy(np.asarray(T)).float()[None])[0]
            s = cfg.point_stride
            clouds.append(pts[:, ::s, ::s].reshape(3, -1).T.numpy())
            colors.append(np.asarray(rgb)[::s, ::s].reshape(-1, 3))
        cloud, col = np.concatenate(clouds), np.concatenate(colors)
        keep = np.isfinite(cloud).all(1) & (cloud[:, 2] > 0.2)  # drop the floor far below the table
        rec.log("world/points", rr.Points3D(cloud[keep], colors=col[keep], radii=0.002))
        points += int(keep.sum())
        robot = ep.robot_obs[t]
        from el3dd_core.geometry.rotations import euler_to_matrix

        R = euler_to_matrix(robot[3:6])
        rec.log("world/gripper", rr.Arrows3D(origins=np.repeat(robot[None, :3], 3, 0), vectors=R.T * 0.08,
                                             colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]))
        xyz, g = ep.trajectory_to_keypose(t)
        rec.log("world/ground_truth", _strip(rr, xyz, g))
        if ep.instructions[t] != last_instruction:
            last_instruction = ep.instructions[t]
            rec.log("instruction", rr.TextDocument(last_instruction))
        for name, v in zip(ROBOT_NAMES, robot):
            rec.log(f"robot/{name}", rr.Scalars(float(v)))
        for name, v in zip(SCENE_NAMES[:6], ep.scene_obs[t][:6]):
            rec.log(f"scene/{name}", rr.Scalars(float(v)))
        if t in plans:  # a plan an evaluated policy made at this frame
            p = plans[t]
            rec.log("world/executed_plan", _strip(rr, p[:, :3], (p[:, 3] > 0).astype(float), 0.004))
        if policy is not None and (t - start) % cfg.predict_every == 0:
            trace: dict = {}
            policy.predict(_observation(f, robot), ep.instructions[t], gen, trace=trace)
            rec.log("world/prediction/fps_tokens", rr.Points3D(trace["fps_xyz"], colors=(255, 200, 0), radii=0.004))
            for i, (pxyz, popen) in enumerate(trace["denoising"]):
                rec.set_time("denoise_step", sequence=i)
                rec.log("world/prediction/denoising", _strip(rr, pxyz, popen, 0.004))
            rec.disable_timeline("denoise_step")
            rec.log("world/prediction/plan", _strip(rr, pxyz, popen, 0.005))
            predictions += 1
        if on_frame is not None:
            on_frame(t)
    return {"frames": stop - start, "points": points, "predictions": predictions}


def visualize(ep: Episode, cfg: VisualizeConfig, save: str | Path | None = None,
              policy=None, on_frame=None) -> dict:
    """Write an .rrd (atomically), or stream to a spawned viewer when ``save`` is None; -> counts."""
    import rerun as rr

    from el3dd_core.io import atomic_path

    if cfg.frames is not None:
        a, b = cfg.frames
        if not (0 <= a < b <= ep.num_frames):
            raise ValueError(f"{ep.path}: frames {a}:{b} are outside the episode's 0:{ep.num_frames}")
    rec = rr.RecordingStream("el3dd", recording_id=f"{Path(ep.path).name}")
    stats: dict = {}
    if save is None:
        rec.spawn(default_blueprint=blueprint())
        return log_episode(rec, ep, cfg, policy, on_frame)
    with atomic_path(save, ".rrd") as tmp:
        rec.save(str(tmp), default_blueprint=blueprint())
        stats = log_episode(rec, ep, cfg, policy, on_frame)
        rec.flush()
        rec.disconnect()
    stats["bytes"] = os.path.getsize(save)
    stats["bytes_per_frame"] = stats["bytes"] / max(1, stats["frames"])
    return stats
