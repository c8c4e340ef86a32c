import json

import numpy as np
import pytest

from el3dd_core.sim import layout as L
from el3dd_core.tasks.symbolic import (
    TASK_CATEGORIES, TASK_NAMES, _chains_for_state, apply_task, calvin_shuffle, chain_counts, evaluation_chains,
    calvin_ordered, fnv1_32, initial_states, is_valid_chain, state_hash, state_to_scene_obs,
)


def test_task_table_has_34_tasks_in_calvins_sampling_order():
    assert len(TASK_NAMES) == 34 and set(TASK_NAMES) == set(TASK_CATEGORIES)
    # CALVIN samples from its rule table, where stack/unstack precede the lights.
    assert TASK_NAMES.index("unstack_block") < TASK_NAMES.index("turn_on_lightbulb") < TASK_NAMES.index("push_into_drawer")


def test_192_initial_states():
    states = initial_states()
    assert len(states) == 192
    for s in states:
        blocks = [s["red_block"], s["blue_block"], s["pink_block"]]
        assert blocks.count("table") in (1, 2)


def _reference_in_drawing_order(reference_dir) -> list[dict]:
    """The reference chains unshuffled: CALVIN's final shuffle is a fixed permutation of 1000 places."""
    ref = json.loads((reference_dir / "calvin_eval_sequences.json").read_text())
    places = calvin_shuffle(list(range(len(ref))))  # places[k]: the drawn pair that lands at k
    drawn = [None] * len(ref)
    for k, place in enumerate(places):
        drawn[place] = ref[k]
    return drawn


def test_sampled_states_draw_calvins_chains_in_order(reference_dir):
    """A quarter of the start states (the default suite's share of the full check below; drawing all
    1000 chains takes ~45 s on a slow core), including the ones that need the most draws."""
    drawn = _reference_in_drawing_order(reference_dir)
    states, counts = initial_states(), chain_counts(1000)
    offsets = np.cumsum([0] + counts)
    checked = sorted({*range(0, 192, 4), 5, 8, 17, 55, 127})
    for i in checked:
        mine = _chains_for_state(states[i], counts[i], i)
        theirs = drawn[offsets[i]:offsets[i + 1]]
        assert [r["initial_state"] for r in theirs] == [states[i]] * counts[i]
        assert [list(c) for c in mine] == [r["tasks"] for r in theirs], f"state {i}"


def test_drawing_chains_leaves_numpys_global_generator_alone():
    # CALVIN's own order is checked above: a wrong final shuffle would put other states in each block.
    np.random.seed(7)
    expected = np.random.rand(3)
    np.random.seed(7)
    calvin_shuffle(list(range(10)))
    evaluation_chains(3)
    np.testing.assert_array_equal(np.random.rand(3), expected)


@pytest.mark.slow
def test_chains_match_calvin_exactly(reference_dir):
    ref = json.loads((reference_dir / "calvin_eval_sequences.json").read_text())
    got = evaluation_chains(1000)
    assert len(got) == len(ref) == 1000
    for (state, chain), r in zip(got, ref):
        assert state == r["initial_state"]
        assert list(chain) == r["tasks"]
        assert is_valid_chain(state, chain)


def test_initial_state_mapping_matches_calvin(reference_dir):
    ref = json.loads((reference_dir / "calvin_initial_states.json").read_text())
    by_key = {json.dumps(r["initial_state"], sort_keys=True): r for r in ref["states"]}
    assert len(by_key) == 192
    for state in initial_states():
        r = by_key[json.dumps(state, sort_keys=True)]
        assert str(state.values()) == r["hash_input"]
        assert state_hash(state) == r["fnv1_32"]
        robot_obs, scene_obs = state_to_scene_obs(state)
        np.testing.assert_allclose(scene_obs, r["scene_obs"], atol=1e-12)
        np.testing.assert_allclose(robot_obs, ref["robot_obs"], atol=1e-12)


def test_a_state_read_back_with_sorted_keys_is_placed_as_calvin_places_it():
    # Bug: the chain cache is JSON with sorted keys, and CALVIN's placement seed hashes
    # str(state.values()), so every evaluation that read its chains from the cache placed the blocks elsewhere.
    for state in initial_states():
        read_back = json.loads(json.dumps(state, sort_keys=True))
        assert list(read_back) != list(state)
        assert list(calvin_ordered(read_back)) == list(state)
        assert state_hash(read_back) == state_hash(state)
        for spots in (L.DESK_SPOTS, None):
            args = () if spots is None else (spots,)
            np.testing.assert_array_equal(state_to_scene_obs(read_back, *args)[1], state_to_scene_obs(state, *args)[1])


def test_a_state_in_any_key_order_matches_calvins_placement(reference_dir):
    ref = json.loads((reference_dir / "calvin_initial_states.json").read_text())
    for r in ref["states"][::8]:
        state = r["initial_state"]
        for order in (sorted(state), sorted(state, reverse=True)):
            shuffled = {k: state[k] for k in order}
            assert state_hash(shuffled) == r["fnv1_32"]
            np.testing.assert_allclose(state_to_scene_obs(shuffled)[1], r["scene_obs"], atol=1e-12)


def test_a_state_that_is_not_calvins_is_refused():
    state = dict(initial_states()[0])
    del state["grasped"]
    with pytest.raises(ValueError, match=r"missing keys \['grasped'\]"):
        state_hash(state)
    with pytest.raises(ValueError, match=r"unknown keys \['door'\]"):
        state_to_scene_obs({**initial_states()[0], "door": "open"})


def test_fnv1_known_values():
    # FNV-1 with seed 0: one byte b gives b; two bytes give b0 * prime ^ b1.
    assert fnv1_32(b"") == 0
    assert fnv1_32(b"a") == 0x61
    assert fnv1_32(b"ab") == ((0x61 * 0x01000193) & 0xFFFFFFFF) ^ 0x62


def test_desk_mapping_uses_desk_spots_and_same_seeds():
    state = initial_states()[5]
    _, calvin = state_to_scene_obs(state)
    _, desk = state_to_scene_obs(state, L.DESK_SPOTS)
    np.testing.assert_allclose(desk[[11, 17, 23]], calvin[[11, 17, 23]])  # same hashed yaws
    assert np.max(np.abs(desk[6:9] - calvin[6:9])) < 0.01  # block spots within 1 cm of CALVIN's


def test_apply_task_rejects_inapplicable():
    state = initial_states()[0]
    import pytest

    with pytest.raises(ValueError):
        apply_task(state, "place_in_drawer")
