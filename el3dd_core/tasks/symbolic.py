"""CALVIN's symbolic task model, the evaluation-chain generator and the initial-state mapping.

Everything here must reproduce CALVIN bit for bit (the conformance files in
``shared/reference/`` are the test), so the order of dicts and the way numpy's global RNG is
driven follow CALVIN's evaluation code exactly. The task *names and order* are the order of
CALVIN's task table: ``np.random.choice`` over that list is what the chains depend on.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass
from itertools import product
from typing import Iterator

import numpy as np

from el3dd_core.calvin_scene import CALVIN_SPOTS, SceneSpots

BLOCKS = ("red_block", "blue_block", "pink_block")
COLORS = ("red", "blue", "pink")

# Task name -> category; a chain uses five distinct categories. Order matters (see module doc).
TASK_CATEGORIES: dict[str, int] = {}
for _c in COLORS:
    TASK_CATEGORIES[f"rotate_{_c}_block_right"] = 1
    TASK_CATEGORIES[f"rotate_{_c}_block_left"] = 1
for _c in COLORS:
    TASK_CATEGORIES[f"push_{_c}_block_right"] = 1
    TASK_CATEGORIES[f"push_{_c}_block_left"] = 1
TASK_CATEGORIES.update({"move_slider_left": 2, "move_slider_right": 2, "open_drawer": 3, "close_drawer": 3})
for _c in COLORS:
    TASK_CATEGORIES[f"lift_{_c}_block_table"] = 4
    TASK_CATEGORIES[f"lift_{_c}_block_slider"] = 5
    TASK_CATEGORIES[f"lift_{_c}_block_drawer"] = 6
TASK_CATEGORIES.update(
    {
        "place_in_slider": 7,
        "place_in_drawer": 7,
        "turn_on_lightbulb": 8,
        "turn_off_lightbulb": 8,
        "turn_on_led": 8,
        "turn_off_led": 8,
        "push_into_drawer": 9,
        "stack_block": 10,
        "unstack_block": 11,
    }
)


@dataclass(frozen=True)
class Rule:
    """One condition -> effect pair. A condition value that is a tuple means "any of these"."""

    condition: dict
    effect: dict


def _table_rule(block: str) -> list[Rule]:
    return [Rule({block: "table", "grasped": 0}, {block: "table"})]


def _build_rules() -> dict[str, list[Rule]]:
    rules: dict[str, list[Rule]] = {}
    for c in COLORS:
        rules[f"rotate_{c}_block_right"] = _table_rule(f"{c}_block")
        rules[f"rotate_{c}_block_left"] = _table_rule(f"{c}_block")
    for c in COLORS:
        rules[f"push_{c}_block_right"] = _table_rule(f"{c}_block")
        rules[f"push_{c}_block_left"] = _table_rule(f"{c}_block")
    rules["move_slider_left"] = [Rule({"slider": "right", "grasped": 0}, {"slider": "left"})]
    rules["move_slider_right"] = [Rule({"slider": "left", "grasped": 0}, {"slider": "right"})]
    rules["open_drawer"] = [Rule({"drawer": "closed", "grasped": 0}, {"drawer": "open"})]
    rules["close_drawer"] = [Rule({"drawer": "open", "grasped": 0}, {"drawer": "closed"})]
    for c in COLORS:
        b = f"{c}_block"
        held = {b: "grasped", "grasped": 1}
        rules[f"lift_{c}_block_table"] = [Rule({b: "table", "grasped": 0}, held)]
        rules[f"lift_{c}_block_slider"] = [
            Rule({b: "slider_left", "slider": "right", "grasped": 0}, held),
            Rule({b: "slider_right", "slider": "left", "grasped": 0}, held),
        ]
        rules[f"lift_{c}_block_drawer"] = [Rule({b: "drawer", "drawer": "open", "grasped": 0}, held)]
    rules["place_in_slider"] = [
        Rule({b: "grasped", "slider": side, "grasped": 1}, {b: f"slider_{side}", "grasped": 0})
        for b in BLOCKS
        for side in ("right", "left")
    ]
    rules["place_in_drawer"] = [
        Rule({b: "grasped", "drawer": "open", "grasped": 1}, {b: "drawer", "grasped": 0}) for b in BLOCKS
    ]
    pairs = [(t, u) for t in BLOCKS for u in BLOCKS if t != u]
    rules["stack_block"] = [
        Rule({t: "grasped", u: "table", "grasped": 1}, {t: "stacked_top", u: "stacked_bottom", "grasped": 0})
        for t, u in pairs
    ]
    rules["unstack_block"] = [
        Rule({t: "stacked_top", u: "stacked_bottom", "grasped": 0}, {t: "table", u: "table"}) for t, u in pairs
    ]
    rules["turn_on_lightbulb"] = [Rule({"lightbulb": 0, "grasped": 0}, {"lightbulb": 1})]
    rules["turn_off_lightbulb"] = [Rule({"lightbulb": 1, "grasped": 0}, {"lightbulb": 0})]
    rules["turn_on_led"] = [Rule({"led": 0, "grasped": 0}, {"led": 1})]
    rules["turn_off_led"] = [Rule({"led": 1, "grasped": 0}, {"led": 0})]
    sliders = ("slider_right", "slider_left")
    rules["push_into_drawer"] = [
        Rule(
            {b: "table", **{o: sliders for o in BLOCKS if o != b}, "drawer": "open", "grasped": 0},
            {b: "drawer", "grasped": 0},
        )
        for b in BLOCKS
    ]
    assert set(rules) == set(TASK_CATEGORIES)
    return rules


TASK_RULES: dict[str, list[Rule]] = _build_rules()
# The sampling order of the chain generator: CALVIN's rule table order, which differs from the
# category table's order (stack/unstack come before the lights there).
TASK_NAMES: tuple[str, ...] = tuple(TASK_RULES)

# The symbolic state keys in CALVIN's order (the hash of the initial state depends on it).
STATE_VALUES: dict[str, tuple] = {
    "led": (0, 1),
    "lightbulb": (0, 1),
    "slider": ("right", "left"),
    "drawer": ("closed", "open"),
    "red_block": ("table", "slider_right", "slider_left"),
    "blue_block": ("table", "slider_right", "slider_left"),
    "pink_block": ("table", "slider_right", "slider_left"),
    "grasped": (0,),
}


def _holds(state: dict, condition: dict) -> bool:
    for key, want in condition.items():
        if isinstance(want, tuple):
            if state[key] not in want:
                return False
        elif state[key] != want:
            return False
    return True


def next_states(state: dict, task: str) -> list[dict]:
    """Symbolic states reachable by ``task`` from ``state`` (one per applicable rule)."""
    out = []
    for rule in TASK_RULES[task]:
        if _holds(state, rule.condition):
            new = dict(state)  # states are flat dicts of str/int
            new.update(rule.effect)
            out.append(new)
    return out


def apply_task(state: dict, task: str) -> dict:
    """The unique next state, or ValueError when the task does not apply exactly once."""
    states = next_states(state, task)
    if len(states) != 1:
        raise ValueError(f"task {task!r} has {len(states)} applicable rules in state {state}")
    return states[0]


def is_valid_chain(state: dict, chain) -> bool:
    """CALVIN's check: every task applies exactly once in turn; categories all distinct."""
    for task in chain:
        states = next_states(state, task)
        if len(states) != 1:
            return False
        state = states[0]
    categories = [TASK_CATEGORIES[t] for t in chain]
    return len(categories) == len(set(categories))


def initial_states() -> list[dict]:
    """The 192 evaluation start states: 1 or 2 blocks on the table, at most one per slider half."""
    out = []
    for values in product(*STATE_VALUES.values()):
        blocks = values[4:7]
        if blocks.count("table") in (1, 2) and blocks.count("slider_right") < 2 and blocks.count("slider_left") < 2:
            out.append(dict(zip(STATE_VALUES, values)))
    return out


@contextlib.contextmanager
def _numpy_seed(seed: int) -> Iterator[None]:
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def _chains_for_state(state: dict, count: int, index: int) -> list[tuple[str, ...]]:
    """CALVIN's rejection sampler for one start state.

    ``np.random.choice(names, 5, replace=False)`` is ``permutation(len(names))[:5]`` in numpy's
    legacy generator, and ``permutation(n)`` is ``shuffle(arange(n))``: shuffling a reset array
    in place consumes the same random numbers (verified by the conformance test) while skipping
    choice()'s and permutation()'s per-call overhead. About 7 million draws give the 1000 chains,
    so the loop is kept lean: the cheap category test runs first, and the symbolic check walks a
    table of (state, task) -> next state that ``next_states`` fills as the draws need it.
    """
    np.random.seed(index)
    n = len(TASK_NAMES)
    categories = [TASK_CATEGORIES[t] for t in TASK_NAMES]
    keys = tuple(state)
    start = tuple(state.values())
    transition: dict[tuple[tuple, int], tuple | None] = {}
    base = np.arange(n)
    draw = base.copy()
    shuffle = np.random.shuffle
    found: list[tuple[str, ...]] = []
    while len(found) < count:
        draw[:] = base
        shuffle(draw)
        first = draw[:5].tolist()
        if len({categories[i] for i in first}) != 5:
            continue
        current = start
        for i in first:
            step = transition.get((current, i), ())
            if step == ():
                states = next_states(dict(zip(keys, current)), TASK_NAMES[i])
                step = tuple(states[0].values()) if len(states) == 1 else None
                transition[(current, i)] = step
            if step is None:
                break
            current = step
        else:
            found.append(tuple(TASK_NAMES[i] for i in first))
    return found


def chain_counts(num_chains: int) -> list[int]:
    """How many chains CALVIN draws from each of the 192 start states, in their order."""
    return [len(part) for part in np.array_split(np.arange(num_chains), len(initial_states()))]


def calvin_shuffle(pairs: list) -> list:
    """CALVIN's final order: the (state, chain) list shuffled under a fresh ``np.random.seed(0)``.

    CALVIN draws the chains of state i in a worker process after ``np.random.seed(i)``; in the
    parent the seed-0 state is untouched by the workers, so the shuffle starts from seed 0.
    """
    saved = np.random.get_state()
    try:
        np.random.seed(0)
        # Shuffle an object array exactly as CALVIN shuffles its list of pairs.
        boxed = np.empty(len(pairs), dtype=object)
        boxed[:] = list(pairs)
        np.random.shuffle(boxed)
        return list(boxed)
    finally:
        np.random.set_state(saved)


def evaluation_chains(num_chains: int = 1000) -> list[tuple[dict, tuple[str, ...]]]:
    return [(dict(s), c) for s, c in _evaluation_chains(num_chains)]


@functools.lru_cache(maxsize=4)
def _evaluation_chains(num_chains: int) -> tuple:
    """CALVIN's (initial_state, 5-task chain) list, in CALVIN's order."""
    saved = np.random.get_state()
    try:
        pairs = []
        for i, (state, count) in enumerate(zip(initial_states(), chain_counts(num_chains))):
            for chain in _chains_for_state(state, count, i):
                pairs.append((state, chain))
    finally:
        np.random.set_state(saved)
    return tuple((dict(s), tuple(c)) for s, c in calvin_shuffle(pairs))


def fnv1_32(data: bytes, seed: int = 0) -> int:
    """FNV-1 32-bit hash (multiply, then xor) starting from ``seed`` as pyhash's ``fnv1_32`` does."""
    h = seed & 0xFFFFFFFF
    for byte in data:
        h = (h * 0x01000193) & 0xFFFFFFFF
        h ^= byte
    return h


def calvin_ordered(state: dict) -> dict:
    """``state`` with its keys in CALVIN's order (``STATE_VALUES``: led, lightbulb, slider, drawer, the
    three blocks, grasped). Why: CALVIN seeds a start state's block placement with a hash of
    ``str(state.values())``, which depends on the order of the dict's keys, and a state read back from
    JSON written with sorted keys (as the chain cache is) would otherwise be placed differently: without
    it, every evaluation that read its chains from the cache put the blocks of CALVIN's start states on
    other spots, at other yaws, than CALVIN does."""
    if set(state) != set(STATE_VALUES):
        missing, extra = sorted(set(STATE_VALUES) - set(state)), sorted(set(state) - set(STATE_VALUES))
        raise ValueError(f"not a CALVIN symbolic state: missing keys {missing}, unknown keys {extra}")
    return {k: state[k] for k in STATE_VALUES}


def state_hash(state: dict) -> int:
    """CALVIN's per-state seed: pyhash fnv1_32 of ``str(state.values())`` (UTF-16-LE, seed 0), the values
    taken in CALVIN's key order whatever the order of ``state`` (``calvin_ordered``)."""
    return fnv1_32(str(calvin_ordered(state).values()).encode("utf-16-le"))


def state_to_scene_obs(state: dict, spots: SceneSpots = CALVIN_SPOTS) -> tuple[np.ndarray, np.ndarray]:
    """Symbolic state -> (robot_obs, scene_obs) exactly as CALVIN's evaluation maps it."""
    robot_obs = np.array(spots.neutral_robot_obs, dtype=np.float64)
    table = [np.array(spots.block_table[0]), np.array(spots.block_table[1])]
    spot = {"slider_left": np.array(spots.block_slider_left), "slider_right": np.array(spots.block_slider_right)}
    with _numpy_seed(state_hash(state)):
        np.random.shuffle(table)
        scene = np.zeros(24)
        if state["slider"] == "left":
            scene[0] = spots.slider_left_value
        if state["drawer"] == "open":
            scene[1] = spots.drawer_open_value
        if state["lightbulb"] == 1:
            scene[3] = spots.switch_on_value
        scene[4] = state["lightbulb"]
        scene[5] = state["led"]
        red, blue, pink = state["red_block"], state["blue_block"], state["pink_block"]
        scene[6:9] = spot[red] if red in spot else table[0]
        scene[11] = np.random.uniform(*spots.block_yaw_range)
        if blue in spot:
            scene[12:15] = spot[blue]
        else:
            scene[12:15] = table[1] if red == "table" else table[0]
        scene[17] = np.random.uniform(*spots.block_yaw_range)
        scene[18:21] = spot[pink] if pink in spot else table[1]
        scene[23] = np.random.uniform(*spots.block_yaw_range)
    return robot_obs, scene
