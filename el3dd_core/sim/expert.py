"""A scripted expert for the 34 CALVIN tasks, on the desk and on calvin_env.

The expert reads privileged state (block poses, joint values, link poses) from a *world*: the
desk's ``DeskEnv`` or calvin_env's ``CalvinWorld`` (``evaluation/calvin_world.py``), which offer the
same few reads (``robot_obs``, ``target_pos``/``target_euler``/``gripper_action``, ``snapshot``,
``joint_value``, ``link_pose``) and a ``geometry`` (``sim/expert_geometry.py``: where handles, the
button, the drawer and the shelf are). It drives the same ``step()`` a policy uses, with absolute TCP targets interpolated at <= 1.2 cm and <= 0.06 rad per 30 Hz step,
so every recorded motion is smooth and physically executed: grasps hold by finger friction,
doors and the drawer are moved by grasping their knobs, the button is pressed, the switch is
grasped and slid along its axis.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from el3dd_core.sim.expert_geometry import DESK, ExpertGeometry

MAX_STEP_POS = 0.012
MAX_STEP_ROT = 0.06
NEUTRAL_YAW = np.pi / 2
OPEN, CLOSE = 1.0, -1.0
# The link whose knob each knob task grasps.
KNOB_LINKS = {"open_drawer": "drawer_link", "close_drawer": "drawer_link", "move_slider_left": "slide_link",
              "move_slider_right": "slide_link", "turn_on_lightbulb": "switch_link", "turn_off_lightbulb": "switch_link"}


def down_quat(yaw: float) -> Rotation:
    """Hand pointing down (-z) with the fingers closing along (cos(yaw - pi/2), sin(yaw - pi/2))."""
    return Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)


def handle_quat(handle) -> Rotation:
    """The hand at a handle (``expert_geometry.Handle``): pointing down at its yaw, then tilted about x."""
    return Rotation.from_euler("x", handle.tilt) * down_quat(handle.yaw)


def grasp_yaw(block_yaw: float) -> float:
    """Hand yaw that closes the fingers across the block's short (local y) axis, nearest neutral."""
    candidates = [block_yaw + k * np.pi for k in range(-3, 4)]
    return min(candidates, key=lambda y: abs(y - NEUTRAL_YAW))


class ExpertGaveUp(RuntimeError):
    """The scene no longer allows the task as the chain planned it: a block the plan puts on the table has
    fallen to the floor, say. The task fails like any other; the chain's plan was symbolic, the world is not."""


class Expert:
    """``run(env, task)`` executes one task; ``actions(env, task)`` yields its absolute actions."""

    PUSH_TRAVEL = 0.13  # the hand's travel in a block push: the block moves 0.10-0.11 m, CALVIN's 0.10 asked

    def __init__(self, env, push_travel: float = PUSH_TRAVEL):
        """push_travel: how far the hand moves a pushed block's side (m). Why not fixed: at 0.13 the
        block stops 0-7 mm past the oracle's 0.10, so demonstrations that run past success
        (``collect --segment-end motion``) push farther, and the policy learns a margin."""
        self.env = env
        self.geo: ExpertGeometry = getattr(env, "geometry", DESK)
        self._gripper = OPEN
        self.push_travel = push_travel

    # --------------------------------------------------------------- primitives
    def _tcp(self) -> tuple[np.ndarray, Rotation]:
        obs = self.env.robot_obs()
        return obs[:3].copy(), Rotation.from_euler("xyz", obs[3:6])

    def move(self, pos, rot: Rotation, gripper: float | None = None, settle: int = 3) -> Iterator[tuple]:
        """Straight-line, constant-speed motion to (pos, rot), then a few settling steps."""
        g = self._gripper if gripper is None else gripper
        self._gripper = g
        start_pos = np.asarray(self.env.target_pos, dtype=float)
        start_rot = Rotation.from_euler("xyz", self.env.target_euler)
        pos = np.asarray(pos, dtype=float)
        angle = (rot * start_rot.inv()).magnitude()
        n = int(max(np.ceil(np.linalg.norm(pos - start_pos) / MAX_STEP_POS), np.ceil(angle / MAX_STEP_ROT), 1))
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([start_rot, rot]))
        for i in range(1, n + 1):
            t = i / n
            s = 0.5 - 0.5 * np.cos(np.pi * t)  # smooth start and stop
            yield (start_pos + s * (pos - start_pos), slerp([s])[0].as_euler("xyz"), (g,))
        for _ in range(settle):
            yield (pos, rot.as_euler("xyz"), (g,))

    def gripper(self, g: float, steps: int = 12) -> Iterator[tuple]:
        self._gripper = g
        pos = np.asarray(self.env.target_pos, dtype=float)
        euler = np.asarray(self.env.target_euler, dtype=float)
        for _ in range(steps):
            yield (pos, euler, (g,))

    # --------------------------------------------------------------- state
    def block(self, color: str) -> tuple[np.ndarray, float]:
        s = self.env.snapshot().blocks[color]
        m = Rotation.from_quat(s.quat_xyzw).as_matrix()
        return s.pos.copy(), float(np.arctan2(m[1, 0], m[0, 0]))  # yaw of the block's x axis

    def knob(self, link: str) -> np.ndarray:
        """World position of ``link``'s handle (its grasp point, ``geometry.handles``)."""
        pos, rot = self.env.link_pose(link)
        return np.asarray(pos) + np.asarray(rot) @ np.asarray(self.geo.handles[link].offset)

    # --------------------------------------------------------------- skills
    def pick(self, color: str, lift: float = 0.1) -> Iterator[tuple]:
        pos, yaw = self.block(color)
        shelf = pos[1] > self.geo.table_y_max
        rot = down_quat(grasp_yaw(yaw))
        if shelf and self.geo.shelf_grasp_tilt:  # lean the hand back, its top towards the robot, clear of what is above the shelf's back
            rot = Rotation.from_euler("x", self.geo.shelf_grasp_tilt) * rot
        grasp = pos + np.array([0.0, 0.0, self.geo.block_grasp_dz])
        lo, hi = self.geo.shelf_x
        if shelf and not lo <= grasp[0] <= hi:
            # A shelf block near a cabinet wall: the hand, 0.2 m long along the closing axis, would hit the
            # wall; tilt it about y so that its end by the wall rises, and lift the TCP so the other finger clears.
            side = 1.0 if grasp[0] > hi else -1.0
            rot = Rotation.from_euler("y", -side * self.WALL_TILT) * rot
            grasp[2] += 0.02 * np.sin(self.WALL_TILT)
        yield from self.move(grasp + [0, 0, 0.1], rot, OPEN)
        yield from self.move(grasp, rot)
        yield from self.gripper(CLOSE)
        yield from self.move(grasp + [0, 0, lift], rot, settle=6)

    WALL_TILT = np.deg2rad(20.0)

    def release_and_retreat(self, up: float = 0.1) -> Iterator[tuple]:
        yield from self.gripper(OPEN, steps=10)
        pos = np.asarray(self.env.target_pos) + [0, 0, up]
        yield from self.move(pos, Rotation.from_euler("xyz", self.env.target_euler))

    def place_at(self, spot: np.ndarray, drop: float = 0.008) -> Iterator[tuple]:
        rot = Rotation.from_euler("xyz", self.env.target_euler)
        here = np.asarray(self.env.target_pos, dtype=float)
        carry = max(self.geo.carry_z, spot[2] + 0.1)
        spot = np.array([spot[0], min(spot[1], self.geo.low_tcp_y_max), spot[2]])
        yield from self.move([here[0], here[1], carry], rot, settle=1)
        entry = self.geo.shelf_entry_y
        if entry is not None and spot[1] > self.geo.table_y_max:
            # The sliding door stands higher than the hand can carry a block under the cabinet's top:
            # pass in front of it, then go into the shelf's open half low, straight along y.
            yield from self.move([spot[0], min(here[1], entry), carry], rot)
            yield from self.move([spot[0], min(here[1], entry), spot[2] + 0.04], rot)
            yield from self.move([spot[0], spot[1], spot[2] + 0.04], rot)
        else:
            yield from self.move([spot[0], spot[1], carry], rot)
        yield from self.move(np.asarray(spot) + [0, 0, drop], rot, settle=4)
        yield from self.release_and_retreat()

    def slide_knob(self, link: str, delta: np.ndarray) -> Iterator[tuple]:
        knob, handle = self.knob(link), self.geo.handles[link]
        rot = handle_quat(handle)
        yield from self.move(knob + [0, 0, handle.approach], rot, OPEN)
        yield from self.move(knob + [0, 0, 0.002], rot)
        yield from self.gripper(CLOSE)
        yield from self.move(knob + delta, rot, settle=6)
        yield from self.gripper(OPEN, steps=8)
        yield from self.move(knob + delta + [0, 0, handle.approach], rot)

    def push(self, color: str, dx: float) -> Iterator[tuple]:
        pos, yaw = self.block(color)
        hx, hy, _ = self.geo.block_half_extents[color]
        reach = abs(hx * np.cos(yaw)) + abs(hy * np.sin(yaw))
        side = -np.sign(dx)
        rot = down_quat(NEUTRAL_YAW)  # the hand's long side along x: it stays clear of the door
        start = pos + [side * (reach + 0.025), 0.0, 0.0]
        start[2] = pos[2] + 0.002
        yield from self.move(start + [0, 0, 0.08], rot, CLOSE)
        yield from self.move(start, rot)
        yield from self.move(start + [dx, 0, 0], rot, settle=4)
        yield from self.move(start + [dx - side * 0.03, 0, 0.0], rot, settle=1)
        yield from self.move(start + [dx - side * 0.03, 0, 0.1], rot)

    def rotate(self, color: str, angle: float) -> Iterator[tuple]:
        yield from self.pick(color, lift=0.02)
        rot = Rotation.from_euler("z", angle) * Rotation.from_euler("xyz", self.env.target_euler)
        pos = np.asarray(self.env.target_pos)
        yield from self.move(pos, rot)
        yield from self.move(pos - [0, 0, 0.016], rot, settle=3)
        yield from self.release_and_retreat()

    def press_button(self) -> Iterator[tuple]:
        top = np.asarray(self.geo.button_top, dtype=float)
        rot = down_quat(NEUTRAL_YAW)
        yield from self.move(top + [0, 0, 0.08], rot, CLOSE)
        yield from self.move(top + [0, 0, -self.geo.button_press], rot, settle=6)
        yield from self.move(top + [0, 0, 0.08], rot)

    def toggle_switch(self, on: bool) -> Iterator[tuple]:
        axis = np.asarray(self.geo.switch_axis)
        travel = self.geo.switch_travel if on else -self.geo.switch_travel
        yield from self.slide_knob("switch_link", axis * travel)

    # --------------------------------------------------------------- tasks
    def held_block(self) -> str | None:
        snap = self.env.snapshot()
        for color, b in snap.blocks.items():
            if snap.robot_uid in {u for u, _ in b.contacts}:
                return color
        return None

    SAFE_Z = 0.56

    def leave_upwards(self) -> Iterator[tuple]:
        """Leave the previous task's end pose upwards to SAFE_Z first, when it is below it."""
        pos = np.asarray(self.env.target_pos, dtype=float)
        if pos[2] < self.SAFE_Z - 0.02:
            yield from self.move([pos[0], pos[1], self.SAFE_Z], Rotation.from_euler("xyz", self.env.target_euler), settle=1)

    def actions(self, task: str) -> Iterator[tuple]:
        env = self.env
        parts = task.split("_")
        yield from self.leave_upwards()
        if task.startswith("rotate_"):
            yield from self.rotate(parts[1], -np.pi / 2 if parts[-1] == "right" else np.pi / 2)
        elif task.startswith("push_into_drawer"):
            yield from self.push_into_drawer()
        elif task.startswith("push_"):
            yield from self.push(parts[1], self.push_travel if parts[-1] == "right" else -self.push_travel)
        elif task in ("move_slider_left", "move_slider_right"):
            d = self.geo.slider_travel
            yield from self.slide_knob("slide_link", np.array([-d if task.endswith("left") else d, 0, 0]))
        elif task in ("open_drawer", "close_drawer"):
            d = self.geo.drawer_travel
            yield from self.slide_knob("drawer_link", np.array([0, -d if task == "open_drawer" else d, 0]))
        elif task.startswith("lift_"):
            yield from self.pick(parts[1])
        elif task == "place_in_slider":
            yield from self.place_at(self._free_shelf_spot() + [0, 0, 0.004])
        elif task == "place_in_drawer":
            x, y, z = self.geo.drawer_floor
            spot = np.array([x, y - env.joint_value("drawer_link"), z])
            yield from self.place_at(spot)
        elif task == "stack_block":
            held = self.held_block()
            others = [c for c in ("red", "blue", "pink") if c != held and self._on_table(c)]
            if not others:
                raise ExpertGaveUp(f"stack_block: no block rests on the table besides the held {held}")
            pos, _ = self.block(others[0])
            yield from self.place_at(pos + [0, 0, 0.044])
        elif task == "unstack_block":
            top = self._top_block()
            yield from self.pick(top, lift=0.06)
            free = self._free_table_spot()
            yield from self.place_at(free + [0, 0, 0.004])
        elif task in ("turn_on_lightbulb", "turn_off_lightbulb"):
            yield from self.toggle_switch(task == "turn_on_lightbulb")
        elif task in ("turn_on_led", "turn_off_led"):
            yield from self.press_button()
        else:
            raise ValueError(f"unknown task {task!r}")

    def _on_table(self, color: str) -> bool:
        """Resting on the table top (by geometry: contacts may include the button or another block)."""
        b = self.env.snapshot().blocks[color]
        return abs(b.pos[2] - (self.geo.table_top_z + 0.02)) < 0.01 and b.pos[1] < self.geo.table_y_max

    def _top_block(self) -> str:
        snap = self.env.snapshot()
        uids = {b.uid for b in snap.blocks.values()}
        for color, b in snap.blocks.items():
            contacts = {u for u, _ in b.contacts}
            if contacts & uids and not (contacts - uids - {snap.robot_uid}):
                return color
        raise ExpertGaveUp("unstack_block: no stacked block to unstack")

    def _free_table_spot(self) -> np.ndarray:
        snap = self.env.snapshot()
        candidates = [np.array([x, y, self.geo.table_top_z + 0.02]) for x, y in self.geo.free_table_spots]
        occupied = [b.pos for b in snap.blocks.values()]
        return max(candidates, key=lambda p: min(np.linalg.norm(p[:2] - o[:2]) for o in occupied))

    def _free_shelf_spot(self) -> np.ndarray:
        """A spot on the open shelf half, clear of the door and as far as possible from other blocks."""
        geo = self.geo
        slider = self.env.joint_value("slide_link")
        door = geo.door_x(slider)
        left_open = slider < geo.slider_mid
        # The hand is 0.2 m long along the finger axis (x here): keep it 1 cm inside the cabinet walls.
        clear = geo.door_half_width + geo.door_clearance
        lo, hi = (geo.shelf_x[0], door - clear) if left_open else (door + clear, geo.shelf_x[1])
        spot = np.array(geo.shelf_spots[0] if left_open else geo.shelf_spots[1])
        snap = self.env.snapshot()
        held = self.held_block()
        others = [b.pos for c, b in snap.blocks.items() if c != held and b.pos[1] > geo.table_y_max + 0.01]
        candidates = [np.array([x, spot[1], spot[2]]) for x in np.linspace(lo, hi, 12)]
        clear = [p for p in candidates if all(abs(p[0] - o[0]) > 0.065 for o in others)]
        if not clear:
            return max(candidates, key=lambda p: min(abs(p[0] - o[0]) for o in others))
        return min(clear, key=lambda p: abs(p[0] - spot[0]))

    def push_into_drawer(self) -> Iterator[tuple]:
        on_table = [c for c in ("red", "blue", "pink") if self._on_table(c)]
        if not on_table:
            raise ExpertGaveUp("push_into_drawer: no block rests on the table")
        color = on_table[0]
        pos, _ = self.block(color)
        cx, half = self.geo.drawer_floor[0], self.geo.drawer_x_half
        target_x = np.clip(pos[0], cx - half, cx + half)
        rot = down_quat(NEUTRAL_YAW)  # fingers closing along x: broad side faces -y
        behind = np.array([pos[0], pos[1] + 0.05, pos[2] + 0.002])
        yield from self.move(behind + [0, 0, 0.08], rot, CLOSE)
        yield from self.move(behind, rot)
        if abs(target_x - pos[0]) > 0.01:  # first line the block up with the drawer
            yield from self.move(behind + [0, -0.04, 0], rot)
        end = np.array([target_x, self.geo.drawer_push_end_y, pos[2] + 0.002])
        yield from self.move(end, rot, settle=10)
        yield from self.move(end + [0, 0.03, 0.12], rot, settle=20)

    # --------------------------------------------------------------- deliberate misses
    def grasp_target(self, task: str) -> tuple[np.ndarray, Rotation, str] | None:
        """Where ``task``'s grasp closes (TCP position, hand orientation, "block" or "knob"); None without one."""
        parts = task.split("_")
        if task in KNOB_LINKS:
            link = KNOB_LINKS[task]
            return self.knob(link) + [0, 0, 0.002], handle_quat(self.geo.handles[link]), "knob"
        if task.startswith(("lift_", "rotate_")) or task == "unstack_block":
            pos, yaw = self.block(self._top_block() if task == "unstack_block" else parts[1])
            return pos + [0, 0, self.geo.block_grasp_dz], down_quat(grasp_yaw(yaw)), "block"
        return None

    def missed_grasp(self, task: str, offset: np.ndarray) -> Iterator[tuple]:
        """Go down ``offset`` (m, horizontal) beside ``task``'s grasp and close the gripper (on nothing or an edge).

        Why: a policy that misses a grasp by a few centimetres closes its gripper on nothing, and
        demonstrations that never miss never show what to do then. ``collect --recoveries`` records
        this miss outside any annotation and the recovery (:meth:`recover`) inside one, so a policy
        learns the correction and never the miss."""
        target = self.grasp_target(task)
        if target is None:
            raise ValueError(f"{task!r} has no grasp to miss")
        pos, rot, _ = target
        pos = pos + [offset[0], offset[1], 0.0]
        yield from self.leave_upwards()
        yield from self.move(pos + [0, 0, 0.08], rot, OPEN)
        yield from self.move(pos, rot)
        yield from self.gripper(CLOSE)

    def recover(self, task: str) -> Iterator[tuple]:
        """After a missed grasp: open the gripper, back off upwards, then do ``task`` as usual."""
        yield from self.gripper(OPEN, steps=10)
        pos = np.asarray(self.env.target_pos, dtype=float) + [0, 0, 0.06]
        yield from self.move(pos, Rotation.from_euler("xyz", self.env.target_euler), settle=1)
        yield from self.actions(task)

    def miss_offset(self, task: str, rng: np.random.Generator) -> np.ndarray | None:
        """A random horizontal miss of 2-5 cm for ``task``'s grasp, None when it has none. Beside a knob
        the miss never points into the furniture (+y), where the hand would hit the desk instead."""
        target = self.grasp_target(task)
        if target is None:
            return None
        r = rng.uniform(0.02, 0.05)
        a = rng.uniform(-np.pi, 0.0) if target[2] == "knob" else rng.uniform(-np.pi, np.pi)
        return np.array([r * np.cos(a), r * np.sin(a)])

    def run(self, task: str, max_steps: int = 360, render=()) -> tuple[bool, int]:
        """Execute ``task``; True when the oracle sees it done within ``max_steps``."""
        from el3dd_core.tasks.oracle import completed_tasks

        start = self.env.snapshot()
        steps = 0
        self._gripper = self.env.gripper_action
        for action in self.actions(task):
            _, _, _, info = self.env.step(action, render=render)
            steps += 1
            if task in completed_tasks(start, info["snapshot"], [task]):
                return True, steps
            if steps >= max_steps:
                break
        return False, steps
