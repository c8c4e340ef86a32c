"""benchmarks/desk_subtask_positions.py: first vs later subtask counts and the expectation from first rates."""

import importlib
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its sibling ``report``
    return importlib.import_module("desk_subtask_positions")


def _chain(*subtasks):
    return {"subtasks": [{"task": t, "success": ok, "steps": 10} for t, ok in subtasks]}


def test_later_subtasks_are_compared_with_their_tasks_first_rates(bench):
    chains = [
        _chain(("a", True), ("b", False)),
        _chain(("a", False)),
        _chain(("b", True), ("a", True), ("c", True)),  # c never comes first: left out of the comparison
        _chain(("b", True), ("a", False)),
    ]
    r = bench.positions(chains)
    assert r["first"] == {"success": 3, "total": 4}
    # later: b once (first rate 2/2), a twice (first rate 1/2) -> expected 1 + 1 = 2; won: a once
    assert r["later"]["total"] == 3 and r["later"]["success"] == 1
    assert r["later"]["expected_from_first_rates"] == pytest.approx(2.0)
    assert r["later"]["expected_sd"] == pytest.approx(0.5 ** 0.5, abs=0.05)
    assert r["per_task"]["c"] == {"first": [0, 0], "later": [1, 1]}


def test_a_folder_without_chain_records_is_refused(bench, tmp_path):
    with pytest.raises(SystemExit, match="no chains"):
        bench._read_chains(tmp_path)
    (tmp_path / "chains-0-of-1.jsonl").write_text(json.dumps(_chain(("a", True))) + "\n{broken\n")
    with pytest.raises(SystemExit, match=r"chains-0-of-1.jsonl:2: not a JSON chain record"):
        bench._read_chains(tmp_path)
