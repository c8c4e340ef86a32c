"""Instruction sentences for the 34 tasks, in two sets.

``calvin`` (the default of ``evaluate`` and ``collect``): CALVIN's own annotations, shipped as package data
from mees/calvin (MIT; ``calvin_annotations/`` holds its LICENSE): ``new_playtable.yaml``, 389 training
sentences (7 to 20 per task), and ``new_playtable_validation.yaml``, the one sentence per task that CALVIN's
evaluation gives a policy. The two are disjoint.

``desk``: el3dd's own set, ten training paraphrases and one held-out sentence per task
(``TRAIN_INSTRUCTIONS``, ``EVAL_INSTRUCTIONS``). ``collect --instructions desk`` never writes a held-out
sentence into a dataset, and no desk paraphrase is one of CALVIN's validation sentences. 22 of the 34
held-out sentences differ from CALVIN's; one (``push_into_drawer``'s) is a CALVIN training sentence, so
``--instructions desk`` is a held-out test only for data collected with the desk set.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from el3dd_core.tasks.symbolic import TASK_NAMES

INSTRUCTION_SETS = ("calvin", "desk")
CALVIN_ANNOTATIONS = "calvin_annotations"  # package data beside this module
CALVIN_TRAINING_FILE = "new_playtable.yaml"
CALVIN_VALIDATION_FILE = "new_playtable_validation.yaml"

_BLOCK = {"red": "red", "blue": "blue", "pink": "pink"}


def _block_tasks() -> dict[str, tuple[list[str], str]]:
    out = {}
    for c in _BLOCK:
        out[f"rotate_{c}_block_right"] = (
            [f"rotate the {c} block to the right", f"turn the {c} block clockwise", f"twist the {c} block rightwards",
             f"rotate the {c} block clockwise", f"spin the {c} block to the right", f"give the {c} block a clockwise turn",
             f"grab the {c} block and turn it clockwise", f"turn the {c} block towards the right",
             f"pick up the {c} block and twist it to the right", f"rotate the {c} one rightwards"],
            f"take the {c} block and rotate it to the right",
        )
        out[f"rotate_{c}_block_left"] = (
            [f"rotate the {c} block to the left", f"turn the {c} block counterclockwise", f"twist the {c} block leftwards",
             f"rotate the {c} block anticlockwise", f"spin the {c} block to the left", f"give the {c} block a counterclockwise turn",
             f"grab the {c} block and turn it counterclockwise", f"turn the {c} block towards the left",
             f"pick up the {c} block and twist it to the left", f"rotate the {c} one leftwards"],
            f"take the {c} block and rotate it to the left",
        )
        out[f"push_{c}_block_right"] = (
            [f"push the {c} block to the right", f"slide the {c} block rightwards", f"shove the {c} block right",
             f"nudge the {c} block rightwards", f"push the {c} block towards the right side", f"slide the {c} block over to the right",
             f"give the {c} block a push to the right", f"move the {c} block right by pushing it",
             f"push the {c} one right", f"shift the {c} block to the right with a push"],
            f"go push the {c} block right",
        )
        out[f"push_{c}_block_left"] = (
            [f"push the {c} block to the left", f"slide the {c} block leftwards", f"shove the {c} block left",
             f"nudge the {c} block leftwards", f"push the {c} block towards the left side", f"slide the {c} block over to the left",
             f"give the {c} block a push to the left", f"move the {c} block left by pushing it",
             f"push the {c} one left", f"shift the {c} block to the left with a push"],
            f"go push the {c} block left",
        )
        out[f"lift_{c}_block_table"] = (
            [f"lift the {c} block from the table", f"pick up the {c} block on the table", f"grasp the {c} block and raise it off the table",
             f"raise the {c} block off the table", f"pick the {c} block up from the table", f"lift up the {c} block lying on the table",
             f"grab the {c} block on the table and lift it", f"hold the {c} block from the table up in the air",
             f"pick up the {c} block from the tabletop", f"lift the {c} block off the desk"],
            f"take the {c} block from the table",
        )
        out[f"lift_{c}_block_slider"] = (
            [f"lift the {c} block from the shelf", f"pick up the {c} block in the cabinet", f"grasp the {c} block behind the sliding door",
             f"lift up the {c} block inside the cabinet", f"pick the {c} block up from the shelf", f"lift the {c} block out of the cabinet",
             f"pick up the {c} block under the sliding door", f"raise the {c} block from the cupboard shelf",
             f"grab the {c} block that sits in the cabinet and lift it", f"get the {c} block off the shelf"],
            f"take the {c} block from the sliding cabinet",
        )
        out[f"lift_{c}_block_drawer"] = (
            [f"lift the {c} block from the drawer", f"pick up the {c} block in the drawer", f"grasp the {c} block lying in the drawer",
             f"lift up the {c} block inside the drawer", f"pick the {c} block up from the drawer", f"grab the {c} block in the drawer and lift it",
             f"get the {c} block from inside the drawer", f"lift the {c} block that lies in the drawer",
             f"pick up the {c} block from the open drawer", f"raise the {c} block from the drawer"],
            f"take the {c} block out of the drawer",
        )
    return out


_TASKS: dict[str, tuple[list[str], str]] = {
    **_block_tasks(),
    "move_slider_left": (["slide the door to the left", "move the sliding door left", "push the cabinet door to the left side",
                         "pull the sliding door to the left", "move the slider left", "slide the cabinet door left",
                         "drag the sliding door to the left side", "push the slider leftwards", "move the door of the cabinet to the left",
                         "slide the sliding door leftwards"], "shift the sliding door to the left"),
    "move_slider_right": (["slide the door to the right", "move the sliding door right", "push the cabinet door to the right side",
                          "pull the sliding door to the right", "move the slider right", "slide the cabinet door right",
                          "drag the sliding door to the right side", "push the slider rightwards", "move the door of the cabinet to the right",
                          "slide the sliding door rightwards"], "shift the sliding door to the right"),
    "open_drawer": (["open the drawer", "pull the drawer open", "pull out the drawer", "slide the drawer open", "open the desk drawer",
                    "tug the drawer open by its handle", "drag the drawer out", "open up the drawer", "pull on the drawer to open it",
                    "draw the drawer out"], "grasp the handle and open the drawer"),
    "close_drawer": (["close the drawer", "push the drawer shut", "push in the drawer", "slide the drawer closed", "close the desk drawer",
                     "shove the drawer closed by its handle", "shut the drawer", "push the drawer back in", "close up the drawer",
                     "slide the drawer shut"], "grasp the handle and close the drawer"),
    "place_in_slider": (["put the block in the cabinet", "place the grasped block on the shelf", "store the block behind the sliding door",
                        "put the block you hold onto the shelf", "place the block inside the cabinet", "drop the block on the cabinet shelf",
                        "put the held block in the cupboard", "place it in the cabinet", "leave the block on the shelf",
                        "move the block into the cabinet"], "set the block down in the sliding cabinet"),
    "place_in_drawer": (["put the block in the drawer", "place the grasped block into the drawer", "drop the block in the drawer",
                        "put the block you hold into the drawer", "place the block inside the drawer", "store the block in the drawer",
                        "put the held block in the open drawer", "place it in the drawer", "leave the block in the drawer",
                        "lower the block into the drawer"], "set the block down inside the drawer"),
    "stack_block": (["stack the blocks", "put the block on top of the other block", "place the block onto another block",
                    "build a stack with the blocks", "set the block onto the other one", "pile the block on another block",
                    "stack one block on the other", "place the block you are holding on top of a block", "make a tower of two blocks",
                    "put one block onto another"], "stack the block you hold on another one"),
    "unstack_block": (["unstack the blocks", "take the top block off the stack", "remove the block from the stack",
                      "lift the top block off the other one", "unstack the tower", "remove the top block", "pick the top block off the stack",
                      "separate the stacked blocks", "get the block off the stack", "break up the stack of blocks"], "take the stacked block off"),
    "turn_on_lightbulb": (["turn on the light bulb", "switch the yellow light on", "push the switch up to light the bulb",
                          "light the bulb", "flip the switch up", "turn the yellow light on", "slide the switch up",
                          "make the bulb light up", "switch on the light bulb", "raise the switch to turn the bulb on"], "move the switch up to turn on the yellow lamp"),
    "turn_off_lightbulb": (["turn off the light bulb", "switch the yellow light off", "push the switch down to darken the bulb",
                           "turn the bulb off", "flip the switch down", "turn the yellow light off", "slide the switch down",
                           "make the bulb go dark", "switch off the light bulb", "lower the switch to turn the bulb off"], "move the switch down to turn off the yellow lamp"),
    "turn_on_led": (["turn on the green light", "press the button to switch the led on", "light up the green led",
                    "press the button to light the led", "switch on the green led", "turn the led on", "hit the button to turn on the led",
                    "make the green light turn on", "click the button to turn on the led", "press the green light's button"], "push the button to turn on the green lamp"),
    "turn_off_led": (["turn off the green light", "press the button to switch the led off", "darken the green led",
                     "press the button to turn the led off", "switch off the green led", "turn the led off", "hit the button to turn off the led",
                     "make the green light go off", "click the button to turn off the led", "press the button to darken the green light"], "push the button to turn off the green lamp"),
    "push_into_drawer": (["push the block into the drawer", "shove the block off the table into the drawer", "slide the block into the open drawer",
                         "push the block off the table into the drawer", "slide the block over the edge into the drawer",
                         "nudge the block into the drawer", "shove the block into the open drawer", "push the block so it falls into the drawer",
                         "move the block into the drawer by pushing it", "slide the block into the drawer"], "sweep the block into the drawer"),
}
assert set(_TASKS) == set(TASK_NAMES)

TRAIN_INSTRUCTIONS: dict[str, list[str]] = {t: list(_TASKS[t][0]) for t in TASK_NAMES}
EVAL_INSTRUCTIONS: dict[str, str] = {t: _TASKS[t][1] for t in TASK_NAMES}


def check_instruction_set(name: str, flag: str = "--instructions") -> str:
    if name not in INSTRUCTION_SETS:
        raise ValueError(f"{flag} must be {' or '.join(INSTRUCTION_SETS)}, got {name!r}")
    return name


def _read_calvin_yaml(name: str) -> dict[str, list[str]]:
    import yaml

    text = resources.files("el3dd_core.tasks").joinpath(CALVIN_ANNOTATIONS, name).read_text(encoding="utf-8")
    data = yaml.safe_load(text)
    if not isinstance(data, dict) or set(data) != set(TASK_NAMES) or not all(
            isinstance(v, list) and v and all(isinstance(x, str) for x in v) for v in data.values()):
        raise ValueError(f"el3dd_core/tasks/{CALVIN_ANNOTATIONS}/{name}: not CALVIN's sentences for its 34 tasks")
    return {t: list(data[t]) for t in TASK_NAMES}


@cache
def _calvin() -> tuple[dict[str, list[str]], dict[str, str]]:
    train = _read_calvin_yaml(CALVIN_TRAINING_FILE)
    val = _read_calvin_yaml(CALVIN_VALIDATION_FILE)
    return train, {t: v[0] for t, v in val.items()}  # CALVIN's evaluation takes the first (and only) one


def training_sentences(instruction_set: str = "calvin") -> dict[str, list[str]]:
    """Task -> the sentences ``collect`` annotates with under ``instruction_set``."""
    check_instruction_set(instruction_set)
    src = _calvin()[0] if instruction_set == "calvin" else TRAIN_INSTRUCTIONS
    return {t: list(v) for t, v in src.items()}


def evaluation_sentences(instruction_set: str = "calvin") -> dict[str, str]:
    """Task -> the one sentence ``evaluate`` gives each subtask under ``instruction_set``: CALVIN's
    validation sentence (what CALVIN's evaluation gives), or el3dd's held-out desk sentence."""
    check_instruction_set(instruction_set)
    return dict(_calvin()[1] if instruction_set == "calvin" else EVAL_INSTRUCTIONS)


INSTRUCTION_SET_NAMES = {"calvin": "CALVIN's validation sentences", "desk": "el3dd's held-out desk sentences"}
