"""benchmarks/desk_stats.py: ``seeds`` (one recipe over training seeds, the mean and its interval, and the refusals:
another recipe, a repeated seed, not a report), ``pair`` (two evaluations paired by chain index, the exact McNemar
test, per-task counts, and the refusals: other chains, not an evaluation folder) and ``eval-seeds`` (one policy over
evaluation seeds, the mean and its interval, the chains that end alike, and the refusals: another policy or
setting, a repeated seed, an unfinished evaluation)."""

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
RECIPE = {"benchmark": "desk_quality", "lr": 6e-4, "batch_size": 16, "chains": 100, "steps": None}
TASKS = ("open_drawer", "move_slider_left", "turn_on_led", "lift_red_block_table", "push_into_drawer")
PAIR_CONFIG = {"env": "desk", "chains": 4, "seed": 0, "step_budget": 360, "calvin_config": None}
EVAL_CONFIG = {"env": "desk", "chains": 4, "step_budget": 360, "calvin_config": None, "policy": "/runs/p/final_ema",
               "plan_pace": 0.012, "inference_steps": None, "replan_every": None}


@pytest.fixture()
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the script imports its sibling ``report``
    return importlib.import_module("desk_stats")


def test_the_subcommand_is_required_and_every_help_prints():
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_stats.py")], capture_output=True, text=True)
    assert r.returncode == 2 and "seeds" in r.stderr and "eval-seeds" in r.stderr
    for args in ([], ["seeds"], ["pair"], ["eval-seeds"]):
        r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_stats.py"), *args, "--help"], capture_output=True, text=True)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
        assert ("--out" in r.stdout) == bool(args)


# --- seeds ---------------------------------------------------------------------------------------------------


def _report(path: Path, seed: int, rates: list[float], **settings) -> Path:
    avg_len = sum(rates)
    path.write_text(json.dumps({**RECIPE, "train_seed": seed, "data_frames": 57000 + seed, "seconds": {"train": 3600 + seed},
                                **settings, "policies": {"el3dd": {"success_rates": rates, "avg_len": avg_len,
                                                                   "chains": 100, "train_steps": 13000 + seed}}}))
    return path


def test_mean_spread_and_interval_by_hand(bench, tmp_path):
    paths = [_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0]),
             _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1]),
             _report(tmp_path / "c.json", 2, [0.8, 0.5, 0.3, 0.2, 0.1])]
    s = bench.summarize_seeds(paths)
    assert s["seeds"] == 3
    assert s["success_1"]["mean"] == pytest.approx(0.7)
    assert s["success_1"]["sd"] == pytest.approx(0.1)
    half = 4.303 * 0.1 / 3 ** 0.5  # Student's t, 2 degrees of freedom
    assert s["success_1"]["ci95"] == pytest.approx([0.7 - half, 0.7 + half], abs=1e-4)
    assert s["avg_len"]["mean"] == pytest.approx((1.3 + 1.7 + 1.9) / 3, abs=1e-4)
    assert s["mean_success_rates"][1] == pytest.approx((0.4 + 0.5 + 0.5) / 3, abs=1e-4)
    assert [r["met"] for r in s["runs"]] == [False, True, True]
    assert s["seeds_meeting_target"] == 2
    assert s["mean_meets_target"] is True  # 70 % and 1.63
    assert [r["train_steps"] for r in s["runs"]] == [13000, 13001, 13002]


def test_mean_below_the_target_is_said(bench, tmp_path):
    paths = [_report(tmp_path / "a.json", 0, [0.76, 0.43, 0.26, 0.13, 0.04]),
             _report(tmp_path / "b.json", 1, [0.62, 0.36, 0.16, 0.07, 0.02])]
    s = bench.summarize_seeds(paths)
    assert s["seeds_meeting_target"] == 1 and s["mean_meets_target"] is False
    assert s["avg_len"]["mean"] == pytest.approx((1.62 + 1.23) / 2)


def test_one_seed_has_no_spread(bench, tmp_path):
    s = bench.summarize_seeds([_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0])])
    assert s["avg_len"]["sd"] is None and s["avg_len"]["ci95"] is None


def test_the_t_quantile_between_tabulated_degrees_is_the_wider(bench):
    assert bench.t975(11) == bench.T975[10]
    assert bench.t975(100) == bench.T975[30]


def test_settings_only_older_reports_lack_are_listed_not_refused(bench, tmp_path):
    paths = [_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], fps_update="per-observation"),
             _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1])]
    assert bench.summarize_seeds(paths)["settings_not_in_every_report"] == ["fps_update"]


def _run_seeds(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BENCHMARKS / "desk_stats.py"), "seeds", *map(str, args)], capture_output=True, text=True)


def test_another_recipe_is_refused_naming_the_setting(tmp_path):
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0])
    b = _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1], lr=1.2e-3)
    r = _run_seeds(a, b)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "lr differs" in r.stderr and "b.json: 0.0012" in r.stderr


def test_a_repeated_seed_and_a_bad_file_are_refused(tmp_path):
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0])
    b = _report(tmp_path / "b.json", 0, [0.7, 0.5, 0.3, 0.1, 0.1])
    r = _run_seeds(a, b)
    assert r.returncode != 0 and "same training seed" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    r = _run_seeds(a, bad)
    assert r.returncode != 0 and "bad.json: not a desk_quality report" in r.stderr and "Traceback" not in r.stderr


def test_the_report_is_written(tmp_path):
    out = tmp_path / "seeds.json"
    r = _run_seeds(_report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0]),
             _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1]), "--out", out)
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert report["benchmark"] == "desk_stats" and report["statistic"] == "seeds" and report["seeds"] == 2 and "machine" in report


def test_reports_averaging_more_evaluations_are_the_same_recipe(bench, tmp_path):
    """desk_quality.py --evaluations measures an hour more precisely; it does not change the recipe."""
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], evaluations=1)
    b = _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1], evaluations=3)
    b_report = json.loads(b.read_text())
    b_report["policies"]["el3dd"]["evaluations"] = [{"eval_seed": s} for s in range(3)]
    b.write_text(json.dumps(b_report))
    s = bench.summarize_seeds([a, b])
    assert [r["evaluations"] for r in s["runs"]] == [1, 3] and s["seeds"] == 2


def _runs(seed: int, vae: str, lr: float = 6e-4) -> dict:
    """desk_quality.py's ``runs``: each policy's train_config.json, which records its seed and its VAE's folder."""
    return {"el3dd": {"training": {"seed": seed, "vae": vae, "lr": lr}, "policy": {"plan_pace": 0.012}}}


def test_hours_differ_in_their_runs_seed_and_vae_folder_only(bench, tmp_path):
    """Each run's recorded training config names its own seed and VAE folder: still one recipe."""
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], runs=_runs(0, "/w/q0/vae"))
    b = _report(tmp_path / "b.json", 1, [0.8, 0.6, 0.3, 0.2, 0.1], runs=_runs(1, "/w/q1/vae"))
    assert bench.summarize_seeds([a, b])["seeds"] == 2
    c = _report(tmp_path / "c.json", 2, [0.7, 0.5, 0.3, 0.1, 0.1], runs=_runs(2, "/w/q2/vae", lr=1.2e-3))
    r = _run_seeds(a, c)
    assert r.returncode != 0 and "runs differs" in r.stderr and "Traceback" not in r.stderr


def test_settings_named_may_differ_are_listed_per_report_and_others_still_refused(tmp_path):
    """Hours stopped at step counts matched to another frame's hours: one recipe but for where they stopped."""
    a = _report(tmp_path / "a.json", 0, [0.6, 0.4, 0.2, 0.1, 0.0], steps=13000)
    b = _report(tmp_path / "b.json", 1, [0.7, 0.5, 0.3, 0.1, 0.1], steps=18123)
    r = _run_seeds(a, b)
    assert r.returncode != 0 and "steps differs" in r.stderr
    out = tmp_path / "seeds.json"
    r = _run_seeds(a, b, "--may-differ", "steps", "--out", out)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["settings_allowed_to_differ"] == {"steps": [13000, 18123]}
    c = _report(tmp_path / "c.json", 2, [0.7, 0.5, 0.3, 0.1, 0.1], steps=18123, lr=1.2e-3)
    r = _run_seeds(a, c, "--may-differ", "steps")
    assert r.returncode != 0 and "lr differs" in r.stderr


# --- pair ----------------------------------------------------------------------------------------------------


def _pair_evaluation(folder: Path, successes: dict[int, int], **config) -> Path:
    """An `el3dd evaluate` folder: chain i solves its first successes[i] subtasks, the k-th of task TASKS[k]."""
    folder.mkdir(parents=True)
    (folder / "eval_config.json").write_text(json.dumps({**PAIR_CONFIG, "policy": str(folder), **config}))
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
    a = _pair_evaluation(tmp_path / "a", {i: 1 if i < 42 else 0 for i in range(51)})
    b = _pair_evaluation(tmp_path / "b", {i: 0 if i < 42 else 1 for i in range(51)})
    r = bench.pair(bench.read_evaluation(a), bench.read_evaluation(b))
    assert (r["first_only_A"], r["first_only_B"]) == (42, 9)
    assert r["exact_mcnemar_p"] == 3.4e-06 and r["exact_mcnemar_p"] == pytest.approx(bench.exact_mcnemar(42, 9), rel=0.02)
    assert bench.significant(0.23951) == 0.24 and bench.significant(1.0) == 1.0


def test_pairs_by_chain_index_over_the_common_chains(bench, tmp_path):
    a = _pair_evaluation(tmp_path / "a", {0: 2, 1: 0, 2: 1, 3: 0})
    b = _pair_evaluation(tmp_path / "b", {2: 0, 0: 1, 1: 3})  # chain 3 not finished: left out
    r = bench.pair(bench.read_evaluation(a), bench.read_evaluation(b))
    assert r["chains"] == 3
    assert (r["first_only_A"], r["first_only_B"], r["both"]) == (1, 1, 1)
    assert r["A"]["success"] == [round(2 / 3, 3), round(1 / 3, 3), 0.0, 0.0, 0.0] and r["A"]["avg_len"] == 1.0
    assert r["B"]["avg_len"] == round(4 / 3, 3)
    ta = r["A"]
    assert ta["tasks"] == {"open_drawer": "2/3", "move_slider_left": "1/2", "turn_on_led": "0/1"}
    assert ta["solved"] == 3 and ta["attempted"] == 6 and ta["solved_after_120_steps"] == 2
    assert r["same_course"] == 0 and ta["numerics"] == ["unrecorded"]
    again = bench.pair(bench.read_evaluation(a), bench.read_evaluation(_pair_evaluation(tmp_path / "a2", {0: 2, 1: 0, 2: 1})))
    assert again["same_course"] == 3  # a repeat ends every chain's subtasks alike
    reseeded = bench.pair(bench.read_evaluation(a), bench.read_evaluation(_pair_evaluation(tmp_path / "a3", {0: 2, 1: 0}, seed=1)))
    assert reseeded["chains"] == 2 and (reseeded["A"]["seed"], reseeded["B"]["seed"]) == (0, 1)  # same chains, other noise


def test_evaluations_of_other_chains_are_refused(bench, tmp_path):
    a = _pair_evaluation(tmp_path / "a", {0: 1})
    b = _pair_evaluation(tmp_path / "b", {0: 1}, chains=20)
    with pytest.raises(ValueError, match="chains differ"):
        bench.pair(bench.read_evaluation(a), bench.read_evaluation(b))
    c = _pair_evaluation(tmp_path / "c", {1: 1})
    with pytest.raises(ValueError, match="no finished chain in common"):
        bench.pair(bench.read_evaluation(a), bench.read_evaluation(c))


def test_a_folder_that_is_not_an_evaluation_is_one_line(tmp_path):
    a = _pair_evaluation(tmp_path / "a", {0: 1})
    (tmp_path / "empty").mkdir()
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_stats.py"), "pair", str(a), str(tmp_path / "empty")],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert r.stderr.strip() == f"{tmp_path / 'empty'}: no eval_config.json (not an el3dd evaluation folder)"
    out = tmp_path / "pair.json"
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_stats.py"), "pair", str(a), str(a), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert report["both"] == 1 and report["statistic"] == "pair" and "machine" in report


def test_a_desk_quality_report_pairs_with_an_evaluation_of_its_chains(bench, tmp_path):
    """A report's chain_successes stand for an evaluation with `el3dd evaluate`'s defaults."""
    report = tmp_path / "desk_quality.json"
    report.write_text(json.dumps({"chains": 4, "policies": {"el3dd": {"chain_successes": [2, 0, 1, 0]}}}))
    b = _pair_evaluation(tmp_path / "b", {0: 0, 1: 1, 2: 3, 3: 0})
    r = bench.pair(bench.read_report(report), bench.read_evaluation(b))
    assert (r["chains"], r["first_only_A"], r["first_only_B"], r["both"]) == (4, 1, 1, 1)
    assert r["A"]["success"][0] == 0.5 and r["A"]["avg_len"] == 0.75 and r["A"]["tasks"] == {}
    other = _pair_evaluation(tmp_path / "c", {0: 1}, step_budget=1140)
    with pytest.raises(ValueError, match="step_budget differ"):
        bench.pair(bench.read_report(report), bench.read_evaluation(other))
    report.write_text(json.dumps({"chains": 4, "policies": {}}))
    with pytest.raises(bench.ResultsError, match="not a desk_quality report with el3dd's chain_successes"):
        bench.read_report(report)


def test_evaluations_told_other_instruction_sets_do_not_pair(bench, tmp_path):
    old = _pair_evaluation(tmp_path / "old", {0: 1, 1: 0})  # from before --instructions: the desk's sentences
    desk = _pair_evaluation(tmp_path / "desk", {0: 0, 1: 1}, instructions="desk")
    calvin = _pair_evaluation(tmp_path / "calvin", {0: 0, 1: 1}, instructions="calvin")
    assert bench.pair(bench.read_evaluation(old), bench.read_evaluation(desk))["chains"] == 2
    with pytest.raises(ValueError, match=r"different chains or sentences \(instructions differ\)"):
        bench.pair(bench.read_evaluation(old), bench.read_evaluation(calvin))
    report = tmp_path / "report.json"
    report.write_text(json.dumps({"chains": 2, "policies": {"el3dd": {"chain_successes": [1, 0]}}}))
    assert bench.read_report(report)[0]["instructions"] == "desk"  # reports from before eval_instructions
    report.write_text(json.dumps({"chains": 4, "eval_instructions": "calvin", "policies": {"el3dd": {"chain_successes": [1, 0, 0, 0]}}}))
    assert bench.pair(bench.read_report(report), bench.read_evaluation(calvin))["chains"] == 2


# --- eval-seeds ----------------------------------------------------------------------------------------------


def _seed_evaluation(folder: Path, seed: int, lengths: list[int], **config) -> Path:
    """An `el3dd evaluate` folder whose chain i solved its first lengths[i] subtasks."""
    folder.mkdir(parents=True)
    (folder / "eval_config.json").write_text(json.dumps({**EVAL_CONFIG, "seed": seed, **config}))
    lines = [json.dumps({"index": i, "success": s, "numerics": "abcd1234",
                         "subtasks": [{"task": "open_drawer", "success": k < s, "steps": 50} for k in range(min(s + 1, 5))]})
             for i, s in enumerate(lengths)]
    (folder / "chains-0-of-1.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_mean_spread_and_chains_alike_by_hand(bench, tmp_path):
    a = _seed_evaluation(tmp_path / "a", 0, [2, 0, 1, 3])  # 75 %, 1.5
    b = _seed_evaluation(tmp_path / "b", 1, [2, 1, 0, 1])  # 75 %, 1.0
    c = _seed_evaluation(tmp_path / "c", 2, [2, 1, 1, 0])  # 75 %, 1.0
    s = bench.summarize_eval_seeds([a, b, c])
    assert s["evaluations"] == 3 and s["chains"] == 4 and [r["seed"] for r in s["runs"]] == [0, 1, 2]
    assert s["avg_len"]["mean"] == pytest.approx(3.5 / 3, abs=1e-4)
    sd = (((1.5 - 3.5 / 3) ** 2 + 2 * (1.0 - 3.5 / 3) ** 2) / 2) ** 0.5
    assert s["avg_len"]["sd"] == pytest.approx(sd, abs=1e-4)
    half = 4.303 * sd / 3 ** 0.5
    assert s["avg_len"]["ci95"] == pytest.approx([3.5 / 3 - half, 3.5 / 3 + half], abs=1e-4)
    assert s["success_1"]["sd"] == 0.0 and s["chains_same_length_in_all"] == 1  # only chain 0 ends at 2 in all
    assert s["evaluations_meeting_target"] == 1 and not s["mean_meets_target"]
    assert s["runs"][0]["numerics"] == ["abcd1234"]


def test_refusals_name_the_folder_and_the_problem(bench, tmp_path):
    a = _seed_evaluation(tmp_path / "a", 0, [1, 1, 1, 1])
    with pytest.raises(SystemExit, match="same seed"):
        bench.summarize_eval_seeds([a, _seed_evaluation(tmp_path / "again", 0, [1, 1, 1, 1])])
    with pytest.raises(SystemExit, match=r"b: evaluated with a different plan_pace"):
        bench.summarize_eval_seeds([a, _seed_evaluation(tmp_path / "b", 1, [1, 1, 1, 1], plan_pace=None)])
    with pytest.raises(SystemExit, match=r"c: 1 of 4 chains have no result yet \(first: 3\)"):
        bench.summarize_eval_seeds([a, _seed_evaluation(tmp_path / "c", 1, [1, 1, 1])])
    r = subprocess.run([sys.executable, str(BENCHMARKS / "desk_stats.py"), "eval-seeds", str(a), str(tmp_path / "none")],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "none: no eval_config.json" in r.stderr and "Traceback" not in r.stderr
