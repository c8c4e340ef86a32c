"""CALVIN's task oracle (calvin_env's ``Tasks`` with the 34-task table) over ``Snapshot`` pairs.

Each check compares the snapshot at subtask start with the snapshot now, with CALVIN's
thresholds (mees/calvin: calvin_env's ``envs/tasks.py`` and ``conf/tasks/new_playtable_tasks.yaml``).
Contacts are (uid, link) pairs of the other body.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from el3dd_core.tasks.state import Snapshot
from el3dd_core.tasks.symbolic import TASK_NAMES

COLORS = ("red", "blue", "pink")


def _uids(contacts: set) -> set:
    return {uid for uid, _ in contacts}


def rotated(s: Snapshot, e: Snapshot, color: str, z_deg: float) -> bool:
    a, b = s.blocks[color], e.blocks[color]
    x, y, z = (Rotation.from_quat(b.quat_xyzw) * Rotation.from_quat(a.quat_xyzw).inv()).as_euler("xyz", degrees=True)
    if np.linalg.norm(b.pos - a.pos) > 0.1:
        return False
    if not (_uids(b.contacts) - {s.robot_uid}):
        return False
    if abs(x) >= 30 or abs(y) >= 30:
        return False
    return z_deg < z < 180 if z_deg > 0 else -180 < z < z_deg


def pushed(s: Snapshot, e: Snapshot, color: str, dx: float) -> bool:
    a, b = s.blocks[color], e.blocks[color]
    start = {c for c in a.contacts if c[0] != s.robot_uid}
    end = {c for c in b.contacts if c[0] != s.robot_uid}
    if not (start and end and start <= end):
        return False
    diff = b.pos[0] - a.pos[0]
    return diff > dx if dx > 0 else diff < dx


def lifted(s: Snapshot, e: Snapshot, color: str, dz: float, link: str) -> bool:
    a, b = s.blocks[color], e.blocks[color]
    end_uids = _uids(b.contacts)
    on_surface = (s.table_uid, s.table_links[link]) in a.contacts
    return b.pos[2] - a.pos[2] > dz and s.robot_uid in end_uids and len(end_uids) == 1 and on_surface


def placed(s: Snapshot, e: Snapshot, link: str) -> bool:
    held = _uids(s.robot_contacts)
    if len(held) != 1:
        return False
    uid = next(iter(held))
    if uid in _uids(e.robot_contacts):
        return False
    names = [n for n, b in s.blocks.items() if b.uid == uid]
    if len(names) != 1:
        return False
    start_uids = _uids(s.blocks[names[0]].contacts)
    return (
        s.robot_uid in start_uids
        and len(start_uids) == 1
        and (s.table_uid, s.table_links[link]) in e.blocks[names[0]].contacts
    )


def stacked(s: Snapshot, e: Snapshot, max_vel: float = 1.0) -> bool:
    block_uids = {b.uid for b in s.blocks.values()}
    for name in s.blocks:
        start, end = _uids(s.blocks[name].contacts), _uids(e.blocks[name].contacts)
        if not (block_uids & start) and (block_uids & end) and not (end - block_uids):
            b = e.blocks[name]
            if np.all(np.abs(b.lin_vel) < max_vel) and np.all(np.abs(b.ang_vel) < max_vel):
                return True
    return False


def unstacked(s: Snapshot, e: Snapshot, max_vel: float = 1.0) -> bool:
    block_uids = {b.uid for b in s.blocks.values()}
    for name in s.blocks:
        start, end = _uids(s.blocks[name].contacts), _uids(e.blocks[name].contacts)
        if (block_uids & start) and not (start - block_uids) and not (block_uids & end):
            b = s.blocks[name]
            if np.all(np.abs(b.lin_vel) < max_vel) and np.all(np.abs(b.ang_vel) < max_vel):
                return True
    return False


def pushed_into_drawer(s: Snapshot, e: Snapshot) -> bool:
    src = (s.table_uid, s.table_links["base_link"])
    dst = (s.table_uid, s.table_links["drawer_link"])
    for color in COLORS:
        a, b = s.blocks[color].contacts, e.blocks[color].contacts
        if s.robot_uid not in _uids(a | b) and len(a) == 1 and src in a and dst in b:
            return True
    return False


def joint_moved(s: Snapshot, e: Snapshot, joint: str, threshold: float) -> bool:
    d = e.joints[joint] - s.joints[joint]
    return 0 < threshold < d or 0 > threshold > d


def light_toggled(s: Snapshot, e: Snapshot, light: str, before: int, after: int) -> bool:
    return s.lights[light] == before and e.lights[light] == after


def _checks() -> dict:
    checks = {}
    for c in COLORS:
        checks[f"rotate_{c}_block_right"] = lambda s, e, c=c: rotated(s, e, c, -60)
        checks[f"rotate_{c}_block_left"] = lambda s, e, c=c: rotated(s, e, c, 60)
        checks[f"push_{c}_block_right"] = lambda s, e, c=c: pushed(s, e, c, 0.1)
        checks[f"push_{c}_block_left"] = lambda s, e, c=c: pushed(s, e, c, -0.1)
        checks[f"lift_{c}_block_table"] = lambda s, e, c=c: lifted(s, e, c, 0.05, "base_link")
        checks[f"lift_{c}_block_slider"] = lambda s, e, c=c: lifted(s, e, c, 0.03, "plank_link")
        checks[f"lift_{c}_block_drawer"] = lambda s, e, c=c: lifted(s, e, c, 0.05, "drawer_link")
    checks["move_slider_left"] = lambda s, e: joint_moved(s, e, "slider", 0.15)
    checks["move_slider_right"] = lambda s, e: joint_moved(s, e, "slider", -0.15)
    checks["open_drawer"] = lambda s, e: joint_moved(s, e, "drawer", 0.12)
    checks["close_drawer"] = lambda s, e: joint_moved(s, e, "drawer", -0.12)
    checks["place_in_slider"] = lambda s, e: placed(s, e, "plank_link")
    checks["place_in_drawer"] = lambda s, e: placed(s, e, "drawer_link")
    checks["stack_block"] = stacked
    checks["unstack_block"] = unstacked
    checks["turn_on_lightbulb"] = lambda s, e: light_toggled(s, e, "lightbulb", 0, 1)
    checks["turn_off_lightbulb"] = lambda s, e: light_toggled(s, e, "lightbulb", 1, 0)
    checks["turn_on_led"] = lambda s, e: light_toggled(s, e, "led", 0, 1)
    checks["turn_off_led"] = lambda s, e: light_toggled(s, e, "led", 1, 0)
    checks["push_into_drawer"] = pushed_into_drawer
    assert set(checks) == set(TASK_NAMES)
    return checks


TASK_CHECKS = _checks()


def completed_tasks(start: Snapshot, end: Snapshot, tasks=None) -> set[str]:
    """The tasks (of ``tasks``, default all 34) that the change start -> end accomplishes."""
    names = TASK_NAMES if tasks is None else tasks
    unknown = [t for t in names if t not in TASK_CHECKS]
    if unknown:
        raise ValueError(f"unknown task name(s): {', '.join(unknown)}")
    return {t for t in names if TASK_CHECKS[t](start, end)}
