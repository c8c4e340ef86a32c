"""Perfect-plan replay: can a policy that predicts the training targets exactly solve the task?

For each keypose interval of a preprocessed segment, the target trajectory (recomputed from the
segment's states or actions, ``sample_targets``) is executed the way ``PolicyAgent`` executes a
plan: relative poses added back onto a gripper pose, one absolute pose per env step, all of them,
then the next interval. The oracle then says whether the segment's task was solved.

This is the ceiling of any policy trained on these targets, so it is the first thing to check
about a dataset. On the desk it exposed that state targets stop short of success (7 of 40
subtasks solved) where action targets do not (37 of 40); docs/benchmarks.md, "perfect-plan replay".
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from el3dd_core.geometry.rotations import matrix_to_euler, sixd_to_matrix
from el3dd_core.geometry.trajectory import TARGET_SOURCES, sample_intervals, sample_targets

ANCHORS = ("recorded", "actual")


def replay_segment(env, path: str | Path, source: str | None = None, anchor: str = "recorded",
                   num_poses: int = 20, shortfall: float = 0.0) -> dict:
    """-> {"task", "success", "steps"} of one segment (an h5 file written by ``el3dd preprocess``).

    ``source``: "states" or "actions"; None = what the dataset's own targets were made from.
    The points between frames are filled in as the dataset's own targets were (its
    ``gripper_interpolation`` and ``rotation_interpolation``, ``resample``); a fractional gripper
    target is executed as open above 0.5.

    ``anchor``: which gripper pose the relative targets are added to: "recorded" (the pose the
    demonstration had at the observed frame: the targets replayed as absolute poses) or "actual"
    (where the arm is now, as a policy does; errors then add up over the intervals, which a policy
    that sees the scene can correct and a blind replay cannot).

    ``shortfall`` (m): every interval's plan stops this far short of its keypose, its poses pulled
    towards the interval's start in proportion (the hand stays where an interval shorter than that
    starts). Why: a policy's keyposes are a centimetre or two off, and a task whose demonstrations end
    exactly at the oracle's threshold fails when they fall short; this measures how much a dataset forgives.
    """
    if shortfall < 0:
        raise ValueError(f"shortfall must be >= 0 m, got {shortfall}")
    if source is not None and source not in TARGET_SOURCES:
        raise ValueError(f"source must be one of {', '.join(TARGET_SOURCES)}, got {source!r}")
    if anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {', '.join(ANCHORS)}, got {anchor!r}")
    with h5py.File(path, "r") as h:
        if source is None:  # datasets from before the choice existed have state targets
            source = str(h["targets"].attrs.get("source", "states")) if "targets" in h else "states"
        attrs = h["targets"].attrs if "targets" in h else {}
        interpolation = {k: str(attrs.get(k, before)) for k, before in
                         (("gripper_interpolation", "step"), ("rotation_interpolation", "slerp"))}
        task = str(h.attrs["task"])
        robot, scene, actions = h["robot_obs"][:], h["scene_obs"][:], h["actions"][:]
        keys = h["keyposes"][:]
    env.reset(robot[0], scene[0])
    start = env.task_state()
    done, steps = False, 0
    for s, e in sample_intervals(keys):
        tg = sample_targets(robot, s, e, num_poses, actions, source, **interpolation)
        base = robot[s] if anchor == "recorded" else np.asarray(env.observe(())["robot_obs"])
        xyz = tg["trajectory"][:, :3] + base[:3]
        if shortfall > 0:
            reach = float(np.linalg.norm(xyz[-1] - base[:3]))
            xyz = base[:3] + (xyz - base[:3]) * max(0.0, 1.0 - shortfall / reach) if reach > 0 else xyz
        rel = matrix_to_euler(sixd_to_matrix(tg["trajectory"][:, 3:].astype(np.float64)))
        euler = (rel + base[3:6] + np.pi) % (2 * np.pi) - np.pi
        for i in range(len(xyz)):
            env.step((xyz[i], euler[i], (1.0 if tg["open"][i] > 0.5 else -1.0,)))
            steps += 1
            done = done or env.completed(start, task)
    return {"task": task, "success": bool(done), "steps": steps}
