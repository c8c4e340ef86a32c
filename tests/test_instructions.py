"""The instruction sets: CALVIN's annotations shipped as package data, and el3dd's desk sentences."""

from importlib import resources

import pytest

from el3dd_core.tasks.instructions import (CALVIN_ANNOTATIONS, EVAL_INSTRUCTIONS, INSTRUCTION_SETS, TRAIN_INSTRUCTIONS,
                                           check_instruction_set, evaluation_sentences, training_sentences)
from el3dd_core.tasks.symbolic import TASK_NAMES

FILES = ("new_playtable.yaml", "new_playtable_validation.yaml", "LICENSE")


def _packaged(name: str) -> bytes:
    return resources.files("el3dd_core.tasks").joinpath(CALVIN_ANNOTATIONS, name).read_bytes()


def test_packaged_annotations_are_calvins_byte_for_byte(reference_dir):
    ref = reference_dir / "calvin_annotations"
    if not ref.is_dir():
        pytest.skip("shared/reference/calvin_annotations is not present in this checkout")
    for name in FILES:
        assert _packaged(name) == (ref / name).read_bytes(), name


def test_calvin_sets_are_calvins_protocol():
    train, val = training_sentences("calvin"), evaluation_sentences("calvin")
    assert list(train) == list(TASK_NAMES) and list(val) == list(TASK_NAMES)
    assert sum(len(v) for v in train.values()) == 389
    assert len({s for v in train.values() for s in v}) == 389  # no sentence names two tasks
    assert not {s for v in train.values() for s in v} & set(val.values())
    assert val["open_drawer"] == "pull the handle to open the drawer"
    assert val["rotate_red_block_right"] == "take the red block and rotate it to the right"
    assert b"MIT License" in _packaged("LICENSE") and b"Oier Mees" in _packaged("LICENSE")


def test_no_el3dd_training_sentence_is_a_calvin_validation_sentence():
    calvin_val = set(evaluation_sentences("calvin").values())
    leaked = [(t, s) for t, v in TRAIN_INSTRUCTIONS.items() for s in v if s in calvin_val]
    assert leaked == []
    assert training_sentences("desk") == TRAIN_INSTRUCTIONS and evaluation_sentences("desk") == EVAL_INSTRUCTIONS
    for task in TASK_NAMES:  # the desk set's own held-out sentences stay held out
        assert len(TRAIN_INSTRUCTIONS[task]) == 10 and EVAL_INSTRUCTIONS[task] not in TRAIN_INSTRUCTIONS[task]


def test_unknown_set_is_refused():
    assert INSTRUCTION_SETS == ("calvin", "desk") and check_instruction_set("desk") == "desk"
    with pytest.raises(ValueError, match="--instructions must be calvin or desk, got 'held-out'"):
        evaluation_sentences("held-out")
    with pytest.raises(ValueError, match="must be calvin or desk"):
        training_sentences("ours")
