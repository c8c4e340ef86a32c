"""3DDA's training targets: keyposes and the resampled trajectory from one keypose to the next.

Keyposes (3DDA's heuristic for CALVIN): local maxima of the end-effector acceleration that lie in
the top 20 %, at least 5 frames apart; every gripper open/close change and the frame before it;
and the last frame. Two rules pick the acceleration peaks (``keypose_rule``, ``KEYPOSE_RULES``):
"3dda" is 3D Diffuser Actor's ``keypoint_discovery`` exactly (nickgkan/3d_diffuser_actor,
``utils/utils_with_calvin.py``: in time order, each peak at least 5 frames after the last one kept),
"largest-peaks" is el3dd's earlier reading of it (largest first, each at least 5 frames from every
one kept). ``start="gap"`` also keeps the acceleration peaks at least 5 frames from the segment's
first frame; ``start="3dda"`` (the default) does not, as 3DDA does not.

The trajectory from a frame to the next keypose is resampled to ``num_poses`` points, the first of
which (the current pose) is dropped: a cubic spline for xyz, and for rotation and gripper the
choices of ``ROTATION_INTERPOLATIONS`` ("slerp", or 3DDA's "euler-spline") and
``GRIPPER_INTERPOLATIONS`` ("step", or 3DDA's "linear").
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from el3dd_core.geometry.rotations import (euler_to_6d, euler_to_matrix, matrix_to_6d, matrix_to_euler, sixd_to_matrix,
                                           wrap_angle)


KEYPOSE_STARTS = ("3dda", "gap")
KEYPOSE_RULES = ("largest-peaks", "3dda")
GRIPPER_INTERPOLATIONS = ("step", "linear")
ROTATION_INTERPOLATIONS = ("slerp", "euler-spline")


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
             start: str = "3dda", rule: str = "largest-peaks") -> np.ndarray:
    """Sorted keypose frame indices of one segment (T frames). Never includes frame 0 unless T == 1.

    ``rule`` picks the acceleration keyposes (``KEYPOSE_RULES``); both then add every gripper change
    (the first frame of the new state), the frame before it (unless that is frame 0) and the last frame.

    "3dda": 3D Diffuser Actor's ``keypoint_discovery`` (nickgkan/3d_diffuser_actor,
    ``utils/utils_with_calvin.py``, with ``get_eef_velocity_from_trajectories``), computed the same
    way. The acceleration of frame t is ``|v[t+1] - v[t]|`` with ``v[t] = p[t] - p[t-1]``, ``v[0] = 0``
    and the last velocity repeated, so frame 0 gets ``|p[1] - p[0]|`` and the last frame 0. Peaks are
    the frames strictly above both neighbours (``argrelextrema(A, np.greater)``: never the first or
    last frame) at or above ``sort(A)[::-1][int(T * top_fraction)]`` (the threshold is taken over all
    T values, ends included). They are then walked in time order: the first is kept, and each later
    one if it is at least ``min_gap`` frames after the last one kept. (3DDA fails on a segment with
    no such peak; here it just has no acceleration keypose.)

    "largest-peaks": el3dd's earlier reading of that rule, kept because the desk recipe and its
    measurements were made with it. The acceleration is ``|p[t+1] - 2 p[t] + p[t-1]|`` with 0 at
    both ends; peaks are above the previous frame and at least the next; the threshold is the
    ``1 - top_fraction`` quantile (interpolated) of the interior frames; the peaks are taken largest
    first, each kept if it is at least ``min_gap`` frames from *every* peak kept so far (before or
    after it). The two rules differ when peaks closer than ``min_gap`` cluster: 3DDA keeps the
    earliest of a run and measures the gap from the last one kept (so a chain of peaks 3 frames
    apart keeps every other one), el3dd keeps the largest of each cluster.

    ``start``: "gap" counts frame 0 as a chosen keypose for the ``min_gap`` rule, "3dda" does not
    (as 3DDA does not, under either rule). Why the option: a segment that starts from rest (every
    desk segment: a subtask begins where the last one settled) has its largest acceleration where
    the arm sets off, one or two frames in. Without the gap that frame is the first keypose, so
    the sample observed at frame 0 (the state a policy is queried in at the start of every subtask)
    is trained to move to the commanded pose one or two steps on. On the 200-episode desk set, 307
    of 862 segments had their first keypose at frame 1 and 208 at frame 2 ("largest-peaks").
    "gap" made desk policies' first plans as long as the expert's first move, but not their closed
    loop better (docs/benchmarks.md, 'Desk quality'), so "3dda" stays the default. Gripper changes are
    keyposes at any frame: they are events.
    """
    if start not in KEYPOSE_STARTS:
        raise ValueError(f"keypose start must be one of {', '.join(KEYPOSE_STARTS)}, got {start!r}")
    if rule not in KEYPOSE_RULES:
        raise ValueError(f"keypose rule must be one of {', '.join(KEYPOSE_RULES)}, got {rule!r}")
    pos = np.asarray(tcp_pos, dtype=np.float64)
    n = len(pos)
    if n < 2:
        return np.array([n - 1], dtype=np.int64)
    out: set[int] = {n - 1}
    if rule == "3dda":
        out.update(_peaks_in_time_order(pos, top_fraction, min_gap, start))
    elif n >= 3:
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


def _peaks_in_time_order(pos: np.ndarray, top_fraction: float, min_gap: int, start: str) -> list[int]:
    """The acceleration keyposes of ``keyposes(rule="3dda")`` (see there), for T >= 2 frames."""
    n = len(pos)
    vel = np.zeros((n + 1, pos.shape[1]))
    vel[1:n] = pos[1:] - pos[:-1]  # differences of differences, in 3DDA's order of operations
    vel[n] = vel[n - 1]
    acc = np.linalg.norm(vel[1:] - vel[:-1], axis=-1)
    threshold = np.sort(acc)[::-1][min(int(n * top_fraction), n - 1)]
    last = 0 if start == "gap" else None
    chosen: list[int] = []
    for t in range(1, n - 1):
        if acc[t] > acc[t - 1] and acc[t] > acc[t + 1] and acc[t] >= threshold and (last is None or t - last >= min_gap):
            chosen.append(t)
            last = t
    return chosen


def resample(tcp_pos: np.ndarray, tcp_euler: np.ndarray, gripper_open: np.ndarray, start: int, end: int,
             num_poses: int = 20, gripper: str = "step", rotation: str = "slerp") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses from frame ``start`` to ``end`` (inclusive) resampled to ``num_poses``, first dropped.

    The ``num_poses`` points are evenly spaced in time from ``start`` to ``end``; the first is the
    current pose and is dropped (as 3DDA's ``main_trajectory.py`` drops ``trajectory[:, 1:]``; its
    CALVIN script resamples to ``interpolation_length`` 20). xyz: a cubic spline through the frames
    (scipy's ``CubicSpline``, not-a-knot; a line for two frames), as 3DDA's ``TrajectoryInterpolator``
    (nickgkan/3d_diffuser_actor, ``datasets/utils.py``).

    ``rotation`` (``ROTATION_INTERPOLATIONS``): "slerp" (el3dd's choice: the shortest rotation between
    neighbouring frames, at constant speed) or "euler-spline" (3DDA: the same cubic spline as xyz,
    through each Euler angle separately, on the angles as recorded: nothing is unwrapped, so a
    segment whose angle crosses +-pi, as CALVIN's roll does with the gripper pointing down, is
    splined through the 2 pi jump, the long way round: on desk data about a fifth of the intervals
    have a point more than 10 degrees from slerp's). Both pass through every frame's rotation.
    The rotations are returned as matrices; ``relative_targets``' wrapped Euler differences of them
    equal 3DDA's (``to_relative_action`` on the splined angles) while the pitch stays within +-pi/2.

    ``gripper`` (``GRIPPER_INTERPOLATIONS``): "step" (el3dd's choice: each point takes the state of
    the first frame at or after it, so the targets stay 0/1 and the change lands on the frame it was
    recorded at) or "linear" (3DDA: ``interp1d`` of the 0/1 states, so a point between a change's
    two frames has a fractional target, which 3DDA trains with binary cross-entropy on logits).

    Returns absolute (xyz (P, 3), rotation matrices (P, 3, 3), open (P,) float32) with P = num_poses - 1.
    """
    if not 0 <= start < end < len(tcp_pos):
        raise ValueError(f"bad trajectory range {start}..{end} for {len(tcp_pos)} frames")
    if gripper not in GRIPPER_INTERPOLATIONS:
        raise ValueError(f"gripper interpolation must be one of {', '.join(GRIPPER_INTERPOLATIONS)}, got {gripper!r}")
    if rotation not in ROTATION_INTERPOLATIONS:
        raise ValueError(f"rotation interpolation must be one of {', '.join(ROTATION_INTERPOLATIONS)}, got {rotation!r}")
    t = np.arange(start, end + 1, dtype=np.float64)
    query = np.linspace(start, end, num_poses)[1:]
    pos = np.asarray(tcp_pos[start : end + 1], dtype=np.float64)
    xyz = CubicSpline(t, pos, axis=0)(query) if len(t) >= 3 else pos[0] + (pos[-1] - pos[0]) * ((query - start) / (end - start))[:, None]
    euler = np.asarray(tcp_euler[start : end + 1], dtype=np.float64)
    if rotation == "slerp":
        mats = Slerp(t, Rotation.from_euler("xyz", euler))(query).as_matrix()
    else:
        mats = Rotation.from_euler("xyz", CubicSpline(t, euler, axis=0)(query)).as_matrix()
    g = np.asarray(gripper_open[start : end + 1]).astype(np.float32)
    if gripper == "step":
        opens = g[np.clip(np.ceil(query - start - 1e-9).astype(int), 0, len(g) - 1)]
    else:
        opens = np.interp(query, t, g).astype(np.float32)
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
                   source: str = "states", rotation_target: str = "relative", gripper_interpolation: str = "step",
                   rotation_interpolation: str = "slerp") -> dict[str, np.ndarray]:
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
    ``open`` (P,) gripper open 1 / closed 0 (fractional between a change's two frames with
    ``gripper_interpolation="linear"``); ``abs_xyz`` (P, 3). ``gripper_interpolation`` and
    ``rotation_interpolation``: how ``resample`` fills the points between frames (see there).
    """
    from el3dd_core.geometry.rotations import matrix_to_euler

    if source not in TARGET_SOURCES:
        raise ValueError(f"target source must be one of {', '.join(TARGET_SOURCES)}, got {source!r}")
    pos, eul = robot_obs[:, :3], robot_obs[:, 3:6]
    if source == "actions":
        if actions is None:
            raise ValueError("action targets need the segment's actions")
        xyz, mats, opens = resample(actions[:, :3], actions[:, 3:6], actions[:, 6] > 0, start, end, num_poses,
                                    gripper_interpolation, rotation_interpolation)
    else:
        xyz, mats, opens = resample(pos, eul, robot_obs[:, 14] > 0, start, end, num_poses,
                                    gripper_interpolation, rotation_interpolation)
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
