"""The desk's geometry: every coordinate a reader needs to relate the desk to CALVIN scene D.

World frame as in CALVIN (x right, y away from the robot, z up; metres). The robot base pose,
table-top height, block spots and joint ranges are CALVIN scene D's; the furniture is rebuilt
from boxes, so its shapes differ from CALVIN's meshes while staying within a few centimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from el3dd_core.calvin_scene import SceneSpots

ROBOT_BASE_POS = (-0.34, -0.46, 0.24)
ROBOT_INITIAL_JOINTS = (-1.21779206, 1.03987646, 2.11978261, -2.34205014, -0.87015947, 1.64119353, 0.55344866)
TABLE_TOP_Z = 0.44

# Joint ranges (CALVIN scene D after its 0.8 global scaling).
SLIDER_RANGE = (0.0, 0.28)
DRAWER_RANGE = (0.0, 0.22)
BUTTON_RANGE = (0.0, 0.02)
SWITCH_RANGE = (0.0, 0.088)
SWITCH_AXIS = (0.0, 0.5, 0.8660254)  # up and away from the robot, as CALVIN's switch

# Block half extents (CALVIN's red "middle", blue "small", pink "big" blocks, scaled by 0.8).
BLOCK_HALF_EXTENTS = {
    "red": (0.028, 0.02, 0.02),
    "blue": (0.02, 0.02, 0.02),
    "pink": (0.04, 0.02, 0.02),
}
BLOCK_MASS = 0.1

# Where the symbolic state puts things (used by the initial-state mapping, as in CALVIN).
DESK_SPOTS = SceneSpots(
    neutral_robot_obs=(
        0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
        -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0,
    ),
    block_table=((0.05, -0.12, TABLE_TOP_Z + 0.02), (0.23, -0.12, TABLE_TOP_Z + 0.02)),
    block_slider_left=(-0.2408, 0.0924, TABLE_TOP_Z + 0.02),
    block_slider_right=(0.0703, 0.0924, TABLE_TOP_Z + 0.02),
)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre and half extents, in its link frame."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    rgba: tuple[float, float, float, float] = (0.55, 0.42, 0.3, 1.0)
    collide: bool = True


WOOD = (0.6, 0.45, 0.3, 1.0)
DARK = (0.35, 0.25, 0.18, 1.0)
GREY = (0.5, 0.5, 0.55, 1.0)

# Base link of the table body (world frame; the table body sits at the origin).
TABLE_BASE = [
    Box((0.01, -0.115, TABLE_TOP_Z - 0.02), (0.49, 0.145, 0.02), WOOD),  # table top, front part
    Box((-0.45, -0.1, 0.2), (0.02, 0.15, 0.2), DARK),  # left leg panel
    Box((0.47, -0.1, 0.2), (0.02, 0.15, 0.2), DARK),  # right leg panel
    Box((0.18, 0.02, 0.34), (0.17, 0.01, 0.06), DARK),  # drawer housing back
    Box((-0.43, 0.12, 0.6), (0.01, 0.09, 0.16), DARK),  # cabinet left wall
    Box((0.25, 0.12, 0.6), (0.01, 0.09, 0.16), DARK),  # cabinet right wall
    Box((-0.09, 0.205, 0.6), (0.35, 0.01, 0.16), DARK),  # cabinet back wall
    Box((-0.09, 0.18, 0.77), (0.35, 0.035, 0.01), WOOD),  # cabinet top ledge (open above the shelf front)
    Box((0.34, 0.05, 0.53), (0.08, 0.01, 0.09), DARK),  # switch panel
    Box((0.37, 0.1, TABLE_TOP_Z - 0.02), (0.10, 0.06, 0.02), WOOD),  # table top under the switch
    Box((-0.34, -0.46, 0.12), (0.1, 0.1, 0.12), GREY, False),  # robot pedestal (visual only)
]
# The shelf the sliding door covers (CALVIN's "plank_link"); top at table height.
SHELF = [Box((-0.09, 0.115, TABLE_TOP_Z - 0.01), (0.34, 0.085, 0.01), WOOD)]
# Sliding door: joint 0 -> covers the right half; joint 0.28 -> covers the left half.
DOOR_ORIGIN = (0.07, 0.015, 0.525)
DOOR = [
    Box((0.0, 0.0, 0.0), (0.165, 0.008, 0.075), (0.75, 0.6, 0.45, 1.0)),
    Box((0.0, -0.028, 0.0), (0.015, 0.02, 0.015), GREY),  # knob
]
# Drawer under the table top, opening towards the robot (-y).
DRAWER_ORIGIN = (0.18, -0.11, 0.0)
DRAWER = [
    Box((0.0, 0.0, 0.29), (0.15, 0.13, 0.01), WOOD),  # bottom, top surface at z = 0.30
    Box((-0.145, 0.0, 0.34), (0.005, 0.13, 0.04), WOOD),  # left side
    Box((0.145, 0.0, 0.34), (0.005, 0.13, 0.04), WOOD),  # right side
    Box((0.0, 0.125, 0.34), (0.15, 0.005, 0.04), WOOD),  # back
    Box((0.0, -0.135, 0.35), (0.16, 0.005, 0.05), (0.75, 0.6, 0.45, 1.0)),  # front panel
    Box((0.0, -0.19, 0.35), (0.015, 0.015, 0.015), GREY),  # knob
    Box((0.0, -0.155, 0.35), (0.006, 0.02, 0.006), GREY),  # knob stem
]
BUTTON_ORIGIN = (-0.12, -0.12, TABLE_TOP_Z)
BUTTON = [Box((0.0, 0.0, 0.015), (0.025, 0.025, 0.015), (0.9, 0.9, 0.9, 1.0))]
BUTTON_BASE = Box((-0.12, -0.12, TABLE_TOP_Z + 0.002), (0.035, 0.035, 0.002), GREY, False)
SWITCH_ORIGIN = (0.30, -0.05, 0.47)
SWITCH = [
    Box((0.0, 0.0, 0.0), (0.015, 0.015, 0.015), (0.9, 0.9, 0.9, 1.0)),
    Box((0.0, 0.05, 0.0), (0.006, 0.035, 0.006), GREY, False),  # stem into the panel
]
LED_POS = (-0.12, 0.16, 0.80)
LIGHTBULB_POS = (0.36, 0.05, 0.64)
LED_RGBA = {0: (0.1, 0.25, 0.1, 1.0), 1: (0.0, 1.0, 0.0, 1.0)}
LIGHTBULB_RGBA = {0: (0.3, 0.3, 0.2, 1.0), 1: (1.0, 1.0, 0.0, 1.0)}

BLOCK_RGBA = {"red": (0.85, 0.1, 0.1, 1.0), "blue": (0.15, 0.3, 0.9, 1.0), "pink": (0.95, 0.45, 0.75, 1.0)}


def door_x(slider_value: float) -> float:
    """World x of the door's centre for a slider joint value (the joint moves the door to -x)."""
    return DOOR_ORIGIN[0] - slider_value


def shelf_half_x(which: str) -> tuple[float, float]:
    """x-range of a shelf half: 'slider_left' or 'slider_right'."""
    return (-0.43, -0.085) if which == "slider_left" else (-0.085, 0.25)


def in_box(p: np.ndarray, lo, hi) -> bool:
    return bool(np.all(p >= np.asarray(lo)) and np.all(p <= np.asarray(hi)))
