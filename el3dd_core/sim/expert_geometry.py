"""Where the scripted expert's skills go in one scene: the desk's numbers, and the slots calvin_env fills.

The expert (``sim/expert.py``) is one script for every scene; what differs between the desk and
CALVIN's own table is here: the handles it grasps (in their links' frames, so they move with the
drawer, the door and the switch), the button's top, how far each joint must travel, the drawer's floor,
the shelf behind the sliding door, and how the hand meets a block (calvin_env's fingers reach 1.9 cm
below the TCP, the desk's less). ``DESK`` is read off the desk's boxes (``sim/layout.py``); calvin_env's
is measured from its meshes when its world is built (``evaluation/calvin_world.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from el3dd_core.sim import layout as L


@dataclass(frozen=True)
class Handle:
    """A grasp on a moving part. offset: the TCP's grasp point in the link's frame (m). yaw: the hand's
    yaw there (``expert.down_quat``: pi/2 closes the fingers along x, 0 along y). tilt: then a turn about
    world x (rad; > 0 raises the hand's far, +y end, clear of furniture behind). approach: how far above
    the grasp the hand comes down from (m)."""

    offset: tuple[float, float, float]
    yaw: float = np.pi / 2
    tilt: float = 0.0
    approach: float = 0.08


@dataclass(frozen=True)
class ExpertGeometry:
    """One scene's geometry as the expert uses it (world frame: x right, y away from the robot, z up; m).

    handles: "drawer_link", "slide_link", "switch_link" -> their ``Handle``.
    slider_travel / drawer_travel: how far the hand moves the door and the drawer (past their oracle's
        0.15 and 0.12 m, within the joint's range). slider_mid: below this slider value the door covers
        the right half of the shelf, so blocks go on the left.
    switch_axis / switch_travel: the switch's sliding direction (unit, up and away) and the hand's travel.
    button_top: the button's top, unpressed. button_press: how far below it the hand goes.
    table_top_z: the table's surface. table_y_max: blocks with y below this rest on the front table
        (the shelf is behind). block_half_extents: colour -> (x, y, z) half sizes.
    block_grasp_dz: the TCP's height above a block's centre at a grasp.
    carry_z: the TCP height a held block travels at (clears the sliding door).
    drawer_floor: (x, y, z) of the drawer's inside centre when closed (y moves with the drawer).
    drawer_x_half: the drawer's usable half width in x (push_into_drawer lines a block up within it).
    drawer_push_end_y: where push_into_drawer's hand stops (the block is over the drawer by then).
    shelf_spots: (left, right) shelf spots; shelf_x: the TCP x range on the shelf where the hand clears the
        cabinet's walls (blocks are placed within it; one picked outside it is grasped with a tilted hand);
    low_tcp_y_max: the farthest y the TCP may place a block at on the shelf (the hand reaches
        4.5 cm behind it, and a cabinet beam may be there); shelf_grasp_tilt: a shelf block is grasped with
        the hand leant back by this angle about x (rad), its top towards the robot, for the same beam;
    door_x_at_zero / door_half_width: the door's centre x at slider 0 (it moves to -x) and its half width;
        door_clearance: how far from the door's edge a placed block's TCP stays (the hand reaches ~0.1 m
        along its closing axis). shelf_entry_y: None, a held block is carried to the shelf over the door;
        else the y the hand passes the door at, before going into the shelf's open half low (calvin_env's
        door is taller than the space under its cabinet's top).
    free_table_spots: where unstack may put the top block (the one farthest from the others is used).
    """

    handles: dict = field(default_factory=dict)
    slider_travel: float = L.SLIDER_RANGE[1] + 0.01
    slider_mid: float = L.SLIDER_RANGE[1] / 2
    drawer_travel: float = L.DRAWER_RANGE[1] + 0.005
    switch_axis: tuple[float, float, float] = L.SWITCH_AXIS
    switch_travel: float = L.SWITCH_RANGE[1] + 0.01
    button_top: tuple[float, float, float] = (L.BUTTON_ORIGIN[0], L.BUTTON_ORIGIN[1], L.BUTTON_ORIGIN[2] + 0.03)
    button_press: float = 0.012
    table_top_z: float = L.TABLE_TOP_Z
    table_y_max: float = 0.02
    block_half_extents: dict = field(default_factory=lambda: dict(L.BLOCK_HALF_EXTENTS))
    block_grasp_dz: float = 0.004
    carry_z: float = 0.66
    drawer_floor: tuple[float, float, float] = (L.DRAWER_ORIGIN[0], L.DRAWER_ORIGIN[1] - 0.06, 0.30 + 0.024)
    drawer_x_half: float = 0.08
    drawer_push_end_y: float = -0.30
    shelf_spots: tuple = (L.DESK_SPOTS.block_slider_left, L.DESK_SPOTS.block_slider_right)
    low_tcp_y_max: float = float("inf")
    shelf_grasp_tilt: float = 0.0
    shelf_entry_y: float | None = None
    door_clearance: float = 0.05
    shelf_x: tuple[float, float] = (-0.32, 0.14)
    door_x_at_zero: float = L.DOOR_ORIGIN[0]
    door_half_width: float = L.DOOR[0].half[0]
    free_table_spots: tuple = tuple((x, y) for x in (0.05, 0.14, 0.23, 0.32, -0.02) for y in (-0.12, -0.06, -0.18))

    def door_x(self, slider_value: float) -> float:
        """The door's centre x at a slider joint value."""
        return self.door_x_at_zero - slider_value


DESK = ExpertGeometry(handles={
    "drawer_link": Handle(L.DRAWER[5].center),
    "slide_link": Handle(L.DOOR[1].center),
    "switch_link": Handle(L.SWITCH[0].center),
})
