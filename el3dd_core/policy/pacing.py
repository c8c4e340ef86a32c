"""How many of a plan's poses to execute, one per env step: the plan pace (``--plan-pace``)."""

from __future__ import annotations

import numpy as np


RAD_PER_METRE = 0.06 / 0.012  # the desk expert's top speeds: 0.06 rad and 0.012 m per step


def paced_indices(tcp: np.ndarray, xyz: np.ndarray, euler: np.ndarray, pace: float | None) -> list[int]:
    """Which of a plan's P poses to execute, one per env step (``--plan-pace``).

    None: all of them (3DDA). A pace in metres per step: as many evenly spaced poses, the last always
    among them, as the plan's path needs at that speed (and at ``RAD_PER_METRE`` times it in rotation).
    Why: a plan is P poses whether it spans 20 cm or 2 mm, so one pose per step spends P steps on a
    plan to a keypose the demonstrations reached in one or two; on the desk, policies ran out of the
    step budget creeping (docs/benchmarks.md, "Desk quality").
    """
    n = len(xyz)
    if pace is None or n == 0:
        return list(range(n))
    from scipy.spatial.transform import Rotation

    pos = np.concatenate([tcp[None, :3], xyz], 0)
    length = float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())
    rots = Rotation.from_euler("xyz", np.concatenate([tcp[None, 3:6], euler], 0))
    angle = float((rots[1:] * rots[:-1].inv()).magnitude().sum())
    k = int(min(n, max(1, np.ceil(length / pace), np.ceil(angle / (pace * RAD_PER_METRE)))))
    return [int(round(i)) - 1 for i in np.linspace(n / k, n, k)]


def check_plan_pace(pace: float | str | None) -> float | str | None:
    """``pace`` if it is "policy" (the policy's own), None (every pose) or a positive distance per step."""
    if pace == "policy" or pace is None or (not isinstance(pace, str) and pace > 0):
        return pace
    raise ValueError(f"plan_pace must be 'policy', None or a positive distance per step in metres, got {pace!r}")


def parse_plan_pace(text: str) -> float | str | None:
    """``--plan-pace``'s text: "policy" (the policy's own pace), "none" (every pose, one per step) or
    metres per step. A ValueError names what was given."""
    if text in ("policy", "none"):
        return None if text == "none" else text
    try:
        pace = float(text)
    except ValueError:
        pace = float("nan")
    if not pace > 0:
        raise ValueError(f"--plan-pace must be 'policy', 'none' or a positive distance per step in metres, got {text!r}")
    return pace
