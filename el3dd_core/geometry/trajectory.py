"""3DDA's training targets: keyposes and the resampled trajectory from one keypose to the next.

Keyposes (3DDA's heuristic for CALVIN): local maxima of the end-effector acceleration that lie in
the top 20 %, at least 5 frames apart; every gripper open/close change and the frame before it;
and the last frame. ``start="gap"`` also keeps the acceleration peaks at least 5 frames from the
segment's first frame; ``start="3dda"`` (the default) is 3DDA's rule, which does not. The
trajectory from a frame to the next keypose is resampled (cubic spline for xyz, slerp for
rotation, step for the gripper) to ``num_poses`` points, the first of which (the current pose)
is dropped.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from el3dd_core.geometry.rotations import (euler_to_6d, euler_to_matrix, matrix_to_6d, matrix_to_euler, sixd_to_matrix,
                                           wrap_angle)


KEYPOSE_STARTS = ("3dda", "gap")


FINGER_WIDTH_MAX = 0.08  # the Franka hand's full opening (m): robot_obs[6] is in [0, 0.08]


def gripper_state(robot_obs: np.ndarray) -> np.ndarray:
    """(15,) CALVIN robot_obs -> (11,) float32: the TCP's world xyz, its 6D rotation, the open state
    (1 when the commanded gripper action ``robot_obs[14]`` is open) and the finger width over
    ``FINGER_WIDTH_MAX``. Policies read the first 10 (``proprio`` "pose") or all 11 ("pose-width");
    one function so that training samples and closed-loop observations cannot drift apart."""
    robot_obs = np.asarray(robot_obs, dtype=np.float64)
    return np.concatenate([robot_obs[:3], euler_to_6d(robot_obs[3:6]), [float(robot_obs[14] > 0)],
                           [robot_obs[6] / FINGER_WIDTH_MAX]]).astype(np.float32)


def keyposes(tcp_pos: np.ndarray, gripper_open: np.ndarray, top_fraction: float = 0.2, min_gap: int = 5,
             start: str = "3dda") -> np.ndarray:
    """Sorted keypose frame indices of one segment (T frames). Never includes frame 0 unless T == 1.

    ``start``: "gap" counts frame 0 as a chosen keypose for the ``min_gap`` rule, "3dda" does not.
    Why the option: a segment that starts from rest (every desk segment: a subtask begins where the
    last one settled) has its largest acceleration where the arm sets off, one or two frames in.
    Under 3DDA's rule that frame is the first keypose, so the sample observed at frame 0 (the state
    a policy is queried in at the start of every subtask) is trained to move to the commanded pose
    one or two steps on. On the 200-episode desk set, 307 of 862 segments had their first keypose
    at frame 1 and 208 at frame 2. "gap" made desk policies' first plans as long as the expert's
    first move, but not their closed loop better (docs/desk-quality-log.md, session 12),
    so 3DDA's rule stays the default. Gripper changes are keyposes at any frame: they are events.
    """
    if start not in KEYPOSE_STARTS:
        raise ValueError(f"keypose start must be one of {', '.join(KEYPOSE_STARTS)}, got {start!r}")
    pos = np.asarray(tcp_pos, dtype=np.float64)
    n = len(pos)
    if n < 2:
        return np.array([n - 1], dtype=np.int64)
    out: set[int] = {n - 1}
    if n >= 3:
        acc = np.zeros(n)
        acc[1:-1] = np.linalg.norm(pos[2:] - 2 * pos[1:-1] + pos[:-2], axis=-1)
        threshold = np.quantile(acc[1:-1], 1.0 - top_fraction)
        peaks = [t for t in range(1, n - 1) if acc[t] > acc[t - 1] and acc[t] >= acc[t + 1] and acc[t] >= threshold]
        chosen: list[int] = [0] if start == "gap" else []
        for t in sorted(peaks, key=lambda t: -acc[t]):
            if all(abs(t - c) >= min_gap for c in chosen):
                chosen.append(t)
        out.update(chosen)
    g = np.asarray(gripper_open).astype(bool)
    for t in np.nonzero(g[1:] != g[:-1])[0] + 1:
        out.add(int(t))
        if t - 1 > 0:
            out.add(int(t - 1))
    out.discard(0)
    return np.array(sorted(out), dtype=np.int64)


def resample(tcp_pos: np.ndarray, tcp_euler: np.ndarray, gripper_open: np.ndarray, start: int, end: int,
             num_poses: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses from frame ``start`` to ``end`` (inclusive) resampled to ``num_poses``, first dropped.

    Returns absolute (xyz (P, 3), rotation matrices (P, 3, 3), open (P,)) with P = num_poses - 1.
    """
    if not 0 <= start < end < len(tcp_pos):
        raise ValueError(f"bad trajectory range {start}..{end} for {len(tcp_pos)} frames")
    t = np.arange(start, end + 1, dtype=np.float64)
    query = np.linspace(start, end, num_poses)[1:]
    pos = np.asarray(tcp_pos[start : end + 1], dtype=np.float64)
    xyz = CubicSpline(t, pos, axis=0)(query) if len(t) >= 3 else pos[0] + (pos[-1] - pos[0]) * ((query - start) / (end - start))[:, None]
    rots = Rotation.from_euler("xyz", np.asarray(tcp_euler[start : end + 1], dtype=np.float64))
    mats = Slerp(t, rots)(query).as_matrix()
    g = np.asarray(gripper_open[start : end + 1]).astype(np.float32)
    opens = g[np.clip(np.ceil(query - start - 1e-9).astype(int), 0, len(g) - 1)]
    return xyz, mats, opens


def relative_targets(xyz: np.ndarray, tcp_euler_traj: np.ndarray, current_pos: np.ndarray, current_euler: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3DDA's relative targets: xyz minus the current gripper; rotation = wrapped Euler difference -> 6D."""
    rel_xyz = xyz - np.asarray(current_pos)[None]
    rel_euler = wrap_angle(np.asarray(tcp_euler_traj) - np.asarray(current_euler)[None])
    return rel_xyz, matrix_to_6d(euler_to_matrix(rel_euler))


ROTATION_TARGETS = ("relative", "world", "yaw-relative")


def rotations_from_relative(rot_6d: np.ndarray, current_euler: np.ndarray, rotation_target: str) -> np.ndarray:
    """``relative_targets``' rotations (6D of the wrapped Euler deltas, what preprocess stores) -> the same
    poses' rotations in ``rotation_target``'s frame, 6D. ``rot_6d`` (..., P, 6) with ``current_euler``
    (..., 3): the gripper's Euler angles at each sample's observed frame.

    "world": each pose's own orientation. "yaw-relative": the pose's world roll and pitch with its yaw
    relative to the hand's; CALVIN's Euler angles are extrinsic xyz (R = Rz(yaw) Ry(pitch) Rx(roll)), so
    this is the world rotation turned back about the world's z by the hand's current yaw. Why: world
    targets keep the hand level (no tilt carried from one subtask into the next) but most of their
    variance is the desk's yaw (std 0.47 rad over the desk set, against 0.01 for pitch), which relative
    targets do not have."""
    if rotation_target not in ROTATION_TARGETS:
        raise ValueError(f"rotation target must be one of {', '.join(ROTATION_TARGETS)}, got {rotation_target!r}")
    rot_6d = np.asarray(rot_6d, dtype=np.float64)
    if rotation_target == "relative":
        return rot_6d
    rel = matrix_to_euler(sixd_to_matrix(rot_6d))
    world = wrap_angle(rel + np.asarray(current_euler, dtype=np.float64)[..., None, :])
    euler = world if rotation_target == "world" else np.concatenate([world[..., :2], rel[..., 2:]], -1)
    return matrix_to_6d(euler_to_matrix(euler))


def rotations_to_world(rot_6d: np.ndarray, current_euler: np.ndarray) -> np.ndarray:
    """``rotations_from_relative`` into the world frame."""
    return rotations_from_relative(rot_6d, current_euler, "world")


def plan_euler(rot_6d: np.ndarray, current_euler: np.ndarray, rotation_target: str) -> np.ndarray:
    """A predicted plan's rotations (P, 6) -> world Euler angles (P, 3), for any ``rotation_target``."""
    if rotation_target not in ROTATION_TARGETS:
        raise ValueError(f"rotation target must be one of {', '.join(ROTATION_TARGETS)}, got {rotation_target!r}")
    euler = matrix_to_euler(sixd_to_matrix(np.asarray(rot_6d, dtype=np.float64)))
    current = np.asarray(current_euler, dtype=np.float64)
    if rotation_target == "relative":  # 3DDA: Euler deltas added back
        euler = euler + current
    elif rotation_target == "yaw-relative":  # the yaw delta added back; roll and pitch are the world's
        euler = np.concatenate([euler[..., :2], euler[..., 2:] + current[..., 2:]], -1)
    return wrap_angle(euler)


TARGET_SOURCES = ("actions", "states")


def sample_targets(robot_obs: np.ndarray, start: int, end: int, num_poses: int = 20, actions: np.ndarray | None = None,
                   source: str = "states", rotation_target: str = "relative") -> dict[str, np.ndarray]:
    """The training target of the sample observed at ``start``: the resampled trajectory to ``end``.

    ``source`` is what is resampled: ``"states"`` (3DDA: the observed TCP poses of ``robot_obs`` and
    its last gripper action, index 14) or ``"actions"`` (the commanded absolute poses and gripper of
    CALVIN's ``actions``, frames ``start..end``). Why both: a policy's poses are executed as
    absolute *commands*, and the arm lags its commands; a segment ends the step before its task is
    solved, so the observed states stop short of success. On the desk, replaying perfect
    state targets solves 7 of 40 subtasks, action targets 37 (docs/benchmarks.md, "perfect-plan replay").

    ``trajectory`` (P, 9) = xyz relative to the gripper's *observed* pose at ``start`` + 6D
    rotation, relative (``relative_targets``), the world's (``rotation_target="world"``) or the world's
    roll and pitch with a relative yaw ("yaw-relative", ``rotations_from_relative``);
    ``open`` (P,) gripper open 1 / closed 0; ``abs_xyz`` (P, 3).
    """
    from el3dd_core.geometry.rotations import matrix_to_euler

    if source not in TARGET_SOURCES:
        raise ValueError(f"target source must be one of {', '.join(TARGET_SOURCES)}, got {source!r}")
    pos, eul = robot_obs[:, :3], robot_obs[:, 3:6]
    if source == "actions":
        if actions is None:
            raise ValueError("action targets need the segment's actions")
        xyz, mats, opens = resample(actions[:, :3], actions[:, 3:6], actions[:, 6] > 0, start, end, num_poses)
    else:
        xyz, mats, opens = resample(pos, eul, robot_obs[:, 14] > 0, start, end, num_poses)
    if rotation_target not in ROTATION_TARGETS:
        raise ValueError(f"rotation target must be one of {', '.join(ROTATION_TARGETS)}, got {rotation_target!r}")
    world_euler = matrix_to_euler(mats)
    rel_xyz, rel_rot = relative_targets(xyz, world_euler, pos[start], eul[start])
    if rotation_target == "world":
        rel_rot = matrix_to_6d(mats)
    elif rotation_target == "yaw-relative":
        yaw = wrap_angle(world_euler[:, 2:] - eul[start, 2])
        rel_rot = matrix_to_6d(euler_to_matrix(np.concatenate([world_euler[:, :2], yaw], -1)))
    return {"trajectory": np.concatenate([rel_xyz, rel_rot], axis=-1), "open": opens, "abs_xyz": xyz}


def sample_intervals(keys: np.ndarray) -> list[tuple[int, int]]:
    """(observed frame, next keypose) pairs of a segment: frame 0 and every keypose but the last."""
    starts = np.concatenate([[0], np.asarray(keys)[:-1]])
    return [(int(s), int(e)) for s, e in zip(starts, keys) if e > s]
