"""Instruction sentences for the 34 tasks: training paraphrases and one held-out sentence each.

The held-out sentence is what evaluation gives the policy; ``collect`` never writes it into a
dataset, so an evaluated policy always hears an instruction it was not trained on.
"""

from __future__ import annotations

from el3dd_core.tasks.symbolic import TASK_NAMES

_BLOCK = {"red": "red", "blue": "blue", "pink": "pink"}


def _block_tasks() -> dict[str, tuple[list[str], str]]:
    out = {}
    for c in _BLOCK:
        out[f"rotate_{c}_block_right"] = (
            [f"rotate the {c} block to the right", f"turn the {c} block clockwise", f"twist the {c} block rightwards"],
            f"take the {c} block and rotate it to the right",
        )
        out[f"rotate_{c}_block_left"] = (
            [f"rotate the {c} block to the left", f"turn the {c} block counterclockwise", f"twist the {c} block leftwards"],
            f"take the {c} block and rotate it to the left",
        )
        out[f"push_{c}_block_right"] = (
            [f"push the {c} block to the right", f"slide the {c} block rightwards", f"shove the {c} block right"],
            f"go push the {c} block right",
        )
        out[f"push_{c}_block_left"] = (
            [f"push the {c} block to the left", f"slide the {c} block leftwards", f"shove the {c} block left"],
            f"go push the {c} block left",
        )
        out[f"lift_{c}_block_table"] = (
            [f"lift the {c} block from the table", f"pick up the {c} block on the table", f"grasp the {c} block and raise it off the table"],
            f"take the {c} block from the table",
        )
        out[f"lift_{c}_block_slider"] = (
            [f"lift the {c} block from the shelf", f"pick up the {c} block in the cabinet", f"grasp the {c} block behind the sliding door"],
            f"take the {c} block from the sliding cabinet",
        )
        out[f"lift_{c}_block_drawer"] = (
            [f"lift the {c} block from the drawer", f"pick up the {c} block in the drawer", f"grasp the {c} block lying in the drawer"],
            f"take the {c} block out of the drawer",
        )
    return out


_TASKS: dict[str, tuple[list[str], str]] = {
    **_block_tasks(),
    "move_slider_left": (["slide the door to the left", "move the sliding door left", "push the cabinet door to the left side"], "shift the sliding door to the left"),
    "move_slider_right": (["slide the door to the right", "move the sliding door right", "push the cabinet door to the right side"], "shift the sliding door to the right"),
    "open_drawer": (["open the drawer", "pull the drawer open", "pull out the drawer"], "grasp the handle and open the drawer"),
    "close_drawer": (["close the drawer", "push the drawer shut", "push in the drawer"], "grasp the handle and close the drawer"),
    "place_in_slider": (["put the block in the cabinet", "place the grasped block on the shelf", "store the block behind the sliding door"], "set the block down in the sliding cabinet"),
    "place_in_drawer": (["put the block in the drawer", "place the grasped block into the drawer", "drop the block in the drawer"], "set the block down inside the drawer"),
    "stack_block": (["stack the blocks", "put the block on top of the other block", "place the block onto another block"], "stack the block you hold on another one"),
    "unstack_block": (["unstack the blocks", "take the top block off the stack", "remove the block from the stack"], "take the stacked block off"),
    "turn_on_lightbulb": (["turn on the light bulb", "switch the yellow light on", "push the switch up to light the bulb"], "move the switch up to turn on the yellow lamp"),
    "turn_off_lightbulb": (["turn off the light bulb", "switch the yellow light off", "push the switch down to darken the bulb"], "move the switch down to turn off the yellow lamp"),
    "turn_on_led": (["turn on the green light", "press the button to switch the led on", "light up the green led"], "push the button to turn on the green lamp"),
    "turn_off_led": (["turn off the green light", "press the button to switch the led off", "darken the green led"], "push the button to turn off the green lamp"),
    "push_into_drawer": (["push the block into the drawer", "shove the block off the table into the drawer", "slide the block into the open drawer"], "sweep the block into the drawer"),
}
assert set(_TASKS) == set(TASK_NAMES)

TRAIN_INSTRUCTIONS: dict[str, list[str]] = {t: list(_TASKS[t][0]) for t in TASK_NAMES}
EVAL_INSTRUCTIONS: dict[str, str] = {t: _TASKS[t][1] for t in TASK_NAMES}
