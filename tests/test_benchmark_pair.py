"""benchmarks/desk_pair.py: two evaluations paired by chain index, the exact McNemar test, per-task counts,
and the refusals (other chains, not an evaluation folder)."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
TASKS = ("open_drawer", "move_slider_left", "turn_on_led", "lift_red_block_table", "push_into_drawer")
CONFIG = {"env": "desk", "chains": 4, "seed": 0, "step_budget": 360, "calvin_config": None}


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its sibling ``report``
    return importlib.import_module("desk_pair")


def _evaluation(folder: Path, successes: dict[int, int], **config) -> Path:
    """An `el3dd evaluate` folder: chain i solves its first successes[i] subtasks, the k-th of task TASKS[k]."""
    folder.mkdir(parents=True)
    (folder / "eval_config.json").write_text(json.dumps({**CONFIG, "policy": str(folder), **config}))
    lines = []
    for i, s in successes.items():
        subtasks = [{"task": TASKS[k], "success": k < s, "steps": 200 if k == 0 else 50} for k in range(min(s + 1, 5))]
        lines.append(json.dumps({"index": i, "success": s, "subtasks": subtasks}))
    (folder / "chains-0-of-1.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_exact_mcnemar_matches_the_binomial_by_hand(bench):
    assert bench.exact_mcnemar(0, 0) == 1.0
    assert bench.exact_mcnemar(3, 3) == 1.0
    assert bench.exact_mcnemar(0, 5) == pytest.approx(2 / 32)
    assert bench.exact_mcnemar(1, 6) == pytest.approx(2 * (1 + 7) / 128)
    assert bench.exact_mcnemar(6, 1) == bench.exact_mcnemar(1, 6)


def test_a_small_p_value_is_reported_in_significant_figures_not_as_zero(bench, tmp_path):
    """Bug: the report rounded p to 4 decimals, so 42 chains solved by A alone against 9 by B
    (p = 3.4e-06) read as p = 0.0."""
    a = _evaluation(tmp_path / "a", {i: 1 if i < 42 else 0 for i in range(51)})
    b = _evaluation(tmp_path / "b", {i: 0 if i < 42 else 1 for i in range(51)})
    r = bench.pair(bench.read_evaluation(a), bench.read_evaluation(b))
    assert (r["first_only_A"], r["first_only_B"]) == (42, 9)
    assert r["exact_mcnemar_p"] == 3.4e-06 and r["exact_mcnemar_p"] == pytest.approx(bench.exact_mcnemar(42, 9), rel=0.02)
    assert bench.significant(0.23951) == 0.24 and bench.significant(1.0) == 1.0


def test_pairs_by_chain_index_over_the_common_chains(bench, tmp_path):
    a = _evaluation(tmp_path / "a", {0: 2, 1: 0, 2: 1, 3: 0})
    b = _evaluation(tmp_path / "b", {2: 0, 0: 1, 1: 3})  # chain 3 not finished: left out
    r = bench.pair(bench.read_evaluation(a), bench.read_evaluation(b))
    assert r["chains"] == 3
    assert (r["first_only_A"], r["first_only_B"], r["both"]) == (1, 1, 1)
    assert r["A"]["success"] == [round(2 / 3, 3), round(1 / 3, 3), 0.0, 0.0, 0.0] and r["A"]["avg_len"] == 1.0
    assert r["B"]["avg_len"] == round(4 / 3, 3)
    ta = r["A"]
    assert ta["tasks"] == {"open_drawer": "2/3", "move_slider_left": "1/2", "turn_on_led": "0/1"}
    assert ta["solved"] == 3 and ta["attempted"] == 6 and ta["solved_after_120_steps"] == 2
    assert r["same_course"] == 0 and ta["numerics"] == ["unrecorded"]
    again = bench.pair(bench.read_evaluation(a), bench.read_evaluation(_evaluation(tmp_path / "a2", {0: 2, 1: 0, 2: 1})))
    assert again["same_course"] == 3  # a repeat ends every chain's subtasks alike
    reseeded = bench.pair(bench.read_evaluation(a), bench.read_evaluation(_evaluation(tmp_path / "a3", {0: 2, 1: 0}, seed=1)))
    assert reseeded["chains"] == 2 and (reseeded["A"]["seed"], reseeded["B"]["seed"]) == (0, 1)  # same chains, other noise


def test_evaluations_of_other_chains_are_refused(bench, tmp_path):
    a = _evaluation(tmp_path / "a", {0: 1})
    b = _evaluation(tmp_path / "b", {0: 1}, chains=20)
    with pytest.raises(ValueError, match="chains differ"):
        bench.pair(bench.read_evaluation(a), bench.read_evaluation(b))
    c = _evaluation(tmp_path / "c", {1: 1})
    with pytest.raises(ValueError, match="no finished chain in common"):
        bench.pair(bench.read_evaluation(a), bench.read_evaluation(c))


def test_a_folder_that_is_not_an_evaluation_is_one_line(tmp_path):
    a = _evaluation(tmp_path / "a", {0: 1})
    (tmp_path / "empty").mkdir()
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_pair.py"), str(a), str(tmp_path / "empty")],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert r.stderr.strip() == f"{tmp_path / 'empty'}: no eval_config.json (not an el3dd evaluation folder)"
    out = tmp_path / "pair.json"
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_pair.py"), str(a), str(a), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["both"] == 1


def test_a_desk_quality_report_pairs_with_an_evaluation_of_its_chains(bench, tmp_path):
    """A report's chain_successes stand for an evaluation with `el3dd evaluate`'s defaults."""
    report = tmp_path / "desk_quality.json"
    report.write_text(json.dumps({"chains": 4, "policies": {"el3dd": {"chain_successes": [2, 0, 1, 0]}}}))
    b = _evaluation(tmp_path / "b", {0: 0, 1: 1, 2: 3, 3: 0})
    r = bench.pair(bench.read_report(report), bench.read_evaluation(b))
    assert (r["chains"], r["first_only_A"], r["first_only_B"], r["both"]) == (4, 1, 1, 1)
    assert r["A"]["success"][0] == 0.5 and r["A"]["avg_len"] == 0.75 and r["A"]["tasks"] == {}
    other = _evaluation(tmp_path / "c", {0: 1}, step_budget=1140)
    with pytest.raises(ValueError, match="step_budget differ"):
        bench.pair(bench.read_report(report), bench.read_evaluation(other))
    report.write_text(json.dumps({"chains": 4, "policies": {}}))
    with pytest.raises(bench.ResultsError, match="not a desk_quality report with el3dd's chain_successes"):
        bench.read_report(report)


def test_evaluations_told_other_instruction_sets_do_not_pair(bench, tmp_path):
    old = _evaluation(tmp_path / "old", {0: 1, 1: 0})  # from before --instructions: the desk's sentences
    desk = _evaluation(tmp_path / "desk", {0: 0, 1: 1}, instructions="desk")
    calvin = _evaluation(tmp_path / "calvin", {0: 0, 1: 1}, instructions="calvin")
    assert bench.pair(bench.read_evaluation(old), bench.read_evaluation(desk))["chains"] == 2
    with pytest.raises(ValueError, match=r"different chains or sentences \(instructions differ\)"):
        bench.pair(bench.read_evaluation(old), bench.read_evaluation(calvin))
    report = tmp_path / "report.json"
    report.write_text(json.dumps({"chains": 2, "policies": {"el3dd": {"chain_successes": [1, 0]}}}))
    assert bench.read_report(report)[0]["instructions"] == "desk"  # reports from before eval_instructions
    report.write_text(json.dumps({"chains": 4, "eval_instructions": "calvin", "policies": {"el3dd": {"chain_successes": [1, 0, 0, 0]}}}))
    assert bench.pair(bench.read_report(report), bench.read_evaluation(calvin))["chains"] == 2
